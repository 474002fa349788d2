"""The gate before training on imported anatomy: the scripted GS follower must drill every pedicle.

    report = check_instances(instances, env_cfg, episodes=20)      # ImportCheck, one row per pedicle
    report = check_anatomy(cfg.anatomy, cfg.env)                   # builds the anatomy node first
    require_import_check(cfg.anatomy, cfg.env)                     # ImportCheckError unless it passes
    python -m psp.diagnose import-check anatomy=nifti anatomy.path=seg.nii.gz ... [--episodes 20]

An imported patient (``anatomy=nifti`` / ``anatomy=mesh``) can hand the simulator a pedicle that
no policy can drill as planned: a GS the planner found on a segmentation artefact, a cylinder
that only fits without the motion noise, an entry on the grid border. The GS follower
(``psp.policies``, privileged: it reads the true pose and the GS) is the best a policy can be
expected to do, so a pedicle where it stays under ``threshold_pct`` of the GS penetration is one
training would be judged on unfairly. Per pedicle (instance) the follower runs ``episodes``
episodes in an env that draws only that instance (the training env's settings: start poses,
motion noise and surface noise on; ``augment`` scales the anatomy as cross-validation training
does), all pedicles sharing one ``World`` (the grids are built once).

A pedicle passes when its mean penetration is at least ``threshold_pct`` % of its ideal (GS)
penetration, at least ``min_safe_pct`` % of its episodes are safe, and its GS is not short
(at least ``min_gs_mm`` and ``min_gs_share`` of the anatomy's median ideal penetration: a GS
that stops at the lateral body wall is easy to follow and still not a pedicle screw). A
failing pedicle carries the reasons found (``_reasons``): unsafe episodes, episodes that stopped
short (under half the GS), a short GS, a GS end within a few voxels of the grid border.
Levels the import skipped (a vertebra cut by the image border, a split mask, no pedicle found)
are listed in ``ImportCheck.excluded`` with the importer's reason.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from psp.evaluation.rollout import rollout

DEFAULT_EPISODES = 20
DEFAULT_THRESHOLD_PCT = 95.0
DEFAULT_MIN_SAFE_PCT = 95.0
DEFAULT_MIN_GS_SHARE = 0.6
DEFAULT_MIN_GS_MM = 35.0  # the real and synthetic GS are 40-70 mm; a lumbar screw is 35-55 mm long
SHORT_PCT = 50.0  # an episode under this share of the GS "stopped short"
BORDER_VOXELS = 3  # a GS end this close to the grid's border (voxels) is cut by the image


class ImportCheckError(ValueError):
    """The GS follower missed the gate on at least one pedicle of an imported anatomy."""


@dataclass
class PedicleCheck:
    """The GS follower on one pedicle (instance).

    Attributes:
        name, level, side: the instance.
        episodes: episodes run.
        safe_pct: % of the episodes never unsafe.
        penetration_gs_pct: mean final penetration, % of the ideal (GS) penetration.
        min_gs_pct: the lowest episode's penetration, % of the GS.
        short_pct: % of the episodes under ``SHORT_PCT`` % of the GS.
        ideal_penetration_mm: the GS drill's penetration, mm.
        passed: both thresholds met.
        reasons: why it failed, where found (empty when it passed).
    """

    name: str
    level: str
    side: str
    episodes: int
    safe_pct: float
    penetration_gs_pct: float
    min_gs_pct: float
    short_pct: float
    ideal_penetration_mm: float
    passed: bool
    reasons: list[str] = field(default_factory=list)


@dataclass
class ImportCheck:
    """The gate's verdict over every pedicle of one anatomy."""

    pedicles: list[PedicleCheck]
    threshold_pct: float
    min_safe_pct: float
    episodes: int
    seed: int
    excluded: list[str] = field(default_factory=list)  # pedicles the import report left out, with the reason

    @property
    def passed(self) -> bool:
        return all(p.passed for p in self.pedicles)

    @property
    def failures(self) -> list[PedicleCheck]:
        return [p for p in self.pedicles if not p.passed]

    def summary_line(self) -> str:
        """One line: the verdict, and each failing pedicle with its numbers and reasons."""
        head = (f"GS follower, {self.episodes} episodes per pedicle, seed {self.seed}: "
                f"{len(self.pedicles) - len(self.failures)}/{len(self.pedicles)} pedicles reach "
                f">= {self.threshold_pct:g} % of the GS with >= {self.min_safe_pct:g} % safe")
        bad = [f"{p.name} {p.penetration_gs_pct:.1f} % GS, {p.safe_pct:.0f} % safe, lowest {p.min_gs_pct:.0f} %"
               + (f" ({'; '.join(p.reasons)})" if p.reasons else "") for p in self.failures]
        return head + ("; failing: " + " | ".join(bad) if bad else "")

    def markdown(self) -> str:
        rows = ["| pedicle | episodes | safe (%) | pen. (% GS) | lowest (% GS) | short (%) | GS pen. (mm) | "
                "pass | reasons |", "|---|---|---|---|---|---|---|---|---|"]
        for p in self.pedicles:
            rows.append(f"| {p.name} | {p.episodes} | {p.safe_pct:.1f} | {p.penetration_gs_pct:.1f} | "
                        f"{p.min_gs_pct:.1f} | {p.short_pct:.0f} | {p.ideal_penetration_mm:.1f} | "
                        f"{'yes' if p.passed else 'NO'} | {'; '.join(p.reasons)} |")
        text = self.summary_line() + "\n\n" + "\n".join(rows) + "\n"
        if self.excluded:
            text += "\nleft out by the import: " + "; ".join(self.excluded) + "\n"
        return text

    def to_json(self) -> str:
        return json.dumps({"passed": self.passed, "threshold_pct": self.threshold_pct,
                           "min_safe_pct": self.min_safe_pct, "episodes": self.episodes, "seed": self.seed,
                           "excluded": self.excluded, "pedicles": [asdict(p) for p in self.pedicles]}, indent=2)


def _border_reason(inst) -> str | None:
    """A GS end within ``BORDER_VOXELS`` of the grid's border: the image cut the vertebra there."""
    shape = torch.tensor(inst.grid.labels.shape, dtype=torch.float64)
    s = float(inst.grid.spacing)
    origin = torch.as_tensor(inst.grid.origin, dtype=torch.float64)
    for what, p in (("entry", inst.gs.entry), ("exit", inst.gs.exit)):
        v = (torch.as_tensor(p, dtype=torch.float64) - origin) / s
        gap = float(torch.minimum(v, shape - 1 - v).min())
        if gap < BORDER_VOXELS:
            return f"the GS {what} lies {gap * s:.1f} mm from the grid border"
    return None


def _reasons(traj, inst, min_safe_pct: float, threshold_pct: float, gs_floor_mm: float) -> list[str]:
    """Why a pedicle failed, read from its episodes (float[N] penetration, bool[N] safe, ...)."""
    n = len(traj)
    ideal = float(inst.gs.ideal_penetration_mm)
    pct = 100.0 * traj.penetration.double() / ideal
    out = []
    unsafe = int((~traj.safe).sum())
    if 100.0 * (n - unsafe) / n < min_safe_pct:
        out.append(f"{unsafe}/{n} episodes unsafe")
    short = int((pct < SHORT_PCT).sum())
    if short:
        zero = int((traj.penetration <= 0).sum())
        never = f" ({zero} never in bone)" if zero else ""
        out.append(f"{short}/{n} episodes under {SHORT_PCT:g} % of the GS{never}")
    elif float(pct.mean()) < threshold_pct:
        out.append(f"every episode stops {ideal * (1 - float(pct.mean()) / 100):.1f} mm short of the GS on average")
    if ideal < gs_floor_mm:
        out.append(f"the GS is {ideal:.1f} mm long, under {gs_floor_mm:.1f} mm (min_gs_mm / min_gs_share): "
                   f"the planned d = {float(inst.gs.d_mm):.2f} mm fits no converging path (docs/real_anatomy.md)")
    border = _border_reason(inst)
    if border:
        out.append(border)
    return out


def check_instances(instances: Sequence, env_cfg: Any = None, *, episodes: int = DEFAULT_EPISODES,
                    threshold_pct: float = DEFAULT_THRESHOLD_PCT, min_safe_pct: float = DEFAULT_MIN_SAFE_PCT,
                    min_gs_share: float = DEFAULT_MIN_GS_SHARE, min_gs_mm: float = DEFAULT_MIN_GS_MM,
                    seed: int = 0, augment: bool = False,
                    device: str | torch.device = "cpu", excluded: Sequence[str] = ()) -> ImportCheck:
    """Run the GS follower ``episodes`` times on every instance (see the module docstring).

    Args:
        instances: the planned instances (``psp.core.instance.Instance``), e.g. ``build_anatomy(cfg.anatomy)``.
        env_cfg: the env config node the training uses (conf/env/*.yaml; None = SimConfig defaults).
        episodes: per pedicle, >= 1.
        threshold_pct: least mean penetration, % of each pedicle's GS penetration.
        min_safe_pct: least % of safe episodes.
        min_gs_share: least ideal penetration, share of the median over ``instances`` (0 = off).
        min_gs_mm: least ideal penetration, mm (0 = off).
        seed: the rollout seed (the same for every pedicle).
        augment: per-axis anatomy scaling at reset, as cross-validation training.
        excluded: pedicles the import left out, with the reason (reported, not checked).
    Returns:
        ``ImportCheck``, pedicles in the order of ``instances``.
    """
    from psp.envs import make_env
    from psp.policies import make_policy
    from psp.sim import InstanceSampler

    instances = list(instances)
    if not instances:
        raise ValueError("the import check got no instances: the anatomy built no pedicle")
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1 per pedicle, got {episodes}")
    if not 0.0 < float(threshold_pct) <= 100.0:
        raise ValueError(f"threshold_pct must be in (0, 100], got {threshold_pct}")
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(env_cfg, resolve=True) if OmegaConf.is_config(env_cfg) else dict(env_cfg or {})
    gs_floor = max(float(min_gs_mm),
                   float(min_gs_share) * statistics.median(float(i.gs.ideal_penetration_mm) for i in instances))
    world, out = None, []
    for k, inst in enumerate(instances):
        onehot = [float(j == k) for j in range(len(instances))]
        env = make_env(cfg, instances, num_envs=int(episodes), seed=seed, device=device, augment=augment,
                       world=world, privileged=True, observation=False, fine_obs_shape=None,
                       sampler=InstanceSampler(onehot))
        world = env.sim.world
        traj = rollout(env, make_policy("gs_follower", env, seed=seed), int(episodes), seed=seed, record_path=False)
        env.close()
        ideal = float(inst.gs.ideal_penetration_mm)
        pct = 100.0 * traj.penetration.double() / ideal if ideal > 0 else torch.zeros(len(traj), dtype=torch.float64)
        safe_pct = 100.0 * float(traj.safe.double().mean())
        mean_pct = float(pct.mean())
        passed = mean_pct >= threshold_pct and safe_pct >= min_safe_pct and ideal > 0 and ideal >= gs_floor
        reasons = [] if passed else _reasons(traj, inst, min_safe_pct, threshold_pct, gs_floor)
        if ideal <= 0:
            reasons.insert(0, "the GS has no penetration")
        out.append(PedicleCheck(inst.name, inst.level, inst.side, len(traj), safe_pct, mean_pct,
                                float(pct.min()), 100.0 * float((pct < SHORT_PCT).double().mean()), ideal,
                                passed, reasons))
    return ImportCheck(out, float(threshold_pct), float(min_safe_pct), int(episodes), int(seed), list(excluded))


def check_anatomy(anatomy: Any, env_cfg: Any = None, **kwargs) -> ImportCheck:
    """``check_instances`` on the instances of an anatomy config node (``conf/anatomy/*.yaml``,
    resolved or a DictConfig); the levels its import skipped are the warnings it gave (each
    names the level and the reason), listed in ``ImportCheck.excluded`` and shown again."""
    import warnings

    from omegaconf import OmegaConf

    from psp.envs.factory import build_anatomy

    node = OmegaConf.to_container(anatomy, resolve=True) if OmegaConf.is_config(anatomy) else dict(anatomy)
    if OmegaConf.is_config(env_cfg):
        env_cfg = OmegaConf.to_container(env_cfg, resolve=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        instances = build_anatomy(node)
    skipped = [str(w.message) for w in caught if "skipped" in str(w.message)]
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return check_instances(instances, env_cfg, excluded=skipped, **kwargs)


def require_import_check(anatomy: Any, env_cfg: Any = None, **kwargs) -> ImportCheck | None:
    """``check_anatomy``, raising ``ImportCheckError`` (its summary line) unless every pedicle passes.
    Synthetic anatomy (no ``source`` key, or ``source: synthetic``) is not checked: returns None.
    The training pipeline calls this before the policy stage on ``anatomy=nifti`` / ``anatomy=mesh``."""
    node = dict(anatomy) if isinstance(anatomy, Mapping) or hasattr(anatomy, "keys") else {}
    if str(node.get("source", "synthetic")) == "synthetic":  # every other source is imported: checked
        return None
    report = check_anatomy(anatomy, env_cfg, **kwargs)
    if not report.passed:
        raise ImportCheckError(f"anatomy.path={node.get('path')}: {report.summary_line()}; drop those levels "
                               "(anatomy.levels=...) or fix the segmentation (docs/real_anatomy.md, 'The import gate')")
    return report



def check_overrides(overrides: Sequence[str], **kwargs) -> ImportCheck:
    """``check_anatomy`` on the anatomy and env of the training config composed with Hydra
    ``overrides`` (e.g. ``["anatomy=nifti", "anatomy.path=seg.nii.gz", "env=cpu"]``), what
    ``python -m psp.diagnose import-check`` runs."""
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    conf = Path(__file__).resolve().parents[2] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides))
    return check_anatomy(cfg.anatomy, cfg.env, **kwargs)
