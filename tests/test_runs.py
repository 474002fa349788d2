"""Run folders: atomic writes, git capture, checkpoints and their errors, metrics reader."""

import os

import pytest
import torch

from psp import runs


def _state(**kw):
    s = {"format": runs.CHECKPOINT_FORMAT, "frames": 10, "batches": 1, "config": {}, "grid_shape": [2, 2, 2],
         "modules": {"w": torch.ones(2)}, "optimizers": {}}
    s.update(kw)
    return s


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a" / "x.json"
    runs.atomic_write_json(p, {"b": 1})
    runs.atomic_write_json(p, {"b": 2})
    assert p.read_text().strip().endswith("}") and '"b": 2' in p.read_text()
    assert [f.name for f in p.parent.iterdir()] == ["x.json"]


def test_atomic_write_failure_keeps_old_file(tmp_path):
    p = tmp_path / "x.pt"
    runs.atomic_torch_save({"v": 1}, p)

    class Boom:
        def __reduce__(self):
            raise RuntimeError("cannot pickle")

    with pytest.raises(RuntimeError, match="cannot pickle"):
        runs.atomic_torch_save({"v": Boom()}, p)
    assert torch.load(p)["v"] == 1
    assert [f.name for f in tmp_path.iterdir()] == ["x.pt"]


def test_checkpoint_roundtrip_and_errors(tmp_path):
    path = runs.save_checkpoint(tmp_path, "last", _state())
    assert path == tmp_path / "checkpoints" / "last.pt"
    assert runs.load_checkpoint(tmp_path)["frames"] == 10  # a run folder means its last.pt
    with pytest.raises(ValueError, match="lacks"):
        runs.save_checkpoint(tmp_path, "last", {"format": runs.CHECKPOINT_FORMAT})
    with pytest.raises(runs.CheckpointError, match="no checkpoint at"):
        runs.load_checkpoint(tmp_path / "nothing")
    bad = tmp_path / "checkpoints" / "corrupt.pt"
    bad.write_bytes(path.read_bytes()[:100])  # truncated
    with pytest.raises(runs.CheckpointError, match="corrupt or truncated"):
        runs.load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(runs.CheckpointError, match="not a psp-train-1 checkpoint"):
        runs.load_checkpoint(other)


def test_load_module_state_names_the_mismatch():
    small, big = torch.nn.Linear(2, 3), torch.nn.Linear(2, 4)
    with pytest.raises(runs.CheckpointError, match=r"shape mismatch \['weight: checkpoint \(4, 2\) vs model \(3, 2\)"):
        runs.load_module_state(small, big.state_dict(), "x.pt")
    with pytest.raises(runs.CheckpointError, match="missing"):
        runs.load_module_state(small, {"weight": small.weight.detach()}, "x.pt")
    runs.load_module_state(small, torch.nn.Linear(2, 3).state_dict(), "x.pt")


def test_capture_git(tmp_path):
    info = runs.capture_git(tmp_path)
    text = (tmp_path / "git.txt").read_text()
    assert (tmp_path / "git.diff").exists()
    if info["commit"] != "unknown":
        assert len(info["commit"]) == 40 and info["commit"] in text
    # outside a repository: the files say so, nothing raises
    info = runs.capture_git(tmp_path / "x", repo=tmp_path)
    assert info["commit"] == "unknown" and "no git provenance" in (tmp_path / "x" / "git.txt").read_text()


def test_read_metrics(tmp_path):
    d = tmp_path / "metrics" / "scalars" / "train"
    os.makedirs(d)
    (d / "reward.csv").write_text("100,0.5\n200,0.75\n")
    assert runs.read_metrics(tmp_path) == {"train/reward": ([100, 200], [0.5, 0.75])}
