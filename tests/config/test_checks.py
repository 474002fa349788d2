"""psp.config.checks and the protocol's refusal: values checked at start, one line naming the key, the value
and the allowed range; a training config without an experiment."""

from __future__ import annotations

import pytest
import torch

from psp.config import check_device, check_range, check_train_config, resolve_protocol, typed
from psp.config.run_dir import run_dir
from tests.config.helpers import compose_train


def test_check_range_ends_open_and_closed():
    assert check_range("algo.gae.gamma", 1, 0, 1, low_open=True) == 1.0  # (0, 1]: 1 is in
    for bad in (0, 1.5, float("nan"), -0.1):
        with pytest.raises(ValueError, match=rf"^algo.gae.gamma={bad!r} is out of range: allowed "
                                             r"0 < algo.gae.gamma <= 1$"):
            check_range("algo.gae.gamma", bad, 0, 1, low_open=True)
    assert check_range("algo.gae.lmbda", 0, 0, 1) == 0.0  # [0, 1]: 0 is in
    with pytest.raises(ValueError, match=r"algo.lr=inf is out of range: allowed algo.lr > 0"):
        check_range("algo.lr", float("inf"), 0, low_open=True)
    with pytest.raises(ValueError, match=r"episodes=2.5 is out of range: allowed episodes >= 1, a whole number"):
        check_range("episodes", 2.5, low=1, integer=True)
    with pytest.raises(ValueError, match=r"episodes='many' is not a number"):
        check_range("episodes", "many", low=1, integer=True)


def test_check_device():
    assert check_device("device", "cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"device='gpu' is not a torch device: use device=cpu"):
        check_device("device", "gpu")
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="this machine has"):
            check_device("device", f"cuda:{torch.cuda.device_count()}")
    else:
        with pytest.raises(ValueError, match=r"device='cuda' but CUDA is not available on this machine: use dev"):
            check_device("device", "cuda")


@pytest.mark.parametrize("override, message", [
    ("algo.total_frames=0", r"algo.total_frames=0 is out of range: allowed algo.total_frames >= 1"),
    ("algo.total_frames=-5", r"algo.total_frames=-5 is out of range"),
    ("algo.gae.gamma=1.5", r"algo.gae.gamma=1.5 is out of range: allowed 0 < algo.gae.gamma <= 1"),
    ("algo.gae.gamma=0", r"algo.gae.gamma=0.0 is out of range"),
    ("algo.frames_per_batch=0", r"algo.frames_per_batch=0 is out of range: allowed algo.frames_per_batch >= 1"),
    ("algo.minibatch_size=0", r"algo.minibatch_size=0 is out of range"),
    ("checkpoint.every_batches=0", r"checkpoint.every_batches=0 is out of range"),
    ("logger.log_every_batches=0", r"logger.log_every_batches=0 is out of range"),
    ("evaluation.episodes=0", r"evaluation.episodes=0 is out of range: allowed evaluation.episodes >= 1"),
    ("algo.lr=0", r"algo.lr=0.0 is out of range: allowed algo.lr > 0"),
    ("algo.lr=-1e-3", r"algo.lr=-0.001 is out of range"),
    ("num_threads=0", r"num_threads=0 is out of range: allowed num_threads >= 1"),
    ("device=tpu9", r"device='tpu9' is not a torch device"),
])
def test_train_config_values_are_refused_with_the_key(override, message):
    cfg = typed(compose_train("+experiment=smoke", override))
    with pytest.raises(ValueError, match=rf"^{message}"):
        check_train_config(cfg)


def test_the_recipes_pass_the_checks():
    for experiment in ("smoke", "individual", "individual_cpu", "crossval"):
        check_train_config(typed(compose_train(f"+experiment={experiment}", "human=Duke", "holdout=Fats")))


def test_no_experiment_is_refused_with_the_fix():
    cfg = typed(compose_train("human=Duke"))
    assert cfg.protocol is None
    with pytest.raises(ValueError, match=r"^no experiment chosen: add \+experiment=individual human=<name>"):
        resolve_protocol(cfg)


def test_resume_of_a_missing_folder_is_refused_before_hydra_creates_it(tmp_path):
    with pytest.raises(FileNotFoundError, match=rf"resume={tmp_path / 'typo'}: no such folder"):
        run_dir(str(tmp_path / "typo"), "runs/new")
    with pytest.raises(FileNotFoundError, match="no config.yaml there"):
        run_dir(str(tmp_path), "runs/new")
    assert not (tmp_path / "typo").exists()
    (tmp_path / "config.yaml").write_text("seed: 0\n")
    assert run_dir(str(tmp_path), "runs/new") == str(tmp_path)
    assert run_dir(None, "runs/new") == "runs/new"
