"""Episodes of the training rollouts: running sums over consecutive batches, per-batch summaries.

    tracker = EpisodeTracker(num_envs)
    m = batch_metrics(data, tracker, gs_table(instances), is_left)   # {"train/reward": ..., ...}
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from psp.core.frames import angle_to_gs

INFO_KEYS = ("penetration_mm", "damage_mm")


def step_values(td: TensorDictBase, key: str | tuple[str, ...]) -> torch.Tensor | None:
    """``td["next", key]`` or ``td[key]`` (per-step values), squeezed to the batch shape."""
    for k in (("next", key), key):
        value = td.get(k, None)
        if value is not None:
            return value.reshape(td.shape) if value.numel() == td.numel() else value
    return None


def _axis_angle(td: TensorDictBase) -> torch.Tensor | None:
    """float[N, T] rad: angle of the drill axis e_x to the GS direction after each step, from
    the env's "privileged" rot / gs_direction (read like every per-step key, ``step_values``);
    None when they are absent."""
    rot, gs = step_values(td, ("privileged", "rot")), step_values(td, ("privileged", "gs_direction"))
    return None if rot is None or gs is None else angle_to_gs(rot, gs)


def gs_table(instances: list) -> torch.Tensor | None:
    """float[I] the GS ideal penetration (mm) of each instance; None when they have no GS."""
    try:
        return torch.tensor([float(i.gs.ideal_penetration_mm) for i in instances])
    except AttributeError:
        return None


def penetration_gs_pct(pen: torch.Tensor, instance: torch.Tensor, gs: torch.Tensor,
                       is_left: torch.Tensor) -> dict[str, float]:
    """Final penetration as % of the GS ideal: the mean over episodes, and over each side's.

    Args:
        pen: float[E] final penetration b_T (mm) of E episodes.  instance: int[E] their instances.
        gs: float[I] ideal GS penetration (mm) per instance.  is_left: bool[I] left-side instances.
    Returns:
        {"train/penetration_gs_pct": mean of 100 b_T / gs, "train/penetration_gs_pct_left": the
        same over left episodes, "..._right": over the others}; a side without episodes is left out.
    """
    inst = instance.reshape(-1).long().cpu()
    pct = 100.0 * pen.reshape(-1).float().cpu() / gs.cpu()[inst].clamp_min(1e-6)
    out = {"train/penetration_gs_pct": float(pct.mean())}
    left = is_left.cpu()[inst]
    for side, sel in (("left", left), ("right", ~left)):
        if bool(sel.any()):
            out[f"train/penetration_gs_pct_{side}"] = float(pct[sel].mean())
    return out


class EpisodeTracker:
    """Per-env running sums over consecutive batches; reports episodes that finish.

    ``update(data)`` takes a collected batch [N, T] and returns, for the episodes that ended
    in it: return (sum of rewards), safe (never cost > 0), length, the final
    penetration_mm / damage_mm / instance, and angle_rad, the final drill axis's angle to the
    GS direction (when the batch carries the env's "privileged" pose and GS keys).
    """

    def __init__(self, num_envs: int):
        self.ret = torch.zeros(num_envs)
        self.unsafe = torch.zeros(num_envs, dtype=torch.bool)
        self.length = torch.zeros(num_envs, dtype=torch.long)

    def update(self, data: TensorDictBase) -> dict[str, torch.Tensor]:
        reward = step_values(data, "reward").float().cpu()
        cost = step_values(data, "cost")
        cost = torch.zeros_like(reward) if cost is None else cost.float().cpu()
        done = step_values(data, "done").bool().cpu()
        finals = {k: step_values(data, k) for k in (*INFO_KEYS, "instance")}
        finals["angle_rad"] = _axis_angle(data)
        out: dict[str, list[torch.Tensor]] = {k: [] for k in ("return", "safe", "length", *finals)}
        for t in range(reward.shape[1]):
            self.ret += reward[:, t]
            self.unsafe |= cost[:, t] > 0
            self.length += 1
            d = done[:, t]
            if d.any():
                out["return"].append(self.ret[d].clone())
                out["safe"].append((~self.unsafe[d]).float())
                out["length"].append(self.length[d].float())
                for k, v in finals.items():
                    if v is not None:
                        out[k].append(v[:, t].cpu()[d].float())
                self.ret[d] = 0.0
                self.unsafe[d] = False
                self.length[d] = 0
        return {k: torch.cat(v) for k, v in out.items() if v}


def batch_metrics(data: TensorDictBase, tracker: EpisodeTracker, gs_penetration: torch.Tensor | None,
                  is_left: torch.Tensor) -> dict[str, float]:
    """Per-step means of a collected batch [N, T] and summaries of the episodes that ended in it
    (``tracker`` carries the unfinished ones on); ``gs_penetration`` float[I] and ``is_left`` bool[I]
    per instance give the penetration as % of the GS, overall and per side."""
    reward = step_values(data, "reward").float()
    cost = step_values(data, "cost")
    m = {"train/reward": float(reward.mean())}
    if cost is not None:
        m["train/cost"] = float(cost.float().mean())
    eps = tracker.update(data)
    if "return" in eps:
        m["train/return"] = float(eps["return"].mean())
        m["train/safe_rate_pct"] = 100.0 * float(eps["safe"].float().mean())
        m["train/episode_length"] = float(eps["length"].mean())
        m["train/episodes"] = float(eps["return"].numel())
        for k in INFO_KEYS:
            if k in eps:
                m[f"train/{k}"] = float(eps[k].mean())
        if "angle_rad" in eps:  # alignment with the GS at the episode's end, degrees as in eval.json
            m["train/angle_deg"] = math.degrees(float(eps["angle_rad"].mean()))
        if "penetration_mm" in eps:
            m["train/safe_penetration_mm"] = float((eps["penetration_mm"] * eps["safe"]).mean())
        if gs_penetration is not None and "instance" in eps and "penetration_mm" in eps:
            m.update(penetration_gs_pct(eps["penetration_mm"], eps["instance"], gs_penetration, is_left))
    r_align = step_values(data, "r_align")
    if r_align is not None:  # per-step mean of the approach shaping (0 when off), not the final step's
        m["train/r_align"] = float(r_align.float().mean())
    return m
