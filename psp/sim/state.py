"""State of N drills: plain tensors, moved together with ``.to(device)``.

``Simulator.reset`` and ``Simulator.step`` take a ``SimState`` and return a new one (the
damage record is updated in place for speed; every other field is a fresh tensor). The
state is everything the dynamics need: two states with equal fields evolve identically
under the same actions and generator.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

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
        record: uint8[N, B] bit-packed damage record (``psp.sim.damage``): bit k is 1 when
            preserve voxel k (ordinal in drill n's grid) is damaged in this episode.
        surface: float[N, M, 3] this episode's noisy dorsal-surface points, world mm (padding
            rows sit far outside any observation box).
        groups: not a tensor: the drills of each disk class, ((class, int64 indices), ...), set
            by ``reset`` (None: recomputed, with one host synchronisation, by the next step).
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
    groups: tuple | None = field(default=None, compare=False)

    @property
    def batch_size(self) -> int:
        return int(self.tip.shape[0])

    @property
    def device(self) -> torch.device:
        return self.tip.device

    def to(self, device: torch.device | str) -> SimState:
        groups = None if self.groups is None else tuple((c, i.to(device)) for c, i in self.groups)
        return SimState(**{n: getattr(self, n).to(device) for n in tensor_fields()}, groups=groups)

    def clone(self) -> SimState:
        return SimState(**{n: getattr(self, n).clone() for n in tensor_fields()}, groups=self.groups)

    def __getitem__(self, index) -> SimState:
        """Select drills (index: int64[K], bool[N] or a slice); groups are recomputed by the next step."""
        return SimState(**{n: getattr(self, n)[index] for n in tensor_fields()})

    def nbytes(self, exclude: tuple[str, ...] = ()) -> int:
        """Bytes held by the state's tensors (names in ``exclude`` left out)."""
        return sum(getattr(self, n).element_size() * getattr(self, n).nelement()
                   for n in tensor_fields() if n not in exclude)


def tensor_fields() -> list[str]:
    return [f.name for f in fields(SimState) if f.name != "groups"]


def where_state(mask: torch.Tensor, new: SimState, old: SimState) -> SimState:
    """Per-drill select: new where mask[n] else old (bool[N]); no host synchronisation.

    A field that is the same tensor in both (the damage record) is passed through, not copied.
    """
    out = {}
    for name in tensor_fields():
        a, b = getattr(new, name), getattr(old, name)
        if a is b:
            out[name] = a
            continue
        m = mask.view(-1, *([1] * (a.dim() - 1)))
        out[name] = torch.where(m, a, b)
    return SimState(**out)
