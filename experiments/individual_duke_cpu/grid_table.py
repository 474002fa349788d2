"""eval_grid.sh's results as one markdown table (safe % per seed and pooled, % of GS, damage, interventions).

    python experiments/individual_duke_cpu/grid_table.py old5m ft1m   # reads runs/evalgrid/NAME/SEED/VARIANT/results.csv
    python experiments/individual_duke_cpu/grid_table.py --root experiments/individual_duke_cpu/evalgrid old5m  # the copies kept here
    python experiments/individual_duke_cpu/grid_table.py --pedicles mirror8   # per pedicle over all seeds' episodes.csv
"""
import collections
import csv
import glob
import sys

rows = collections.defaultdict(dict)
args = sys.argv[1:]
root = "runs/evalgrid"
if args[:1] == ["--root"]:
    root, args = args[1], args[2:]
if args[:1] == ["--pedicles"]:
    from psp.evaluation.tables import pedicle_markdown  # needs the project's environment

    for name in args[1:]:
        files = sorted(glob.glob(f"{root}/{name}/*/*/episodes.csv"))
        if not files:
            sys.exit(f"no episodes.csv under {root}/{name}/*/*/")
        print(f"{name}: {len(files)} seeds\n")
        print(pedicle_markdown([r for f in files for r in csv.DictReader(open(f))]))
    sys.exit(0)
for name in args:
    for f in sorted(glob.glob(f"{root}/{name}/*/*/results.csv")):
        for r in csv.DictReader(open(f)):
            key = (name, "without_filter" if r["filter"] == "0" else "filter", r["lmbda"], r["margin"])
            rows[key][int(r["seed"])] = (float(r["safe_rate_pct"]), float(r["penetration_gs_pct"]), float(r["damage_mm"]),
                                         r["intervention_rate_pct"], int(r["episodes"]))
# the seeds in the order eval_grid.sh runs them (12345, 1000, 2000), then any others ascending
found = sorted({s for per_seed in rows.values() for s in per_seed}, key=lambda s: ({12345: 0, 1000: 1, 2000: 2}.get(s, 3), s))
SEEDS = found
print(f"| policy | filter | lambda | margin | safe % per seed ({', '.join(map(str, SEEDS))}) | safe % pooled | % of GS | damage mm | interventions % |")
print("|---|---|---|---|---|---:|---:|---:|---:|")
for key, per_seed in rows.items():
    v = [per_seed[s] for s in SEEDS if s in per_seed]
    n = sum(x[4] for x in v)
    safe, gs, dam = (sum(x[i] * x[4] for x in v) / n for i in range(3))
    iv = ", ".join("-" if x[3] in ("nan", "") else f"{float(x[3]):.1f}" for x in v)
    print(f"| {key[0]} | {key[1]} | {key[2]} | {key[3] or '-'} | {', '.join(f'{x[0]:.1f}' for x in v)} | {safe:.1f} ({n}) "
          f"| {gs:.1f} | {dam:.1f} | {iv} |")
