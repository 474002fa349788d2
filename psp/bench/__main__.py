"""``python -m psp.bench <name> [options]``: run one benchmark; ``python -m psp.bench`` lists them.

Each benchmark is a module with ``main(argv: list[str]) -> int``; register it in BENCHMARKS.
"""

from __future__ import annotations

import importlib
import sys

# name -> (module, one-line description)
BENCHMARKS: dict[str, tuple[str, str]] = {
    "sim": ("psp.bench.sim", "batched simulator vs the numpy reference: drill-steps/s and bytes per drill"),
    "train": ("psp.bench.train", "end-to-end training frames/s (collect + PPO + safety update) per preset"),
    "lsafe": ("psp.bench.lsafe", "safe distance vs the simulator's own verdicts on translated drills (lattice on/off)"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m psp.bench <name> [options]   (<name> --help for its options)\n\nbenchmarks:")
        for name, (_, text) in BENCHMARKS.items():
            print(f"  {name:8s} {text}")
        return 0 if argv else 2
    name = argv[0]
    if name not in BENCHMARKS:
        print(f"unknown benchmark {name!r}; choose one of {', '.join(BENCHMARKS)}", file=sys.stderr)
        return 2
    return int(importlib.import_module(BENCHMARKS[name][0]).main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
