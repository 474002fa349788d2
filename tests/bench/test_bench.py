"""The benchmark CLIs run and print the documented rows (timings themselves are not tested)."""

import json

from psp.bench.__main__ import main as bench_main
from psp.sim import native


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


def test_unknown_benchmark_is_refused(capsys):
    assert bench_main(["simulator"]) == 2
    assert "unknown benchmark 'simulator'" in capsys.readouterr().err
