"""GSPoseStates: the drawn poses keep to their documented ranges, and the returned l_safe and
penetration are the simulator's at those poses (checked by hand on the tilted tube)."""

import pytest
import torch

from psp.envs import DrillEnv
from psp.objectives.pose_states import STATE_KEYS, GSPoseStates
from tests.envs.anatomy import LENGTH, tilted_pedicle

FAST = dict(obs_shape=(8, 8, 4), obs_cell=8.0, horizon=6)


@pytest.fixture(scope="module")
def instances():
    return tilted_pedicle()


def test_on_the_gs_line_worked_by_hand(instances):
    """offset 0, tilt 0, depth 10: the tip is 10 mm past the GS entry (t = 1 on the tube's axis,
    so t = 11), inside the cancellous core (radius 4.5 > the drill's 3.15). Penetration: the core
    starts at t = 1, so 10 mm of it lie behind the tip. l_safe: the tip may go on until its
    cross-section leaves the cortical tube at t = L = 42, i.e. 31 mm (to a slice of 0.9 mm)."""
    env = DrillEnv(instances, num_envs=3, seed=0, **FAST)
    ps = GSPoseStates(env, offset_mm=0.0, tilt_rad=0.0, depth_mm=(10.0, 10.0), seed=1)
    inst, tip, rot = ps.poses()
    gs = instances[0].gs
    want = torch.tensor(gs.entry + 10.0 * gs.direction, dtype=torch.float32)
    assert torch.allclose(tip, want.expand(3, 3), atol=1e-4)
    assert torch.allclose(rot[:, :, 0], torch.tensor(gs.direction, dtype=torch.float32).expand(3, 3), atol=1e-5)
    td = ps.sample()
    assert set(td.keys()) == {"observation", *STATE_KEYS} and td.batch_size == (3,)
    assert (td["tip_region"] == 3).all()
    assert torch.allclose(td["penetration_mm"], torch.full((3, 1), 10.0), atol=1.0)
    assert torch.allclose(td["safe_distance"], torch.full((3, 1), LENGTH - 11.0), atol=1.0)


def test_poses_keep_to_offset_tilt_and_depth(instances):
    env = DrillEnv(instances, num_envs=256, seed=0, **FAST)
    r, theta, (lo, hi) = 3.0, 0.2, (-15.0, 40.0)
    inst, tip, rot = GSPoseStates(env, offset_mm=r, tilt_rad=theta, depth_mm=(lo, hi), seed=2).poses()
    gs = instances[0].gs
    e = torch.tensor(gs.entry, dtype=torch.float32)
    g = torch.tensor(gs.direction, dtype=torch.float32)
    u = rot[:, :, 0]
    # tip - e = o + s u with o perpendicular to g: s = (tip - e).g / (u.g), o = tip - e - s u
    s = ((tip - e) @ g) / (u @ g)
    o = tip - e - s[:, None] * u
    assert (o.norm(dim=1) <= r + 1e-3).all() and o.norm(dim=1).max() > 0.8 * r
    assert (o @ g).abs().max() < 1e-3
    ang = torch.arccos((u @ g).clamp(-1, 1))
    assert (ang <= theta + 1e-4).all() and ang.max() > 0.8 * theta
    assert (s >= lo - 1e-3).all() and (s <= hi + 1e-3).all() and s.max() - s.min() > 0.8 * (hi - lo)
    assert torch.allclose(rot.transpose(1, 2) @ rot, torch.eye(3).expand(256, 3, 3), atol=1e-5)
    assert (inst == 0).all()
    # the same seed draws the same poses
    again = GSPoseStates(env, offset_mm=r, tilt_rad=theta, depth_mm=(lo, hi), seed=2).poses()
    assert torch.equal(again[1], tip)


def test_bad_ranges_and_no_observation(instances):
    env = DrillEnv(instances, num_envs=2, seed=0, **FAST)
    with pytest.raises(ValueError, match="low <= high"):
        GSPoseStates(env, depth_mm=(10.0, -10.0))
    with pytest.raises(ValueError, match="offset_mm >= 0"):
        GSPoseStates(env, offset_mm=-1.0)
    with pytest.raises(ValueError, match=r"depth_mm must be \[low, high\]"):
        GSPoseStates(env, depth_mm=(10.0,))
    with pytest.raises(ValueError, match="needs an env with the observation 'observation' on"):
        GSPoseStates(DrillEnv(instances, num_envs=2, seed=0, observation=False, horizon=6))


def test_only_the_ensembles_grid_is_returned(instances):
    env = DrillEnv(instances, num_envs=2, seed=0, fine_obs_shape=(8, 4, 4), **FAST)
    td = GSPoseStates(env, obs_key="observation_fine").sample()
    assert set(td.keys()) == {"observation_fine", *STATE_KEYS} and td["observation_fine"].shape == (2, 8, 4, 4)
    both = GSPoseStates(env, obs_key=["observation_fine", "observation", "observation_fine"])  # pooled ensembles
    assert both.obs_keys == ("observation_fine", "observation") and both.obs_key == "observation_fine"
    assert set(both.sample().keys()) == {"observation_fine", "observation", *STATE_KEYS}
    with pytest.raises(ValueError, match="observation 'observation_back' on"):
        GSPoseStates(env, obs_key=["observation", "observation_back"])
