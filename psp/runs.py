"""Run folders: layout, atomic writes, git provenance, checkpoints, metrics, resume.

A run folder (``runs/<protocol>__<human>__<seed>__<timestamp>``, Hydra's ``hydra.run.dir``)
holds::

    config.yaml          the resolved config of the first start (never overwritten)
    resume_<k>.yaml      the resolved config of the k-th resume
    git.txt              commit, branch and ``git status --short`` at start
    git.diff             ``git diff HEAD`` at start (uncommitted changes)
    metrics/scalars/<namespace>/<name>.csv   torchrl CSVLogger: "frames,value" rows
    checkpoints/last.pt  latest state (atomic: temp file + os.replace)
    checkpoints/best.pt  state with the best ``checkpoint.best_metric``
    eval.json            final evaluation, without and with the filter
    .hydra/              Hydra's own copy of the config and overrides
    wandb/               offline wandb run (``wandb sync`` it later)
"""

from __future__ import annotations

import csv
import ctypes
import json
import os
import subprocess
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

CHECKPOINT_FORMAT = "psp-train-1"
CHECKPOINT_KEYS = ("format", "frames", "batches", "config", "grid_shape", "modules", "optimizers")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt or does not fit the current model."""


# --- atomic writes -------------------------------------------------------------------------


def _atomic_replace(path: Path, write) -> Path:
    """Write via ``write(file_object)`` into a temp file next to ``path``, fsync, os.replace.

    The result gets the usual 0644 permissions (``tempfile.mkstemp`` creates 0600 files).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (utf-8) to ``path`` atomically."""
    return _atomic_replace(Path(path), lambda f: f.write(text.encode("utf-8")))


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=float) + "\n")


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` to ``path`` atomically (a crash never leaves a half-written checkpoint)."""
    return _atomic_replace(Path(path), lambda f: torch.save(obj, f))


# --- provenance ----------------------------------------------------------------------------


def _git(args: list[str], cwd: Path) -> str:
    out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=30)
    if out.returncode != 0:
        raise RuntimeError(out.stderr.strip() or f"git {' '.join(args)} failed")
    return out.stdout


def capture_git(run_dir: str | Path, repo: str | Path | None = None) -> dict[str, str]:
    """Write ``git.txt`` (commit, branch, status) and ``git.diff`` (``git diff HEAD``).

    Outside a git checkout both files say so instead of failing the run.
    Returns {"commit": ..., "branch": ...} ("unknown" when there is no git).
    """
    run_dir = Path(run_dir)
    repo = Path(repo) if repo is not None else Path(__file__).resolve().parents[1]
    try:
        commit = _git(["rev-parse", "HEAD"], repo).strip()
        branch = _git(["rev-parse", "--abbrev-ref", "HEAD"], repo).strip()
        status = _git(["status", "--short"], repo)
        diff = _git(["diff", "HEAD"], repo)
    except (OSError, RuntimeError, subprocess.TimeoutExpired) as err:
        atomic_write_text(run_dir / "git.txt", f"no git provenance: {err}\n")
        atomic_write_text(run_dir / "git.diff", "")
        return {"commit": "unknown", "branch": "unknown"}
    atomic_write_text(run_dir / "git.txt", f"commit: {commit}\nbranch: {branch}\nstatus:\n{status}")
    atomic_write_text(run_dir / "git.diff", diff)
    return {"commit": commit, "branch": branch}


# --- checkpoints ---------------------------------------------------------------------------


def checkpoint_path(run_dir: str | Path, which: str = "last") -> Path:
    """``<run_dir>/checkpoints/<which>.pt`` (which = "last" or "best")."""
    return Path(run_dir) / "checkpoints" / f"{which}.pt"


def save_checkpoint(run_dir: str | Path, which: str, state: Mapping[str, Any]) -> Path:
    """Atomically write ``state`` (see ``CHECKPOINT_KEYS``) as ``checkpoints/<which>.pt``."""
    missing = [k for k in CHECKPOINT_KEYS if k not in state]
    if missing:
        raise ValueError(f"checkpoint state lacks {missing}")
    return atomic_torch_save(dict(state), checkpoint_path(run_dir, which))


def safety_grid_shape(state: dict[str, Any]) -> list[int]:
    """Cells of the grid a checkpoint's safety ensemble reads (``safety.obs_key``); checkpoints
    from before the fine view have one grid for both networks."""
    return [int(s) for s in state.get("safety_grid_shape", state["grid_shape"])]


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint written by ``save_checkpoint``; a clear ``CheckpointError`` otherwise."""
    path = Path(path)
    if path.is_dir():
        path = checkpoint_path(path, "last")
    if not path.is_file():
        raise CheckpointError(
            f"no checkpoint at {path}: the run stopped before its first checkpoint "
            "(checkpoint.every_batches) or the folder is not a psp run folder"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint (found format {found!r})")
    missing = [k for k in CHECKPOINT_KEYS if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {missing}; it is incomplete")
    return state


def load_module_state(module: torch.nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """``module.load_state_dict(state)``, turning a shape or key mismatch into a CheckpointError
    that names the first offending parameters."""
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    extra = [k for k in state if k not in own]
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
              for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or extra or shapes:
        parts = []
        if missing:
            parts.append(f"missing {missing[:4]}")
        if extra:
            parts.append(f"unexpected {extra[:4]}")
        if shapes:
            parts.append(f"shape mismatch {shapes[:4]}")
        raise CheckpointError(
            f"checkpoint {source} does not fit the current model ({'; '.join(parts)}); "
            "was it trained with another model/safety/env config?"
        )
    module.load_state_dict(state)


# --- metrics -------------------------------------------------------------------------------


def read_metrics(run_dir: str | Path) -> dict[str, tuple[list[int], list[float]]]:
    """All scalars of a run: {"train/reward": (frames, values), ...} from metrics/scalars."""
    root = Path(run_dir) / "metrics" / "scalars"
    out: dict[str, tuple[list[int], list[float]]] = {}
    for f in sorted(root.rglob("*.csv")):
        steps, values = [], []
        with open(f, newline="") as fh:
            for row in csv.reader(fh):
                if len(row) == 2:
                    steps.append(int(float(row[0])))
                    values.append(float(row[1]))
        out[f.relative_to(root).with_suffix("").as_posix()] = (steps, values)
    return out


# --- process setup -------------------------------------------------------------------------


def setup_process(num_threads: int) -> None:
    """Torch CPU threads, and keep freed memory in the heap.

    glibc returns every freed block above the mmap threshold to the OS, so each large
    temporary (a batch of float grids) costs fresh page faults; on this project's CPU that
    doubled the encoder's time. Raising the mmap and trim thresholds keeps the memory reused.
    """
    torch.set_num_threads(int(num_threads))
    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3
        libc.mallopt(m_mmap_threshold, 1 << 30)
        libc.mallopt(m_trim_threshold, (1 << 31) - 1)
        libc.mallopt(m_top_pad, 64 << 20)
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass
