"""psp.training.cli and resume.discard_failed_start: a user error is one line and exit status 2, a programming
error keeps its traceback, and a failed start leaves no folder."""

from __future__ import annotations

import sys

import pytest
import torch
from omegaconf import OmegaConf

from psp.config import check_range
from psp.config.run_dir import register_resolvers
from psp.training.checkpoints import CheckpointError
from psp.training.cli import HYDRA_JOB_ERROR, remove_outputs, run_command, user_error
from psp.training.resume import discard_failed_start, prepare_run, release_run
from psp.training.run_folder import FolderBusy, claim_folder
from tests.config.helpers import compose_train


def _raises(err: BaseException):
    def main():
        raise err
    return main


def test_user_errors_and_programming_errors_are_told_apart():
    with pytest.raises(ValueError) as ours:
        check_range("algo.lr", 0, 0, low_open=True)
    assert user_error(ours.value) is ours.value  # raised by psp's own check
    with pytest.raises(ValueError) as theirs:
        torch.distributions.Categorical(probs=torch.tensor([float("nan"), 1.0]), validate_args=True)
    assert user_error(theirs.value) is None  # raised inside torch: a bug to see with its traceback
    assert user_error(CheckpointError("bad")) is not None and user_error(FolderBusy("busy")) is not None
    assert user_error(RuntimeError("x")) is None and user_error(KeyError("k")) is None
    register_resolvers()
    with pytest.raises(Exception) as wrapped:  # a resolver's error reaches us inside OmegaConf's
        _ = OmegaConf.create({"d": "${psp_run_dir:/no/such/run,x}"}).d
    assert isinstance(user_error(wrapped.value), FileNotFoundError)


def test_run_command_prints_one_line_and_exits_2(capsys, monkeypatch):
    monkeypatch.delenv("PSP_DEBUG", raising=False)

    def main():  # as Hydra does: its own line on stderr, then the job's error
        sys.stderr.write(f"{HYDRA_JOB_ERROR}: ['algo.lr=0']\n")
        check_range("algo.lr", 0, 0, low_open=True)

    with pytest.raises(SystemExit) as code:
        run_command(main)
    assert code.value.code == 2
    assert capsys.readouterr().err == "error: algo.lr=0 is out of range: allowed algo.lr > 0\n"
    with pytest.raises(SystemExit):
        run_command(_raises(FolderBusy("run folder x is in use\nby process 1")))
    assert capsys.readouterr().err == "error: run folder x is in use by process 1\n"


def test_programming_errors_and_debug_keep_the_traceback(capsys, monkeypatch):
    def main():
        sys.stderr.write(f"{HYDRA_JOB_ERROR}: ['seed=1']\n")
        raise RuntimeError("a bug")

    with pytest.raises(RuntimeError, match="a bug"):
        run_command(main)
    assert HYDRA_JOB_ERROR in capsys.readouterr().err  # Hydra's line comes back above the traceback
    monkeypatch.setenv("PSP_DEBUG", "1")
    with pytest.raises(CheckpointError, match="bad"):
        run_command(_raises(CheckpointError("bad")))


def test_remove_outputs_removes_only_bookkeeping_and_named_entries(tmp_path):
    base = tmp_path / "run" / "evaluation"
    out = base / "stamp"
    (out / ".hydra").mkdir(parents=True)
    for name in ("evaluate.log", ".lock", "table2.csv"):
        (out / name).write_text("x")
    (tmp_path / "run" / "config.yaml").write_text("x")
    assert remove_outputs(out, names=["table2.csv"], parents=[base])
    assert not base.exists() and (tmp_path / "run" / "config.yaml").is_file()  # the run folder keeps its files
    mine = tmp_path / "mine"
    (mine / ".hydra").mkdir(parents=True)
    (mine / "notes.txt").write_text("keep")
    assert not remove_outputs(mine)
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]


def test_a_failed_new_run_leaves_no_folder(tmp_path):
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)  # what Hydra makes before main()
    (run / "train.log").write_text("")
    prepare_run(compose_train("+experiment=smoke"), run)
    assert (run / "config.yaml").is_file() and (run / "git.txt").is_file()
    (run / "metrics").mkdir()
    release_run(run)
    assert discard_failed_start(run) and not run.exists()
    # a folder this process was refused (another run's) is left as it is
    other = tmp_path / "other"
    lock = claim_folder(other)
    with pytest.raises(FolderBusy):
        prepare_run(compose_train("+experiment=smoke"), other)
    assert not discard_failed_start(other) and other.is_dir()
    lock.release()


def test_a_failed_resume_puts_the_folder_back(tmp_path):
    run = tmp_path / "run"
    prepare_run(compose_train("+experiment=smoke"), run)
    release_run(run)
    (run / "git.txt").write_text("the run's own provenance\n")
    cfg = compose_train(f"resume={run}")
    prepare_run(cfg, run, overrides=["algo.total_frames=4096"])
    assert (run / "resume_1.yaml").is_file() and (run / "git.txt").read_text() != "the run's own provenance\n"
    assert discard_failed_start(run)
    assert not (run / "resume_1.yaml").exists() and (run / "git.txt").read_text() == "the run's own provenance\n"
    assert (run / "config.yaml").is_file()
    # a resume that wrote a checkpoint before failing keeps everything
    prepare_run(cfg, run, overrides=["algo.total_frames=4096"])
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "last.pt").write_bytes(b"new")
    assert not discard_failed_start(run) and (run / "resume_1.yaml").is_file()
