"""Learning curves of a run folder: ``metrics.csv`` (every metric, one table) and ``learning_curves.png``.

    csv, png = write_curves("runs/<run>")          # both files into the run folder, atomically
    draw_curves({"run A": read_metrics(a), "run B": read_metrics(b)}, "compare.png")   # overlay

``metrics.csv`` has a header ``frames,<metric>,...`` (metrics sorted by name) and one row per frame count any
metric was logged at, in increasing order; a cell is empty where that metric was not logged at that frame.
After a resume a frame count can appear twice in a metric's file (the batches after the last checkpoint are
collected again): the later value wins, as it is the one the run went on from.

The picture has one panel per quantity of ``PANELS`` against collected frames: episode return, safe episodes
(%), final penetration (% of the GS ideal), the safety ensemble's error (mm) and the filter's interventions
(% of steps). matplotlib is imported inside the functions (Agg backend): training does not need it, and
without it ``write_curves`` still writes the CSV.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from psp.training.run_folder import atomic_replace, atomic_write_text, read_metrics

log = logging.getLogger(__name__)

CSV_NAME = "metrics.csv"
PNG_NAME = "learning_curves.png"

Series = tuple[Sequence[float], Sequence[float]]  # (frames, values) of one metric


@dataclass(frozen=True)
class Panel:
    """One panel: the first of ``sources`` (metric name, factor to the axis's unit) that a run logged.

    ``reference``: a value drawn as a dotted line with ``reference_label`` (e.g. 100 % of the GS).
    ``percent``: a rate in 0..100 %, drawn on a fixed 0-100 axis so a flat 100 % reads as such.
    """

    title: str
    ylabel: str
    sources: tuple[tuple[str, float], ...]
    reference: float | None = None
    reference_label: str = ""
    percent: bool = False


PENETRATION_GS = Panel("penetration", "final penetration (% of the GS ideal)", (("train/penetration_gs_pct", 1.0),),
                       reference=100.0, reference_label="gold standard (100 %)")
PANELS: tuple[Panel, ...] = (
    Panel("episode return", "return per episode (sum of rewards)", (("train/return", 1.0),)),
    Panel("safe episodes", "safe rate (% of episodes)", (("train/safe_rate_pct", 1.0), ("train/safe_rate", 100.0)),
          percent=True),
    PENETRATION_GS,
    Panel("safety ensemble error", "RMSE of predicted safe distance (mm)", (("safety/rmse_mm", 1.0),)),
    Panel("filter interventions", "interventions (% of steps)",
          (("safety/intervention_rate_pct", 1.0), ("safety/intervention_rate", 100.0)), percent=True),
)
#: when a run has no GS table (no ``train/penetration_gs_pct``), its penetration panel shows millimetres
PENETRATION_MM = Panel("penetration", "final penetration (mm)", (("train/penetration_mm", 1.0),))


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only, no display); ImportError without matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """``fig.savefig`` to ``path`` atomically (format from the suffix, png by default), then close the figure."""
    path = Path(path)
    fmt = path.suffix[1:].lower() or "png"
    try:
        return atomic_replace(path, lambda f: fig.savefig(f, format=fmt, dpi=dpi, bbox_inches="tight"))
    finally:
        pyplot().close(fig)


# --- the table ------------------------------------------------------------------------------


def by_frame(series: Series) -> dict[int, float]:
    """{frames: value} of one metric, the later row winning where a frame count repeats (a resume)."""
    return {int(f): float(v) for f, v in zip(*series, strict=True)}


def metrics_table(metrics: Mapping[str, Series]) -> str:
    """The CSV text of ``metrics`` (``read_metrics``): header ``frames,<names sorted>``, one row per frame count,
    empty cells where a metric was not logged; values as Python writes floats (``repr``: exact, nan, inf)."""
    names = sorted(metrics)
    columns = {n: by_frame(metrics[n]) for n in names}
    frames = sorted(set().union(*columns.values())) if columns else []
    lines = [",".join(["frames", *names])]
    for f in frames:
        lines.append(",".join([str(f), *(repr(columns[n][f]) if f in columns[n] else "" for n in names)]))
    return "\n".join(lines) + "\n"


# --- the picture ----------------------------------------------------------------------------


def panel_series(panel: Panel, metrics: Mapping[str, Series]) -> tuple[list[int], list[float]] | None:
    """(frames, values in the panel's unit) from the first source the run logged, sorted by frames; None if none."""
    for name, factor in panel.sources:
        if name in metrics and len(metrics[name][0]):
            points = sorted(by_frame(metrics[name]).items())
            return [f for f, _ in points], [factor * v for _, v in points]
    return None


def panels_for(runs: Mapping[str, Mapping[str, Series]]) -> list[Panel]:
    """``PANELS``, with the penetration in mm where no run logged it as % of the GS."""
    gs = any(panel_series(PENETRATION_GS, m) is not None for m in runs.values())
    return [PENETRATION_MM if p is PENETRATION_GS and not gs else p for p in PANELS]


def _smoothed(x: list[int], y: list[float], window: int) -> tuple[list[int], list[float]]:
    """Trailing moving average over ``window`` logged points (the first window - 1 points dropped)."""
    if window <= 1 or len(y) < window:
        return x, y
    out = [sum(y[i - window + 1:i + 1]) / window for i in range(window - 1, len(y))]
    return x[window - 1:], out


def draw_curves(runs: Mapping[str, Mapping[str, Series]], path: str | Path, title: str = "",
                smooth: int = 1) -> Path:
    """The ``PANELS`` of one or more runs against frames, one line per run (legend by run label), into ``path``.

    Args:
        runs: {label: metrics of ``read_metrics``}.  smooth: moving-average window in logged points (1 = raw).
    A run with few points (one or two) gets markers so a lone point shows; a panel no run logged says so.
    """
    from matplotlib.ticker import EngFormatter

    plt = pyplot()
    panels = panels_for(runs)
    cols = 3
    rows = len(panels) // cols + 1  # one cell past the panels holds the legend
    fig, grid = plt.subplots(rows, cols, figsize=(4.3 * cols, 3.3 * rows), squeeze=False)
    axes = list(grid.flat)
    for ax, panel in zip(axes, panels, strict=False):
        drawn = False
        for k, (label, metrics) in enumerate(runs.items()):
            s = panel_series(panel, metrics)
            if s is None:
                continue
            x, y = _smoothed(*s, smooth)
            few = sum(math.isfinite(v) for v in y) <= 5
            ax.plot(x, y, "-", marker="o" if few else None, ms=4, lw=1.3, color=f"C{k % 10}", label=label)
            drawn = True
        if panel.reference is not None:
            ax.axhline(panel.reference, ls=":", color="0.4", lw=1.0, label=panel.reference_label or None)
        if panel.percent:
            ax.set_ylim(-3.0, 103.0)
        elif panel.reference is not None:
            ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]))
        if not drawn:
            ax.text(0.5, 0.5, "not logged", transform=ax.transAxes, ha="center", va="center", color="0.5")
        ax.set_title(panel.title)
        ax.set_ylabel(panel.ylabel)
        ax.set_xlabel("frames collected")
        ax.xaxis.set_major_formatter(EngFormatter(sep=" "))
        ax.grid(alpha=0.3)
    handles, labels = [], []
    for ax in axes[:len(panels)]:  # one legend: every run once (a run may miss a panel) and the GS line
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    for ax in axes[len(panels):]:
        ax.axis("off")
    if handles:
        axes[len(panels)].legend(handles, labels, loc="center", fontsize=9, frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def write_curves(run_dir: str | Path) -> tuple[Path, Path | None]:
    """Write ``<run_dir>/metrics.csv`` and ``<run_dir>/learning_curves.png`` from the run's logged metrics.

    Returns (csv path, png path); the png is None, with a warning in the log, when matplotlib is missing.
    Both are written atomically, so a reader never sees half a file while training refreshes them.
    """
    run_dir = Path(run_dir)
    metrics = read_metrics(run_dir)
    csv_path = atomic_write_text(run_dir / CSV_NAME, metrics_table(metrics))
    try:
        pyplot()
    except ImportError as err:
        log.warning("no %s: matplotlib is not installed (%s); %s holds the metrics", PNG_NAME, err, csv_path)
        return csv_path, None
    return csv_path, draw_curves({run_dir.name: metrics}, run_dir / PNG_NAME, title=run_dir.name)
