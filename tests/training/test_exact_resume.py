"""Exact resume: a run killed at any moment and resumed ends bit-identical to one that never stopped.

The kill is simulated in-process (an exception that no one catches, raised inside an env step or an
optimiser step, so that nothing after it runs: no checkpoint, no metric row); the resumed trainer is a fresh
object built from the run folder alone, as after a SIGKILL. ``tests/test_train.py`` kills real processes.
"""

from __future__ import annotations

import hashlib
import random

import pytest
import torch

from psp.config import typed
from psp.training.checkpoints import load_checkpoint
from psp.training.metrics import Metrics
from psp.training.run_folder import read_metrics
from psp.training.trainer import start_trainer
from tests.config.helpers import compose_train

pytestmark = pytest.mark.e2e

# 4 batches of 512 frames (16 drills x 32 steps), a checkpoint after each; the safety ensemble's GS pose
# states on, so that their sampler's generators are part of what must be restored
RUN = ("+experiment=smoke", "checkpoint.every_batches=1", "logger.mode=disabled", "logger.progress_bar=false",
       "safety.pose_states.num_states=32")
STEPS_PER_BATCH, FRAMES_PER_BATCH, TOTAL_FRAMES = 32, 512, 2048


class Killed(BaseException):
    """Stands for SIGKILL: not an Exception, so no ``except Exception`` on the way catches it."""


def _tensors(obj, prefix=""):
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, dict):
        for k in sorted(obj, key=str):
            yield from _tensors(obj[k], f"{prefix}/{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _tensors(v, f"{prefix}/{i}")


def fingerprint(run_dir) -> dict[str, str]:
    """sha1 of the final checkpoint's weights, optimiser states and random states, and the frame count."""
    state = load_checkpoint(run_dir)
    out = {"frames": str(state["frames"])}
    for key in ("modules", "optimizers", "rng", "safety_rng", "tracker"):
        h = hashlib.sha1()
        for name, t in _tensors(state[key]):
            h.update(name.encode())
            h.update(t.detach().contiguous().numpy().tobytes())
        out[key] = h.hexdigest()
    return out


def _train(run_dir, resume: bool, kill_after: int | None = None, kill_in: str = "env") -> None:
    """Train (or resume) in ``run_dir``; with ``kill_after`` raise ``Killed`` at that env step or optimiser step."""
    cfg = typed(compose_train(*RUN, *([f"resume={run_dir}"] if resume else [])))
    trainer = start_trainer(cfg, run_dir)
    metrics = Metrics(run_dir, cfg, "run")
    if kill_after is not None:
        target = trainer.env if kill_in == "env" else trainer.safety_optim
        name = "_step" if kill_in == "env" else "step"
        plain, calls = getattr(target, name), {"n": 0}

        def dying(*args, **kw):
            calls["n"] += 1
            if calls["n"] > kill_after:
                raise Killed
            return plain(*args, **kw)

        setattr(target, name, dying)
    try:
        trainer.run(metrics)
    finally:
        for logger in metrics.loggers:  # the CSV files a dead process would leave closed by the kernel
            for f in getattr(logger.experiment, "files", {}).values():
                f.close()


def _curves(run_dir) -> dict:
    return {k: v for k, v in read_metrics(run_dir).items() if not k.startswith("time/")}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("uninterrupted")
    _train(run_dir, resume=False)
    return fingerprint(run_dir), _curves(run_dir)


def _frames_saved(run_dir) -> int:
    last = run_dir / "checkpoints" / "last.pt"
    return int(load_checkpoint(last)["frames"]) if last.is_file() else 0


def test_three_kills_at_random_moments_then_resume_end_bit_identical(uninterrupted, tmp_path):
    rng = random.Random(2026)
    kills = []
    for i, where in enumerate(("env", "optim", "env")):
        # a moment in what is left: an env step of the rollouts, or one of the ensemble's 3 updates per batch
        batches_left = (TOTAL_FRAMES - _frames_saved(tmp_path)) // FRAMES_PER_BATCH
        per_batch = STEPS_PER_BATCH if where == "env" else 3
        kills.append((where, rng.randint(1, batches_left * per_batch - 1)))
        with pytest.raises(Killed):
            _train(tmp_path, resume=i > 0, kill_after=kills[-1][1], kill_in=where)
    _train(tmp_path, resume=True)
    want_fp, want_curves = uninterrupted
    assert fingerprint(tmp_path) == want_fp, kills
    got = _curves(tmp_path)
    assert got.keys() == want_curves.keys()
    for name, (frames, values) in want_curves.items():  # no row twice, none lost, every value the same
        assert got[name][0] == frames, name
        assert torch.equal(torch.tensor(got[name][1]).nan_to_num(-1.0), torch.tensor(values).nan_to_num(-1.0)), name


def test_a_kill_before_the_first_checkpoint_restarts_on_resume(uninterrupted, tmp_path):
    with pytest.raises(Killed):
        _train(tmp_path, resume=False, kill_after=STEPS_PER_BATCH // 2)
    assert not (tmp_path / "checkpoints" / "last.pt").exists()
    _train(tmp_path, resume=True)
    assert fingerprint(tmp_path) == uninterrupted[0]
