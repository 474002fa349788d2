# Root of the training config: python -m psp.train +experiment=individual human=Duke
# Schemas: psp/config/schema.py (typed; a misspelt key or a wrong type fails at start, naming it).
# Groups: anatomy (which humans, levels, sides), env (simulator + observation preset),
# model (actor-critic CNN preset), algo (PPO), safety (ensemble + filter), logger,
# experiment (+experiment=individual|crossval|smoke: small deltas over these defaults).
defaults:
  - train_schema
  - anatomy: synthetic
  - env: cpu
  - model: cpu
  - algo: ppo
  - safety: ensemble
  - logger: default
  - _self_

protocol: null        # individual | crossval | smoke: set by +experiment=...; none chosen is refused
human: null           # individual / smoke: required, one of anatomy.humans
holdout: null         # crossval: required, one of anatomy.humans
seed: 0
device: cpu
num_threads: 1        # torch CPU threads; the CPU is shared, keep it at 1-2
resume: null          # a run folder: continue it from checkpoints/last.pt
init_from: null       # a run folder or .pt: start actor + critic from its weights (new run)

checkpoint:
  every_batches: 10
  best_metric: train/return
  best_mode: max

evaluation:
  episodes: 200       # method section 10
  num_envs: 50
  deterministic: true

# Evaluation episode sets, fixed before any run and disjoint from each other and from the training seeds
# (psp/config/episode_sets.py, checked at start; docs/evaluation.md, "Episode sets"). A set that guided a
# choice is validation from then on; the test set is evaluated once per final artefact.
episodes:
  validation: {seed: 100000000, episodes: 400}  # every choice (lambda, margin, checkpoint, stop) and eval.json
  test: {seed: 200000000, episodes: 200, safe_rate_episodes: 1000}  # reported: 200 episodes + 1,000 for the safe rate

# the stages this run folder holds (docs/training.md, "The pipeline"): policy | safety | select | test;
# +experiment=individual / crossval run all four. stage=<one of them> runs only that one.
stage: all
pipeline:
  stages: [policy]
  import_check_episodes: 20  # the import gate before training on anatomy=nifti / mesh (0 = off)
  safety:
    total_frames: 0
    stop_frames: null
    seed_offset: 1
    overrides: null
  select:
    lmbdas: [0.0, 1.0, 2.0, 4.0, 6.0, 8.0, 12.0]
    safe_rate_pct: 100.0

hydra:
  run:
    # protocol__human__seed__timestamp-<4 random hex>; resume=<folder> continues in that folder.
    # A run takes its folder exclusively (psp.training.resume.prepare_run): docs/training.md, "Run folders".
    dir: ${psp_run_dir:${resume},runs/${protocol}__${psp_run_tag:${protocol},${human},${holdout}}__${seed}__${now:%Y%m%d-%H%M%S}-${psp_unique:}}
  sweep:
    dir: multirun/${now:%Y%m%d-%H%M%S}-${psp_unique:}
    # protocol__human__seed__<job number>-<the job's other overrides>: one folder per job, whatever is swept
    subdir: ${protocol}__${psp_run_tag:${protocol},${human},${holdout}}__${seed}__${psp_sweep_job:${hydra.job.num},${hydra.job.override_dirname}}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [protocol, human, holdout, seed, experiment, resume, logger.mode, logger.progress_bar]
