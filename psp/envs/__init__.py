"""TorchRL environment (and Gymnasium vector wrapper) over the batched simulator; no physics here.

- ``DrillEnv``: ``torchrl.envs.EnvBase`` with batch size [N] over ``psp.sim.Simulator``.
- ``make_env``: builds a ``DrillEnv`` from an env config (conf/env/*.yaml), instances or an
  anatomy selection, num_envs, seed, device; what training and evaluation call.
- ``DrillVectorEnv`` (``psp.envs.gym``): ``gymnasium.vector.VectorEnv`` wrapper, cost in info["cost"].

Keys, specs and semantics: docs/environment.md.
"""

from psp.envs.drill_env import (
    FINE_OBS_KEY,
    FLOAT_INFO_KEYS,
    INFO_KEYS,
    PRIVILEGED_KEY,
    PRIVILEGED_KEYS,
    DrillEnv,
)
from psp.envs.factory import ENV_KEYS, build_sampler, make_env, split_env_config

__all__ = ["DrillEnv", "make_env", "build_sampler", "split_env_config", "DrillVectorEnv", "ENV_KEYS",
           "INFO_KEYS", "FLOAT_INFO_KEYS", "PRIVILEGED_KEY", "PRIVILEGED_KEYS", "FINE_OBS_KEY"]


def __getattr__(name: str):
    # the Gymnasium wrapper is imported on first use (gymnasium is not needed for TorchRL training)
    if name == "DrillVectorEnv":
        from psp.envs.gym import DrillVectorEnv

        return DrillVectorEnv
    raise AttributeError(f"module 'psp.envs' has no attribute {name!r}")
