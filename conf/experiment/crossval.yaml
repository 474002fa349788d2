# @package _global_
# Cross-validation protocol (SPEC section 11): train on the other humans of anatomy.humans
# with the per-axis [0.9, 1.1] scaling augmentation at every reset, test on the held-out one.
#   python -m psp.train +experiment=crossval holdout=Fats
# `holdout` is required (checked in psp.train against anatomy.humans).
protocol: crossval
env:
  # 32 drills x 200 steps = algo.frames_per_batch: every batch holds whole episodes. All drills
  # reset together and every episode lasts the horizon, so a shorter batch would hold one
  # phase of the episode only (air, soft tissue or bone) and PPO's updates would swing with it.
  num_envs: 32
