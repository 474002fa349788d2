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
