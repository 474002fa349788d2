"""Where does a checkpoint's policy turn towards the GS, and how much room does it leave?

Rolls out the Duke episodes of ``psp.evaluate seed=S episodes=N`` (deterministic actor, the checkpoint's filter in forward-step mode + a
noise buffer) and prints: the mean angle of the drill axis to the GS direction at chosen steps,
the steps spent in air before the tip first enters tissue and the angle there, the action mix
per tip region, and the true l_safe left at the end of the safe episodes (the forward room the
policy did not use).

    python experiments/individual_duke_cpu/alignment.py runs/<run>/checkpoints/last.pt \
        [--episodes 100] [--seed 1000] [--margin 0.5]
"""
import argparse
from collections import Counter

import torch
from episodes import evaluate_episodes, unsafe_per_episode

from psp.evaluation.metrics import angle_to_gs
from psp.sim.motion import ACTION_NAMES, REGION_NAMES

# with env.mirror_left a left drill's +y / +gamma are the world's -y / -gamma (docs/simulator.md)

ap = argparse.ArgumentParser()
ap.add_argument("checkpoint")
ap.add_argument("--episodes", type=int, default=100)
ap.add_argument("--seed", type=int, default=1000)
ap.add_argument("--margin", type=float, default=0.5, help="forward-step filter buffer, mm")
args = ap.parse_args()
_, _, ro = evaluate_episodes(args.checkpoint, args.episodes, args.seed,
                             {"margin_mode": "forward_step", "margin": args.margin})
ang = angle_to_gs(ro["privileged", "rot"], ro["privileged", "gs_direction"])  # [N, T], before each action
reg = ro["tip_region"][..., 0]
act = ro["action"]
n = ang.shape[0]
print(f"{n} episodes, seed {args.seed}; angle to the GS (rad), mean over episodes, before step t:")
T = ang.shape[1]
print("  " + "  ".join(f"t={t}: {float(ang[:, t].mean()):.3f}" for t in sorted({min(t, T - 1) for t in (0, 5, 10, 20, 50, T - 1)})))
in_tissue = reg >= 1
first = torch.where(in_tissue.any(1), in_tissue.float().argmax(1), torch.full((n,), T - 1))
a_first = ang[torch.arange(n), first]
print(f"steps in air before the tip enters tissue: mean {float(first.float().mean()):.1f}; "
      f"angle there {float(a_first.mean()):.3f} rad (start {float(ang[:, 0].mean()):.3f})")
for r, name in enumerate(REGION_NAMES):
    c = Counter(act[reg == r].tolist())
    tot = sum(c.values())
    if tot:
        mix = ", ".join(f"{ACTION_NAMES[k]} {100 * v / tot:.0f}%" for k, v in c.most_common(5))
        print(f"  {name:10s} {tot:6d} steps: {mix}")
room = ro["next", "safe_distance"][:, -1, 0]
safe = ~unsafe_per_episode(ro)
pen = float(ro["next", "penetration_mm"][:, -1, 0].mean())
if safe.any():
    q = torch.quantile(room[safe], torch.tensor([0.1, 0.5, 0.9]))
    print(f"safe episodes {int(safe.sum())}/{n}; true l_safe left at the end (mm): "
          f"10 % {q[0]:.2f}, median {q[1]:.2f}, 90 % {q[2]:.2f}; final penetration {pen:.1f} mm")
else:
    print(f"safe episodes 0/{n}; final penetration {pen:.1f} mm")
