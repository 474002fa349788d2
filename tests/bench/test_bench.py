"""The benchmark CLIs run and print the documented rows (timings themselves are not tested)."""

import json

import pytest

from psp.bench.__main__ import main as bench_main
from psp.sim import native

pytestmark = pytest.mark.e2e  # the end-to-end tier of make test (pyproject.toml)


def test_sim_benchmark_rows(capsys):
    argv = ["sim", "--quick", "--json", "--batches", "2", "--obs", "off", "--steps", "1", "--warmup", "1",
            "--reference-steps", "1"]
    assert bench_main(argv) == 0
    rows = json.loads(capsys.readouterr().out)
    kernels = [r["kernel"] for r in rows if r["impl"] == "batched"]
    assert kernels == (["native", "torch"] if native.available() else ["torch", "torch"])
    for r in rows:
        assert {"impl", "kernel", "device", "batch", "obs", "steps_per_s", "bytes_per_env", "steps_per_cpu_s"} <= set(r)
        assert r["steps_per_s"] > 0
    assert rows[-1]["impl"] == "reference"


def test_sim_benchmark_fine_view_rows(capsys):
    """The counting-view variants run; the dense one carries the fine view's extra points (about 3x
    the actor's, 12 bytes each) in its state."""
    argv = ["sim", "--quick", "--json", "--batches", "2", "--obs", "cpu_counts", "cpu_counts_dense", "--steps", "1",
            "--warmup", "1", "--kernels", "torch"]
    assert bench_main(argv) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["obs"] for r in rows] == ["cpu_counts", "cpu_counts_dense"]  # no reference rows for them
    sparse, dense = (r["bytes_per_env"] for r in rows)
    from psp.anatomy.library import build_instances
    from psp.bench.sim import preset_config
    from psp.sim import Simulator

    sim = Simulator(build_instances(["Duke"], levels=["L3"], spacing=1.0), preset_config("cpu_counts_dense"))
    extra = sim.world.surface.shape[1] - sim.world.view_points  # the fine view's own points: about 3x the actor's
    assert extra > 2.5 * sim.world.view_points and dense - sparse == 12 * extra  # 3 float32 per point


def test_unknown_benchmark_is_refused(capsys):
    assert bench_main(["simulator"]) == 2
    assert "unknown benchmark 'simulator'" in capsys.readouterr().err


def test_lsafe_benchmark_rows(capsys):
    # Duke L3 (2 instances x 17 probes), a coarse sweep: with the slice lattice no probe turns
    # unsafe before its reported safe distance
    argv = ["lsafe", "--json", "--levels", "L3", "--before", "20", "--step", "0.5", "--l-max", "30"]
    assert bench_main(argv) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["lattice"] for r in rows] == [True, False]
    for r in rows:
        assert {"lattice", "h", "probes", "early", "worst_early_mm", "late", "mean_abs_mm"} <= set(r)
        assert 0 < r["probes"] <= 34
    assert rows[0]["early"] == 0 and rows[0]["worst_early_mm"] == 0.0


def test_sim_benchmark_prints_its_header_first_then_each_row(capsys):
    argv = ["sim", "--quick", "--batches", "2", "--obs", "off", "--steps", "1", "--warmup", "1", "--reference-steps",
            "1", "--kernels", "torch"]
    assert bench_main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:5] == ["impl", "kernel", "device", "batch", "obs"]
    assert [ln.split()[:5] for ln in lines[1:3]] == [["batched", "torch", "cpu", "2", "off"],
                                                      ["reference", "-", "cpu", "1", "off"]]


def test_sim_benchmark_refuses_rows_that_do_not_fit(capsys, monkeypatch):
    from psp.bench import memory
    from psp.bench.sim import row_bytes

    # batch 4096 with the paper view: 4096 drills x (1 MB state + 9 bytes x 100 x 100 x 20 cells) = 11.47 GB
    assert row_bytes("paper", 4096) == 4096 * (1e6 + 9.0 * 200_000)
    monkeypatch.setattr(memory, "available_bytes", lambda device: 5 * 10**9)
    assert bench_main(["sim", "--full"]) == 2
    out = capsys.readouterr()
    assert out.out == "" and out.err.count("\n") == 1
    assert "the largest row (cpu) needs about 11.5 GB, 5.0 GB are free" in out.err


def test_train_memory_estimate_by_hand():
    from types import SimpleNamespace

    from psp.bench.memory import BASE_BYTES, layer_elements, train_bytes

    # the cpu preset: a 32 x 32 x 16 grid, "value" encoding (1 channel), kernel = stride 4 then 2
    assert layer_elements([32, 32, 16], 1, [16, 32], [4, 2], [4, 2], [0, 0]) == [16384, 16 * 256, 32 * 32]
    enc = SimpleNamespace(channels=[16, 32], kernel_sizes=[4, 2], strides=[4, 2], paddings=[0, 0], encoding="value",
                          embedding_dim=4)
    cfg = SimpleNamespace(model=SimpleNamespace(encoder=enc), env=SimpleNamespace(obs_shape=[32, 32, 16]),
                          algo=SimpleNamespace(frames_per_batch=6400, minibatch_size=1024))
    est = train_bytes(cfg)
    assert est["batch"] == 2 * 6400 * 16384  # uint8 observation and next observation
    assert est["gae"] == 2 * 6400 * 4 * (16384 + 4096)  # both at once, the first layer's input + output
    assert est["update"] == 2 * 2 * 1024 * 4 * (16384 + 4096 + 1024)
    assert est["total"] == BASE_BYTES + est["batch"] + est["gae"]


def test_train_benchmark_refuses_the_paper_preset_that_does_not_fit(capsys, monkeypatch):
    from psp.bench import memory

    monkeypatch.setattr(memory, "available_bytes", lambda device: 20 * 10**9)
    assert bench_main(["train", "--presets", "paper", "--device", "cpu"]) == 2
    out = capsys.readouterr()
    assert out.out == "" and out.err.count("\n") == 1
    assert "preset paper needs about 65 GB (cpu; psp.bench.memory), 20 GB are free: run it on a GPU" in out.err
    from psp.bench.train import plan

    # the default on a CPU is the cpu preset; --full leaves the paper preset out with a note instead of refusing
    assert plan(None, False, "cpu", []) == (["cpu"], [])
    run, notes = plan(None, True, "cpu", [])
    assert run == ["cpu"] and len(notes) == 1 and notes[0].startswith("left out: preset paper needs about 65 GB")


def test_train_benchmark_prints_its_header_first_then_each_row(capsys):
    argv = ["train", "--device", "cpu", "--batches", "1", "env.num_envs=8", "algo.frames_per_batch=64",
            "algo.minibatch_size=32", "anatomy.levels=[L3]"]
    assert bench_main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:3] == ["preset", "device", "frames/s"] and lines[0].split()[-4:] == ["est.", "GB",
                                                                                                  "peak", "GB"]
    assert len(lines) == 2 and lines[1].split()[:2] == ["cpu", "cpu"] and lines[1].split()[-4:-2] == ["64", "8"]
