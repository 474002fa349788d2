"""Fix the config of a run before it starts: a new run's provenance, or a resume's overrides.

A new run writes config.yaml and the git commit + diff. With ``resume=<run folder>`` the
folder's config.yaml is the base and only plain ``key=value`` overrides of existing keys apply
on top (not ``resume``, not ``hydra.*``, no group choices, no ``+``/``~``), e.g. a larger
``algo.total_frames``; what the networks read (the grids' box, cells and side convention)
cannot change. The result is written as resume_<k>.yaml.

The values are checked before anything is written (``psp.config.check_train_config``). A start that fails
(``discard_failed_start``, called by ``python -m psp.train``) leaves nothing behind: a new run's folder is
removed, a resume's files are put back as they were, unless training got as far as a checkpoint.

The process takes the run folder exclusively (``psp.training.run_folder.claim_folder``: ``.lock``, held
until ``release_run`` or exit): a second process on the same folder is refused, and so is a new run in a
folder that already holds one (its config.yaml or checkpoints/) unless it is ``resume=`` of that folder.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from psp.config import check_train_config, resolve_protocol, typed
from psp.config.checks import STAGES_FILE
from psp.models.actor_critic import OBS_KEY
from psp.training.checkpoints import CheckpointError, checkpoint_path, view_differences
from psp.training.cli import remove_outputs
from psp.training.run_folder import FolderBusy, FolderLock, atomic_write_text, capture_git, claim_folder

_HELD: dict[Path, FolderLock] = {}  # run folders this process owns (prepare_run .. release_run)
# what a new run's start and training put into its folder (besides Hydra's bookkeeping): removed when it fails
RUN_OUTPUTS = ("config.yaml", "git.txt", "git.diff", "metrics", "metrics.csv", "learning_curves.png", "wandb",
               "checkpoints", "eval.json", "evaluations")


@dataclass
class _Start:
    """What ``prepare_run`` did to a run folder, to undo it when the start fails (``discard_failed_start``)."""

    new: bool  # a new run (the folder held no run before), not a resume
    checkpoint: tuple | None  # (mtime_ns, size) of checkpoints/last.pt when the process took the folder
    written: dict[Path, bytes | None] = field(default_factory=dict)  # file -> its content before (None: new)


_STARTS: dict[Path, _Start] = {}


def _stamp(run_dir: Path) -> tuple | None:
    """(mtime_ns, size) of every checkpoints/last.pt in the run folder (a pipeline's safety stage has its own)
    and of its stages.json: what says that training or a stage produced something; None when there is none."""
    found = [p for p in (checkpoint_path(run_dir, "last"), *run_dir.glob("*/checkpoints/last.pt"),
                         run_dir / STAGES_FILE) if p.is_file()]
    return tuple((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(found)) or None


def _remember(run_dir: Path, *names: str) -> None:
    """Keep the current content of ``run_dir/<name>`` (None when absent) before this process overwrites it."""
    start = _STARTS.get(Path(run_dir).resolve())
    for name in names:
        path = run_dir / name
        if start is not None and path not in start.written:
            start.written[path] = path.read_bytes() if path.is_file() else None


def claim_run(run_dir: Path, resume: bool) -> FolderLock:
    """Own ``run_dir`` for this process (re-entrant within it); ``FolderBusy`` when another process holds it
    or, for a new run (``resume`` False), when it already holds a run's config.yaml or checkpoints/."""
    key = Path(run_dir).resolve()
    lock = _HELD.get(key)
    if lock is None or lock.fd is None:
        lock = claim_folder(run_dir, "run folder", "start a new run in another folder (leave hydra.run.dir unset, "
                                                   "or give a new hydra.run.dir=...)")
        _HELD[key] = lock
    if not resume:
        found = [n for n in ("config.yaml", "checkpoints") if (run_dir / n).exists()]
        if found:
            release_run(run_dir)
            raise FolderBusy(f"run folder {run_dir} already holds a run ({', '.join(found)}): continue it with "
                             f"resume={run_dir}, or start a new run in another folder (leave hydra.run.dir unset, "
                             "or give a new hydra.run.dir=...)")
    return lock


def discard_failed_start(run_dir: Path) -> bool:
    """Undo what this process did to ``run_dir`` when its run failed before writing a checkpoint: a new run's
    folder is removed (its start files, metrics and Hydra's bookkeeping; anything else stays), a resume's
    ``resume_<k>.yaml`` is removed and its git provenance put back. Nothing is done when this process never
    took the folder (it was refused: another process's or another run's), when another process holds it now,
    or when training wrote a checkpoint. Returns whether anything was undone."""
    run_dir = Path(run_dir)
    release_run(run_dir)
    start = _STARTS.pop(run_dir.resolve(), None)
    if start is None or not run_dir.is_dir() or _stamp(run_dir) != start.checkpoint:
        return False
    try:
        lock = claim_folder(run_dir, "run folder")  # after release_run: make sure no one else came in meanwhile
    except FolderBusy:
        return False
    with lock:
        for path, before in start.written.items():
            if before is None:
                path.unlink(missing_ok=True)
            else:
                atomic_write_text(path, before.decode("utf-8"))
        if start.new:
            remove_outputs(run_dir, RUN_OUTPUTS)
    return True


def release_run(run_dir: Path) -> None:
    """Give up the ownership ``prepare_run`` took (removes ``.lock``); a no-op when not held."""
    lock = _HELD.pop(Path(run_dir).resolve(), None)
    if lock is not None:
        lock.release()


def resume_overrides(known: DictConfig, overrides: Sequence[str]) -> list[str]:
    """The command line's ``key=value`` overrides that apply on resume, checked against ``known``
    (the run's config typed onto the current schema); ValueError for any other kind."""
    dotlist = []
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+~")
        if key == "resume" or key.startswith("hydra.") or "=" not in o:
            continue
        value = OmegaConf.select(known, key, default="__missing__")
        if o[0] in "+~" or value == "__missing__":
            raise ValueError(f"on resume only value overrides of existing keys apply; {o!r} is not one")
        if isinstance(value, DictConfig):
            raise ValueError(f"on resume a config group cannot change ({o!r}); start a new run instead")
        dotlist.append(o)
    return dotlist


def prepare_run(cfg: DictConfig, run_dir: Path, overrides: Sequence[str] = ()) -> DictConfig:
    """Take the run folder (``claim_run``), fix the config of this run and write the run folder's provenance
    (module docstring); returns the typed config the run trains with. The folder stays owned until
    ``release_run`` (or exit)."""
    if cfg.get("resume") and cfg.get("init_from"):
        raise ValueError(f"resume={cfg.resume} and init_from={cfg.init_from} exclude each other: resume "
                         "continues a run in its folder, init_from starts a new run from another's weights")
    claim_run(run_dir, resume=bool(cfg.resume))  # creates the folder
    _STARTS[Path(run_dir).resolve()] = _Start(new=not cfg.resume, checkpoint=_stamp(Path(run_dir)))
    try:
        return _prepare(cfg, run_dir, overrides)
    except BaseException:
        release_run(run_dir)
        raise


def _prepare(cfg: DictConfig, run_dir: Path, overrides: Sequence[str]) -> DictConfig:
    if not cfg.resume:
        cfg = typed(cfg)
        resolve_protocol(cfg)  # fail before any heavy work
        check_train_config(cfg)
        _remember(run_dir, "config.yaml", "git.txt", "git.diff")
        atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        capture_git(run_dir)
        return cfg
    resume_dir = Path(cfg.resume)
    saved = resume_dir / "config.yaml"
    if not saved.is_file():
        raise CheckpointError(f"resume={cfg.resume}: no config.yaml there; is it a psp run folder?")
    if resume_dir.resolve() != run_dir.resolve():
        raise ValueError(f"resume={cfg.resume} but the run folder is {run_dir}; leave hydra.run.dir unset on resume")
    if (resume_dir.resolve().parent / STAGES_FILE).is_file():
        raise ValueError(f"resume={cfg.resume} is a stage of the pipeline run {resume_dir.resolve().parent}: "
                         f"continue that one, resume={resume_dir.resolve().parent}")
    base = OmegaConf.load(saved)
    known = typed(base)  # + the schema's keys newer than the run (their defaults), e.g. algo.stop_frames
    dotlist = resume_overrides(known, overrides)
    cfg = typed(OmegaConf.merge(base, OmegaConf.from_dotlist(dotlist), {"resume": str(resume_dir)}))
    # the checkpoint's networks learned the grids as the run showed them: a change there would
    # silently retrain them on another view (or flip the side convention midway)
    diff = view_differences(base.env, cfg.env, (OBS_KEY, cfg.safety.obs_key))
    if diff:
        raise ValueError(f"on resume the grids the networks read cannot change (saved vs now: {diff}); drop those "
                         "env overrides, or start a new run from this one's weights with init_from=<run folder>")
    check_train_config(cfg)
    k = len(list(run_dir.glob("resume_*.yaml"))) + 1
    _remember(run_dir, f"resume_{k}.yaml", "git.txt", "git.diff")
    atomic_write_text(run_dir / f"resume_{k}.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    capture_git(run_dir)  # overwrites git.txt/git.diff with the code that continues the run
    return cfg
