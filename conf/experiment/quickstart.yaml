# @package _global_
# The first run of a new user (`make run`): the individual recipe on the CPU preset, sized to about
# 12 minutes on two cores. Its schedules (learning rate, start-pose curriculum) run over its own
# frames, so it ends the same way on any machine; it learns the approach and most of the depth, not
# the full recipe's result (+experiment=individual_cpu: 3.2 M frames, about 70 minutes of one core,
# experiments/individual_duke_cpu/README.md).
#   python -m psp.train +experiment=quickstart human=Duke
defaults:
  - individual_cpu
  - _self_
human: Duke
num_threads: 2
algo:
  total_frames: 576000  # 90 batches of 6,400 frames
  stop_frames: null
  start_align_until: 0.3
evaluation:
  episodes: 50
