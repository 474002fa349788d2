"""How often does a checkpoint's filter let a forward step into a wall pass? The same states,
drawn around the GS lines independently of any policy, for every checkpoint
(``psp.evaluation.near_wall``: what is drawn and how each rate is defined).

    python experiments/individual_duke_cpu/near_wall.py runs/A/checkpoints/last.pt runs/B/... \
        [--states 6000] [--seed 7] [--offset 3] [--tilt 0.1] [--depth 0 20] [--lmbdas 1 4 16] \
        [--margin-mode forward_step --margin 0.5] [--pool]

--pool adds a row for all the checkpoints' ensembles pooled into the first one's filter
(``psp.evaluation.evaluator.pool_ensembles``; put first a checkpoint whose env has every view).
"""
import argparse

import torch

from psp.evaluation import load_agent
from psp.evaluation.evaluator import pool_ensembles
from psp.evaluation.near_wall import draw_near_wall_states, markdown_table, score_filter

ap = argparse.ArgumentParser()
ap.add_argument("checkpoints", nargs="+")
ap.add_argument("--states", type=int, default=6000)
ap.add_argument("--batch", type=int, default=1000)
ap.add_argument("--seed", type=int, default=7)
ap.add_argument("--offset", type=float, default=3.0, help="mm, radius of the line offsets at the entry")
ap.add_argument("--tilt", type=float, default=0.1, help="rad, largest tilt from the GS direction")
ap.add_argument("--depth", type=float, nargs=2, default=(0.0, 20.0), help="mm along the axis from the entry")
ap.add_argument("--human", default=None, help="default: the first checkpoint's first evaluation human, for all")
ap.add_argument("--lmbdas", type=float, nargs="+", default=None, help="filter lambdas, one row each (default: the checkpoint's)")
ap.add_argument("--margin-mode", default=None, choices=["constant", "forward_step"], help="default: the checkpoint's")
ap.add_argument("--margin", type=float, default=None, help="mm (forward_step mode: the buffer); default: the checkpoint's")
ap.add_argument("--pool", action="store_true", help="also score all the ensembles pooled into the first's filter")
args = ap.parse_args()
if args.pool and len(args.checkpoints) < 2:
    ap.error("--pool needs at least two checkpoints")
torch.set_num_threads(1)

human = args.human
rows = []
filters = [load_agent(ckpt, safety={"margin_mode": args.margin_mode, "margin": args.margin})
           for ckpt in args.checkpoints]
if args.pool:
    filters.append(pool_ensembles(filters[0], filters[1:]))
for loaded in filters:
    human = human or list(loaded.protocol.eval_humans)[0]  # one human for all: the same states
    states = draw_near_wall_states(loaded, args.states, args.batch, args.seed, args.offset, args.tilt, args.depth,
                                   human)
    rows += [{"checkpoint": loaded.source, **r} for r in score_filter(states, loaded.agent.filter, args.lmbdas)]
print(f"{human}: {args.states} poses drawn (batches of {args.batch}), offset <= {args.offset} mm, tilt <= {args.tilt} "
      f"rad, depth {list(args.depth)} mm, seed {args.seed}; only those with the tip in bone count\n")
print(markdown_table(rows))
