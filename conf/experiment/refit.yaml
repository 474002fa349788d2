# @package _global_
# A new safety ensemble for a trained, fixed policy: collect with the policy's weights (from
# init_from, given on the command line) and train only a fresh ensemble on its rollouts, from
# the method's start poses. The recipe of experiments/individual_duke_cpu/README.md, "The filter":
#   python -m psp.train +experiment=refit human=Duke init_from=runs/mirror8 seed=1 hydra.run.dir=runs/refit
# For a policy trained without env.mirror_left add env.mirror_left=false (init_from warns otherwise).
defaults:
  - individual
  - _self_
pipeline:
  stages: [policy]  # one training run (the recipe's safety stage is this, inside the run folder)
algo:
  train_policy: false  # PPO's update and GAE are skipped; the actor and critic stay init_from's
  start_align: 0.0     # the policy's own start distribution: the method's
  start_align_until: 0.5  # no effect at start_align 0; the value the reported refits' configs hold
  # the schedule runs over 2 M frames, collection stops at 1.27 M (rounded up to 1,273,600): run
  # longer, the quantile ensemble grew less cautious (README, "What we tried": 99.9 % at 2.06 M)
  total_frames: 2000000
  stop_frames: 1270000
env:
  l_max: 30.0  # the heads' target, as the policy's run (conf/experiment/individual_cpu.yaml)
safety:
  epochs: 4
  encoder:
    channels: [32, 64]  # twice the CPU preset's: the failing steps predicted 10-19 mm instead of 28-30
  expectile: 0.1  # over-prediction costs 9x under-prediction (README, "What we tried")
  # extra training states around the GS lines (psp/objectives/pose_states.py): without them an
  # ensemble lets every near-wall state through (README, "What we tried", near-wall rates)
  pose_states:
    num_states: 3200
    offset_mm: 5.0
    tilt_rad: 0.15
    depth_mm: [-5.0, 25.0]
  # the filter of the reported numbers (README, "The filter"): the tip region's forward step + 0.5 mm of
  # motion noise, the ablation that reads the simulator's true tip region (the run-time rule: max_step)
  margin_mode: true_region
  margin: 0.5
