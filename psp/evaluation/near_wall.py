"""A policy-free test of the safety filter near the pedicle walls.

Counting unsafe episodes tests a filter only where its policy happens to go: a good policy
reaches a wall in about 1 % of its episodes, so 1,200 episodes hold a handful of the states that
matter. Here the states are drawn directly around the GS lines (``psp.objectives.pose_states``:
line offset, axis tilt and tip depth from the GS cancellous entry), the same states for every
checkpoint, and the filter's verdict on the action "forward" is scored against the true l_safe.

For each drawn state with the tip in bone (cortical or cancellous), with step = the forward step
of the tip's region (method section 4, ``psp.config.forward_steps``), t = the filter's threshold there
(``SafetyFilter.threshold``: the constant margin, the largest step plus the buffer in max_step
mode, the region's step plus the buffer in the true_region ablation) and l = the true l_safe (mm);
the true region and l_safe only score the filter here, its rule reads them only in the ablations:

    edge    0 < l <= step          still safe, but a noiseless forward step ends unsafe (l_safe
                                   is the smallest unsafe translation, exact along the axis with
                                   the slice lattice): the filter must intervene here, where an
                                   episode's first unsafe forward step starts
    unsafe  l = 0                  the drill is already unsafe now: the filter should back out
    clear   l > max(step, t) + 2   a forward step is safe by 2 mm more than the filter asks

``score_filter`` reports the miss rate on edge states (and the confident misses, passed with
m - lambda s above l + 5 mm), the miss rate on unsafe states, the false-alarm rate on clear
states (what the filter costs in penetration) and the ensemble's RMSE.

The states are the same for every checkpoint with the same seed, batch, human, anatomy and env
config (l_safe depends on the last two). Edge states are rare (131 of about 5,900 kept states
with the defaults on Duke), so use several thousand states; two checkpoints are scored on the
same states, so their difference is a paired one. For an ensemble trained with
``safety.pose_states`` over these ranges the states are in its training distribution (not its
training samples); for any other they are not. Command line: ``python -m psp.diagnose near-wall``;
results: experiments/individual_duke_cpu/README.md, "The filter".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from psp.config import forward_steps
from psp.evaluation.evaluator import (
    LoadedAgent,
    build_human_instances,
    check_env_grids,
    make_eval_env,
)
from psp.evaluation.tables import fmt_cell, markdown_grid
from psp.models.safety import SafetyFilter
from psp.objectives.pose_states import GSPoseStates
from psp.sim.motion import FORWARD, REGION_CORTICAL

#: a confident miss: the filter's lower bound m - lambda s exceeds the true l_safe by this much (mm)
GROSS_MISS_MM = 5.0
#: a clear state is safe for a forward step by this much more than the filter asks (mm)
CLEAR_SLACK_MM = 2.0


@dataclass
class NearWallStates:
    """Drawn states with the tip in bone, and the ensemble's prediction on them.

    Attributes:
        drawn: poses drawn (N of them had the tip in bone).
        mean, std: float[N] the ensemble's m and s (mm).
        step: float[N] forward step of the tip's region (mm).
        td: TensorDict [N] of the states besides their observation: "safe_distance" (the truth)
            and the true state the ablations' rules read ("tip_region", "penetration_mm").
    """

    drawn: int
    mean: torch.Tensor
    std: torch.Tensor
    step: torch.Tensor
    td: TensorDictBase

    @property
    def safe_distance(self) -> torch.Tensor:
        """float[N] true l_safe (mm)."""
        return self.td["safe_distance"].reshape(-1)


def draw_near_wall_states(loaded: LoadedAgent, num_states: int = 6000, batch: int = 1000, seed: int = 7,
                          offset_mm: float = 3.0, tilt_rad: float = 0.1,
                          depth_mm: Sequence[float] = (0.0, 20.0), human: str | None = None) -> NearWallStates:
    """Draw ``num_states`` poses around ``human``'s GS lines (batches of ``batch`` drills) and run
    the checkpoint's ensemble on them (the pooled ensembles with ``pool_ensembles``); states with
    the tip out of bone are dropped.

    Args:
        loaded: the checkpoint (``load_agent``).
        num_states: poses drawn: ceil(num_states / batch) batches, the last one trimmed.
        batch: drills reset at once (at most num_states).
        seed: pose seed (the surface noise follows from it too): the same seed gives the same
            states for every checkpoint with the same env config.
        offset_mm, tilt_rad, depth_mm: the pose ranges (``GSPoseStates``).
        human: the anatomy (default: the checkpoint's first evaluation human).
    """
    if num_states < 1 or batch < 1:
        raise ValueError(f"num_states and batch must be >= 1, got {num_states} and {batch}")
    batch = min(int(batch), int(num_states))
    cfg, agent = loaded.config, loaded.agent
    human = human or list(loaded.protocol.eval_humans)[0]
    device = next(agent.ensemble.parameters()).device
    env = make_eval_env(cfg.env, build_human_instances(cfg.anatomy, human), batch, batch, 0, device,
                        observation=True)
    check_env_grids(loaded, env)
    keys = [key for _, key, _ in loaded.safety_grids()]  # one per ensemble the filter reads (pooled: several)
    sampler = GSPoseStates(env, offset_mm=offset_mm, tilt_rad=tilt_rad, depth_mm=list(depth_mm), seed=seed,
                           obs_key=keys)
    steps = torch.tensor(forward_steps(cfg), dtype=torch.float32, device=device)  # mm per tip region
    parts, left = [], int(num_states)
    with torch.no_grad():
        while left > 0:
            td = sampler.sample()[:left]
            left -= td.shape[0]
            td = td[td["tip_region"].reshape(-1) >= REGION_CORTICAL]
            out = agent.safety(td.select(*sampler.obs_keys))  # the filter's own ensemble module
            m, s = out["safety_mean"], out["safety_std"]
            parts.append((td.exclude(*sampler.obs_keys), m.reshape(-1), s.reshape(-1)))
    td = torch.cat([p[0] for p in parts])
    return NearWallStates(drawn=int(num_states), mean=torch.cat([p[1] for p in parts]),
                          std=torch.cat([p[2] for p in parts]),
                          step=steps[td["tip_region"].reshape(-1).long()], td=td)


def _pct(mask: torch.Tensor, of: torch.Tensor) -> float:
    """% of the states ``of`` where ``mask`` holds (nan when there are none)."""
    n = int(of.sum())
    return 100.0 * float((mask & of).sum()) / n if n else float("nan")


def score_filter(states: NearWallStates, filt: SafetyFilter, lmbdas: Sequence[float] | None = None) -> list[dict]:
    """One row per lambda (default: the filter's own): the module docstring's rates for the action
    "forward", decided by the filter's own rule (``intervenes``) at each lambda, its other settings
    kept (``SafetyFilter.replace``; ``filt`` itself is unchanged)."""
    l, m, s = states.safe_distance, states.mean, states.std
    edge = (l > 0) & (l <= states.step)
    unsafe = l <= 0
    clear = l > torch.maximum(states.step, torch.as_tensor(filt.threshold(states.td)).to(l)) + CLEAR_SLACK_MM
    err = m - l
    near = l < 10.0
    forward = torch.full_like(l, FORWARD, dtype=torch.int64)
    rows = []
    for f in [filt] if lmbdas is None else [filt.replace(lmbda=float(x)) for x in lmbdas]:
        stop = f.intervenes(states.td, m, s, forward)
        rows.append({
            "filter": f.margin_label, "lmbda": f.lmbda, "states": int(l.numel()),
            "edge_states": int(edge.sum()), "edge_missed_pct": _pct(~stop, edge),
            "edge_missed_by_5mm_pct": _pct(~stop & (m - f.lmbda * s > l + GROSS_MISS_MM), edge),
            "edge_mean_mm": float(m[edge].mean()) if edge.any() else float("nan"),
            "unsafe_states": int(unsafe.sum()), "unsafe_missed_pct": _pct(~stop, unsafe),
            "clear_states": int(clear.sum()), "false_alarm_pct": _pct(stop, clear),
            "rmse_near_mm": float(err[near].pow(2).mean().sqrt()) if near.any() else float("nan"),
            "rmse_mm": float(err.pow(2).mean().sqrt()),
        })
    return rows


#: (column header, row key, digits; None = as is) of ``markdown_table``
COLUMNS: tuple[tuple[str, str, int | None], ...] = (
    ("filter", "filter", None), ("lambda", "lmbda", None), ("states in bone", "states", None),
    ("edge states", "edge_states", None), ("missed (%)", "edge_missed_pct", 1),
    ("missed by > 5 mm (%)", "edge_missed_by_5mm_pct", 1), ("pred. on edge (mm)", "edge_mean_mm", 1),
    ("unsafe states", "unsafe_states", None), ("unsafe missed (%)", "unsafe_missed_pct", 1),
    ("clear states", "clear_states", None), ("false alarms (%)", "false_alarm_pct", 1),
    ("RMSE, l < 10 mm", "rmse_near_mm", 2), ("RMSE, all", "rmse_mm", 2),
)


def markdown_table(rows: Sequence[dict], label: str = "checkpoint") -> str:
    """``score_filter`` rows (each with a ``label`` key added by the caller) as a markdown table
    (nan as "–", like the evaluation tables)."""
    def cell(value, digits: int | None) -> str:
        if digits is not None:
            return fmt_cell(value, digits)
        return f"{value:g}" if isinstance(value, float) else str(value)

    body = [[str(r[label])] + [cell(r[k], d) for _, k, d in COLUMNS] for r in rows]
    return markdown_grid([label] + [c[0] for c in COLUMNS], body)
