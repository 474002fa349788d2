"""Damage as a true union over an episode (SPEC section 6), exact at the grid's resolution.

Every preserve voxel of a grid gets an ordinal 0..P_g-1 (C order); ``ordinal`` is a flat
int32 map aligned with ``GridBank.flat`` holding that ordinal for preserve voxels and P (the
sink) for every other voxel, with P = max_g P_g. A drill's record is uint8[P + 1]: entry k is
1 once preserve voxel k has been cut in this episode. Writing 1 is idempotent, so moving back
and forth through the same muscle cannot count a voxel twice, and N drills on one vertebra
share the ordinal map (one copy per grid, never per drill).

Which voxels a cylinder cuts: voxel v is cut when its centre lies inside the cylinder
(0 <= (p - c).e_x <= L and radial distance <= d/2). Counting centres is an unbiased estimate
of the cut volume (the reference counts exactly this set); counting every voxel a sample
falls in would add a half-voxel rim, ~35 % too much for d = 6 mm on a 1 mm grid. The batched
simulator finds candidate voxels through its cylinder samples (the voxel each sample falls
in), then keeps those whose centre passes the test; a voxel whose centre is inside but that
no sample reaches is missed, which at > 1 sample per grid spacing happens only at the rim.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from psp.anatomy.grid import LabelGrid
from psp.anatomy.labels import PRESERVE


def preserve_ordinals(grids: Sequence[LabelGrid]) -> tuple[np.ndarray, int]:
    """Flat int32 ordinal map (C order, grids back to back, like ``GridBank.flat``) and P.

    Returns:
        (ordinal, P): ordinal[i] = rank of voxel i among its grid's preserve voxels, or P for
        voxels that are not preserve; P = the largest preserve count of any grid.
    """
    counts = [int((g.labels == PRESERVE).sum()) for g in grids]
    p = max(counts) if counts else 0
    parts = []
    for g in grids:
        m = (g.labels == PRESERVE).ravel()
        o = np.full(m.shape, p, dtype=np.int32)
        o[m] = np.arange(int(m.sum()), dtype=np.int32)
        parts.append(o)
    return np.concatenate(parts), p


def damage_count(record: torch.Tensor) -> torch.Tensor:
    """int64[N]: damaged preserve voxels per drill (the sink column excluded). record: uint8[N, P+1]."""
    return record[:, :-1].sum(dim=1, dtype=torch.int64)


def damage_mm(count: torch.Tensor, voxel_volume: torch.Tensor, diameter: torch.Tensor) -> torch.Tensor:
    """float[N]: m = |V_dam| / (pi d^2 / 4) = count * voxel_volume / (pi d^2 / 4), mm."""
    return count.to(voxel_volume.dtype) * voxel_volume / (torch.pi * diameter**2 / 4.0)
