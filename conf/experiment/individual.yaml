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
  # potential-based approach shaping (docs/simulator.md): pays alignment with the GS while the
  # drill approaches; it telescopes, so it cannot be farmed. Not in the SPEC: set [0.0, 0.0] for
  # the SPEC's reward. Measured in experiments/individual_duke_cpu/RESULTS.md (with it the Duke
  # run reached 50 % of GS penetration at 0.37 M frames, without it 17 %).
  approach_shaping: [0.2, 10.0]
algo:
  # start-pose curriculum (docs/training.md): starts blended towards the GS axis, falling
  # linearly to the SPEC's start distribution over the first half of training
  start_align: 1.0
  start_align_until: 0.5
