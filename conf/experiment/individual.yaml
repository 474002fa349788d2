# @package _global_
# Individual protocol (SPEC section 11): train and test on one human, all levels, both sides.
#   python -m psp.train +experiment=individual human=Duke
# `human` is required (checked in psp.train against anatomy.humans).
protocol: individual
