"""Run folders: layout, atomic writes, git provenance, the metrics a run logged.

A run folder (``runs/<protocol>__<human>__<seed>__<timestamp>``, Hydra's ``hydra.run.dir``)
holds::

    config.yaml          the resolved config of the first start (never overwritten)
    resume_<k>.yaml      the resolved config of the k-th resume
    git.txt              commit, branch and ``git status --short`` at start
    git.diff             ``git diff HEAD`` at start (uncommitted changes)
    metrics/scalars/<namespace>/<name>.csv   torchrl CSVLogger: "frames,value" rows
    checkpoints/last.pt  latest state (atomic: temp file + os.replace; psp.training.checkpoints)
    checkpoints/best.pt  state with the best ``checkpoint.best_metric``
    eval.json            final evaluation, without and with the filter (psp.evaluation.after_training)
    .hydra/              Hydra's own copy of the config and overrides
    wandb/               offline wandb run (``wandb sync`` it later)
    .lock                held (flock) by the process that trains in the folder; removed at its exit

A process owns its folder exclusively (``claim_folder``): a second process on the same folder is refused
while the first holds ``.lock``; the kernel drops the lock when its holder dies, so a killed run's
folder can be resumed.
"""

from __future__ import annotations

import atexit
import csv
import errno
import fcntl
import json
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[2]  # the checkout whose commit a run records


def atomic_replace(path: Path, write) -> Path:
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
    return atomic_replace(Path(path), lambda f: f.write(text.encode("utf-8")))


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=float) + "\n")


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` to ``path`` atomically (a crash never leaves a half-written checkpoint)."""
    return atomic_replace(Path(path), lambda f: torch.save(obj, f))


# --- exclusive ownership --------------------------------------------------------------------

LOCK_NAME = ".lock"


def is_bookkeeping(name: str) -> bool:
    """Whether a folder entry is Hydra's or the lock's (``.hydra``, ``*.log``, ``.lock``): what a folder holds
    before a command's own files."""
    return name in (".hydra", LOCK_NAME) or name.endswith(".log")


class FolderBusy(RuntimeError):
    """Another process holds the folder's lock (or the folder already holds another run's files)."""


class FolderLock:
    """An exclusive lock on a folder: ``<folder>/.lock``, created and ``flock``-ed by its holder.

    ``release`` (also at interpreter exit) removes the file. A holder killed by a signal leaves the file,
    but not the lock: the kernel releases it, and the next ``claim_folder`` takes the folder over.
    """

    def __init__(self, folder: Path, fd: int):
        self.folder, self.fd = folder, fd
        atexit.register(self.release)

    @property
    def path(self) -> Path:
        return self.folder / LOCK_NAME

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if os.path.exists(self.path) and os.stat(self.path).st_ino == os.fstat(self.fd).st_ino:
                os.unlink(self.path)
        except OSError:
            pass
        finally:
            os.close(self.fd)
            self.fd = None
            atexit.unregister(self.release)

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _holder(path: Path) -> str:
    try:
        pid = path.read_text().strip()
    except OSError:
        return "another process"
    return f"process {pid}" if pid else "another process"


def claim_folder(folder: str | Path, what: str = "folder", hint: str = "use another folder") -> FolderLock:
    """Create ``folder`` if needed and take its ``.lock`` exclusively (``O_CREAT`` + ``flock``, checked to be the
    file at the path); ``FolderBusy`` naming the folder, the holder and ``hint`` when another process holds it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    for _ in range(10):
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            raise FolderBusy(f"{what} {folder} is in use by {_holder(path)} (it holds {path}): wait until it "
                             f"ends, or {hint}") from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # the previous holder removed the file between our open and flock: take the new one
            os.close(fd)
            continue
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        return FolderLock(folder, fd)
    raise FolderBusy(f"{what} {folder}: could not take {path} (it keeps changing): {hint}")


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
    repo = Path(repo) if repo is not None else REPO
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


def _metric_rows(lines: list[str]) -> list[tuple[int, str]]:
    """(frames, line) of each well-formed "frames,value" row of a metric file's ``lines``; a torn last line (a kill
    while writing) and any other malformed line are dropped."""
    rows = []
    for line in lines:
        parts = line.split(",")
        if len(parts) != 2:
            continue
        try:
            frames = int(float(parts[0]))
            float(parts[1])
        except ValueError:
            continue
        rows.append((frames, line))
    return rows


def truncate_metrics(run_dir: str | Path, frames: int, drop_eval_at: bool = False) -> int:
    """Cut every metric file of a run to the rows at or before ``frames`` (a resumed run's checkpoint), so that
    the rows a killed run logged after its checkpoint are not logged twice; with ``drop_eval_at`` the
    ``eval/`` rows at ``frames`` go too (the resume evaluates that checkpoint again). Files left empty are removed.
    Each file is rewritten atomically; returns the number of rows removed."""
    root = Path(run_dir) / "metrics" / "scalars"
    removed = 0
    for f in sorted(root.rglob("*.csv")) if root.is_dir() else []:
        is_eval = f.relative_to(root).parts[0] == "eval"
        lines = f.read_text().splitlines()
        keep = [line for step, line in _metric_rows(lines)
                if step < frames or (step == frames and not (is_eval and drop_eval_at))]
        n_lines = len(lines)
        if len(keep) == n_lines:
            continue
        removed += n_lines - len(keep)
        if keep:
            atomic_write_text(f, "".join(f"{line}\n" for line in keep))
        else:
            f.unlink()
    return removed


def remove_stale_temps(run_dir: str | Path) -> list[Path]:
    """Remove the temp files of atomic writes (``.<name>.*.tmp``, see ``atomic_replace``) that a killed process
    left in a run folder (its own files, not wandb/); call it only while holding the folder. Returns them."""
    run_dir = Path(run_dir)
    stale = [p for p in run_dir.rglob(".*.tmp") if p.is_file() and "wandb" not in p.relative_to(run_dir).parts]
    for p in stale:
        p.unlink()
    return stale
