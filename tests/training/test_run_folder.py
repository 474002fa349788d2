"""psp.training.run_folder: atomic writes, git capture, the metrics reader."""

import os
from pathlib import Path

import pytest
import torch

from psp.training.run_folder import (
    REPO,
    atomic_torch_save,
    atomic_write_json,
    capture_git,
    read_metrics,
    remove_stale_temps,
    truncate_metrics,
)


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a" / "x.json"
    atomic_write_json(p, {"b": 1})
    atomic_write_json(p, {"b": 2})
    assert p.read_text().strip().endswith("}") and '"b": 2' in p.read_text()
    assert [f.name for f in p.parent.iterdir()] == ["x.json"]


def test_atomic_write_failure_keeps_old_file(tmp_path):
    p = tmp_path / "x.pt"
    atomic_torch_save({"v": 1}, p)

    class Boom:
        def __reduce__(self):
            raise RuntimeError("cannot pickle")

    with pytest.raises(RuntimeError, match="cannot pickle"):
        atomic_torch_save({"v": Boom()}, p)
    assert torch.load(p)["v"] == 1
    assert [f.name for f in tmp_path.iterdir()] == ["x.pt"]


def test_capture_git(tmp_path):
    assert REPO == Path(__file__).resolve().parents[2]  # the checkout of this package
    info = capture_git(tmp_path)
    text = (tmp_path / "git.txt").read_text()
    assert (tmp_path / "git.diff").exists()
    if info["commit"] != "unknown":
        assert len(info["commit"]) == 40 and info["commit"] in text
    # outside a repository: the files say so, nothing raises
    info = capture_git(tmp_path / "x", repo=tmp_path)
    assert info["commit"] == "unknown" and "no git provenance" in (tmp_path / "x" / "git.txt").read_text()


def test_read_metrics(tmp_path):
    d = tmp_path / "metrics" / "scalars" / "train"
    os.makedirs(d)
    (d / "reward.csv").write_text("100,0.5\n200,0.75\n")
    assert read_metrics(tmp_path) == {"train/reward": ([100, 200], [0.5, 0.75])}


# --- exclusive ownership ------------------------------------------------


def _hold_in_subprocess(folder: Path):
    """A second process that takes ``folder`` (claim_folder) and keeps it until its stdin closes."""
    import subprocess
    import sys

    code = ("import sys; from psp.training.run_folder import claim_folder; lock = claim_folder(sys.argv[1]); "
            "print('held', flush=True); sys.stdin.read(); lock.release()")
    proc = subprocess.Popen([sys.executable, "-c", code, str(folder)], cwd=REPO, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_process_is_refused_on_a_held_lock(tmp_path):
    from psp.training.run_folder import FolderBusy, claim_folder

    holder = _hold_in_subprocess(tmp_path / "run")
    try:
        with pytest.raises(FolderBusy, match=rf"{tmp_path / 'run'} is in use by process {holder.pid}"):
            claim_folder(tmp_path / "run", "run folder")
    finally:
        holder.communicate("", timeout=60)
    assert not (tmp_path / "run" / ".lock").exists()  # removed at the holder's exit
    with claim_folder(tmp_path / "run") as lock:  # free again
        assert lock.path.read_text().strip() == str(os.getpid())
    assert not (tmp_path / "run" / ".lock").exists()


def test_a_killed_holders_lock_is_taken_over(tmp_path):
    from psp.training.run_folder import claim_folder

    holder = _hold_in_subprocess(tmp_path / "run")
    holder.kill()
    holder.wait(timeout=60)
    assert (tmp_path / "run" / ".lock").exists()  # the file stays, the kernel dropped the lock
    with claim_folder(tmp_path / "run"):
        pass


def _smoke_cfg(*overrides):
    from tests.config.helpers import compose_train

    return compose_train("+experiment=smoke", *overrides)


def test_a_new_run_refuses_a_folder_that_holds_a_run(tmp_path):
    from psp.training.resume import prepare_run, release_run
    from psp.training.run_folder import FolderBusy

    run = tmp_path / "run"
    prepare_run(_smoke_cfg(), run)
    release_run(run)
    config = (run / "config.yaml").read_text()
    with pytest.raises(FolderBusy, match=rf"run folder {run} already holds a run \(config.yaml\): continue it with "
                                         rf"resume={run}, or start a new run in another folder"):
        prepare_run(_smoke_cfg("algo.lr=1e-3"), run)
    assert (run / "config.yaml").read_text() == config and not (run / ".lock").exists()
    (tmp_path / "ckpt_only" / "checkpoints").mkdir(parents=True)
    with pytest.raises(FolderBusy, match="already holds a run"):
        prepare_run(_smoke_cfg(), tmp_path / "ckpt_only")
    prepare_run(_smoke_cfg(f"resume={run}"), run)  # resume= of that folder is what may continue it
    assert (run / "resume_1.yaml").is_file() and (run / ".lock").is_file()
    release_run(run)
    assert not (run / ".lock").exists()


def test_a_run_folder_held_by_another_process_is_refused(tmp_path):
    from psp.training.resume import prepare_run
    from psp.training.run_folder import FolderBusy

    run = tmp_path / "run"
    holder = _hold_in_subprocess(run)
    try:
        with pytest.raises(FolderBusy, match=r"in use by process .*hydra.run.dir"):
            prepare_run(_smoke_cfg(), run)
        assert not (run / "config.yaml").exists()
    finally:
        holder.communicate("", timeout=60)


def _metric(run: Path, name: str, text: str) -> Path:
    f = run / "metrics" / "scalars" / f"{name}.csv"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(text)
    return f


def test_truncate_metrics_keeps_the_rows_up_to_the_checkpoint(tmp_path):
    # a run checkpointed at 1024 frames, killed while writing the row at 2048 (a torn last line)
    reward = _metric(tmp_path, "train/reward", "512,0.1\n1024,0.2\n1536,0.3\n2048,0.")
    late = _metric(tmp_path, "train/late", "1536,1.0\n")  # first logged after the checkpoint
    ev = _metric(tmp_path, "eval/safe_rate", "512,50.0\n1024,nan\n")
    assert truncate_metrics(tmp_path, 1024) == 3
    assert reward.read_text() == "512,0.1\n1024,0.2\n"
    assert not late.exists()
    assert ev.read_text() == "512,50.0\n1024,nan\n"  # an evaluation at the checkpoint stays ...
    assert truncate_metrics(tmp_path, 1024, drop_eval_at=True) == 1  # ... unless the resume evaluates it again
    assert ev.read_text() == "512,50.0\n"
    assert read_metrics(tmp_path)["train/reward"] == ([512, 1024], [0.1, 0.2])
    assert truncate_metrics(tmp_path, 1024) == 0  # nothing left to cut
    assert truncate_metrics(tmp_path, 0) == 3  # a resume that starts over
    assert read_metrics(tmp_path) == {}


def test_remove_stale_temps_takes_only_interrupted_writes(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "wandb").mkdir()
    stale = [tmp_path / "checkpoints" / ".last.pt.ab12.tmp", tmp_path / ".eval.json.cd34.tmp"]
    kept = [tmp_path / "checkpoints" / "last.pt", tmp_path / "wandb" / ".x.tmp", tmp_path / "notes.tmp"]
    for p in stale + kept:
        p.write_bytes(b"x")
    assert sorted(remove_stale_temps(tmp_path)) == sorted(stale)
    assert all(p.exists() for p in kept) and not any(p.exists() for p in stale)
