"""Where do a checkpoint's unsafe episodes start? First unsafe step per episode: action, tip region, true l_safe and the ensemble's mean and std (default 100 Duke episodes, seed 1000, the checkpoint's filter).

The episodes are those of ``psp.evaluate seed=S episodes=N`` (one batch of N, seeded the same
way), so the episode numbers match its episodes.csv.

    python experiments/individual_duke_cpu/unsafe_episodes.py runs/<run>/checkpoints/last.pt \
        [--margin-mode forward_step] [--margin 0.5] [--side-guard] [--lmbda 4] [--episodes 200] [--seed 12345]
"""
import argparse
from collections import Counter

import torch
from episodes import evaluate_episodes, first_unsafe_steps, unsafe_per_episode

from psp.evaluation.metrics import angle_to_gs
from psp.sim.motion import ACTION_NAMES

ap = argparse.ArgumentParser()
ap.add_argument("checkpoint")
ap.add_argument("--margin-mode", default=None, choices=["constant", "forward_step"])
ap.add_argument("--episodes", type=int, default=100)
ap.add_argument("--seed", type=int, default=1000)
ap.add_argument("--margin", type=float, default=None, help="filter margin (forward_step mode: buffer added to the step)")
ap.add_argument("--side-guard", action="store_true", help="the filter's side guard (SafetyFilter)")
ap.add_argument("--lmbda", type=float, default=None, help="filter lambda (default: the checkpoint's)")
args = ap.parse_args()
safety = {"margin_mode": args.margin_mode, "margin": args.margin, "side_guard": True if args.side_guard else None,
          "lmbda": args.lmbda}
L, inst, ro = evaluate_episodes(args.checkpoint, args.episodes, args.seed, safety)
names = ACTION_NAMES  # with env.mirror_left a left drill's +y/+gamma is the world's -y/-gamma
cost = ro["next", "cost"][..., 0]          # [N, T]
lsafe = ro["safe_distance"][..., 0]        # before the action
m, s = ro["safety_mean"][..., 0], ro["safety_std"][..., 0]
act = ro["action"]
reg = ro["tip_region"][..., 0]
reg2 = ro["next", "tip_region"][..., 0]
unsafe = unsafe_per_episode(ro)
print("unsafe episodes", int(unsafe.sum()), "of", len(unsafe), "| filter interventions (% of steps)",
      round(100 * float(ro["filter_intervened"].float().mean()), 2))
c = Counter()
rows = []


def offset_from_gs(tip: torch.Tensor, axis: torch.Tensor, entry: torch.Tensor, g: torch.Tensor) -> float:
    """mm from the GS cancellous entry to where the drill's line crosses the plane through the
    entry normal to the GS direction g (the offset range of safety.pose_states)."""
    g = g / g.norm()
    cross = tip + torch.dot(entry - tip, g) / torch.dot(axis, g) * axis
    return float((cross - entry).norm())


for i, t in first_unsafe_steps(ro):  # i = the episode number of psp.evaluate's episodes.csv
    if t is None:  # unsafe at the start pose only
        rows.append((inst[int(ro["instance"][i, 0, 0])].name, i, "unsafe start pose"))
        continue
    iid = int(ro["instance"][i, 0, 0])
    c[(names[int(act[i, t])], int(reg[i, t]), int(reg2[i, t]))] += 1
    priv = ro["privileged"][i, t].apply(lambda x: x.double())
    off = offset_from_gs(priv["tip"], priv["rot"][:, 0], priv["gs_entry"], priv["gs_direction"])
    tilt = float(angle_to_gs(priv["rot"], priv["gs_direction"]))
    rows.append((inst[iid].name if hasattr(inst[iid], "name") else iid, i, t, names[int(act[i, t])], int(reg[i, t]), int(reg2[i, t]),
                 round(float(lsafe[i, t]), 1), round(float(m[i, t]), 1), round(float(s[i, t]), 2),
                 round(float(ro["next", "penetration_mm"][i, t, 0]), 1), int((cost[i] > 0).sum()), round(off, 2),
                 round(tilt, 3)))
print("first unsafe step: (action, region before, region after) -> count", c.most_common())
print("instance, episode, t, action, reg, reg2, true l_safe, pred mean, pred std, pen, unsafe steps, "
      "line offset from the GS at its entry (mm), tilt from the GS (rad)")
for r in rows:
    print(r)
# ensemble quality on all steps
err = (m - lsafe)
print("ensemble: rmse", float(err.pow(2).mean().sqrt()), "mean err", float(err.mean()),
      "| where true l_safe < 5: rmse", float(err[lsafe < 5].pow(2).mean().sqrt()), "mean", float(err[lsafe < 5].mean()), "n", int((lsafe < 5).sum()))
