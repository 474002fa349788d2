"""The slice lattice (``SimConfig.slice_lattice``): l_safe is exact for moves along the drill axis.

For random slab worlds and poses (anywhere, grazing the no-go, near the far cortex; tilts up to
30 degrees; anatomy scaling; with and without the wall-breach rule; both cylinder kernels) the
simulator's own verdict on the drill translated along e_x must flip exactly at l_safe: safe at
l_safe - eps, unsafe at l_safe + eps (eps = 0.02 mm, well under h / 2 and well above float
rounding of the axial coordinate), and no translation on a 0.3 mm sweep shorter than l_safe may
be unsafe. Without the lattice the sweep finds drills unsafe more than h before l_safe (grazing
contacts), which is why the lattice exists (docs/simulator.md, "Slice lattice").
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from psp.bench.lsafe import first_unsafe_translation
from psp.sim import SimConfig, Simulator, native
from tests.sim.compare import random_poses, random_world

EPS = 0.02


def _translated_costs(sim: Simulator, inst_idx, tip, rot, scale, delta):
    g = torch.Generator().manual_seed(0)
    moved = tip + delta[:, None] * rot[:, :, 0]
    _, out = sim.initial_state(tip.shape[0], g, instance=inst_idx, tip=moved, rot=rot, scale=scale)
    return out["cost"]


def _flip_errors(seed: int, kernel: str, wall: bool, lattice: bool = True, n: int = 256) -> tuple[int, int]:
    """(poses checked, poses whose verdict does not flip at l_safe) for one random world."""
    rng = np.random.default_rng(seed)
    inst, layers, nogo = random_world(rng)
    cfg = SimConfig(observation=False, kernel=kernel, wall_breach=wall, wall_tolerance=1.0, l_max=30.0,
                    slice_lattice=lattice)
    sim = Simulator(inst, cfg)
    tip, rot = random_poses(rng, n, layers, nogo, inst[0].gs.d_mm)
    inst_idx = torch.as_tensor(rng.integers(0, 2, n))
    scale = torch.as_tensor(rng.uniform(0.92, 1.08, (n, 3)), dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    _, out = sim.initial_state(n, g, instance=inst_idx, tip=tip, rot=rot, scale=scale)
    ls, cost = out["safe_distance"], out["cost"]
    # drills currently safe with a finite safe distance, at least 2 eps ahead
    keep = (cost == 0) & (ls > 2 * EPS) & (ls < cfg.l_max - EPS)
    before = _translated_costs(sim, inst_idx, tip, rot, scale, ls - EPS)
    after = _translated_costs(sim, inst_idx, tip, rot, scale, ls + EPS)
    wrong = keep & ((before != 0) | (after != 1))
    return int(keep.sum()), int(wrong.sum())


KERNELS = ["torch"] + (["native"] if native.available() else [])


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("wall", [False, True])
def test_l_safe_is_where_the_translated_drill_turns_unsafe(kernel, wall):
    checked = wrong = 0
    for seed in range(4):
        c, w = _flip_errors(seed, kernel, wall)
        checked, wrong = checked + c, wrong + w
    assert checked > 200  # the worlds and poses give plenty of finite safe distances
    assert wrong == 0


def _first_unsafe_on_a_sweep(seed: int, lattice: bool, n: int = 48, step: float = 0.3):
    """(l_safe, first unsafe translation on a 0.3 mm sweep of 0..30 mm) of the safe drills with l_safe < l_max."""
    rng = np.random.default_rng(seed)
    inst, layers, nogo = random_world(rng)
    sim = Simulator(inst, SimConfig(observation=False, kernel=KERNELS[-1], l_max=30.0, slice_lattice=lattice))
    tip, rot = random_poses(rng, n, layers, nogo, inst[0].gs.d_mm)
    inst_idx = torch.as_tensor(rng.integers(0, 2, n))
    _, out = sim.initial_state(n, torch.Generator().manual_seed(0), instance=inst_idx, tip=tip, rot=rot)
    first = first_unsafe_translation(sim, tip, rot, inst_idx, torch.arange(0.0, 30.0, step))
    keep = (out["cost"] == 0) & (out["safe_distance"] < 30.0)
    return out["safe_distance"][keep], first[keep]


@pytest.mark.parametrize("lattice", [True, False])
def test_no_translation_shorter_than_l_safe_is_unsafe(lattice):
    # With the lattice no swept translation shorter than l_safe is unsafe. Tip-indexed slices
    # (lattice off) promise only a threshold in (l_safe - h, l_safe], and break even that on
    # grazing contacts: the same stretch of the axis is re-sampled at other points after a move,
    # so a one-voxel contact can be missed by l_safe (measured: 7 of 281 drills over 6 worlds
    # unsafe more than h before l_safe, by up to 3.6 mm). That defect is why the lattice exists.
    h = SimConfig().axial_step_ratio  # 1 mm grid
    checked = early = 0
    for seed in range(4):
        ls, first = _first_unsafe_on_a_sweep(seed, lattice)  # about 34 drills a world
        allowed = ls - EPS if lattice else ls - h - EPS
        checked, early = checked + len(ls), early + int((first < allowed).sum())
    assert checked > 100
    if lattice:
        assert early == 0
    else:
        assert early > 0
