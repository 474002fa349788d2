# CPU preset for the 32 x 32 x 16 CPU observation (conf/env/cpu.yaml).
# Convs with kernel = stride (non-overlapping 4^3 then 2^3 patches): 32x32x16 -> 8x8x4 x 16
# -> 4x4x2 x 32 -> 128 features. On this project's 2-core CPU Conv3d cost is dominated by
# the first layer over all 16k cells, so it reads one "value" channel (docs/training.md).
encoder:
  channels: [16, 32]
  kernel_sizes: [4, 2]
  strides: [4, 2]
  paddings: [0, 0]
  feature_dim: 128
  encoding: value
  embedding_dim: 4
  activation: elu
actor_hidden: [128]
critic_hidden: [128]
share_encoder: true
activation: elu
# initial action probabilities (0 forward, 1 backward, 2/3 +-y, 4/5 +-z, 6/7 +-beta, 8/9 +-gamma,
# 10 none): a uniform policy never reaches bone (forward and backward cancel), so exploration
# starts forward-biased, with the rotations that align the drill (docs/training.md)
action_prior: [0.25, 0.05, 0.05, 0.05, 0.05, 0.05, 0.075, 0.075, 0.1, 0.1, 0.05]
