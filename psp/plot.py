"""``python -m psp.plot RUN [RUN ...] [--out FILE] [--smooth N]``: learning curves of training run folders.

One run: redraws ``RUN/learning_curves.png`` and ``RUN/metrics.csv`` (what training writes at each checkpoint),
or draws into ``--out``. Several runs: one figure with a line per run (legend: the run folder names) into
``--out`` (default ``learning_curves.png`` in the current folder). Prints the picture's path.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


class NotARun(ValueError):
    """A folder given on the command line is not a training run folder with metrics."""


def check_run(path: Path) -> Path:
    """``path`` if it is a run folder of ``python -m psp.train`` that logged metrics; else ``NotARun``."""
    if not (path / "config.yaml").is_file():
        raise NotARun(f"RUN={path} is not a run folder (no config.yaml from python -m psp.train): pass the folder "
                      "a training run printed, e.g. runs/<run folder>")
    if not any((path / "metrics" / "scalars").rglob("*.csv")):
        raise NotARun(f"RUN={path} has no metrics yet (metrics/scalars holds no CSV): plot it after its first "
                      "training batch")
    return path


def run_labels(paths: Sequence[Path]) -> list[str]:
    """Legend labels: each folder's name, with its parent's where two runs share a name (sweep job folders)."""
    names = [p.name for p in paths]
    return [n if names.count(n) == 1 else f"{p.parent.name}/{n}" for n, p in zip(names, paths, strict=True)]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m psp.plot", description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="training run folders")
    ap.add_argument("--out", type=Path, default=None,
                    help="picture to write (.png, .pdf, .svg); default RUN/learning_curves.png for one run, "
                         "learning_curves.png here for several")
    ap.add_argument("--smooth", type=int, default=1, help="moving average over this many logged points (1 = raw)")
    args = ap.parse_args(argv)
    if args.smooth < 1:
        print(f"psp.plot: --smooth={args.smooth} must be at least 1 (1 draws the logged points)", file=sys.stderr)
        return 2
    try:
        runs = [check_run(p) for p in args.runs]
    except NotARun as err:
        print(f"psp.plot: {err}", file=sys.stderr)
        return 2
    from psp.training.curves import draw_curves, write_curves
    from psp.training.run_folder import read_metrics

    try:
        if len(runs) == 1 and args.out is None and args.smooth == 1:
            _, png = write_curves(runs[0])
            if png is None:
                raise ImportError("matplotlib")
        else:
            out = args.out or (runs[0] / "learning_curves.png" if len(runs) == 1 else Path("learning_curves.png"))
            curves = {label: read_metrics(p) for label, p in zip(run_labels(runs), runs, strict=True)}
            png = draw_curves(curves, out, title=runs[0].name if len(runs) == 1 else "", smooth=args.smooth)
    except ImportError:
        print("psp.plot: matplotlib is not installed: pip install matplotlib (the dev install has it)", file=sys.stderr)
        return 2
    print(png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
