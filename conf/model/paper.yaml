# Paper-size preset for the 100 x 100 x 20 observation (conf/env/paper.yaml), for a GPU.
# 100x100x20 -> 50x50x10 x 32 -> 25x25x5 x 64 -> 13x13x3 x 64 -> 7x7x2 x 64 -> 512 features.
encoder:
  channels: [32, 64, 64, 64]
  kernel_sizes: [4, 3, 3, 3]
  strides: [2, 2, 2, 2]
  paddings: [1, 1, 1, 1]
  feature_dim: 512
  encoding: onehot
  embedding_dim: 4
  activation: elu
actor_hidden: [256]
critic_hidden: [256]
share_encoder: true
activation: elu
# initial action probabilities (0 forward, 1 backward, 2/3 +-y, 4/5 +-z, 6/7 +-beta, 8/9 +-gamma,
# 10 none): a uniform policy never reaches bone (forward and backward cancel), so exploration
# starts forward-biased, with the rotations that align the drill (docs/training.md)
action_prior: [0.25, 0.05, 0.05, 0.05, 0.05, 0.05, 0.075, 0.075, 0.1, 0.1, 0.05]
