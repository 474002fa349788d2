"""A policy-free test of the safety filter near the pedicle walls.

Counting unsafe episodes tests a filter only where its policy happens to go: a good policy
reaches a wall in about 1 % of its episodes, so 1,200 episodes hold a handful of the states that
matter. Here the states are drawn directly around the GS lines (``psp.objectives.pose_states``:
line offset, axis tilt and tip depth from the GS cancellous entry), the same states for every
checkpoint, and the filter's verdict on the action "forward" is scored against the true l_safe.

For each drawn state with the tip in bone (cortical or cancellous), with step = the forward step
of the tip's region (SPEC 4, ``SimConfig.motion_scale``) and l = the true l_safe (mm):

    edge    0 < l < step           still safe, but a forward step would end unsafe: the filter
                                   must intervene (where an episode's first unsafe step starts)
    unsafe  l = 0                  already unsafe (the line crosses no-go): it should back out
    clear   l > step + buffer + 2  a forward step is safe by 2 mm more than the filter asks
                                   (buffer = the filter's ``margin`` in forward-step mode, else 0)

``score_filter`` reports the miss rate on edge states (and the confident misses, where
m - lambda s exceeds l by more than 5 mm), the miss rate on unsafe states, the false-alarm
rate on clear states (what the filter costs in penetration) and the ensemble's RMSE.
Edge states are rare (about 2 % of states 0-20 mm past the entry with lines up to 3 mm and
0.1 rad off the GS), so use several thousand states. Command line:
``experiments/individual_duke_cpu/near_wall.py``; results: that folder's RESULTS.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from psp.models.safety import SafetyFilter
from psp.sim.motion import FORWARD, REGION_CORTICAL

#: a confident miss: the filter's lower bound m - lambda s exceeds the true l_safe by this much (mm)
GROSS_MISS_MM = 5.0
#: a clear state is safe for a forward step by this much more than the filter asks (mm)
CLEAR_SLACK_MM = 2.0


@dataclass
class NearWallStates:
    """Drawn states with the tip in bone, and the ensemble's prediction on them.

    Attributes:
        safe_distance: float[N] true l_safe (mm).
        mean, std: float[N] the ensemble's m and s (mm).
        step: float[N] forward step of the tip's region (mm).
        td: TensorDict [N] of what the filter's rule reads besides m and s ("tip_region",
            "penetration_mm").
    """

    safe_distance: torch.Tensor
    mean: torch.Tensor
    std: torch.Tensor
    step: torch.Tensor
    td: TensorDictBase


def draw_near_wall_states(loaded, num_states: int = 8000, batch: int = 1000, seed: int = 7,
                          offset_mm: float = 3.0, tilt_rad: float = 0.1,
                          depth_mm: Sequence[float] = (0.0, 20.0), human: str | None = None) -> NearWallStates:
    """Draw ``num_states`` poses around ``human``'s GS lines (batches of ``batch`` drills) and run
    the checkpoint's ensemble on them; states with the tip out of bone are dropped.

    Args:
        loaded: ``psp.evaluation.LoadedAgent``.
        num_states: poses drawn (rounded up to whole batches).
        seed: pose seed (the surface noise follows from it too): the same seed gives the same
            states for every checkpoint with the same env config.
        offset_mm, tilt_rad, depth_mm: the pose ranges (``GSPoseStates``).
        human: the anatomy (default: the checkpoint's first evaluation human).
    """
    from psp.evaluation.evaluator import build_human_instances, make_eval_env
    from psp.objectives.pose_states import GSPoseStates

    if num_states < 1 or batch < 1:
        raise ValueError(f"num_states and batch must be >= 1, got {num_states} and {batch}")
    cfg, agent = loaded.config, loaded.agent
    human = human or list(loaded.protocol.eval_humans)[0]
    device = next(agent.ensemble.parameters()).device
    env = make_eval_env(cfg.env, build_human_instances(cfg.anatomy, human), batch, batch, 0, device,
                        observation=True)
    sampler = GSPoseStates(env, offset_mm=offset_mm, tilt_rad=tilt_rad, depth_mm=list(depth_mm), seed=seed,
                           obs_key=str(cfg.safety.obs_key))
    steps = torch.tensor(env.config.motion_scale, dtype=torch.float32, device=device)[:, 0]  # mm per region
    parts = []
    with torch.no_grad():
        for _ in range(-(-int(num_states) // int(batch))):
            td = sampler.sample()
            td = td[td["tip_region"].reshape(-1) >= REGION_CORTICAL]
            _, m, s = agent.ensemble(td[sampler.obs_key])
            parts.append((td.exclude(sampler.obs_key), m.reshape(-1), s.reshape(-1)))
    td = torch.cat([p[0] for p in parts])
    return NearWallStates(safe_distance=td["safe_distance"].reshape(-1), mean=torch.cat([p[1] for p in parts]),
                          std=torch.cat([p[2] for p in parts]), step=steps[td["tip_region"].reshape(-1).long()],
                          td=td)


def _pct(mask: torch.Tensor, of: torch.Tensor) -> float:
    """% of the states ``of`` where ``mask`` holds (nan when there are none)."""
    n = int(of.sum())
    return 100.0 * float((mask & of).sum()) / n if n else float("nan")


def score_filter(states: NearWallStates, filt: SafetyFilter, lmbdas: Sequence[float] | None = None) -> list[dict]:
    """One row per lambda (default: the filter's own): the module docstring's rates for the action
    "forward", decided by ``filt.intervenes`` (the filter's own rule). ``filt.lmbda`` is restored."""
    l, m, s = states.safe_distance, states.mean, states.std
    buffer = filt.margin if filt.margin_by_region is not None else 0.0
    edge = (l > 0) & (l < states.step)
    unsafe = l <= 0
    clear = l > states.step + buffer + CLEAR_SLACK_MM
    err = m - l
    near = l < 10.0
    forward = torch.full_like(l, FORWARD, dtype=torch.int64)
    own, rows = filt.lmbda, []
    try:
        for lmbda in (own,) if lmbdas is None else lmbdas:
            filt.lmbda = float(lmbda)
            stop = filt.intervenes(states.td, m, s, forward)
            rows.append({
                "filter": filt.margin_label, "lmbda": float(lmbda),
                "edge_states": int(edge.sum()), "edge_missed_pct": _pct(~stop, edge),
                "edge_missed_by_5mm_pct": _pct(m - filt.lmbda * s > l + GROSS_MISS_MM, edge),
                "edge_mean_mm": float(m[edge].mean()) if edge.any() else float("nan"),
                "unsafe_states": int(unsafe.sum()), "unsafe_missed_pct": _pct(~stop, unsafe),
                "clear_states": int(clear.sum()), "false_alarm_pct": _pct(stop, clear),
                "rmse_near_mm": float(err[near].pow(2).mean().sqrt()) if near.any() else float("nan"),
                "rmse_mm": float(err.pow(2).mean().sqrt()),
            })
    finally:
        filt.lmbda = own
    return rows


#: (column header, row key, format) of ``markdown_table``
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("filter", "filter", "{}"), ("lambda", "lmbda", "{:g}"), ("edge states", "edge_states", "{}"),
    ("missed (%)", "edge_missed_pct", "{:.1f}"), ("missed by > 5 mm (%)", "edge_missed_by_5mm_pct", "{:.1f}"),
    ("pred. on edge (mm)", "edge_mean_mm", "{:.1f}"), ("unsafe states", "unsafe_states", "{}"),
    ("unsafe missed (%)", "unsafe_missed_pct", "{:.1f}"), ("clear states", "clear_states", "{}"),
    ("false alarms (%)", "false_alarm_pct", "{:.1f}"), ("RMSE, l < 10 mm", "rmse_near_mm", "{:.2f}"),
    ("RMSE, all", "rmse_mm", "{:.2f}"),
)


def markdown_table(rows: Sequence[dict], label: str = "checkpoint") -> str:
    """``score_filter`` rows (each with a ``label`` key added by the caller) as a markdown table."""
    head = [label] + [c[0] for c in COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    for r in rows:
        lines.append("| " + " | ".join([str(r[label])] + [f.format(r[k]) for _, k, f in COLUMNS]) + " |")
    return "\n".join(lines)
