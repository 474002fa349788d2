"""python -m psp.plot: redraws one run in place, overlays several into --out, refuses a folder that is not a run
in one line."""

from __future__ import annotations

from pathlib import Path

from psp.plot import main, run_labels

PNG = b"\x89PNG\r\n\x1a\n"


def _run(path: Path, rows: list[tuple[int, float]]) -> Path:
    """A minimal run folder: config.yaml and one metric file as the CSVLogger writes it."""
    f = path / "metrics" / "scalars" / "train" / "return.csv"
    f.parent.mkdir(parents=True)
    f.write_text("".join(f"{s},{v}\n" for s, v in rows))
    (path / "config.yaml").write_text("protocol: smoke\n")
    return path


def test_one_run_is_redrawn_in_its_folder(tmp_path, capsys):
    run = _run(tmp_path / "smoke__Duke__0__ab12", [(512, 1.0)])
    assert main([str(run)]) == 0
    assert capsys.readouterr().out.strip() == str(run / "learning_curves.png")
    assert (run / "learning_curves.png").read_bytes()[:8] == PNG
    assert (run / "metrics.csv").read_text() == "frames,train/return\n512,1.0\n"


def test_several_runs_overlay_into_out(tmp_path, capsys):
    a = _run(tmp_path / "a" / "0", [(512, 1.0), (1024, 2.0)])
    b = _run(tmp_path / "b" / "0", [(512, 0.5)])
    out = tmp_path / "figs" / "both.png"
    assert main([str(a), str(b), "--out", str(out), "--smooth", "2"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert out.read_bytes()[:8] == PNG
    assert not (a / "learning_curves.png").exists()  # an overlay leaves the run folders alone
    assert run_labels([a, b]) == ["a/0", "b/0"] and run_labels([a, tmp_path / "c"]) == ["0", "c"]


def test_a_folder_that_is_not_a_run_is_refused_in_one_line(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"RUN={tmp_path} is not a run folder" in err
    empty = tmp_path / "fresh"
    (empty / "metrics" / "scalars").mkdir(parents=True)
    (empty / "config.yaml").write_text("protocol: smoke\n")
    assert main([str(empty)]) == 2
    assert "has no metrics yet" in capsys.readouterr().err
    assert main([str(_run(tmp_path / "r", [(1, 1.0)])), "--smooth", "0"]) == 2
    assert "--smooth=0 must be at least 1" in capsys.readouterr().err
