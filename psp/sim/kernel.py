"""The cylinder pass: one extended cylinder per drill sampled against the packed labels.

This is where nearly all simulator time goes, so it is a pure tensor function of one chunk
of drills (eager, or ``torch.compile``-d by the simulator when ``SimConfig.compile``).

Slices. Slice k (integer) sits k * h behind the tip (k < 0: ahead, for l_safe). A drill is
sampled on a window of W consecutive slices k0 .. k0 + W - 1 chosen per drill so that every
slice whose disk can touch a relevant voxel (no-go, bone, preserve) lies inside it; slices
outside the window only see air or free tissue and count nothing, so the window changes no
result. k0 and W are multiples of the number P of disk patterns: slice k uses pattern k mod P
(the Vogel spiral rotated by k * 0.618 turns), so consecutive slices sample different points
and a drill parallel to a grid axis does not alias, and the [W, C] sample block factorises as
[W / P, P, C] (axis part + cross-section part) without ever building [N, W, C, 3].

Per slice the pass returns the number of no-go, bone and cancellous samples (the inputs of
``psp.sim.measure``). It also updates the damage record (``psp.sim.damage``): every sample
of a drill slice (k >= 0) that lies in a preserve voxel whose centre is inside the drill
cylinder proposes that voxel; proposals whose record entry is 0 are new damage. Several
samples may propose the same voxel, so new voxels are counted exactly by multiplicity: add 1
per proposal (the entry becomes m), read m back, sum 1/m, then store 1.
"""

from __future__ import annotations

import torch

from psp.anatomy.labels import CANCELLOUS, CORTICAL, NOGO, PRESERVE


def cylinder_pass(flat: torch.Tensor, ordinal: torch.Tensor, record: torch.Tensor, rows: torch.Tensor,
                  tip_v: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor, fz: torch.Tensor,
                  to_b: torch.Tensor, radius: torch.Tensor, k0: torch.Tensor, shape: torch.Tensor,
                  offset: torch.Tensor, disks: torch.Tensor, h: float, window: int,
                  drill_length: float, num_preserve: int, damage: bool = True
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sample a window of slices of n cylinders.

    Args:
        flat: uint8[V] packed labels (``GridBank.flat``).  ordinal: int32[V] preserve ordinals
            (P = sink for other voxels).  record: uint8[N_all * (P + 1)] all damage records, flat.
        rows: int64[n] which record rows these drills own.
        tip_v: float[n, 3] tip in voxel coordinates, plus 0.5 (so floor() rounds).
        fx, fy, fz: float[n, 3] e_x, e_y, e_z in voxels per mm.
        to_b: float[n, 3, 3] voxel offset -> B coordinates in mm (R^T diag(mm per voxel)).
        radius: float[n] d / 2.  k0: int64[n] first slice of the window (multiple of P).
        shape: int64[n, 3] grid shape.  offset: int64[n] start of the grid in ``flat``.
        disks: float[P, C, 2] unit-disk patterns.  h: axial step (mm).  window: W (multiple of P).
        drill_length: L (mm).  num_preserve: P (record row length - 1).
        damage: update the record (False: counts only).
    Returns:
        (nogo, bone, cancellous) int32[n, W] per-slice counts, and new_damage int64[n]: preserve
        voxels newly added to the record.
    """
    n = tip_v.shape[0]
    npat, C = disks.shape[0], disks.shape[1]
    W = window
    B = W // npat
    dev = tip_v.device
    k = k0[:, None] + torch.arange(W, device=dev)[None, :]  # [n, W] slice index
    tau = k.to(tip_v.dtype) * h  # mm behind the tip
    # axis part of every sample, voxel coordinates: tip - tau e_x        [n, W, 3]
    ax = tip_v[:, None, :] - tau[:, :, None] * fx[:, None, :]
    u = radius[:, None, None] * disks[None, :, :, 0]  # [n, P, C] mm along e_y
    v = radius[:, None, None] * disks[None, :, :, 1]
    f = []
    for a in range(3):
        cr = u * fy[:, a, None, None] + v * fz[:, a, None, None]  # [n, P, C] voxels
        s = ax[:, :, a].reshape(n, B, npat, 1) + cr[:, None, :, :]  # [n, B, P, C]
        f.append(torch.floor(s).reshape(n, W, C))
    inside = (f[0] >= 0) & (f[1] >= 0) & (f[2] >= 0)
    inside &= f[0] < shape[:, 0, None, None].to(f[0].dtype)
    inside &= f[1] < shape[:, 1, None, None].to(f[1].dtype)
    inside &= f[2] < shape[:, 2, None, None].to(f[2].dtype)
    ix, iy, iz = (t.to(torch.int64) for t in f)
    lin = (ix * shape[:, 1, None, None] + iy) * shape[:, 2, None, None] + iz + offset[:, None, None]
    lin = torch.where(inside, lin, torch.zeros_like(lin))
    lab = flat[lin]
    lab = torch.where(inside, lab, torch.zeros_like(lab))
    nogo = (lab == NOGO).sum(-1, dtype=torch.int32)
    bone = ((lab == CORTICAL) | (lab == CANCELLOUS)).sum(-1, dtype=torch.int32)
    can = (lab == CANCELLOUS).sum(-1, dtype=torch.int32)
    new_damage = torch.zeros(n, dtype=torch.int64, device=dev)
    if not damage:
        return nogo, bone, can, new_damage

    pres = (lab == PRESERVE) & (k >= 0)[:, :, None]
    # centre of the sample's voxel in B: sample (-tau, r u, r v) + to_b @ (centre - sample) [voxels]
    # centre - sample = floor(s) - (s - 0.5)  per axis
    qx = -tau[:, :, None].expand(n, W, C)
    qy = u[:, None, :, :].expand(n, B, npat, C).reshape(n, W, C)
    qz = v[:, None, :, :].expand(n, B, npat, C).reshape(n, W, C)
    for a in range(3):
        cr = u * fy[:, a, None, None] + v * fz[:, a, None, None]
        s = ax[:, :, a].reshape(n, B, npat, 1) + cr[:, None, :, :]
        d = (f[a].reshape(n, B, npat, C) - s + 0.5).reshape(n, W, C)  # voxel centre - sample, voxels
        qx = qx + to_b[:, 0, a, None, None] * d
        qy = qy + to_b[:, 1, a, None, None] * d
        qz = qz + to_b[:, 2, a, None, None] * d
    r2 = (radius * radius)[:, None, None]
    centre_in = (qx <= 0) & (qx >= -drill_length) & (qy * qy + qz * qz <= r2)
    cand = pres & centre_in
    p1 = num_preserve + 1
    base = (rows * p1)[:, None, None]
    ordv = ordinal[lin].to(torch.int64)
    idx = base + torch.where(cand, ordv, torch.full_like(ordv, num_preserve))
    old = record[idx]
    new = cand & (old == 0)
    sink = base + num_preserve
    idx = torch.where(new, idx, sink).flatten()
    one = torch.ones((), dtype=record.dtype, device=dev)
    record.index_put_((idx,), one.expand(idx.shape[0]), accumulate=True)  # entry = multiplicity m
    m = record[idx].view(n, -1).to(torch.float32)
    newf = new.view(n, -1)
    new_damage = torch.where(newf, 1.0 / m.clamp(min=1.0), torch.zeros_like(m)).sum(-1).round().to(torch.int64)
    record.index_put_((idx,), one.expand(idx.shape[0]))  # store 1 (and junk in the sinks)
    record.index_put_(((rows * p1 + num_preserve),), torch.zeros((), dtype=record.dtype, device=dev).expand(n))
    return nogo, bone, can, new_damage
