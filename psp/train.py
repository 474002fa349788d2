"""Train the safe agent (SPEC sections 9 and 11): PPO actor-critic + safety ensemble.

    python -m psp.train +experiment=individual human=Duke
    python -m psp.train +experiment=crossval holdout=Fats
    python -m psp.train +experiment=smoke                      # a minute on CPU
    python -m psp.train resume=runs/individual__Duke__0__20250101-120000 algo.total_frames=4000000

Wiring only: the config (conf/, schemas in psp.config) picks the anatomy, the env, the models
(psp.models), the losses (psp.objectives) and the run folder (psp.runs). Each collected batch
trains PPO (``ppo_epochs`` passes) and then the safety ensemble (``safety.epochs`` passes, its
own optimiser) on the same frames. Metrics are stepped by collected frames.
"""

from __future__ import annotations

import logging
import math
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from psp import runs
from psp.config import PROTOCOLS, TrainConfig
from psp.evaluation.metrics import angle_to_gs
from psp.models import Agent, SafetyFilter, make_agent
from psp.models.actor_critic import CRITIC_FEATURES_KEY, FEATURES_KEY, OBS_KEY
from psp.objectives import PPO_LOSS_TERMS, WEIGHTS_KEY, SafetyEnsembleLoss, make_ppo_loss
from psp.objectives.pose_states import GSPoseStates
from psp.sim.motion import NO_MOVE
from psp.sim.observation import FINE_OBS_KEY

log = logging.getLogger("psp.train")

PPO_DIAGNOSTICS = ("entropy", "kl_approx", "clip_fraction", "explained_variance")
INFO_KEYS = ("penetration_mm", "damage_mm")
POSE_KEY = "pose_state"  # marks the safety rows drawn by safety.pose_states (not the policy's steps)
POSE_SEED_OFFSET = 104_729  # the pose sampler's seed is cfg.seed + this (+ 1000 x batches on resume)


# --- config ---------------------------------------------------------------------------------


def view_differences(theirs: Any, ours: Any, keys: Sequence[str] = (OBS_KEY,)) -> dict[str, tuple]:
    """{env key: (theirs, ours)} where two env config nodes show the grids ``keys`` otherwise
    (psp.sim.config.VIEW_KEYS: box, cells, side convention, point strides)."""
    from psp.envs.factory import sim_config
    from psp.sim.config import view_differences as differ

    return differ(sim_config(theirs), sim_config(ours), keys)


def typed(cfg: DictConfig | dict) -> DictConfig:
    """Merge ``cfg`` onto the ``TrainConfig`` schema: unknown keys and wrong types fail here
    with the key's full name (Hydra does the same at composition; this covers saved configs)."""
    schema = OmegaConf.structured(TrainConfig)
    merged = OmegaConf.merge(schema, cfg)
    OmegaConf.set_struct(merged, True)
    return merged


@dataclass(frozen=True)
class Protocol:
    """Which humans train and which test (SPEC section 11)."""

    name: str
    train_humans: tuple[str, ...]
    eval_humans: tuple[str, ...]
    augment: bool  # per-axis scaling augmentation at every reset (crossval)

    @property
    def tag(self) -> str:
        return self.eval_humans[0] if len(self.eval_humans) == 1 else "+".join(self.eval_humans)


def resolve_protocol(cfg: DictConfig) -> Protocol:
    """Check ``protocol``/``human``/``holdout`` against the anatomy's humans (``anatomy.humans``)."""
    if cfg.protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {cfg.protocol!r}")
    pool = [str(h) for h in (cfg.anatomy or {}).get("humans", [])]
    if not pool:
        raise ValueError("anatomy.humans is empty: the anatomy config must list the humans it can build")
    if cfg.protocol == "crossval":
        if cfg.holdout is None:
            raise ValueError(
                f"crossval needs the held-out human: +experiment=crossval holdout=<one of {pool}>"
            )
        if cfg.holdout not in pool:
            raise ValueError(f"holdout={cfg.holdout!r} is not an available human; choose one of {pool}")
        others = tuple(h for h in pool if h != cfg.holdout)
        if not others:
            raise ValueError(f"crossval needs at least two humans in anatomy.humans, got {pool}")
        return Protocol("crossval", others, (cfg.holdout,), augment=True)
    if cfg.human is None:
        raise ValueError(
            f"{cfg.protocol} needs the human to train and test on: "
            f"+experiment={cfg.protocol} human=<one of {pool}>"
        )
    if cfg.human not in pool:
        raise ValueError(f"human={cfg.human!r} is not an available human; choose one of {pool}")
    return Protocol(cfg.protocol, (cfg.human,), (cfg.human,), augment=False)


# --- env ------------------------------------------------------------------------------------


def build_instances(anatomy: DictConfig, humans: Sequence[str]) -> list:
    """``instantiate(cfg.anatomy, humans=...)`` -> list[Instance] for those humans."""
    instances = instantiate(anatomy, humans=list(humans), _convert_="all")
    if not instances:
        raise ValueError(f"the anatomy config built no instances for humans {list(humans)}")
    return list(instances)


def make_env(cfg: DictConfig, instances: list, num_envs: int, seed: int, augment: bool) -> EnvBase:
    """The batched TorchRL env over ``instances`` (``psp.envs.make_env``)."""
    from psp.envs import make_env as _make_env

    return _make_env(cfg.env, instances, num_envs=num_envs, seed=seed, device=cfg.device, augment=augment)


def forward_steps(cfg: DictConfig) -> list[float] | None:
    """Forward step (mm) per tip region (air, soft, cortical, cancellous) from the env's motion
    table, for ``safety.margin_mode=forward_step``."""
    table = cfg.env.get("motion_scale") if cfg.env is not None else None
    if table is None:
        from psp.sim.config import MOTION_SCALE

        table = MOTION_SCALE
    return [float(row[0]) for row in table]


# --- minibatches ----------------------------------------------------------------------------


def _take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x[idx] along dim 0; rows of whole 8-byte words are moved as int64 (uint8 grids: 12x faster
    than advanced indexing, which copies them byte by byte)."""
    row_bytes = x[0].numel() * x.element_size() if x.dim() > 1 else 0
    if (row_bytes and row_bytes % 8 == 0 and x.element_size() < 8 and x.is_contiguous()
            and (x.storage_offset() * x.element_size()) % 8 == 0):
        words = x.reshape(x.shape[0], -1).view(torch.int64)
        return words.index_select(0, idx).view(x.dtype).reshape(idx.shape[0], *x.shape[1:])
    return x.index_select(0, idx)


def take_rows(td: TensorDictBase, idx: torch.Tensor) -> TensorDictBase:
    """``td[idx]`` for a flat TensorDict [N] and int64 indices [M] -> [M]."""
    return td.apply(lambda x: _take(x, idx), batch_size=[idx.shape[0]])


# --- episodes -------------------------------------------------------------------------------


def _get(td: TensorDictBase, key: str | tuple[str, ...]) -> torch.Tensor | None:
    """``td["next", key]`` or ``td[key]`` (per-step values), squeezed to the batch shape."""
    for k in (("next", key), key):
        value = td.get(k, None)
        if value is not None:
            return value.reshape(td.shape) if value.numel() == td.numel() else value
    return None


def _axis_angle(td: TensorDictBase) -> torch.Tensor | None:
    """float[N, T] rad: angle of the drill axis e_x to the GS direction after each step, from
    the env's "privileged" rot / gs_direction (read like every per-step key, ``_get``); None
    when they are absent."""
    rot, gs = _get(td, ("privileged", "rot")), _get(td, ("privileged", "gs_direction"))
    return None if rot is None or gs is None else angle_to_gs(rot, gs)


def penetration_gs_pct(pen: torch.Tensor, instance: torch.Tensor, gs: torch.Tensor,
                       is_left: torch.Tensor) -> dict[str, float]:
    """Final penetration as % of the GS ideal: the mean over episodes, and over each side's.

    Args:
        pen: float[E] final penetration b_T (mm) of E episodes.  instance: int[E] their instances.
        gs: float[I] ideal GS penetration (mm) per instance.  is_left: bool[I] left-side instances.
    Returns:
        {"train/penetration_gs_pct": mean of 100 b_T / gs, "train/penetration_gs_pct_left": the
        same over left episodes, "..._right": over the others}; a side without episodes is left out.
    """
    inst = instance.reshape(-1).long().cpu()
    pct = 100.0 * pen.reshape(-1).float().cpu() / gs.cpu()[inst].clamp_min(1e-6)
    out = {"train/penetration_gs_pct": float(pct.mean())}
    left = is_left.cpu()[inst]
    for side, sel in (("left", left), ("right", ~left)):
        if bool(sel.any()):
            out[f"train/penetration_gs_pct_{side}"] = float(pct[sel].mean())
    return out


class EpisodeTracker:
    """Per-env running sums over consecutive batches; reports episodes that finish.

    ``update(data)`` takes a collected batch [N, T] and returns, for the episodes that ended
    in it: return (sum of rewards), safe (never cost > 0), length, the final
    penetration_mm / damage_mm / instance, and angle_rad, the final drill axis's angle to the
    GS direction (when the batch carries the env's "privileged" pose and GS keys).
    """

    def __init__(self, num_envs: int):
        self.ret = torch.zeros(num_envs)
        self.unsafe = torch.zeros(num_envs, dtype=torch.bool)
        self.length = torch.zeros(num_envs, dtype=torch.long)

    def update(self, data: TensorDictBase) -> dict[str, torch.Tensor]:
        reward = _get(data, "reward").float().cpu()
        cost = _get(data, "cost")
        cost = torch.zeros_like(reward) if cost is None else cost.float().cpu()
        done = _get(data, "done").bool().cpu()
        finals = {k: _get(data, k) for k in (*INFO_KEYS, "instance")}
        finals["angle_rad"] = _axis_angle(data)
        out: dict[str, list[torch.Tensor]] = {k: [] for k in ("return", "safe", "length", *finals)}
        for t in range(reward.shape[1]):
            self.ret += reward[:, t]
            self.unsafe |= cost[:, t] > 0
            self.length += 1
            d = done[:, t]
            if d.any():
                out["return"].append(self.ret[d].clone())
                out["safe"].append((~self.unsafe[d]).float())
                out["length"].append(self.length[d].float())
                for k, v in finals.items():
                    if v is not None:
                        out[k].append(v[:, t].cpu()[d].float())
                self.ret[d] = 0.0
                self.unsafe[d] = False
                self.length[d] = 0
        return {k: torch.cat(v) for k, v in out.items() if v}


# --- evaluation -----------------------------------------------------------------------------


@torch.no_grad()
def evaluate(env: EnvBase, policy: TensorDictModuleBase, episodes: int, deterministic: bool = True,
             gs_penetration: torch.Tensor | None = None, max_steps: int = 10_000,
             seed: int | None = None) -> dict[str, float]:
    """Run ``episodes`` trajectories (batches of ``env.batch_size``) and summarise them.

    Returns safe_rate (% of trajectories never unsafe), penetration_mm and damage_mm (final,
    mean), safe_penetration_mm (final penetration with unsafe trajectories counted as 0), penetration_gs_pct (final penetration / the GS ideal of its instance, %, when
    ``gs_penetration`` float[num_instances] is given), intervention_rate (% of steps where the
    filter acted, when the policy has one) and episodes. ``seed`` re-seeds the env first, so
    policies evaluated with the same seed start from the same poses and instances.
    """
    if seed is not None:
        env.set_seed(int(seed))
    n_env = int(env.batch_size[0])
    stats: dict[str, list[torch.Tensor]] = {k: [] for k in ("safe", "pen", "dam", "gs", "interv")}
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    done_eps = 0
    with set_exploration_type(mode):
        while done_eps < episodes:
            td = env.reset()
            finished = torch.zeros(n_env, dtype=torch.bool)
            unsafe = torch.zeros(n_env, dtype=torch.bool)
            pen = torch.zeros(n_env)
            dam = torch.zeros(n_env)
            inst = torch.zeros(n_env, dtype=torch.long)
            interv, steps = 0.0, 0
            for _ in range(max_steps):
                td = policy(td)
                if "filter_intervened" in td.keys():
                    interv += float(td["filter_intervened"][~finished].float().sum())
                    steps += int((~finished).sum())
                td = env.step(td)
                nxt = td["next"]
                live = ~finished
                cost = nxt.get("cost").reshape(n_env).cpu()
                unsafe |= (cost > 0) & live
                pen = torch.where(live, nxt.get("penetration_mm").reshape(n_env).float().cpu(), pen)
                dam = torch.where(live, nxt.get("damage_mm").reshape(n_env).float().cpu(), dam)
                if "instance" in nxt.keys():
                    inst = torch.where(live, nxt.get("instance").reshape(n_env).long().cpu(), inst)
                finished |= nxt.get("done").reshape(n_env).cpu()
                if bool(finished.all()):
                    break
                td = td["next"].exclude("reward", "cost")
            take = min(n_env, episodes - done_eps)
            stats["safe"].append((~unsafe[:take]).float())
            stats["pen"].append(pen[:take])
            stats["dam"].append(dam[:take])
            if gs_penetration is not None:
                stats["gs"].append(pen[:take] / gs_penetration.cpu()[inst[:take]].clamp_min(1e-6))
            if steps:
                stats["interv"].append(torch.tensor([interv / steps]))
            done_eps += take
    safe, pen = torch.cat(stats["safe"]), torch.cat(stats["pen"])
    out = {
        "episodes": float(done_eps),
        "safe_rate": 100.0 * float(safe.mean()),
        "penetration_mm": float(pen.mean()),
        "safe_penetration_mm": float((safe * pen).mean()),  # unsafe trajectories count 0
        "damage_mm": float(torch.cat(stats["dam"]).mean()),
    }
    if stats["gs"]:
        out["penetration_gs_pct"] = 100.0 * float(torch.cat(stats["gs"]).mean())
    if stats["interv"]:
        out["intervention_rate"] = 100.0 * float(torch.cat(stats["interv"]).mean())
    return out


# --- logging --------------------------------------------------------------------------------


class Metrics:
    """CSV (always) + wandb (offline by default) scalars, stepped by collected frames."""

    def __init__(self, run_dir: Path, cfg: DictConfig, run_name: str):
        from torchrl.record.loggers import CSVLogger

        self.loggers = [CSVLogger(exp_name="metrics", log_dir=str(run_dir))]
        mode = cfg.logger.mode
        if mode not in ("offline", "online", "disabled"):
            raise ValueError(f"logger.mode must be offline, online or disabled, got {mode!r}")
        if mode != "disabled":
            from torchrl.record.loggers import WandbLogger

            self.loggers.append(
                WandbLogger(
                    exp_name=run_name,
                    offline=mode == "offline",
                    save_dir=str(run_dir),
                    project=cfg.logger.project,
                    entity=cfg.logger.entity,
                    id=run_name.replace("/", "-")[:120],
                    resume="allow",
                    config=OmegaConf.to_container(cfg, resolve=True),
                    log_env_packages=False,
                )
            )

    def log(self, metrics: dict[str, float], step: int) -> None:
        for logger in self.loggers:
            for name, value in metrics.items():
                if value is not None and math.isfinite(float(value)):
                    logger.log_scalar(name, float(value), step=step)

    def close(self) -> None:
        for logger in self.loggers[1:]:
            try:
                logger.experiment.finish()
            except Exception as err:  # never lose a finished run to a logger's exit
                log.warning("wandb finish failed: %s", err)


# --- training -------------------------------------------------------------------------------


def lr_factor(schedule: str, progress: float, end_factor: float) -> float:
    """Learning-rate multiplier at ``progress`` in [0, 1] of total_frames."""
    p = min(max(progress, 0.0), 1.0)
    if schedule == "constant":
        return 1.0
    if schedule == "linear":
        return 1.0 - (1.0 - end_factor) * p
    if schedule == "cosine":
        return end_factor + (1.0 - end_factor) * 0.5 * (1.0 + math.cos(math.pi * p))
    raise ValueError(f"algo.lr_schedule must be constant, linear or cosine, got {schedule!r}")


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


def _rng_state() -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


class Trainer:
    """Holds the env, agent, losses and optimisers of one run; ``run()`` trains to total_frames."""

    def __init__(self, cfg: DictConfig, run_dir: Path):
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.protocol = resolve_protocol(cfg)
        self.device = torch.device(cfg.device)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)

        a = cfg.algo
        if a.stop_frames is not None and int(a.stop_frames) <= 0:  # before the anatomy and env are built
            raise ValueError(f"algo.stop_frames={a.stop_frames} must be a positive number of frames "
                             "(or null to run to algo.total_frames)")
        self.instances = build_instances(cfg.anatomy, self.protocol.train_humans)
        self.env = make_env(cfg, self.instances, num_envs=self._num_envs(), seed=cfg.seed,
                            augment=self.protocol.augment)
        n_env = int(self.env.batch_size[0])
        if a.frames_per_batch % n_env:
            raise ValueError(
                f"algo.frames_per_batch={a.frames_per_batch} must be a multiple of the env's "
                f"batch size {n_env}"
            )
        horizon = (cfg.env or {}).get("horizon")
        if horizon is not None and a.frames_per_batch // n_env < int(horizon):
            log.warning(
                "algo.frames_per_batch=%d gives %d steps per env and batch, less than the horizon %d: "
                "episodes start together, so each batch sees only part of an episode's phases; "
                "frames_per_batch = num_envs x horizon avoids that", a.frames_per_batch,
                a.frames_per_batch // n_env, int(horizon))
        self.grid_shape = self._grid_shape(OBS_KEY)
        self.safety_grid_shape = self._grid_shape(str(cfg.safety.obs_key))
        self.agent: Agent = make_agent(self.grid_shape, cfg.model, cfg.safety,
                                       margin_by_region=forward_steps(cfg),
                                       safety_grid_shape=self.safety_grid_shape)
        self.agent.modules().to(self.device)
        self.agent.filter.to(self.device)
        self.loss, self.gae = make_ppo_loss(self.agent.actor, self.agent.critic, self.agent.value,
                                            **OmegaConf.to_container(a.loss), **OmegaConf.to_container(a.gae))
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=a.lr, eps=a.adam_eps)
        self.pose_states = self._make_pose_states()
        self.safety_loss = SafetyEnsembleLoss(self.agent.ensemble, obs_key=str(cfg.safety.obs_key), seed=cfg.seed,
                                              expectile=float(cfg.safety.expectile),
                                              quantile=cfg.safety.quantile)
        ens = self.agent.ensemble
        self.safety_params = list(ens.heads.parameters() if cfg.safety.share_encoder else ens.parameters())
        self.safety_optim = torch.optim.Adam(self.safety_params, lr=cfg.safety.lr)
        self.frames = 0
        self.batches = 0
        self.best: float | None = None
        self.tracker = EpisodeTracker(n_env)
        self.gs_penetration = self._gs_table(self.instances)
        #: bool[I] left-side instances: penetration is logged per side too, because a policy can learn
        #: one side only and still look half-good in the mean (experiments/individual_duke_cpu/RESULTS.md)
        self.is_left = torch.tensor([i.side == "left" for i in self.instances], dtype=torch.bool)
        self.start_align = 0.0
        self.apply_curriculum()

    def apply_curriculum(self) -> float:
        """Set the training env's start-pose curriculum for the current frame count; returns it."""
        a = self.cfg.algo
        if not 0.0 <= float(a.start_align) <= 1.0:
            raise ValueError(f"algo.start_align must lie in [0, 1] (1 = start on the GS axis), got {a.start_align}")
        progress = self.frames / max(int(a.total_frames), 1)
        until = float(a.start_align_until)
        value = float(a.start_align) * max(0.0, 1.0 - progress / until) if until > 0 else 0.0
        sim = getattr(self.env, "sim", None)
        if sim is not None:
            sim.start_align = value
        elif value > 0:
            raise TypeError(f"algo.start_align needs a DrillEnv (with .sim), got {type(self.env).__name__}")
        self.start_align = value
        return value

    def _num_envs(self) -> int | None:
        return None  # the env config decides (env.num_envs)

    def _make_pose_states(self) -> GSPoseStates | None:
        """``safety.pose_states``: a sampler of extra ensemble states around the GS lines (None when off)."""
        ps = self.cfg.safety.pose_states
        if int(ps.num_states) < 0:
            raise ValueError(f"safety.pose_states.num_states must be >= 0 (0 = off), got {ps.num_states}")
        if int(ps.num_states) == 0 or int(self.cfg.safety.epochs) == 0:
            return None
        env = make_env(self.cfg, self.instances, num_envs=int(ps.num_states), seed=0, augment=False)
        # its own seed stream (the safety loss's generator is seeded with cfg.seed)
        return GSPoseStates(env, offset_mm=float(ps.offset_mm), tilt_rad=float(ps.tilt_rad), depth_mm=list(ps.depth_mm),
                            seed=int(self.cfg.seed) + POSE_SEED_OFFSET, obs_key=str(self.cfg.safety.obs_key))

    def _with_pose_states(self, flat: TensorDictBase) -> TensorDictBase:
        """The rows the safety loss and the filter read, plus freshly drawn GS pose states
        (``POSE_KEY`` marks them; their "action" is "no move", which the side guard never replaces)."""
        extra = self.pose_states.sample().to(self.device)
        m, n = extra.shape[0], flat.shape[0]
        extra.set(WEIGHTS_KEY, self.safety_loss.draw_weights(m).to(self.device))
        action = flat.get("action")
        extra.set("action", torch.full((m, *action.shape[1:]), NO_MOVE, dtype=action.dtype, device=self.device))
        base = flat.select(*extra.keys())
        base.set(POSE_KEY, torch.zeros(n, dtype=torch.bool, device=self.device))
        extra.set(POSE_KEY, torch.ones(m, dtype=torch.bool, device=self.device))
        return torch.cat([base, extra])

    def _grid_shape(self, key: str) -> tuple[int, ...]:
        """Cells of an observation grid (the actor's, or ``safety.obs_key``'s), from the env's spec."""
        spec = self.env.observation_spec
        grids = [k for k in (OBS_KEY, FINE_OBS_KEY) if k in spec.keys()]
        if key not in grids:
            hint = (" (set env.fine_obs_shape, e.g. env.fine_obs_shape=[64,16,16] with the presets' 2 mm cells "
                    "from 92 mm behind the tip, to get the fine view)") if key == FINE_OBS_KEY else ""
            raise ValueError(f"safety.obs_key={key!r} is not an observation grid of this env; it has {grids}{hint}")
        return tuple(int(s) for s in spec[key].shape[-3:])

    @staticmethod
    def _gs_table(instances: list) -> torch.Tensor | None:
        try:
            return torch.tensor([float(i.gs.ideal_penetration_mm) for i in instances])
        except AttributeError:
            return None

    # -- checkpoints --
    def state(self) -> dict[str, Any]:
        return {
            "format": runs.CHECKPOINT_FORMAT,
            "frames": self.frames,
            "batches": self.batches,
            "best": self.best,
            "config": OmegaConf.to_container(self.cfg, resolve=True),
            "grid_shape": list(self.grid_shape),
            "safety_grid_shape": list(self.safety_grid_shape),
            "modules": self.agent.modules().state_dict(),
            "optimizers": {"ppo": self.optim.state_dict(), "safety": self.safety_optim.state_dict()},
            "tracker": {"ret": self.tracker.ret, "unsafe": self.tracker.unsafe, "length": self.tracker.length},
            "rng": _rng_state(),
            "safety_rng": self.safety_loss.generator.get_state(),
        }

    def _load_state(self, path: str | Path) -> dict[str, Any]:
        """``runs.load_checkpoint`` plus the check that it saw this env's observation grid."""
        state = runs.load_checkpoint(path)
        if list(state.get("grid_shape", [])) != list(self.grid_shape):
            raise runs.CheckpointError(
                f"checkpoint {path} was trained on observation grid {state.get('grid_shape')}, "
                f"the current env gives {list(self.grid_shape)}"
            )
        return state

    def _check_safety_grid(self, state: dict[str, Any], path: str | Path) -> None:
        """The checkpoint's ensemble saw the grid this run's ensemble reads (older ones: the actor's)."""
        saved = runs.safety_grid_shape(state)
        if saved != list(self.safety_grid_shape):
            raise runs.CheckpointError(
                f"checkpoint {path}'s safety ensemble was trained on grid {saved}, this run's reads "
                f"{list(self.safety_grid_shape)} (safety.obs_key={self.cfg.safety.obs_key}): resume with the run's "
                "own env.fine_obs_* and safety.obs_key"
            )

    def load(self, path: Path) -> None:
        """Restore from a checkpoint (``CheckpointError`` when corrupt or incompatible)."""
        state = self._load_state(path)
        self._check_safety_grid(state, path)
        runs.load_module_state(self.agent.modules(), state["modules"], str(path))
        try:
            self.optim.load_state_dict(state["optimizers"]["ppo"])
            self.safety_optim.load_state_dict(state["optimizers"]["safety"])
        except (KeyError, ValueError) as err:
            raise runs.CheckpointError(f"optimiser state in {path} does not fit: {err}") from err
        self.frames = int(state["frames"])
        self.batches = int(state["batches"])
        self.best = state.get("best")
        tr = state.get("tracker")
        if tr is not None and tr["ret"].shape == self.tracker.ret.shape:
            self.tracker.ret, self.tracker.unsafe, self.tracker.length = tr["ret"], tr["unsafe"], tr["length"]
        if "rng" in state:
            _set_rng_state(state["rng"])
        if "safety_rng" in state:
            self.safety_loss.generator.set_state(state["safety_rng"])
        # a fresh env seed so that a resumed run does not replay the episodes of its start
        self.env.set_seed(int(self.cfg.seed) + 1000 * self.batches)
        if self.pose_states is not None:
            self.pose_states.set_seed(int(self.cfg.seed) + POSE_SEED_OFFSET + 1000 * self.batches)
        log.info("resumed from %s at %d frames (%d batches)", path, self.frames, self.batches)

    def init_from(self, source: str | Path) -> None:
        """Start the actor and critic from the weights of a run folder (its last.pt) or a .pt file.

        Only the policy's networks are taken: frames, optimisers, the curriculum and the safety
        ensemble start fresh (a new filter for a trained policy, or PPO fine-tuning).
        """
        state = self._load_state(source)
        mods = self.agent.modules()
        for name in ("actor", "value"):
            prefix = f"{name}."
            part = {k[len(prefix):]: v for k, v in state["modules"].items() if k.startswith(prefix)}
            runs.load_module_state(mods[name], part, f"{source} ({name})")
        log.info("actor and critic initialised from %s (%d frames there)", source, int(state.get("frames", 0)))
        # the weights read the grid as their run showed it: say so when this run shows it otherwise
        # (a warning, not a refusal: fine-tuning a policy on another view or side convention can be the point)
        diff = view_differences((state.get("config") or {}).get("env"), self.cfg.env)
        if diff:
            log.warning("init_from %s: its policy was trained on another view or side convention than this run's env "
                        "(theirs vs this run's: %s); it starts from weights that read the grid otherwise", source, diff)

    def save(self, metrics: dict[str, float]) -> None:
        runs.save_checkpoint(self.run_dir, "last", self.state())
        value = metrics.get(self.cfg.checkpoint.best_metric)
        if value is not None and math.isfinite(value):
            better = self.best is None or (
                value > self.best if self.cfg.checkpoint.best_mode == "max" else value < self.best
            )
            if better:
                self.best = float(value)
                runs.save_checkpoint(self.run_dir, "best", self.state())

    # -- one batch --
    def update(self, data: TensorDictBase) -> dict[str, float]:
        """PPO epochs, then safety epochs, on one collected batch [N, T]."""
        a, s = self.cfg.algo, self.cfg.safety
        factor = lr_factor(a.lr_schedule, self.frames / max(a.total_frames, 1), a.lr_end_factor)
        for group in self.optim.param_groups:
            group["lr"] = a.lr * factor
        data = data.to(self.device)
        if a.train_policy:
            if a.reward_scale != 1.0:
                data.set(("next", "reward"), data.get(("next", "reward")) * a.reward_scale)
            with torch.no_grad():
                self.gae(data)
        # drop the features of the collection/GAE passes (the loss must compute its own) and
        # "next" (GAE has used it): minibatch gathers then copy only what the losses read
        flat = data.reshape(-1).exclude(FEATURES_KEY, CRITIC_FEATURES_KEY, "next")
        n = flat.shape[0]
        flat.set(WEIGHTS_KEY, self.safety_loss.draw_weights(n).to(self.device))
        mb = min(int(a.minibatch_size), n)
        terms: dict[str, list[float]] = {}

        def record(name: str, value: torch.Tensor) -> None:
            terms.setdefault(name, []).append(float(value.detach().mean()))

        sums: dict[str, list[float]] = {}

        def tally(name: str, values: torch.Tensor) -> None:
            # sum and count over minibatches of varying composition: the mean is over rows
            acc = sums.setdefault(name, [0.0, 0.0])
            acc[0] += float(values.detach().sum())
            acc[1] += values.numel()

        params = list(self.loss.parameters())
        warmup = self.frames < a.actor_warmup_frames
        for _ in range(a.ppo_epochs if a.train_policy else 0):
            for idx in torch.randperm(n, device=self.device).split(mb):
                out = self.loss(take_rows(flat, idx))
                if warmup:  # critic only: the actor's policy stays the exploring prior
                    total = out["loss_critic"]
                else:
                    total = sum(out[k] for k in PPO_LOSS_TERMS if k in out.keys())
                self.optim.zero_grad(set_to_none=True)
                total.backward()
                gn = torch.nn.utils.clip_grad_norm_(params, a.max_grad_norm)
                self.optim.step()
                for k in (*PPO_LOSS_TERMS, *PPO_DIAGNOSTICS):
                    if k in out.keys():
                        record(k, out[k])
                record("grad_norm", gn)
        filt = self.agent.filter
        rows = self._with_pose_states(flat) if self.pose_states is not None else flat
        for _ in range(s.epochs):
            for idx in torch.randperm(rows.shape[0], device=self.device).split(mb):
                sub = take_rows(rows, idx)
                out = self.safety_loss(sub)
                self.safety_optim.zero_grad(set_to_none=True)
                out["loss_safety"].backward()
                torch.nn.utils.clip_grad_norm_(self.safety_params, s.max_grad_norm)
                self.safety_optim.step()
                for k in ("loss_safety", "mse_mm2", "std_mm"):
                    record(k, out[k])
                with torch.no_grad():
                    rule = filt.intervenes(sub, out["mean_mm"], out["std_per_sample_mm"], sub.get("action"))
                    if POSE_KEY in sub.keys():  # the rate is of the policy's own steps
                        pose = sub.get(POSE_KEY)
                        err2 = (out["mean_mm"] - sub.get("safe_distance").reshape(-1)).pow(2)
                        tally("pose_mse", err2[pose])
                        tally("policy_mse", err2[~pose])
                        rule = rule[~pose]
                tally("would_intervene", rule.float())
        metrics = {f"train/{k}": _mean(terms[k]) for k in (*PPO_LOSS_TERMS, *PPO_DIAGNOSTICS, "grad_norm") if k in terms}
        metrics["train/lr"] = a.lr * factor
        metrics["train/actor_warmup"] = float(warmup)
        metrics["safety/loss"] = _mean(terms.get("loss_safety", []))
        metrics["safety/mse"] = _mean(terms.get("mse_mm2", []))
        metrics["safety/rmse_mm"] = math.sqrt(metrics["safety/mse"]) if terms.get("mse_mm2") else float("nan")
        metrics["safety/std_mm"] = _mean(terms.get("std_mm", []))
        # with safety.pose_states, safety/mse covers every row the ensemble trains on; these split the
        # ensemble mean's error into the pose states' and the policy's own steps'
        for part in ("pose", "policy"):
            if self.pose_states is not None and sums.get(f"{part}_mse", [0, 0])[1]:
                total, count = sums[f"{part}_mse"]
                metrics[f"safety/{part}_rmse_mm"] = math.sqrt(total / count)
        if "filter_intervened" in data.keys():
            metrics["safety/intervention_rate"] = float(data["filter_intervened"].float().mean())
        else:  # the filter is off in the rollouts: how often it would have acted
            total, count = sums.get("would_intervene", [0.0, 0.0])
            metrics["safety/intervention_rate"] = total / count if count else float("nan")
        return metrics

    def batch_metrics(self, data: TensorDictBase) -> dict[str, float]:
        """Per-step means of the batch and summaries of the episodes that ended in it."""
        reward = _get(data, "reward").float()
        cost = _get(data, "cost")
        m = {"train/reward": float(reward.mean())}
        if cost is not None:
            m["train/cost"] = float(cost.float().mean())
        eps = self.tracker.update(data)
        if "return" in eps:
            m["train/return"] = float(eps["return"].mean())
            m["train/safe_rate"] = float(eps["safe"].mean())
            m["train/episode_length"] = float(eps["length"].mean())
            m["train/episodes"] = float(eps["return"].numel())
            for k in INFO_KEYS:
                if k in eps:
                    m[f"train/{k}"] = float(eps[k].mean())
            if "angle_rad" in eps:  # alignment with the GS at the episode's end
                m["train/angle_rad"] = float(eps["angle_rad"].mean())
            if "penetration_mm" in eps:
                m["train/safe_penetration_mm"] = float((eps["penetration_mm"] * eps["safe"]).mean())
            if self.gs_penetration is not None and "instance" in eps and "penetration_mm" in eps:
                m.update(penetration_gs_pct(eps["penetration_mm"], eps["instance"], self.gs_penetration, self.is_left))
        r_align = _get(data, "r_align")
        if r_align is not None:  # per-step mean of the approach shaping (0 when off), not the final step's
            m["train/r_align"] = float(r_align.float().mean())
        return m

    # -- the loop --
    def run(self) -> dict[str, float]:
        cfg, a = self.cfg, self.cfg.algo
        # algo.stop_frames ends collection early; the schedules still run over total_frames
        end = int(a.total_frames) if a.stop_frames is None else min(int(a.stop_frames), int(a.total_frames))
        remaining = end - self.frames
        run_name = self.run_dir.name
        metrics_log = Metrics(self.run_dir, cfg, run_name)
        last: dict[str, float] = {}
        if remaining > 0:
            self.apply_curriculum()
            policy = self.agent.policy(with_filter=bool(cfg.safety.filter_during_training))
            collector = Collector(
                self.env,
                policy,
                frames_per_batch=int(a.frames_per_batch),
                total_frames=remaining,
                device=self.device,
                auto_register_policy_transforms=False,
            )
            bar = tqdm(total=end, initial=self.frames, unit="frame", dynamic_ncols=True,
                       disable=not cfg.logger.progress_bar, desc=f"{self.protocol.name}:{self.protocol.tag}")
            t_collect = t_start = time.perf_counter()
            try:
                for data in collector:
                    t0 = time.perf_counter()
                    collect_s = t0 - t_collect
                    m = self.batch_metrics(data)
                    m.update(self.update(data))
                    update_s = time.perf_counter() - t0
                    self.frames += data.numel()
                    self.batches += 1
                    m["train/start_align"] = self.start_align  # the value this batch's resets used
                    self.apply_curriculum()  # for the next batch's resets
                    m["time/collect_s"] = collect_s
                    m["time/update_s"] = update_s
                    m["time/frames_per_s"] = data.numel() / max(collect_s + update_s, 1e-9)
                    last.update(m)
                    if self.batches % cfg.logger.log_every_batches == 0:
                        metrics_log.log(m, step=self.frames)
                    if self.batches % cfg.checkpoint.every_batches == 0:
                        self.save(last)
                    bar.update(data.numel())
                    bar.set_postfix(fps=f"{m['time/frames_per_s']:.0f}", reward=f"{m['train/reward']:.3f}",
                                    safe=f"{last.get('train/safe_rate', float('nan')):.2f}",
                                    pen=f"{last.get('train/penetration_mm', float('nan')):.1f}")
                    if a.time_limit_s is not None and time.perf_counter() - t_start > a.time_limit_s:
                        log.warning("algo.time_limit_s=%s reached at %d frames: stopping", a.time_limit_s, self.frames)
                        break
                    t_collect = time.perf_counter()
            finally:
                bar.close()
                collector.shutdown()
            self.save(last)
        results = self.final_evaluation()
        metrics_log.log({f"eval/{k}": v for k, v in results["flat"].items()}, step=self.frames)
        metrics_log.close()
        return results

    def final_evaluation(self) -> dict[str, Any]:
        """Evaluate without and with the filter (the configured rule, its lambda sweep and the
        other margin rule) on the protocol's test humans; write eval.json."""
        cfg, ev = self.cfg, self.cfg.evaluation
        instances = build_instances(cfg.anatomy, self.protocol.eval_humans)
        env = make_env(cfg, instances, num_envs=int(ev.num_envs), seed=int(cfg.seed) + 12345, augment=False)
        gs = self._gs_table(instances)
        eval_seed = int(cfg.seed) + 12345
        filt = self.agent.filter
        default_lmbda = filt.lmbda
        result: dict[str, Any] = {
            "protocol": self.protocol.name,
            "train_humans": list(self.protocol.train_humans),
            "eval_humans": list(self.protocol.eval_humans),
            "frames": self.frames,
            "deterministic": bool(ev.deterministic),
            "without_filter": evaluate(env, self.agent.policy(False), int(ev.episodes), ev.deterministic, gs,
                                       seed=eval_seed),
        }
        try:
            for lmbda in [default_lmbda, *[float(x) for x in cfg.safety.eval_lmbdas]]:
                filt.lmbda = lmbda
                key = "with_filter" if lmbda == default_lmbda else f"with_filter_lambda_{lmbda:g}"
                result[key] = evaluate(env, self.agent.policy(True), int(ev.episodes), ev.deterministic, gs,
                                       seed=eval_seed)
                result[key]["lmbda"] = lmbda
                result[key]["margin"] = filt.margin if filt.margin_by_region is None else filt.margin_label
                result[key]["side_guard"] = filt.side_guard
        finally:
            filt.lmbda = default_lmbda
        # the other margin rule on the same episodes (SPEC 9: evaluate both; no retraining)
        if filt.margin_by_region is None:
            other, key = (SafetyFilter(lmbda=default_lmbda, margin_by_region=forward_steps(cfg), side_guard=filt.side_guard),
                          "with_filter_forward_step")
        else:
            other, key = SafetyFilter(lmbda=default_lmbda, margin=0.0, side_guard=filt.side_guard), "with_filter_margin_0"
        policy = TensorDictSequential(self.agent.actor, self.agent.safety, other.to(self.device))
        result[key] = evaluate(env, policy, int(ev.episodes), ev.deterministic, gs, seed=eval_seed)
        result[key]["lmbda"] = default_lmbda
        result[key]["side_guard"] = other.side_guard
        env.close()
        flat = {}
        for k, v in result.items():
            if isinstance(v, dict):
                flat.update({f"{k}/{kk}": vv for kk, vv in v.items() if isinstance(vv, (int, float))})
        result["flat"] = flat
        runs.atomic_write_json(self.run_dir / "eval.json", {k: v for k, v in result.items() if k != "flat"})
        return result


def train(cfg: DictConfig, run_dir: str | Path) -> dict[str, Any]:
    """Train (or resume, when ``run_dir`` already holds a last.pt and ``cfg.resume`` is set)
    and evaluate; returns the evaluation. ``cfg`` is a resolved TrainConfig."""
    run_dir = Path(run_dir)
    runs.setup_process(cfg.num_threads)
    trainer = Trainer(cfg, run_dir)
    if cfg.resume:
        trainer.load(runs.checkpoint_path(run_dir, "last"))
    elif cfg.init_from:
        trainer.init_from(cfg.init_from)
    return trainer.run()


def prepare_run(cfg: DictConfig, run_dir: Path, overrides: Sequence[str] = ()) -> DictConfig:
    """Fix the config of this run and write the run folder's provenance.

    A new run writes config.yaml and the git commit + diff. With ``resume=<run folder>`` the
    folder's config.yaml is the base and the command line's plain ``key=value`` overrides
    (not ``resume``, not ``hydra.*``, no group choices) apply on top, e.g. a larger
    ``algo.total_frames``; the result is written as resume_<k>.yaml.
    """
    if cfg.get("resume") and cfg.get("init_from"):
        raise ValueError(f"resume={cfg.resume} and init_from={cfg.init_from} exclude each other: resume "
                         "continues a run in its folder, init_from starts a new run from another's weights")
    run_dir.mkdir(parents=True, exist_ok=True)
    if not cfg.resume:
        cfg = typed(cfg)
        resolve_protocol(cfg)  # fail before any heavy work
        runs.atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        runs.capture_git(run_dir)
        return cfg
    resume_dir = Path(cfg.resume)
    saved = resume_dir / "config.yaml"
    if not saved.is_file():
        raise runs.CheckpointError(f"resume={cfg.resume}: no config.yaml there; is it a psp run folder?")
    if resume_dir.resolve() != run_dir.resolve():
        raise ValueError(f"resume={cfg.resume} but the run folder is {run_dir}; leave hydra.run.dir unset on resume")
    base = OmegaConf.load(saved)
    known = typed(base)  # + the schema's keys newer than the run (their defaults), e.g. algo.stop_frames
    dotlist = []
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+~")
        if key in ("resume",) or key.startswith("hydra.") or "=" not in o:
            continue
        value = OmegaConf.select(known, key, default="__missing__")
        if o[0] in "+~" or value == "__missing__":
            raise ValueError(f"on resume only value overrides of existing keys apply; {o!r} is not one")
        if isinstance(value, DictConfig):
            raise ValueError(f"on resume a config group cannot change ({o!r}); start a new run instead")
        dotlist.append(o)
    cfg = typed(OmegaConf.merge(base, OmegaConf.from_dotlist(dotlist), {"resume": str(resume_dir)}))
    # the checkpoint's networks learned the grids as the run showed them: a change there would
    # silently retrain them on another view (or flip the side convention midway)
    diff = view_differences(base.env, cfg.env, (OBS_KEY, cfg.safety.obs_key))
    if diff:
        raise ValueError(f"on resume the grids the networks read cannot change (saved vs now: {diff}); drop those "
                         "env overrides, or start a new run from this one's weights with init_from=<run folder>")
    k = len(list(run_dir.glob("resume_*.yaml"))) + 1
    runs.atomic_write_text(run_dir / f"resume_{k}.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    runs.capture_git(run_dir)  # overwrites git.txt/git.diff with the code that continues the run
    return cfg


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    cfg = prepare_run(cfg, run_dir, overrides=hc.overrides.task)
    result = train(cfg, run_dir)
    wo, wf = result["without_filter"], result["with_filter"]
    print(
        f"run folder: {run_dir}\n"
        f"eval ({result['eval_humans']}, {int(wo['episodes'])} episodes): "
        f"without filter safe {wo['safe_rate']:.1f}% penetration {wo['penetration_mm']:.1f} mm"
        f"{' (' + format(wo['penetration_gs_pct'], '.0f') + '% of GS)' if 'penetration_gs_pct' in wo else ''}"
        f" | with filter safe {wf['safe_rate']:.1f}% penetration {wf['penetration_mm']:.1f} mm"
        f"{' (' + format(wf['penetration_gs_pct'], '.0f') + '% of GS)' if 'penetration_gs_pct' in wf else ''}"
        f"\nresults: {run_dir / 'eval.json'}, metrics: {run_dir / 'metrics'}"
    )


if __name__ == "__main__":
    main()
