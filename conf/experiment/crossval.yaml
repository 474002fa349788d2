# @package _global_
# Cross-validation protocol (method section 11): train on the other humans of anatomy.humans with the
# per-axis [0.9, 1.1] scaling augmentation at every reset, test on the held-out one. The individual
# recipe (conf/experiment/individual.yaml: its shaping, mirror, discount, curriculum, l_max, ensemble,
# filter and pipeline), measured on the Fats hold-out (experiments/crossval_fats_cpu/README.md).
#   python -m psp.train +experiment=crossval holdout=Fats
# `holdout` is required (checked in psp.train against anatomy.humans).
defaults:
  - individual
  - _self_
protocol: crossval
algo:
  stop_frames: 3100000  # rounded up to 3,104,000 (485 batches), where the reported Fats policy stopped
