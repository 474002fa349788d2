# @package _global_
# Cross-validation protocol (SPEC section 11): train on the other humans of anatomy.humans
# with the per-axis [0.9, 1.1] scaling augmentation at every reset, test on the held-out one.
#   python -m psp.train +experiment=crossval holdout=Fats
# `holdout` is required (checked in psp.train against anatomy.humans).
protocol: crossval
