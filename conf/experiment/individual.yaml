# @package _global_
# Individual protocol (SPEC section 11): train and test on one human, all levels, both sides.
#   python -m psp.train +experiment=individual human=Duke
# `human` is required (checked in psp.train against anatomy.humans).
protocol: individual
env:
  # 32 drills x 200 steps = algo.frames_per_batch: every batch holds whole episodes. All drills
  # reset together and every episode lasts the horizon, so a shorter batch would hold one
  # phase of the episode only (air, soft tissue or bone) and PPO's updates would swing with it.
  num_envs: 32
