"""The run folder's name (``hydra.run.dir`` / ``hydra.sweep.*`` in ``conf/config.yaml``, the evaluation's
``hydra.run.dir`` in ``conf/evaluate.yaml``): the resolvers ``psp_run_tag``, ``psp_run_dir``, ``psp_unique`` and
``psp_sweep_job`` (``register_resolvers``).

Folder rules (docs/training.md, "Run folders"): a default run folder is
``runs/<protocol>__<tag>__<seed>__<YYYYmmdd-HHMMSS>-<4 hex>``, the random suffix making two launches in the
same second distinct; a sweep job's folder is ``<sweep dir>/<protocol>__<tag>__<seed>__<job number>-<the
job's overrides>`` (Hydra's ``override_dirname`` without the keys already in the name), so no two jobs of a
sweep share a folder whatever key is swept.
"""

from __future__ import annotations

import re
import secrets
from pathlib import Path

from omegaconf import OmegaConf

SWEEP_OVERRIDES_MAX = 100  # characters of the overrides kept in a sweep job's folder name (the job number is unique)


def run_tag(protocol: str, human: str | None, holdout: str | None) -> str:
    """The human part of a run folder's name: the holdout for crossval, else the human."""
    tag = holdout if protocol == "crossval" else human
    return str(tag) if tag else "none"


def run_dir(resume: str | None, default: str) -> str:
    """``resume`` (an existing run folder) when set, else the new run folder's pattern. A ``resume`` that is
    not a run folder (no ``config.yaml`` there) is refused here, before Hydra creates the folder."""
    if not resume:
        return default
    if not (Path(str(resume)) / "config.yaml").is_file():
        what = "no config.yaml there" if Path(str(resume)).is_dir() else "no such folder"
        raise FileNotFoundError(f"resume={resume}: {what}; give the folder of a run of python -m psp.train "
                                "(it holds config.yaml and checkpoints/)")
    return str(resume)


def unique_suffix() -> str:
    """A short random suffix (4 hex digits) for a folder name. Registered with ``use_cache``: one value per
    composed config (Hydra copies the cache into each sweep job's config), a new one for every launch."""
    return secrets.token_hex(2)


def sweep_job(num: int | str, override_dirname: str | None) -> str:
    """The sweep-specific part of a job's folder name: ``<job number>`` and, when the job has any, its
    overrides (``algo.lr=0.001,algo.gamma=0.9``; path separators and odd characters replaced by ``_``)."""
    overrides = re.sub(r"[^-\w.=,+@]", "_", str(override_dirname or ""))[:SWEEP_OVERRIDES_MAX]
    return f"{num}-{overrides}" if overrides else str(num)


def register_resolvers() -> None:
    """Register ``psp_run_tag``, ``psp_run_dir``, ``psp_unique`` and ``psp_sweep_job`` (idempotent)."""
    for name, fn in (("psp_run_tag", run_tag), ("psp_run_dir", run_dir), ("psp_unique", unique_suffix),
                     ("psp_sweep_job", sweep_job)):
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn, use_cache=fn is unique_suffix)
