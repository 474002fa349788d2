"""Atomic writes for evaluation outputs: single files (temp file in the target folder, fsync, os.replace) and
whole result sets (``results_folder``: a temporary sibling folder renamed into place).

Thin names over ``psp.training.run_folder``'s one implementation: a reader (or a crash) never sees half a file,
and never half an evaluation.
"""

from __future__ import annotations

import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from psp.training.run_folder import FolderBusy, atomic_replace, atomic_write_text, is_bookkeeping

STAGING_MARK = ".partial-"  # <parent>/.<name>.partial-<hex>: an evaluation being written (gather skips it)
NEW_FOLDER_HINT = "evaluate into a new folder (leave hydra.run.dir unset, or give another hydra.run.dir=...)"


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    return atomic_replace(Path(path), lambda f: f.write(data))


write_text = atomic_write_text  # write utf-8 text to a path atomically; returns the path


def check_free(folder: str | Path) -> None:
    """``FolderBusy`` (one line: the folder, what it holds, what to do) when ``folder`` already holds results
    (anything but Hydra's .hydra/ and log, and .lock)."""
    folder = Path(folder)
    found = sorted(p.name for p in folder.iterdir() if not is_bookkeeping(p.name)) if folder.is_dir() else []
    if found:
        shown = ", ".join(found[:4]) + (", ..." if len(found) > 4 else "")
        raise FolderBusy(f"evaluation folder {folder} already holds results ({shown}): {NEW_FOLDER_HINT}")


def is_staging(path: str | Path) -> bool:
    """Whether ``path`` lies inside a result set still being written (or left by a killed evaluation)."""
    return any(part.startswith(".") and STAGING_MARK in part for part in Path(path).parts)


@contextmanager
def results_folder(out_dir: str | Path) -> Iterator[Path]:
    """Yield a temporary sibling of ``out_dir`` to write one result set into; on success it becomes
    ``out_dir`` as a whole (``os.rename`` of the folder; Hydra's .hydra/, log and .lock already in ``out_dir``
    move along), on an exception it is removed. ``out_dir`` holding results already is refused before and
    after (``check_free``), so results never mix and an interrupted evaluation leaves none in ``out_dir``."""
    out = Path(out_dir)
    check_free(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}{STAGING_MARK}{secrets.token_hex(4)}"
    stage.mkdir()
    moved: list[str] = []
    try:
        yield stage
        check_free(out)
        if out.is_dir():  # Hydra made it (and writes its log there): its entries join the set
            for entry in list(out.iterdir()):
                os.rename(entry, stage / entry.name)
                moved.append(entry.name)
            os.rmdir(out)  # fails if anything appeared meanwhile
        os.rename(stage, out)
    except BaseException:
        if moved and stage.is_dir():  # give Hydra's files back before dropping the partial set
            out.mkdir(parents=True, exist_ok=True)
            for name in moved:
                if (stage / name).exists() and not (out / name).exists():
                    os.rename(stage / name, out / name)
        shutil.rmtree(stage, ignore_errors=True)
        raise
