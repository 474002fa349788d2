"""The notebooks: stored without outputs, read through psp.results, never train; executed with
nbclient on a smoke run's outputs (end-to-end tier: a smoke training run + its evaluation first)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = [ROOT / "notebooks" / "learning_curves.ipynb", ROOT / "notebooks" / "results.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_stored_clean_and_read_only(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "no code cells"
    for c in code:
        assert c.outputs == [] and c.execution_count is None, "outputs must be stripped before committing"
    src = "\n".join(c.source for c in code)
    assert "psp.results" in src
    for forbidden in (r"psp\.train\b", r"\bTrainer\b", r"psp\.evaluate import", "evaluate_agent", r"rollout\("):
        assert not re.search(forbidden, src), f"notebooks only read results; found {forbidden!r}"  # psp.training: fine
    assert "os.environ.get(" in src  # the parameter convention: PSP_RUNS / PSP_RESULTS / PSP_FIGURES


def _py(args: list[str], timeout: float = 400.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_SILENT": "true"}
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def smoke_outputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("nb")
    run = root / "runs" / "smoke__Duke__0__test"
    out = _py(["psp.train", "+experiment=smoke", "logger.mode=disabled", "logger.progress_bar=false",
               f"hydra.run.dir={run}"])
    assert out.returncode == 0, out.stderr[-3000:]
    ev = run / "evaluation" / "test"
    out = _py(["psp.evaluate", f"run={run}", "episodes=4", "lambdas=[0,2]", "figures=false", f"hydra.run.dir={ev}"])
    assert out.returncode == 0, out.stderr[-3000:]
    return root


@pytest.mark.e2e
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_executes_on_a_smoke_run(path, smoke_outputs, monkeypatch, tmp_path):
    from nbclient import NotebookClient

    monkeypatch.setenv("PSP_RUNS", str(smoke_outputs / "runs"))
    monkeypatch.setenv("PSP_RESULTS", str(smoke_outputs / "runs"))
    monkeypatch.setenv("PSP_FIGURES", str(tmp_path))
    nb = nbformat.read(path, as_version=4)
    resources = {"metadata": {"path": str(ROOT / "notebooks")}}
    NotebookClient(nb, timeout=300, kernel_name="python3", resources=resources).execute()
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    if path.name == "learning_curves.ipynb":
        assert pngs == ["learning_curves_smoke.png"]
    else:
        assert pngs == ["grades.png", "tradeoff.png"]
        text = "".join(o.get("data", {}).get("text/markdown", "") for c in nb.cells for o in c.get("outputs", []))
        assert "| smoke | Duke |" in text


@pytest.mark.e2e
def test_the_documented_nbconvert_command_runs(smoke_outputs, tmp_path):
    """docs/evaluation.md's command: ``jupyter nbconvert --to notebook --execute`` from the dev install, the
    executed copy into --output-dir (the stored notebook stays clean)."""
    env = {**os.environ, "PSP_RUNS": str(smoke_outputs / "runs"), "PSP_FIGURES": str(tmp_path / "figures")}
    out = subprocess.run([sys.executable, "-m", "jupyter", "nbconvert", "--to", "notebook", "--execute",
                          "--output-dir", str(tmp_path / "executed"), "notebooks/learning_curves.ipynb"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    executed = nbformat.read(tmp_path / "executed" / "learning_curves.ipynb", as_version=4)
    assert any(o.get("output_type") == "display_data" for c in executed.cells for o in c.get("outputs", []))
    assert (tmp_path / "figures" / "learning_curves_smoke.png").is_file()
