"""python -m psp.train killed by real signals: SIGKILL at random moments, then resume=; SIGINT and SIGTERM.

Each kill lands at a random moment after the run's first checkpoint (or before it); the resumed processes end
with the same weights, optimiser and random states, and the same metric rows, as a run never interrupted.
The default suite kills twice; the slow tier ten times (the goal of exact resume).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from psp.training.run_folder import read_metrics
from tests.training.test_exact_resume import fingerprint

pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parents[1]
RUN = ["+experiment=smoke", "algo.total_frames=4096", "checkpoint.every_batches=1", "logger.mode=disabled",
       "logger.progress_bar=false", "evaluation.episodes=4", "evaluation.num_envs=4"]


def _cmd(*overrides: str) -> list[str]:
    return [sys.executable, "-m", "psp.train", *RUN, *overrides]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1", "WANDB_SILENT": "true"}


def _start(run_dir: Path, resume: bool) -> subprocess.Popen:
    # a resume reads everything else from the run folder's config.yaml
    cmd = [sys.executable, "-m", "psp.train", f"resume={run_dir}"] if resume else _cmd(f"hydra.run.dir={run_dir}")
    return subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    raise TimeoutError(f"{path} did not appear")


def _curves(run_dir: Path) -> dict:
    return {k: v for k, v in read_metrics(run_dir).items() if not k.startswith("time/")}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("whole") / "run"
    out = subprocess.run(_cmd(f"hydra.run.dir={run_dir}"), cwd=REPO, env=_env(), capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    return fingerprint(run_dir), _curves(run_dir)


def _kill_and_resume(run_dir: Path, kills: int, seed: int) -> list[str]:
    """Start a run, SIGKILL it ``kills`` times at random moments (resuming after each), then let the last resume
    finish; returns what happened, for the assertion message."""
    rng = random.Random(seed)
    what = []
    last = run_dir / "checkpoints" / "last.pt"
    for i in range(kills):
        # a run killed before it wrote config.yaml never started: it is started again, as a user would
        proc = _start(run_dir, resume=(run_dir / "config.yaml").is_file())
        if rng.random() < 0.8 and not _wait_for(last, proc):  # mostly after a checkpoint, sometimes before one
            what.append(f"kill {i}: ended by itself")
            break
        time.sleep(rng.uniform(0.0, 2.0))
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=60) == -signal.SIGKILL, proc.communicate()[0][-3000:]
        what.append(f"kill {i}: rc {proc.returncode}, checkpoint {last.is_file()}")
        if (run_dir / "checkpoints").is_dir():  # a kill during torch.save leaves the atomic write's temp file
            (run_dir / "checkpoints" / ".last.pt.x1y2z3.tmp").write_bytes(b"torn")
    proc = _start(run_dir, resume=(run_dir / "config.yaml").is_file())
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, "\n".join(what) + "\n" + out[-4000:]
    assert not list(run_dir.rglob(".*.tmp")), "a stale temp file survived the resume"
    return what


def _check_identical(run_dir: Path, uninterrupted, what: list[str]) -> None:
    want_fp, want_curves = uninterrupted
    assert fingerprint(run_dir) == want_fp, what
    got = _curves(run_dir)
    assert got.keys() == want_curves.keys(), what
    for name, (frames, values) in want_curves.items():
        assert got[name][0] == frames, (name, what)
        assert [repr(v) for v in got[name][1]] == [repr(v) for v in values], (name, what)


def test_two_sigkills_then_resume_end_bit_identical(uninterrupted, tmp_path):
    run_dir = tmp_path / "run"
    what = _kill_and_resume(run_dir, kills=2, seed=1)
    _check_identical(run_dir, uninterrupted, what)


@pytest.mark.slow
def test_ten_sigkills_then_resume_end_bit_identical(uninterrupted, tmp_path):
    run_dir = tmp_path / "run"
    what = _kill_and_resume(run_dir, kills=10, seed=2)
    _check_identical(run_dir, uninterrupted, what)


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_and_sigterm_checkpoint_and_exit_cleanly(tmp_path, sig, code):
    """Ctrl-C (SIGINT) or SIGTERM during the first batches, before any periodic checkpoint: the run finishes the
    batch, writes last.pt, skips the evaluation and exits with one line that says how to continue."""
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(_cmd(f"hydra.run.dir={run_dir}", "checkpoint.every_batches=1000"), cwd=REPO, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert _wait_for(run_dir / "metrics" / "scalars" / "train" / "reward.csv", proc), proc.communicate()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err[-3000:]
    lines = [line for line in err.splitlines() if line.startswith("stopped:")]
    assert len(lines) == 1 and f"resume={run_dir}" in lines[0] and "Traceback" not in err, err[-3000:]
    frames = fingerprint(run_dir)["frames"]
    assert 0 < int(frames) < 4096 and f"stopped at {frames} frames" in lines[0]
    assert not (run_dir / "eval.json").exists() and not (run_dir / ".lock").exists()
    done = subprocess.run([sys.executable, "-m", "psp.train", f"resume={run_dir}"], cwd=REPO, env=_env(),
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and (run_dir / "eval.json").is_file(), done.stderr[-3000:]
