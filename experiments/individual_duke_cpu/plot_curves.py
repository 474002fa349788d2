"""Learning curves of one or more psp.train run folders -> PNG (reads metrics/, never trains).

    python experiments/individual_duke_cpu/plot_curves.py runs/<run folder> [out.png]
    python experiments/individual_duke_cpu/plot_curves.py runs/<a> runs/<b> ... -o out.png   # overlaid
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from psp.runs import read_metrics  # noqa: E402

PANELS = [
    ("train/penetration_gs_pct", "final penetration, % of GS"),
    ("train/safe_rate", "safe episodes (fraction)"),
    ("train/return", "episode return"),
    ("train/damage_mm", "final damage, mm"),
    ("safety/rmse_mm", "safety ensemble RMSE, mm"),
    ("safety/intervention_rate", "filter intervention rate"),
    ("train/entropy", "policy entropy"),
    ("train/explained_variance", "critic explained variance"),
    ("train/r_align", "approach shaping, per step"),
    ("train/angle_rad", "final axis angle to GS, rad"),
]


def plot(run_dirs: list[Path], out: Path) -> Path:
    fig, axes = plt.subplots(2, 5, figsize=(20, 6.5))
    for i, run_dir in enumerate(run_dirs):
        m = read_metrics(run_dir)
        for ax, (key, _) in zip(axes.flat, PANELS, strict=True):
            if key in m:  # one colour per run in every panel, also where a run lacks a metric
                x, y = m[key]
                ax.plot([v / 1e3 for v in x], y, lw=1, color=f"C{i}", label=run_dir.name)
    for ax, (_, title) in zip(axes.flat, PANELS, strict=True):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("frames (thousands)")
        ax.grid(alpha=0.3)
    if len(run_dirs) > 1:
        axes.flat[0].legend(fontsize=8)
    fig.suptitle(", ".join(r.name for r in run_dirs))
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    return out


if __name__ == "__main__":
    args = sys.argv[1:]
    if "-o" in args:
        i = args.index("-o")
        dest, runs = Path(args[i + 1]), [Path(a) for a in args[:i] + args[i + 2:]]
    elif len(args) == 2 and args[1].endswith(".png"):
        runs, dest = [Path(args[0])], Path(args[1])
    else:
        runs, dest = [Path(a) for a in args], Path(__file__).parent / "learning_curves.png"
    print(plot(runs, dest))
