"""What a drill cylinder touches: safety (SPEC section 5) and penetration (section 6).

Shared by the simulator and the gold-standard planner so both judge a cylinder the same way.
Input is the label of every cylinder sample, uint8[N, S, C], slice 0 at the tip and slices
going backward in steps of ``axial_step`` mm (see ``psp.sim.cylinder``).
"""

from __future__ import annotations

import torch

from psp.anatomy.labels import CANCELLOUS, CORTICAL, NOGO, PRESERVE


def bone_mask(labels: torch.Tensor) -> torch.Tensor:
    return (labels == CORTICAL) | (labels == CANCELLOUS)


def touches_nogo(labels: torch.Tensor) -> torch.Tensor:
    """bool[N]: any sample in no-go."""
    return (labels == NOGO).flatten(1).any(dim=1)


def broke_through(labels: torch.Tensor, tip_exit_fraction: float = 0.0) -> torch.Tensor:
    """bool[N]: the drill went into bone and out again.

    Some shaft sample (slices 1..S-1) is bone while the tip cross-section (slice 0) has left
    bone: its bone fraction is <= ``tip_exit_fraction`` (0 = no tip sample in bone).
    """
    bone = bone_mask(labels)
    shaft_bone = bone[:, 1:].flatten(1).any(dim=1)
    tip_frac = bone[:, 0].float().mean(dim=-1)
    return shaft_bone & (tip_frac <= tip_exit_fraction)


def is_safe(labels: torch.Tensor, tip_exit_fraction: float = 0.0) -> torch.Tensor:
    """bool[N]: safe_t = not (no-go contact or breakthrough)."""
    return ~(touches_nogo(labels) | broke_through(labels, tip_exit_fraction))


def cancellous_length(labels: torch.Tensor, axial_step: float) -> torch.Tensor:
    """float[N] mm: b = |V_drill ∩ V_can| / (pi d^2/4) = step * sum_s (cancellous fraction of slice s)."""
    return axial_step * (labels == CANCELLOUS).float().mean(dim=-1).sum(dim=-1)


def preserve_length(labels: torch.Tensor, axial_step: float) -> torch.Tensor:
    """float[N] mm: preserve volume under the cylinder / (pi d^2/4), without union over time."""
    return axial_step * (labels == PRESERVE).float().mean(dim=-1).sum(dim=-1)
