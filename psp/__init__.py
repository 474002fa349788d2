"""psp: safe deep reinforcement learning for pedicle-screw drilling planning.

Subpackages
-----------
psp.anatomy   label grids, procedural humans, NIfTI/mesh import, gold-standard planner
psp.sim       pure batched torch simulator (drill pose, cylinder sampling, motion, safety,
              reward, observation); imports neither torchrl, hydra, wandb nor open3d
psp.envs      TorchRL EnvBase adapter and Gymnasium wrapper
psp.models    CNN encoders, actor, critic, safety ensemble
psp.objectives PPO and safety-head losses
"""

__version__ = "0.1.0"
