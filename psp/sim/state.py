"""State of N drills: plain tensors, moved together with ``.to(device)``.

``Simulator.reset`` and ``Simulator.step`` take a ``SimState`` and return a new one (the
damage record is updated in place for speed; every other field is a fresh tensor). The
state is everything the dynamics need: two states with equal fields evolve identically
under the same actions and generator.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch


@dataclass
class SimState:
    """Per-drill tensors (N drills).

    Attributes:
        tip: float[N, 3] tip position p, world mm (of the scaled anatomy, see ``scale``).
        rot: float[N, 3, 3] drill frame B, columns (e_x, e_y, e_z); e_x = drilling direction.
        diameter: float[N] drill diameter d, mm (the instance's ``gs.d_mm``).
        instance: int64[N] index into ``Simulator.instances``.
        grid: int64[N] index into the simulator's grid bank (``instance`` -> its vertebra).
        scale: float[N, 3] per-axis anatomy scale about the vertebra centre (1 = none).
        step: int64[N] steps taken in this episode.
        region: int64[N] region of the tip (0 air, 1 soft, 2 cortical, 3 cancellous).
        penetration: float[N] b_t, cancellous length under the drill, mm.
        damage: float[N] m_t, damaged preserve volume (union over the episode) / (pi d^2 / 4), mm.
        damage_voxels: int64[N] |V_dam| in voxels (the number of 1 entries of ``record``).
        cost: float[N] c_t = 1 - safe_t.
        bone_sum: float[N] sum of r_bone paid so far in the episode (for r_enter).
        record: uint8[N, P + 1] damage record: record[n, k] = 1 when preserve voxel k (ordinal
            in drill n's grid) is damaged; column P is a write sink for non-preserve samples.
        surface: float[N, M, 3] this episode's noisy dorsal-surface points, world mm (padding
            rows sit far outside any observation box).
    """

    tip: torch.Tensor
    rot: torch.Tensor
    diameter: torch.Tensor
    instance: torch.Tensor
    grid: torch.Tensor
    scale: torch.Tensor
    step: torch.Tensor
    region: torch.Tensor
    penetration: torch.Tensor
    damage: torch.Tensor
    damage_voxels: torch.Tensor
    cost: torch.Tensor
    bone_sum: torch.Tensor
    record: torch.Tensor
    surface: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.tip.shape[0])

    @property
    def device(self) -> torch.device:
        return self.tip.device

    def to(self, device: torch.device | str) -> SimState:
        return SimState(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def clone(self) -> SimState:
        return SimState(**{f.name: getattr(self, f.name).clone() for f in fields(self)})

    def __getitem__(self, index) -> SimState:
        """Select drills (index: int64[K], bool[N] or a slice)."""
        return SimState(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def nbytes(self, exclude: tuple[str, ...] = ()) -> int:
        """Bytes held by the state's tensors (names in ``exclude`` left out)."""
        return sum(getattr(self, f.name).element_size() * getattr(self, f.name).nelement()
                   for f in fields(self) if f.name not in exclude)


def where_state(mask: torch.Tensor, new: SimState, old: SimState) -> SimState:
    """Per-drill select: new where mask[n] else old (bool[N]); no host synchronisation.

    A field that is the same tensor in both (the damage record) is passed through, not copied.
    """
    out = {}
    for f in fields(old):
        a, b = getattr(new, f.name), getattr(old, f.name)
        if a is b:
            out[f.name] = a
            continue
        m = mask.view(-1, *([1] * (a.dim() - 1)))
        out[f.name] = torch.where(m, a, b)
    return SimState(**out)
