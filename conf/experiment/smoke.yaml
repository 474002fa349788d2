# @package _global_
# Smoke run: the whole pipeline (anatomy, env, PPO + safety ensemble, checkpoints, final
# evaluation without/with the filter) in well under a minute on CPU. Tiny observation grid,
# one level, a few thousand frames; it proves the wiring, not learning.
#   python -m psp.train +experiment=smoke
protocol: smoke
human: Duke
anatomy:
  levels: [L3]
env:
  num_envs: 16
  horizon: 32
  obs_shape: [16, 16, 8]
  obs_cell: 8.0
  approach_shaping: [0.2, 10.0]  # exercised here; see conf/experiment/individual.yaml
algo:
  total_frames: 2048
  frames_per_batch: 512
  ppo_epochs: 2
  minibatch_size: 256
  start_align: 1.0        # the curriculum: 1.0, 0.5, 0, 0 for the four batches (until 0.5)
  start_align_until: 0.5
evaluation:
  episodes: 16
  num_envs: 16
checkpoint:
  every_batches: 2
# every stage of the pipeline (docs/pipeline.md) on a toy budget: a safety stage of two batches, two
# lambdas on 16 validation episodes, 16 + 16 test episodes
pipeline:
  stages: [policy, safety, select, test]
  safety:
    total_frames: 1024
    overrides:
      algo:
        start_align: 0.0
  select:
    lmbdas: [0.0, 2.0]
episodes:
  validation:
    episodes: 16
  test:
    episodes: 16
    safe_rate_episodes: 16
