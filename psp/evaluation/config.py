"""Typed schema of ``conf/evaluate.yaml`` (``python -m psp.evaluate``), registered in the ConfigStore.

What to evaluate is one of:
  run=<run folder>            a learned policy from ``python -m psp.train`` (its checkpoints/<which>.pt)
  checkpoint=<file.pt>        the same from a checkpoint file
  policy=gs_follower|random   a scripted reference policy (needs ``human``)
  gather=<folder>             no new evaluation of its own: combine every evaluation and run folder
                              found under <folder> into one Table 2 (evaluating runs that have none)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

FILTER_MODES = ("both", "without", "with")


@dataclass
class SafetyOverrides:
    """Filter settings applied on top of the checkpoint's ``safety`` section (null = keep it).

    ``lmbda`` is the filter's lambda (``FilterSettings.lmbda``, the training key
    ``safety.lmbda``): ``python -m psp.evaluate -m run=... safety.lmbda=0,1,2`` sweeps it.
    """

    lmbda: float | None = None
    margin: float | None = None  # mm (constant mode; max_step / true_region: added to the step)
    margin_mode: str | None = None  # constant | max_step | true_region (ablation: reads the true tip region)
    # ablation (reads the true state): also replace sideways / turning steps with the tip out of bone, the shaft in it
    true_side_guard: bool | None = None
    # ensemble | oracle: the privileged oracle shield (the true l_safe as m, s = 0) on any run's policy
    source: str | None = None


@dataclass
class EvaluateConfig:
    """Root of ``conf/evaluate.yaml``."""

    run: str | None = None  # a run folder of python -m psp.train
    checkpoint: str | None = None  # a checkpoint file (instead of run)
    which: str = "last"  # last | best: which checkpoint of the run folder
    policy: str | None = None  # gs_follower | random: a scripted policy instead of a checkpoint
    human: Any = None  # human(s) to evaluate on; null = the run's test human(s) (required for policy)
    # validation | test: the run's episode set (its config's ``episodes`` section; psp.config.episode_sets);
    # null = the validation set, or a custom seed with seed=... (every row records which: episode_set)
    episode_set: str | None = None
    episodes: int | None = None  # trajectories per policy and human; null = the set's (at most its size)
    num_envs: int | None = None  # drills per batch; null = all episodes in one batch
    seed: int | None = None  # a custom evaluation seed (not with episode_set); null = the set's
    deterministic: bool = True  # argmax actions (else sampled)
    filter: str = "both"  # both | without | with (learned policies)
    lambdas: list[float] = field(default_factory=list)  # extra lambdas: the trade-off, no retraining
    safety: SafetyOverrides = field(default_factory=SafetyOverrides)
    references: list[str] = field(default_factory=list)  # scripted policies evaluated on the same episodes
    # run folders (their <which>.pt) / checkpoints whose ensembles join the filter
    pool: list[str] = field(default_factory=list)
    anatomy: Any = None  # anatomy for scripted policies (group conf/anatomy); runs use their own
    env: Any = None  # env for scripted policies (group conf/env); runs use their own + env.* overrides
    device: str = "cpu"
    num_threads: int = 1  # torch CPU threads
    gather: str | None = None  # a folder: combine its evaluations / run folders into Table 2
    gather_evaluate: bool = True  # gather: evaluate run folders that have no evaluation yet
    figures: bool = True  # trajectory figure (and trade-off plot with lambdas)
    figure_episodes: int = 6  # trajectories drawn per figure
    mesh: bool = False  # PLY export of one trajectory inside the anatomy (open3d)
    grade_tolerance_mm: float | None = None  # breach <= this is grade A; null = half a voxel


def _check_source(run: str | None, checkpoint: str | None, gather: str | None) -> None:
    """A one-line ``FileNotFoundError`` (a missing path) or ``ValueError`` (a file for a folder or the reverse)
    naming the key and the path, unless each given path exists as what it names."""
    for key, path, want_dir in (("run", run, True), ("gather", gather, True), ("checkpoint", checkpoint, False)):
        if not path:
            continue
        p = Path(str(path))
        if not p.exists():
            raise FileNotFoundError(f"{key}={path}: no such {'folder' if want_dir else 'file'}")
        if p.is_dir() != want_dir:
            hint = ("give a run folder as run=... or a checkpoint file as checkpoint=..." if key != "gather"
                    else "give the folder that holds the runs or evaluations")
            raise ValueError(f"{key}={path} is a {'file' if want_dir else 'folder'}: {hint}")


def _eval_dir(run: str | None, checkpoint: str | None, policy: str | None, human: Any,
              gather: str | None) -> str:
    """Base folder of an evaluation's output (Hydra's run dir adds a timestamp):
    <run>/evaluation, <run of the checkpoint>/evaluation, outputs/evaluate/<policy>__<human>,
    <gather>/table2. A ``run``, ``checkpoint`` or ``gather`` path that does not exist (or is of the wrong kind) is
    refused here, before Hydra creates a folder under it."""
    _check_source(run, checkpoint, gather)
    if gather:
        return str(Path(gather) / "table2")
    if run:
        return str(Path(run) / "evaluation")
    if checkpoint:
        p = Path(checkpoint)
        if p.parent.name == "checkpoints":
            return str(p.parent.parent / "evaluation")
        return str(Path("outputs") / "evaluate" / p.stem)
    who = "+".join(human) if isinstance(human, (list, tuple)) or OmegaConf.is_list(human) else str(human)
    return str(Path("outputs") / "evaluate" / f"{policy or 'none'}__{who}")


def eval_base(cfg: Any) -> Path:
    """The folder a default evaluation folder (``<base>/<timestamp>-<4 hex>``) is created in, for ``cfg``."""
    return Path(_eval_dir(cfg.run, cfg.checkpoint, cfg.policy, cfg.human, cfg.gather))


def register_configs() -> None:
    """Register ``evaluate_schema`` and the ``psp_eval_dir`` resolver (+ ``psp_unique``, ``psp_sweep_job`` of
    ``psp.config.run_dir``; idempotent)."""
    from psp.config.run_dir import register_resolvers

    ConfigStore.instance().store(name="evaluate_schema", node=EvaluateConfig)
    register_resolvers()
    if not OmegaConf.has_resolver("psp_eval_dir"):
        OmegaConf.register_new_resolver("psp_eval_dir", _eval_dir)


register_configs()
