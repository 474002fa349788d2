"""Gymnasium vector-env wrapper: the batched simulator for users of other RL libraries.

    venv = DrillVectorEnv(make_env(cfg, instances, num_envs=16))      # or DrillVectorEnv.make(...)
    obs, info = venv.reset(seed=0)
    obs, reward, terminated, truncated, info = venv.step(venv.action_space.sample())
    info["cost"]                      # float32[N] c_t, as Safety-Gymnasium reports it

A ``gymnasium.vector.VectorEnv`` over a ``DrillEnv`` (which holds the simulator): one simulator
step for all N envs per ``step``; NumPy arrays out.

- observation: uint8[N, X, Y, Z] (``single_observation_space`` = Box(0, 2, (X, Y, Z), uint8));
  action: int[N] in 0..10 (``single_action_space`` = Discrete(11)). With ``mirror_left`` both are the
  mirror image's on left-side instances (docs/simulator.md, "Canonical side").
- reward float32[N]; terminated bool[N] (always False: an unsafe state does not end an
  episode); truncated bool[N] (step >= horizon).
- info: "cost" float32[N], and ``INFO_KEYS`` ("safe_distance", "penetration_mm", "damage_mm",
  "tip_region", "instance", "r_bone", "r_dam", "r_enter", "r_recover", "r_align"), each with its
  Gymnasium mask "_<key>" (all True: every env reports every key every step).
- autoreset (``metadata["autoreset_mode"]``): ``NEXT_STEP`` (Gymnasium's default) or
  ``SAME_STEP``. NEXT_STEP: the step after an episode ends resets those envs and ignores their
  actions; it returns their first observation with reward 0, cost 0 and terminated / truncated
  False. SAME_STEP: an ending env is reset inside the same ``step``; the returned observation is
  the new episode's first, the last one is in info["final_obs"] (object array, None for envs
  that did not end) and the last info in info["final_info"] (with masks "_final_obs",
  "_final_info").
- ``reset(seed=s)`` re-seeds the env's generator (same seed, same actions -> same episodes);
  ``reset(options={"reset_mask": bool[N]})`` resets only the masked envs.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from tensordict import TensorDictBase

from psp.envs.drill_env import INFO_KEYS, DrillEnv
from psp.sim.motion import NUM_ACTIONS


class DrillVectorEnv(gymnasium.vector.VectorEnv):
    """Gymnasium ``VectorEnv`` over a ``DrillEnv``.

    Args:
        env: the TorchRL env (its simulator must build the observation).
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (default) or ``SAME_STEP`` (or their names).
    """

    def __init__(self, env: DrillEnv, autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP):
        if not env.sim.config.observation:
            raise ValueError("DrillVectorEnv needs the observation: build the env with observation=True")
        mode = AutoresetMode(autoreset_mode) if isinstance(autoreset_mode, str) else autoreset_mode
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {mode}")
        self.env = env
        self.num_envs = env.num_envs
        self.metadata = {"autoreset_mode": mode}
        self.render_mode = None
        shape = tuple(env.sim.config.obs_shape)
        self.single_observation_space = gymnasium.spaces.Box(0, 2, shape=shape, dtype=np.uint8)
        self.single_action_space = gymnasium.spaces.Discrete(NUM_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._td: TensorDictBase | None = None
        self._autoreset = np.zeros(self.num_envs, dtype=bool)

    @classmethod
    def make(cls, *args, autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, **kwargs) -> DrillVectorEnv:
        """``DrillVectorEnv(psp.envs.make_env(*args, **kwargs))``."""
        from psp.envs.factory import make_env

        return cls(make_env(*args, **kwargs), autoreset_mode=autoreset_mode)

    # ------------------------------------------------------------------ conversion
    def _info(self, td: TensorDictBase, zero: np.ndarray | None = None) -> dict[str, Any]:
        """Per-env info arrays [N] (+ Gymnasium's all-True masks); ``zero`` bool[N] zeroes the
        cost (envs whose "step" was an autoreset, not a transition)."""
        info: dict[str, Any] = {}
        for k in INFO_KEYS:
            v = td.get(k).reshape(self.num_envs).cpu().numpy()
            if k == "cost" and zero is not None:
                v = np.where(zero, 0.0, v).astype(v.dtype)
            info[k] = v
            info[f"_{k}"] = np.ones(self.num_envs, dtype=bool)
        return info

    def _obs(self, td: TensorDictBase) -> np.ndarray:
        return td.get("observation").cpu().numpy()

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset all envs (or ``options["reset_mask"]`` bool[N]); ``seed`` re-seeds the generator
        (one int; a list must hold a single value, since the N envs share one generator)."""
        if seed is not None:
            if isinstance(seed, (list, tuple)):
                if len(set(seed)) != 1:
                    raise ValueError("DrillVectorEnv has one generator for all envs: pass one int seed")
                seed = seed[0]
            self.env.set_seed(int(seed))
        mask = None if options is None else options.get("reset_mask")
        if mask is None or self._td is None:
            td = self.env.reset()
            self._autoreset[:] = False
        else:
            mask = np.asarray(mask)
            if mask.dtype != bool or mask.shape != (self.num_envs,):
                raise ValueError(f'options["reset_mask"] must be bool[{self.num_envs}], got '
                                 f"{mask.dtype}{list(mask.shape)}")
            td = self._reset_where(mask)
            self._autoreset[mask] = False
        self._td = td
        return self._obs(td), self._info(td)

    def _reset_where(self, mask: np.ndarray) -> TensorDictBase:
        """Reset the masked envs, keeping the others' current values."""
        td = self._td.clone()
        td.set("_reset", torch.as_tensor(mask, device=self.env.device).reshape(self.num_envs, 1))
        return self.env.reset(td)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions)
        if a.shape != (self.num_envs,):
            raise ValueError(f"actions must have shape ({self.num_envs},), got {a.shape}")
        if not np.issubdtype(a.dtype, np.integer):
            raise TypeError(f"actions must be integers in 0..{NUM_ACTIONS - 1}, got dtype {a.dtype}")
        td = self._td.exclude("reward", "done", "terminated", "truncated")
        td.set("action", torch.as_tensor(a, dtype=torch.int64, device=self.env.device))
        nxt = self.env.step(td).get("next")
        reward = nxt.get("reward").reshape(-1).cpu().numpy().astype(np.float32)
        terminated = nxt.get("terminated").reshape(-1).cpu().numpy().copy()
        truncated = nxt.get("truncated").reshape(-1).cpu().numpy().copy()
        mode = self.metadata["autoreset_mode"]
        if mode == AutoresetMode.NEXT_STEP:
            redo = self._autoreset.copy()
            if redo.any():
                # these envs ended last step: their stepped values are discarded for a fresh start
                self._td = nxt
                nxt = self._reset_where(redo)
                reward[redo] = 0.0
                terminated[redo] = False
                truncated[redo] = False
            info = self._info(nxt, zero=redo)
            self._autoreset = terminated | truncated
            self._td = nxt
            return self._obs(nxt), reward, terminated, truncated, info
        # SAME_STEP: ended envs restart now; their last observation / info go to final_*
        info = self._info(nxt)
        ended = terminated | truncated
        self._td = nxt
        if ended.any():
            obs_last = self._obs(nxt)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended):
                final_obs[i] = obs_last[i]
            final_info = {k: v.copy() for k, v in info.items()}
            info["final_obs"], info["_final_obs"] = final_obs, ended.copy()
            info["final_info"], info["_final_info"] = final_info, ended.copy()
            self._td = self._reset_where(ended)
            # as in gymnasium's SyncVectorEnv: the info of a restarted env is its reset info
            fresh = self._info(self._td)
            for k in INFO_KEYS:
                info[k] = np.where(ended, fresh[k], info[k]).astype(info[k].dtype)
        return self._obs(self._td), reward, terminated, truncated, info

    def close_extras(self, **kwargs) -> None:
        self.env.close()


__all__ = ["DrillVectorEnv"]
