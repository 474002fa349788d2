"""How a command fails (``python -m psp.train``, ``psp.evaluate``, ``psp.diagnose``): a user error is one line on
stderr and exit code 2, a programming error keeps its traceback, and a failed command leaves no folder behind.

A user error is one the person at the keyboard can fix from the message: a value out of range or a key that
names nothing (``ValueError`` raised by psp's own checks, by OmegaConf or by Hydra), a missing file or folder
(``FileNotFoundError``), a checkpoint that does not fit (``CheckpointError``), a folder another run owns
(``FolderBusy``), a config that does not compose (Hydra's errors), training stopped by a non-finite value
(``NonFiniteTrainingError``). Anything else, and a ``ValueError`` raised inside torch, numpy or another
library, is a programming error. ``PSP_DEBUG=1`` in the environment shows the traceback of user errors too.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import sys
import threading
from collections.abc import Callable, Iterable
from pathlib import Path

import hydra
import omegaconf
from hydra.errors import CompactHydraException
from omegaconf.errors import InterpolationResolutionError

import psp
from psp.training.run_folder import is_bookkeeping

DEBUG_ENV = "PSP_DEBUG"  # 1: user errors show their traceback too
EXIT_USER_ERROR = 2  # the exit status of a refused command (argparse's for a bad command line)
_OMEGACONF_TRAILER = re.compile(r"\s*(full_key:|reference_type=|object_type=)")
# the modules whose ValueError / FileNotFoundError is a message to the user: psp's checks, the config's
_OWN_CODE = tuple(str(Path(m.__file__).resolve().parent) + os.sep for m in (psp, omegaconf, hydra))


def _raised_in_own_code(err: BaseException) -> bool:
    tb = err.__traceback__
    if tb is None:  # an exception raised in another process (a launcher's job) and re-raised here
        return True
    while tb.tb_next is not None:
        tb = tb.tb_next
    return str(Path(tb.tb_frame.f_code.co_filename).resolve()).startswith(_OWN_CODE)


def _always_user_errors() -> tuple[type[BaseException], ...]:
    from psp.training.checkpoints import CheckpointError
    from psp.training.run_folder import FolderBusy
    from psp.training.trainer import NonFiniteTrainingError

    return CompactHydraException, CheckpointError, FolderBusy, NonFiniteTrainingError


def user_error(err: BaseException) -> BaseException | None:
    """The exception whose message tells the user what to fix (``err`` itself, or the user error a config
    resolver raised inside OmegaConf's ``InterpolationResolutionError``), or None for a programming error."""
    inner = err.__cause__ or err.__context__  # OmegaConf raises the resolver's error as the context
    if isinstance(err, InterpolationResolutionError) and inner is not None:
        return user_error(inner)
    if isinstance(err, _always_user_errors()):
        return err
    if isinstance(err, (ValueError, FileNotFoundError, NotADirectoryError)) and _raised_in_own_code(err):
        return err
    return None


def _message(err: BaseException) -> str:
    """``err``'s text without OmegaConf's trailer lines (``full_key: ...``, ``object_type=...``)."""
    text = str(err.args[0]) if isinstance(err, OSError) and len(err.args) == 1 else str(err)
    return "\n".join(line for line in text.splitlines() if not _OMEGACONF_TRAILER.match(line))


def one_line(err: BaseException) -> str:
    """``err``'s message on one line (a Hydra error's cause appended, as Hydra prints it)."""
    text = _message(err)
    cause = err.__cause__
    if isinstance(err, CompactHydraException) and cause is not None and _message(cause) not in text:
        text = f"{text}: {_message(cause)}"
    return " ".join(text.split()) or type(err).__name__


HYDRA_JOB_ERROR = "Error executing job with overrides"  # what Hydra writes to stderr before it raises a job's error


class _HoldJobError:
    """``sys.stderr`` while a command runs, holding back Hydra's "Error executing job with overrides: [...]"
    line (written just before it re-raises a job's error): a user error is then one line, and a programming
    error gets the line back above its traceback. Everything else passes through."""

    def __init__(self, stream):
        self.stream, self.held = stream, []

    def write(self, text: str) -> int:
        if text.startswith(HYDRA_JOB_ERROR):
            self.held.append(text)
            return len(text)
        return self.stream.write(text)

    def __getattr__(self, name: str):
        return getattr(self.stream, name)


def run_command(main: Callable[[], object]) -> None:
    """Run an entry point's ``main`` (a ``@hydra.main`` function or an argparse one): a user error prints
    ``error: <one line>`` to stderr and exits with ``EXIT_USER_ERROR``; anything else propagates (traceback).

    Hydra is told to raise its errors instead of printing its own report (``HYDRA_FULL_ERROR``), so that a
    config that does not compose is reported the same way."""
    os.environ.setdefault("HYDRA_FULL_ERROR", "1")
    stderr = sys.stderr = _HoldJobError(sys.stderr)
    from psp.training.trainer import TrainingInterrupted

    # SIGTERM outside a training loop (an evaluation, a pipeline's select or test stage) stops like Ctrl-C, with
    # one line; inside one the trainer's own handlers finish the batch and checkpoint first
    old_term = signal.signal(signal.SIGTERM, _terminate) if threading.current_thread() is threading.main_thread() \
        else None
    try:
        main()
    except TrainingInterrupted as err:  # a checkpoint is written: say where, exit as the shell does for a signal
        sys.stderr = stderr.stream
        print(f"stopped: {one_line(err)}", file=sys.stderr)
        sys.exit(err.exit_code)
    except (KeyboardInterrupt, _Terminated) as err:
        sys.stderr = stderr.stream
        name = "SIGTERM" if isinstance(err, _Terminated) else "SIGINT"
        print(f"stopped: {name} outside training: what had finished is kept (checkpoints, finished stages); "
              "what was running is not written (resume=<run folder> continues)", file=sys.stderr)
        sys.exit(128 + int(getattr(signal, name)))
    except Exception as err:
        sys.stderr = stderr.stream
        shown = user_error(err)
        if shown is None or os.environ.get(DEBUG_ENV, "") not in ("", "0"):
            sys.stderr.write("".join(stderr.held))
            raise
        print(f"error: {one_line(shown)}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    finally:
        sys.stderr = stderr.stream
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


class _Terminated(BaseException):
    """SIGTERM, raised where the process is (as Python raises KeyboardInterrupt for SIGINT)."""


def _terminate(signum: int, frame) -> None:
    raise _Terminated


def remove_outputs(folder: str | Path, names: Iterable[str] = (), parents: Iterable[str | Path] = ()) -> bool:
    """Remove ``folder``'s bookkeeping (``is_bookkeeping``) and the entries ``names``, then ``folder`` itself
    when nothing else is left in it, then those of ``parents`` (innermost first) and of its parents inside the
    current folder that are left empty (Hydra creates them all). Never anything else: a folder that also holds
    other files keeps them. Returns whether ``folder`` is gone."""
    folder = Path(folder)
    if not folder.is_dir():
        return not folder.exists()
    wanted = set(names)
    for entry in folder.iterdir():
        if is_bookkeeping(entry.name) or entry.name in wanted:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)
    try:
        folder.rmdir()
    except OSError:  # something else is in it: not ours to remove
        return False
    cwd = Path.cwd().resolve()
    inside = [p for p in folder.resolve().parents if cwd in p.parents]
    for parent in [Path(p).resolve() for p in parents] + inside:
        try:
            parent.rmdir()
        except OSError:  # not empty (or already gone): it and those above stay
            if parent.exists():
                break
    return True
