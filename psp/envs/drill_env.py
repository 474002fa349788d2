"""TorchRL environment over the batched simulator (``psp.sim.Simulator``): a thin adapter.

    env = DrillEnv(instances, num_envs=64, device="cpu", seed=0, horizon=200)
    td = env.reset()                       # TensorDict [64]
    td = env.rand_step(td)                 # or env.rollout(200, policy)

No physics lives here: ``_reset`` and ``_step`` call ``Simulator.reset`` / ``Simulator.step``
and copy the outputs into a TensorDict with the leading batch dim [N]. Every spec is declared
once in ``_make_specs``. Keys (N = num_envs; all per-env scalars carry a trailing 1, like
"reward"):

    observation      uint8[N, X, Y, Z] in {0, 1, 2}  (0 empty, 1 drill, 2 surface point; absent
                     when SimConfig.observation is False)
    observation_fine uint8[N, *fine_obs_shape]        the same points and drill in the finer box of
                     SimConfig.fine_obs_shape / fine_obs_cell / fine_obs_center (absent when off)
    action           int64[N] in 0..10                (psp.sim.motion: 0 forward ... 10 no move)
                     With SimConfig.mirror_left, "observation", "observation_fine" and "action" of a
                     left-side instance are those of its mirror image (docs/simulator.md, "Canonical
                     side"); "privileged" stays the world's.
    reward           float[N, 1]                      r = w1 r_bone + w2 r_dam + w3 r_enter + w4 r_recover + r_align
    cost             float[N, 1] in {0, 1}            c_t = 1 - safe_t  (an observation key, see below)
    done, terminated, truncated   bool[N, 1]          terminated is always False (an unsafe state does
                                                      not end the episode); truncated = step >= horizon
    safe_distance    float[N, 1] mm in [0, l_max]     l_safe of the current pose (the safety ensemble's target)
    penetration_mm   float[N, 1]                      b_t
    damage_mm        float[N, 1]                      m_t
    tip_region       int64[N, 1] in 0..3              air, soft, cortical, cancellous (the motion row)
    instance         int64[N, 1]                      index into env.instances
    r_bone, r_dam, r_enter, r_recover  float[N, 1]    the reward's terms, unweighted (logging)
    r_align          float[N, 1]                      approach shaping Phi(s') - Phi(s) (0 unless
                                                      SimConfig.approach_shaping is set; weighted)
    privileged/      (when privileged=True) the true state, for scripted policies and analysis:
        tip float[N, 3], rot float[N, 3, 3] (columns e_x, e_y, e_z), gs_entry, gs_exit,
        gs_direction float[N, 3]: world frame of the episode's (scaled) anatomy, mm.

Everything except reward and done flags lives in the observation spec, so after a step TorchRL's
``step_mdp`` carries it to the root: the root's "safe_distance", "tip_region" and "cost"
always describe the state whose "observation" sits beside them (what the safety filter and
the safety loss read). A learning agent must read only "observation" (and "observation_fine");
"privileged" is the
simulator's ground truth.

Resets: ``tensordict["_reset"]`` bool[N, 1] resets only the masked envs (``Simulator.reset``
muxes with ``torch.where``). ``env.reset(tip=..., rot=..., instance=..., scale=...)`` starts
every env from a given pose / instance / scale (float[N, 3], float[N, 3, 3], int64[N],
float[N, 3]) instead of the drawn ones (evaluation from fixed poses, tests).

Randomness: one ``torch.Generator`` on ``device``, created in ``__init__`` from ``seed`` and
re-seeded by ``set_seed``; the same seed and the same actions give the same rollout.

Validation (``validate=True``, the default): the action's dtype, shape and range and the current
pose's finiteness are checked in ``_step`` (one reduction and one host sync per step); the
``_reset`` mask's dtype and shape always, and reset poses always (finite, orthonormal).
``validate=False`` removes the per-step sync for speed once a policy is known to be correct.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from psp.core.instance import Instance
from psp.sim import InstanceSampler, SimConfig, SimState, Simulator, World
from psp.sim.motion import NUM_ACTIONS, REGION_NAMES
from psp.sim.observation import FINE_OBS_KEY
from psp.sim.state import tensor_fields

PRIVILEGED_KEY = "privileged"
PRIVILEGED_KEYS: tuple[str, ...] = ("tip", "rot", "gs_entry", "gs_exit", "gs_direction")
#: float[N, 1] per-step values copied from the simulator's outputs (same names)
FLOAT_INFO_KEYS: tuple[str, ...] = (
    "cost", "safe_distance", "penetration_mm", "damage_mm", "r_bone", "r_dam", "r_enter", "r_recover", "r_align",
)
#: every per-step key besides "observation", "reward" and the done flags
INFO_KEYS: tuple[str, ...] = (*FLOAT_INFO_KEYS, "tip_region", "instance")

SamplerArg = InstanceSampler | Callable[[Sequence[Instance]], InstanceSampler] | None


class DrillEnv(EnvBase):
    """Batched pedicle-drilling env: N independent drills, one ``Simulator`` step per ``env.step``.

    Args:
        instances: the (human, level, side) instances the sampler draws from (>= 1).
        config: ``SimConfig`` (or None for the defaults); ``sim_overrides`` are applied on top.
        num_envs: N, the batch size.
        sampler: which instance (and per-axis scale) each reset draws: an ``InstanceSampler``, a
            callable ``instances -> InstanceSampler`` (e.g. a Hydra ``_partial_`` of
            ``InstanceSampler.from_instances``), or None (uniform, no scaling).
        device: where the simulator's tables, the state and the outputs live.
        seed: seed of the env's generator (every random draw: instances, start poses, surface
            noise, motion noise).
        validate: check actions at every step (one host sync); see the module docstring.
        privileged: add the "privileged" key group (true pose and gold standard).
        world: the simulator's precomputed ``World`` of ``instances`` (``psp.sim.build_world``),
            shared with other envs over the same instances (e.g. ``world=train_env.sim.world``
            for an evaluation env); None builds it (see ``Simulator``).
        **sim_overrides: ``SimConfig`` fields (e.g. ``horizon=50``), so that config keys are
            constructor keywords.
    """

    batch_locked = True

    def __init__(self, instances: Sequence[Instance], config: SimConfig | None = None, num_envs: int = 64, *,
                 sampler: SamplerArg = None, device: torch.device | str = "cpu", seed: int = 0,
                 validate: bool = True, privileged: bool = True, world: World | None = None, **sim_overrides):
        instances = list(instances)
        if not instances:
            raise ValueError("DrillEnv needs at least one Instance (got an empty list); build them with "
                             "psp.anatomy.library.build_instances or psp.envs.make_env")
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        for inst in instances:
            d = float(inst.gs.d_mm)
            if not d > 0 or d != d or d == float("inf"):
                raise ValueError(f"instance {inst.name} has drill diameter gs.d_mm={d}; it must be a finite "
                                 "number > 0 mm (d = diameter_ratio * pedicle width: re-plan the instance)")
        n = int(num_envs)
        device = torch.device(device)
        super().__init__(device=device, batch_size=torch.Size([n]))
        if callable(sampler) and not isinstance(sampler, InstanceSampler):
            sampler = sampler(instances)
        if sampler is not None and not isinstance(sampler, InstanceSampler):
            raise TypeError(f"sampler must be an InstanceSampler, a callable instances -> InstanceSampler or "
                            f"None, got {type(sampler).__name__}")
        self.sim = Simulator(instances, config, sampler=sampler, device=device, world=world, **sim_overrides)
        self.instances = instances
        self.num_envs = n
        self.validate = bool(validate)
        self.privileged = bool(privileged)
        self._generator = torch.Generator(device=device)
        self._generator.manual_seed(int(seed))
        self._state: SimState | None = None
        # GS end points per instance in the unscaled anatomy, float[I, 3]
        self._gs_entry = torch.tensor([list(i.gs.entry) for i in self.instances], dtype=torch.float32, device=device)
        self._gs_exit = torch.tensor([list(i.gs.exit) for i in self.instances], dtype=torch.float32, device=device)
        self._make_specs()

    # ------------------------------------------------------------------ specs
    @property
    def config(self) -> SimConfig:
        return self.sim.config

    @property
    def sampler(self) -> InstanceSampler:
        return self.sim.sampler

    @property
    def state(self) -> SimState:
        """The simulator state of the N drills (after the first reset)."""
        if self._state is None:
            raise RuntimeError("the env has no state yet: call env.reset() first")
        return self._state

    def _make_specs(self) -> None:
        n, dev, cfg = self.num_envs, self.device, self.sim.config
        one = (n, 1)
        obs = {}
        if cfg.observation:
            obs["observation"] = Bounded(low=0, high=2, shape=(n, *cfg.obs_shape), dtype=torch.uint8, device=dev)
        if self.sim.fine_obs_shape is not None:
            high = 255 if cfg.fine_obs_counts else 2  # counts: 1 + points per cell (psp/sim/observation.py)
            obs[FINE_OBS_KEY] = Bounded(low=0, high=high, shape=(n, *self.sim.fine_obs_shape), dtype=torch.uint8,
                                        device=dev)
        obs["cost"] = Bounded(low=0.0, high=1.0, shape=one, dtype=torch.float32, device=dev)
        obs["safe_distance"] = Bounded(low=0.0, high=float(cfg.l_max), shape=one, dtype=torch.float32, device=dev)
        for k in FLOAT_INFO_KEYS[2:]:
            obs[k] = Unbounded(shape=one, dtype=torch.float32, device=dev)
        obs["tip_region"] = Categorical(n=len(REGION_NAMES), shape=one, dtype=torch.int64, device=dev)
        obs["instance"] = Categorical(n=len(self.instances), shape=one, dtype=torch.int64, device=dev)
        if self.privileged:
            obs[PRIVILEGED_KEY] = Composite(
                tip=Unbounded(shape=(n, 3), dtype=torch.float32, device=dev),
                rot=Unbounded(shape=(n, 3, 3), dtype=torch.float32, device=dev),
                gs_entry=Unbounded(shape=(n, 3), dtype=torch.float32, device=dev),
                gs_exit=Unbounded(shape=(n, 3), dtype=torch.float32, device=dev),
                gs_direction=Unbounded(shape=(n, 3), dtype=torch.float32, device=dev),
                shape=(n,), device=dev,
            )
        self.observation_spec = Composite(obs, shape=(n,), device=dev)
        self.action_spec = Categorical(n=NUM_ACTIONS, shape=(n,), dtype=torch.int64, device=dev)
        self.reward_spec = Unbounded(shape=one, dtype=torch.float32, device=dev)
        self.full_done_spec = Composite(
            done=Categorical(n=2, shape=one, dtype=torch.bool, device=dev),
            terminated=Categorical(n=2, shape=one, dtype=torch.bool, device=dev),
            truncated=Categorical(n=2, shape=one, dtype=torch.bool, device=dev),
            shape=(n,), device=dev,
        )

    # ------------------------------------------------------------------ helpers
    def _pack(self, state: SimState, out: dict[str, torch.Tensor], reward: bool) -> TensorDict:
        """Simulator outputs -> the env's TensorDict [N] (reward and done flags included)."""
        n = self.num_envs
        td = {}
        for key in ("observation", FINE_OBS_KEY):
            if key in out:
                td[key] = out[key]
        for k in FLOAT_INFO_KEYS:
            td[k] = out[k].float().reshape(n, 1)
        td["tip_region"] = out["tip_region"].long().reshape(n, 1)
        td["instance"] = state.instance.reshape(n, 1)
        if self.privileged:
            td[PRIVILEGED_KEY] = TensorDict(self._privileged(state), batch_size=[n], device=self.device)
        if reward:
            td["reward"] = out["reward"].float().reshape(n, 1)
            truncated = out["truncated"].reshape(n, 1)
        else:
            truncated = torch.zeros(n, 1, dtype=torch.bool, device=self.device)
        td["truncated"] = truncated
        td["terminated"] = torch.zeros_like(truncated)
        td["done"] = truncated.clone()
        return TensorDict(td, batch_size=[n], device=self.device)

    def _privileged(self, state: SimState) -> dict[str, torch.Tensor]:
        """True pose and the episode's gold standard, world mm of the scaled anatomy.

        The simulator scales the anatomy about the vertebra centre c (``InstanceSampler``):
        x_world = c + k * (x_anatomy - c), so the GS end points map the same way and the GS
        direction is the unit vector between them.
        """
        c = self.sim.world.center[state.grid]  # float[N, 3]; the simulator's scaling centre
        k = state.scale
        entry = c + k * (self._gs_entry[state.instance] - c)
        exit_ = c + k * (self._gs_exit[state.instance] - c)
        direction = exit_ - entry
        direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return {"tip": state.tip, "rot": state.rot, "gs_entry": entry, "gs_exit": exit_, "gs_direction": direction}

    def _reset_mask(self, tensordict: TensorDictBase | None) -> torch.Tensor | None:
        """bool[N] from ``tensordict["_reset"]`` (bool[N, 1] or bool[N]); None = reset all."""
        if tensordict is None or "_reset" not in tensordict.keys():
            return None
        mask = tensordict.get("_reset")
        n = self.num_envs
        if mask.dtype != torch.bool:
            raise TypeError(f'"_reset" must be a bool tensor of shape [{n}, 1], got dtype {mask.dtype}')
        if tuple(mask.shape) not in ((n, 1), (n,)):
            raise ValueError(f'"_reset" must have shape [{n}, 1] (one flag per env, like "done"), '
                             f"got {list(mask.shape)}")
        return mask.reshape(n).to(self.device)

    def _start_overrides(self, **kw) -> dict[str, torch.Tensor | None]:
        """Check reset overrides (tip, rot, instance, scale): shape, finiteness, ranges."""
        n = self.num_envs
        shapes = {"tip": (n, 3), "rot": (n, 3, 3), "instance": (n,), "scale": (n, 3)}
        unknown = set(kw) - set(shapes)
        if unknown:
            raise TypeError(f"unknown reset argument(s) {sorted(unknown)}; DrillEnv.reset takes "
                            f"{sorted(shapes)} (and set_state, which it ignores)")
        out = {}
        for name, shape in shapes.items():
            v = kw.get(name)
            if v is None:
                out[name] = None
                continue
            v = torch.as_tensor(v, device=self.device)
            if tuple(v.shape) != shape:
                raise ValueError(f"reset {name} must have shape {list(shape)}, got {list(v.shape)}")
            if name == "instance":
                if v.is_floating_point() or v.dtype == torch.bool:
                    raise TypeError(f"reset instance must be an integer tensor, got {v.dtype}")
                if bool(((v < 0) | (v >= len(self.instances))).any()):
                    raise ValueError(f"reset instance values must lie in 0..{len(self.instances) - 1}, "
                                     f"got {v.unique().tolist()}")
            else:
                v = v.float()
                if not bool(torch.isfinite(v).all()):
                    raise ValueError(f"reset {name} contains NaN or inf: a drill pose must be finite")
                if name == "rot":
                    err = (v.transpose(1, 2) @ v - torch.eye(3, device=self.device)).abs().amax()
                    det = torch.linalg.det(v)
                    if bool(err > 1e-3) or bool((det < 0).any()):
                        raise ValueError("reset rot must be rotation matrices (orthonormal, det +1, columns "
                                         f"e_x, e_y, e_z); max |R^T R - I| = {float(err):.2e}")
                if name == "scale" and bool((v <= 0).any()):
                    raise ValueError("reset scale must be > 0 per axis")
            out[name] = v
        return out

    # ------------------------------------------------------------------ EnvBase hooks
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        kwargs.pop("set_state", None)  # no state to honour: a reset always draws (or takes) a start
        start = self._start_overrides(**kwargs)
        mask = self._reset_mask(tensordict)
        if self._state is None:
            # first reset: every env starts (a partial mask has nothing to keep yet)
            state, out = self.sim.initial_state(self.num_envs, self._generator, **start)
        else:
            if mask is None:
                mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
            state, out = self.sim.reset(self._state, mask, self._generator, **start)
        self._state = state
        return self._pack(state, out, reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = self.state
        action = tensordict.get("action")
        if self.validate:
            action = self._check_action(action, state)
        state, out = self.sim.step(state, action.reshape(self.num_envs), self._generator)
        self._state = state
        return self._pack(state, out, reward=True)

    def _check_action(self, action: torch.Tensor, state: SimState | None = None) -> torch.Tensor:
        """Action dtype / shape (free) and range, plus the current pose's finiteness: one
        reduction and one host sync for both."""
        n = self.num_envs
        if action.is_floating_point() or action.dtype == torch.bool or action.is_complex():
            raise TypeError(f'"action" must be an integer tensor (indices 0..{NUM_ACTIONS - 1}), got {action.dtype}')
        if tuple(action.shape) not in ((n,), (n, 1)):
            raise ValueError(f'"action" must have shape [{n}] (one index per env), got {list(action.shape)}')
        bad = ((action < 0) | (action >= NUM_ACTIONS)).reshape(n)
        if state is not None:
            nan_pose = ~(torch.isfinite(state.tip).all(-1) & torch.isfinite(state.rot).flatten(1).all(-1))
            flag = bad | nan_pose
        else:
            nan_pose, flag = None, bad
        if bool(flag.any()):  # the one host sync of a validated step
            if bool(bad.any()):
                a = action.reshape(n)
                raise ValueError(f'"action" values must lie in 0..{NUM_ACTIONS - 1}; got '
                                 f"{sorted(set(a[bad].tolist()))} (envs {bad.nonzero()[:, 0].tolist()[:10]})")
            raise FloatingPointError(f"the drill pose of env(s) {nan_pose.nonzero()[:, 0].tolist()[:10]} is NaN or "
                                     "inf: reset them (a reset pose is checked; a non-finite state is a simulator bug)")
        return action

    def to(self, device: torch.device | str) -> DrillEnv:
        """Move the simulator (grids, tables), the state and the specs to ``device``.

        The generator cannot move: a new one on ``device`` is seeded from the old one, so the
        stream stays deterministic but differs from a fresh env with the same seed there.
        """
        device = torch.device(device)
        same = device.type == self.device.type and (device.index is None or device.index == self.device.index)
        if same:
            return self
        seed = int(torch.randint(0, 2**62, (1,), generator=self._generator, device=self.device))
        self.sim.to(device)
        if self._state is not None:
            self._state = self._state.to(device)
        self._gs_entry = self._gs_entry.to(device)
        self._gs_exit = self._gs_exit.to(device)
        self._generator = torch.Generator(device=device)
        self._generator.manual_seed(seed)
        return super().to(device)

    def snapshot(self) -> dict[str, Any]:
        """What continues this env exactly: {"state": {field: tensor} of the drills' ``SimState`` (CPU copies;
        None before the first reset), "generator": the generator's state (uint8 tensor)}. With ``restore`` a
        resumed training run draws the same starts, noise and motion as one that never stopped."""
        copy = None if self._state is None else self._state.to("cpu").clone()
        state = None if copy is None else {n: getattr(copy, n) for n in tensor_fields()}
        return {"state": state, "generator": self._generator.get_state()}

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Continue from ``snapshot()`` (moved to this env's device); ValueError when it has another number
        of drills or other state fields (the env was built otherwise)."""
        state = snapshot["state"]
        if state is not None:
            names = sorted(tensor_fields())
            if sorted(state) != names:
                raise ValueError(f"env snapshot holds the fields {sorted(state)}, this simulator's state {names}")
            n = int(state["tip"].shape[0])
            if n != self.num_envs:
                raise ValueError(f"env snapshot holds {n} drills, this env has num_envs={self.num_envs}")
            self._state = SimState(**{k: v.to(self.device) for k, v in state.items()})
        self._generator.set_state(snapshot["generator"])

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._generator.manual_seed(int(seed))

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(num_envs={self.num_envs}, instances={len(self.instances)}, "
                f"obs={self.sim.obs_shape}, horizon={self.sim.config.horizon}, device={self.device})")
