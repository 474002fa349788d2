# Evaluation (method section 10, the paper's Table 2): python -m psp.evaluate <one of>
#   run=<run folder>                 learned policy, without and with the filter
#   checkpoint=<file.pt>             the same from a checkpoint file
#   policy=gs_follower|random human=Duke   scripted reference rows
#   gather=<folder>                  combine run folders / evaluations under it into Table 2
# Schema: psp/evaluation/config.py (typed; a misspelt key fails at start). docs/evaluation.md.
defaults:
  - evaluate_schema
  - anatomy: synthetic   # scripted policies only; a run uses its own anatomy (+ anatomy.* overrides)
  - optional env: cpu    # scripted policies only; a run uses its own env (+ env.* overrides)
  - _self_

run: null
checkpoint: null
which: last              # last | best
policy: null             # gs_follower | random
human: null              # null = the run's test human; a name or a list [Duke, Ella]
episode_set: null        # validation | test: the run's episode set (episodes.*); null = validation (custom: seed=)
episodes: null           # per policy and human; null = the set's (validation 400, test 200: method section 10)
num_envs: null           # drills per batch; null = all episodes in one batch
seed: null               # a custom seed (rows record episode_set custom); null = the set's; shared by every policy
deterministic: true      # argmax actions
filter: both             # both | without | with
lambdas: []              # extra filter lambdas (trade-off table + plot), e.g. [0,0.5,1,2,4]
safety:                  # filter overrides on top of the checkpoint's (null = keep)
  lmbda: null
  margin: null
  margin_mode: null      # constant | max_step | true_region (ablation: reads the true tip region)
  true_side_guard: null  # true: the ablation that backs out of sideways / turning steps, read from the true state
  source: null           # oracle: the privileged shield, the true l_safe for the ensemble ("... oracle (privileged)")
references: []           # scripted policies on the same episodes, e.g. [gs_follower,random]
pool: []                 # run folders (their <which>.pt) / checkpoints whose safety ensembles join the filter (heads pooled), e.g. [runs/B]
device: cpu
num_threads: 1
gather: null
gather_evaluate: true    # gather: evaluate run folders without an evaluation
figures: true
figure_episodes: 6
mesh: false              # PLY export of the first trajectory (open3d)
grade_tolerance_mm: null # breach <= this is grade A; null = half a voxel

hydra:
  run:
    # <timestamp>-<4 random hex>: a new folder per evaluation; one that holds results is refused
    dir: ${psp_eval_dir:${run},${checkpoint},${policy},${human},${gather}}/${now:%Y%m%d-%H%M%S}-${psp_unique:}
  sweep:
    dir: multirun/evaluate/${now:%Y%m%d-%H%M%S}-${psp_unique:}
    subdir: ${psp_sweep_job:${hydra.job.num},${hydra.job.override_dirname}}  # <job number>-<overrides>
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [run, checkpoint, gather, hydra.launcher, hydra/launcher]
