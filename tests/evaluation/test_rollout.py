"""psp.evaluation.rollout: batched, seeded, the same episodes for every policy, chunking."""

import pytest
import torch

from psp.envs import DrillEnv
from psp.evaluation.rollout import chunk_seeds, rollout
from psp.policies import make_policy
from tests.envs.anatomy import tilted_pedicle


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread, set before the module's fixtures run (2 threads on a loaded 2-core machine: ~10x slower)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def env():
    return DrillEnv(tilted_pedicle(), num_envs=4, seed=0, horizon=30, observation=False)


def test_chunk_seeds_are_distinct_and_reproducible():
    a, b = chunk_seeds(7, 5), chunk_seeds(7, 5)
    assert a == b and len(set(a)) == 5 and chunk_seeds(8, 5) != a
    assert all(0 <= s < 2**63 for s in a)


def test_same_seed_same_episodes_for_every_policy(env):
    gs = rollout(env, make_policy("gs_follower", env), episodes=6, seed=3)
    rnd = rollout(env, make_policy("random", seed=1), episodes=6, seed=3)
    # 6 episodes with 4 drills: 2 chunks, the second cut to 2
    assert len(gs) == len(rnd) == 6 and gs.tip_path.shape == (6, 31, 3)
    assert torch.equal(gs.tip_path[:, 0], rnd.tip_path[:, 0])  # same start poses
    assert torch.equal(gs.instance, rnd.instance)
    assert not torch.equal(gs.tip_path[:, -1], rnd.tip_path[:, -1])  # different actions, different ends
    again = rollout(env, make_policy("gs_follower", env), episodes=6, seed=3)
    assert torch.equal(again.tip_path, gs.tip_path) and torch.equal(again.penetration, gs.penetration)
    other = rollout(env, make_policy("gs_follower", env), episodes=6, seed=4)
    assert not torch.equal(other.tip_path[:, 0], gs.tip_path[:, 0])


def test_trajectory_bookkeeping(env):
    tr = rollout(env, make_policy("random", seed=0), episodes=4, seed=0)
    assert torch.equal(tr.safe, tr.cost == 0)  # safe = never unsafe = zero episode cost
    assert (tr.steps == 30).all() and (tr.interventions == 0).all()  # no filter, no interventions
    assert torch.allclose(tr.tip, tr.tip_path[:, -1])
    assert torch.allclose(tr.rot.transpose(1, 2) @ tr.rot, torch.eye(3).expand(4, 3, 3), atol=1e-5)
    assert torch.allclose(tr.gs_direction.norm(dim=-1), torch.ones(4), atol=1e-5)


def test_bad_input(env):
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        rollout(env, make_policy("random"), episodes=0)
    blind = DrillEnv(tilted_pedicle(), num_envs=2, horizon=5, observation=False, privileged=False)
    with pytest.raises(ValueError, match="privileged=True"):
        rollout(blind, make_policy("random"), episodes=2)
