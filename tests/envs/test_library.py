"""Integration with the real instance library: Duke L3 at 1 mm (procedural anatomy + GS planner)."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from psp.envs import PRIVILEGED_KEY, make_env
from psp.policies import make_policy

DUKE_L3 = {"humans": ["Duke"], "levels": ["L3"], "spacing": 1.0}


@pytest.fixture(scope="module")
def duke_l3():
    from psp.anatomy.library import build_instances

    return build_instances(**DUKE_L3)


def run(env, policy, steps):
    data = env.rollout(steps, policy, break_when_any_done=False)
    nxt = data["next"]
    ideal = torch.tensor([i.gs.ideal_penetration_mm for i in env.instances])
    safe = (nxt["cost"][..., 0].amax(dim=1) == 0).float()
    pen = nxt["penetration_mm"][:, -1, 0]
    frac = pen / ideal[nxt["instance"][:, -1, 0]]
    return safe, pen, frac


def test_duke_l3_env_specs_and_gs(duke_l3):
    env = make_env({"horizon": 3, "obs_shape": [16, 16, 8], "obs_cell": 8.0}, duke_l3, num_envs=2, seed=0)
    assert [i.name for i in env.instances] == ["Duke/L3/left", "Duke/L3/right"]
    check_env_specs(env, seed=0)
    td = env.reset()
    for n in range(2):
        gs = env.instances[int(td["instance"][n])].gs
        assert torch.allclose(td[PRIVILEGED_KEY, "gs_exit"][n], torch.tensor(gs.exit, dtype=torch.float32), atol=1e-4)
    # the start is in air above the target pedicle, safe, with room ahead
    assert (td["tip_region"] == 0).all() and (td["cost"] == 0).all() and (td["safe_distance"] > 20).all()


def test_duke_l3_gs_follower_short(duke_l3):
    """4 episodes (a regression guard; the 32-episode check below is marked slow)."""
    env = make_env({"horizon": 200, "observation": False}, duke_l3, num_envs=4, seed=0)
    safe, pen, frac = run(env, make_policy("gs_follower", env), 200)
    assert safe.sum() >= 3, safe
    assert frac.mean() >= 0.9, frac


@pytest.mark.slow
def test_duke_l3_gs_follower_and_random_32_episodes(duke_l3):
    env = make_env({"horizon": 200, "observation": False}, duke_l3, num_envs=32, seed=0)
    safe, pen, frac = run(env, make_policy("gs_follower", env), 200)
    assert safe.mean() >= 0.95, safe
    assert frac.mean() >= 0.95 and frac.min() >= 0.9 and frac.max() <= 1.02, frac
    env.set_seed(0)
    safe_r, pen_r, _ = run(env, make_policy("random", seed=0), 200)
    assert pen_r.mean() < 2.0, pen_r
