"""Learning curves of a psp.train run folder -> PNG (reads metrics/, never trains).

    python experiments/individual_duke_cpu/plot_curves.py runs/<run folder> [out.png]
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
]


def plot(run_dir: Path, out: Path) -> Path:
    m = read_metrics(run_dir)
    fig, axes = plt.subplots(2, 4, figsize=(16, 6.5))
    for ax, (key, title) in zip(axes.flat, PANELS, strict=True):
        if key in m:
            x, y = m[key]
            ax.plot([v / 1e3 for v in x], y, lw=1)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("frames (thousands)")
        ax.grid(alpha=0.3)
    fig.suptitle(run_dir.name)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    return out


if __name__ == "__main__":
    run = Path(sys.argv[1])
    dest = Path(sys.argv[2]) if len(sys.argv) > 2 else Path(__file__).parent / "learning_curves.png"
    print(plot(run, dest))
