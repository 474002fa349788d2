# @package _global_
# Evaluation (python -m psp.evaluate, not psp.train) of a learned policy with the true-region filter
# (the ablation that reads the true tip region; the reported numbers) on six episode seeds of 200
# (1,200 episodes), one job per seed, then pooled:
#   python -m psp.evaluate -m +experiment=filter_seeds run=runs/refit_counts_s1 "pool=[runs/refit_counts_s2]" \
#       hydra.sweep.dir=multirun/duke_pool
#   python -m psp.diagnose seeds multirun/duke_pool --pedicles
# Other episodes: seed=6000,7000,8000,9000,10000,11000 on the command line replaces the seeds below.
# The filter and its lambda: experiments/individual_duke_cpu/README.md, "The filter".
filter: with
figures: false
episodes: 200                # per seed (custom seeds: the rows say episode_set custom, docs/evaluation.md)
safety:
  margin_mode: true_region   # the filter's margin: the tip's true region's forward step (the ablation) ...
  margin: 0.5                # ... + 0.5 mm of motion noise
  lmbda: 6                   # the smallest lambda at 100 % on seeds 12345, 1000-5000 (pool of two)
hydra:
  sweeper:
    params:
      seed: 12345,1000,2000,3000,4000,5000
