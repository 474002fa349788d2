"""Training the safe agent (method sections 9 and 11), one job per module.

- ``trainer``: the loop: collector, PPO epochs, safety epochs, curriculum; ``start_trainer``.
- ``episodes``: the episode tracker and the per-batch summaries of the training rollouts.
- ``minibatch``: the minibatch gather of the epochs.
- ``schedules``: learning-rate schedule and start-pose curriculum over the run's frames.
- ``metrics``: the metrics logger (CSV + wandb).
- ``checkpoints``: the checkpoint format, save/load, resume and init_from of a trainer.
- ``resume``: a run's config before it starts (provenance, the overrides a resume accepts).
- ``run_folder``: the run folder's layout, atomic writes, git provenance, logged metrics.
- ``process``: torch threads and allocator settings of a run's process.
- ``cli``: how a command fails: one line and exit status 2 for a user error, no folder left behind.

Entry point: ``python -m psp.train`` (it runs the trainer, then ``psp.evaluation.after_training``).
"""
