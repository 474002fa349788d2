"""psp.training.curves: the combined metrics.csv (worked out by hand), the picture's panels and units, a run with
one point, a run without a GS table, and a machine without matplotlib."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import pytest

from psp.training import curves
from psp.training.curves import PANELS, metrics_table, panel_series, panels_for, write_curves

PNG = b"\x89PNG\r\n\x1a\n"


def _log(run: Path, name: str, rows: list[tuple[int, float]]) -> None:
    """A metric file as torchrl's CSVLogger writes it: metrics/scalars/<name>.csv, "frames,value" rows."""
    f = run / "metrics" / "scalars" / f"{name}.csv"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text("".join(f"{s},{v}\n" for s, v in rows))


def capture_axes(monkeypatch, module, describe) -> list[list[dict]]:
    """Replace ``module.save_figure`` by one that records ``describe(ax)`` of every axes of each figure, then saves."""
    seen: list[list[dict]] = []
    real = module.save_figure

    def capture(fig, path, dpi=120):
        seen.append([describe(ax) for ax in fig.axes])
        return real(fig, path, dpi)

    monkeypatch.setattr(module, "save_figure", capture)
    return seen


def _panel(ax) -> dict:
    return {"title": ax.get_title(), "ylabel": ax.get_ylabel(), "xlabel": ax.get_xlabel(),
            "lines": [(ln.get_label(), list(ln.get_xdata()), list(ln.get_ydata())) for ln in ax.lines],
            "legend": [t.get_text() for t in ax.get_legend().get_texts()] if ax.get_legend() else []}


@pytest.fixture
def captured(monkeypatch):
    """The axes of each figure as save_figure receives it: title, y label, x label, line data, legend."""
    return capture_axes(monkeypatch, curves, _panel)


def test_metrics_table_joins_metrics_by_frame_and_a_resume_keeps_the_later_value():
    metrics = {"train/return": ([512, 1024, 1024], [1.0, 2.0, 2.5]),  # 1024 logged again after a resume
               "safety/rmse_mm": ([1024], [float("nan")]),
               "eval/with_filter/safe_rate": ([1536], [94.0])}
    assert metrics_table(metrics) == ("frames,eval/with_filter/safe_rate,safety/rmse_mm,train/return\n"
                                      "512,,,1.0\n"
                                      "1024,,nan,2.5\n"
                                      "1536,94.0,,\n")
    assert metrics_table({}) == "frames\n"


def test_panels_are_in_percent_and_fall_back_to_mm_without_a_gs():
    m = {"train/safe_rate": ([2048, 1024], [0.5, 0.25]), "safety/intervention_rate": ([1024], [0.125])}
    assert panel_series(PANELS[1], m) == ([1024, 2048], [25.0, 50.0])  # a fraction becomes %, sorted by frames
    assert panel_series(PANELS[4], m) == ([1024], [12.5])
    assert panel_series(PANELS[1], {"train/safe_rate_pct": ([8], [75.0])}) == ([8], [75.0])
    assert panel_series(PANELS[0], m) is None
    assert panels_for({"a": m})[2].ylabel == "final penetration (mm)"
    with_gs = {"a": m, "b": {"train/penetration_gs_pct": ([8], [40.0])}}
    assert panels_for(with_gs)[2].ylabel == "final penetration (% of the GS ideal)"


def test_write_curves_on_a_run_with_one_point(tmp_path, captured):
    run = tmp_path / "smoke__Duke__0__ab12"
    _log(run, "train/return", [(512, -1.5)])
    _log(run, "train/safe_rate", [(512, 0.75)])
    _log(run, "train/penetration_gs_pct", [(512, 40.0)])
    _log(run, "safety/rmse_mm", [(512, 12.0)])
    csv_path, png = write_curves(run)
    assert csv_path == run / "metrics.csv" and png == run / "learning_curves.png"
    assert csv_path.read_text() == ("frames,safety/rmse_mm,train/penetration_gs_pct,train/return,train/safe_rate\n"
                                    "512,12.0,40.0,-1.5,0.75\n")
    assert png.read_bytes()[:8] == PNG
    axes = captured[0]
    panels = axes[:5]
    assert [a["title"] for a in panels] == ["episode return", "safe episodes", "penetration",
                                            "safety ensemble error", "filter interventions"]
    for a in panels:  # labels in words, with a unit in parentheses
        assert a["xlabel"] == "frames collected" and a["ylabel"].endswith(")")
    assert panels[1]["lines"][0] == ("smoke__Duke__0__ab12", [512], [75.0])
    assert panels[2]["lines"][0][2] == [40.0] and panels[2]["lines"][1][2] == [100.0, 100.0]  # the GS line
    assert panels[4]["lines"] == []  # interventions were not logged: an empty panel, no invented data
    assert axes[5]["legend"] == ["smoke__Duke__0__ab12", "gold standard (100 %)"]
    assert not list(run.glob(".*.tmp"))  # atomic writes leave no temp files


def test_write_curves_without_matplotlib_writes_the_csv(tmp_path, monkeypatch, caplog):
    run = tmp_path / "run"
    _log(run, "train/return", [(512, 1.0), (1024, 2.0)])

    def missing():
        raise ImportError("No module named 'matplotlib'")

    monkeypatch.setattr(curves, "pyplot", missing)
    with caplog.at_level(logging.WARNING, logger="psp.training.curves"):
        csv_path, png = write_curves(run)
    assert png is None and not (run / "learning_curves.png").exists()
    assert csv_path.read_text() == "frames,train/return\n512,1.0\n1024,2.0\n"
    assert "matplotlib is not installed" in caplog.text


def test_overlay_smooths_each_run(tmp_path, captured):
    a = {"train/return": ([1, 2, 3, 4], [0.0, 2.0, 4.0, 6.0])}
    b = {"train/return": ([1], [math.pi])}
    curves.draw_curves({"A": a, "B": b}, tmp_path / "o.png", smooth=2)
    ret = captured[0][0]["lines"]
    assert ret[0] == ("A", [2, 3, 4], [1.0, 3.0, 5.0])  # trailing mean of 2 points
    assert ret[1] == ("B", [1], [math.pi])  # too short to smooth: drawn as logged
