"""Forward steps that the simulator's l_safe calls safe but that end unsafe, re-measured with zero noise at 0.5 mm offsets (100 Duke episodes of a checkpoint, seed 1000).

    python experiments/individual_duke_cpu/lsafe_probe.py runs/<run>/checkpoints/last.pt
"""
import sys

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psp.evaluation.evaluator import load_agent, make_eval_env
from psp.train import build_instances

torch.set_num_threads(1)
L = load_agent(sys.argv[1])
cfg = L.config
inst = build_instances(cfg.anatomy, ["Duke"])
env = make_eval_env(cfg.env, inst, 100, 100, 1000, "cpu")
with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
    ro = env.rollout(200, L.agent.actor, break_when_any_done=False)
cost = ro["next", "cost"][..., 0]
prev = ro["cost"][..., 0]
ls = ro["safe_distance"][..., 0]
act = ro["action"]
bad = (act == 0) & (prev == 0) & (cost > 0) & (ls > 3.0)
idx = torch.nonzero(bad)
print("forward steps with l_safe > 3 mm that end unsafe:", len(idx), "of", int(((act == 0) & (prev == 0) & (ls > 3)).sum()), "such steps")
sim = env.sim
for i, t in idx.tolist()[:8]:
    tip = ro["privileged", "tip"][i, t][None]
    rot = ro["privileged", "rot"][i, t][None]
    ins = ro["instance"][i, t].reshape(1)
    g = torch.Generator().manual_seed(0)
    st, out = sim.initial_state(1, g, instance=ins, tip=tip, rot=rot)
    res = []
    for dx in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0):
        st2, o2 = sim.initial_state(1, g, instance=ins, tip=tip + dx * rot[:, :, 0], rot=rot)
        res.append((dx, int(o2["cost"].item())))
    nxt = ro["next", "privileged", "tip"][i, t] - tip[0]
    print(inst[int(ins)].name, "t", t, "l_safe", round(float(out["safe_distance"]), 1), "region", int(out["tip_region"]),
          "actual move", [round(v, 2) for v in (nxt @ rot[0]).tolist()], "unsafe at forward offsets", res)
