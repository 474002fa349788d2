"""Property tests: the batched simulator against the numpy reference (psp.sim.reference).

Hypothesis draws a seed; the seed draws a slab anatomy (muscle, bone block with a 1-2 mm
cortex, maybe a no-go cylinder inside the bone), drill diameter 4-8 mm, start poses (anywhere,
grazing the no-go, near the far cortex; tilts up to 30 degrees), optional anatomy scaling, and
actions with the same motion noise fed to both. Tolerances and why:

- pose: both apply the same formulas; float32 vs float64 over a few steps: < 1e-3 mm.
- safe / cost: equal wherever the reference's verdict is the same for the tip moved by +-1.1
  voxel and the cylinder's and the tip disk's radii moved by +-1.1 voxel, together and apart
  ("robust"); elsewhere the sample rule (a sample in the voxel) and the
  reference's centre rule (the voxel centre in the cylinder) may legitimately differ, and
  the slow test reports how often.
- penetration: both estimate |V_drill ∩ cancellous| / area; the sim's slices quantise each
  end of a cancellous segment to h / 2, the reference's voxel centres to s / 2, and the
  cross-sections differ by a few percent (C >= 16 samples vs the voxel lattice):
  |b_sim - b_ref| <= 5 % + (h + s).
- damage: the simulator marks a voxel only when its centre is inside the drill (the
  reference's rule), so its set must be a subset of the reference's (no extra voxel); it
  finds a voxel only through a sample falling in it, so it may miss some, mostly at the rim
  and in the layer at the tip (a voxel there is crossed by one or two slices of ~1.4 samples
  per voxel face at 1.25 samples per spacing): 2.5 % of a pose's voxels on average (asserted
  < 4 % over the slow test), up to 11 % for a small set (166 voxels, the drill just inside the
  muscle): per pose <= 15 % + 3 voxels.
- l_safe: the simulator tries translations by whole slices (h) of its slice lattice, whose
  slice 0 lies up to h / 2 ahead of or behind the tip; the reference marches in h / 4:
  |difference| <= 1.5 h, except near a tie, where the sim must lie within 1.5 h of the range
  the reference spans with the radii moved as for the cost.
- observation: identical grids (the reference bins the same noisy points in float64).
"""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.sim.compare import rollout_compare


def check_rows(rows, tally=None):
    for r in rows:
        assert r["pose_err"] < 1e-3, r
        h, s = r["h"], r["spacing"]
        (cs, cr), robust = r["cost"], r["robust"]
        if robust is not None:
            assert bool(cs) == robust, r
        ps, pr = r["pen"]
        assert abs(ps - pr) <= 0.05 * max(ps, pr) + h + s, r
        sv, rv = r["sim_vox"], r["ref_vox"]
        assert not (sv - rv), f"simulator marked voxels the reference does not: {len(sv - rv)}"
        assert len(rv - sv) <= 0.15 * len(rv) + 3, (len(rv - sv), len(rv))
        ls, lr = r["lsafe"]
        tol = 1.5 * h  # whole slices (h) of a lattice whose slice 0 is within h / 2 of the tip
        if abs(ls - lr) > tol:
            lo = min(r["lsafe_bracket"] + (lr,)) - tol
            hi = max(r["lsafe_bracket"] + (lr,)) + tol
            assert lo <= ls <= hi, r
        if "obs_diff" in r:
            assert r["obs_diff"] == 0, r
        if "r_recover" in r and cs == cr:
            assert r["r_recover"][0] == r["r_recover"][1]
        if tally is not None:
            tally["rows"] += 1
            tally["robust"] += robust is not None
            tally["tie_cost_differs"] += robust is None and cs != cr
            tally["lsafe_within_h"] += abs(ls - lr) <= h
            tally["miss"] += len(rv - sv)
            tally["ref_vox"] += len(rv)
            tally["unsafe"] += cr


@settings(max_examples=3, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), scale=st.booleans())
def test_simulator_matches_reference(seed, scale):
    check_rows(rollout_compare(seed, n=2, steps=2, scale=scale))


@pytest.mark.slow
def test_simulator_matches_reference_many():
    """40 worlds x 4 drills x 7 poses; prints the tie and miss rates (pytest -m slow -s)."""
    tally = dict.fromkeys(["rows", "robust", "tie_cost_differs", "lsafe_within_h", "miss", "ref_vox", "unsafe"], 0)
    for seed in range(40):
        check_rows(rollout_compare(seed, n=4, steps=6, scale=seed % 2 == 1), tally)
    n = tally["rows"]
    print(f"\n{n} drill-steps, reference unsafe {tally['unsafe']:.0f}; robust verdicts {tally['robust']} "
          f"({tally['robust'] / n:.1%}), all equal; cost differs at a tie: {tally['tie_cost_differs']} "
          f"({tally['tie_cost_differs'] / n:.1%}); l_safe within one step: {tally['lsafe_within_h'] / n:.1%}; "
          f"damage voxels missed: {tally['miss'] / max(1, tally['ref_vox']):.2%}")
    assert tally["lsafe_within_h"] / n > 0.85
    assert tally["miss"] / max(1, tally["ref_vox"]) < 0.04
