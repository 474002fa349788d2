"""DrillEnv: specs, seeding, partial resets, truncation, bad input, device, collector."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from psp.core.frames import frame_from_direction
from psp.core.instance import GoldStandard, Instance
from psp.envs import FINE_OBS_KEY, INFO_KEYS, PRIVILEGED_KEY, PRIVILEGED_KEYS, DrillEnv
from psp.policies import RandomPolicy
from tests.envs.anatomy import direction, tilted_pedicle

# small observation and short episodes keep every test well under a second of simulation
FAST = dict(obs_shape=(8, 8, 4), obs_cell=8.0, horizon=6)


@pytest.fixture(scope="module")
def instances():
    return tilted_pedicle()


def make(instances, n=3, seed=0, **kw):
    return DrillEnv(instances, num_envs=n, seed=seed, **{**FAST, **kw})


def test_check_env_specs(instances):
    env = make(instances)
    check_env_specs(env, seed=0)


def test_spec_shapes_and_keys(instances):
    env = make(instances, n=4)
    obs = env.observation_spec
    assert obs["observation"].shape == (4, 8, 8, 4) and obs["observation"].dtype == torch.uint8
    assert env.action_spec.shape == (4,) and env.action_spec.space.n == 11
    assert env.reward_spec.shape == (4, 1)
    assert set(env.full_done_spec.keys()) == {"done", "terminated", "truncated"}
    for k in INFO_KEYS:
        assert obs[k].shape == (4, 1), k
    assert set(obs[PRIVILEGED_KEY].keys()) == set(PRIVILEGED_KEYS)
    td = env.reset()
    assert td.batch_size == (4,)
    assert td["observation"].max() <= 2
    # the start is in air above the skin: region 0, nothing cut, safe
    assert (td["tip_region"] == 0).all() and (td["penetration_mm"] == 0).all() and (td["cost"] == 0).all()
    # the GS of an unscaled episode is the instance's own
    gs = instances[0].gs
    assert torch.allclose(td[PRIVILEGED_KEY, "gs_entry"], torch.tensor(gs.entry, dtype=torch.float32).expand(4, 3))
    assert torch.allclose(td[PRIVILEGED_KEY, "gs_direction"],
                          torch.tensor(direction(), dtype=torch.float32).expand(4, 3), atol=1e-5)


def test_fine_view_is_an_observation_key(instances):
    env = make(instances, n=2, fine_obs_shape=(6, 4, 4), fine_obs_cell=2.0)
    check_env_specs(env, seed=0)
    assert env.observation_spec[FINE_OBS_KEY].shape == (2, 6, 4, 4)
    td = env.rollout(3)
    assert td[FINE_OBS_KEY].shape == (2, 3, 6, 4, 4) and td["next", FINE_OBS_KEY].dtype == torch.uint8
    assert FINE_OBS_KEY not in make(instances).observation_spec.keys()  # off by default
    counted = make(instances, n=2, fine_obs_shape=(6, 4, 4), fine_obs_cell=2.0, fine_obs_counts=True)
    check_env_specs(counted, seed=0)
    assert counted.observation_spec[FINE_OBS_KEY].space.high.max() == 255  # 1 + points per cell


def test_observation_off_and_not_privileged(instances):
    env = make(instances, observation=False, privileged=False)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert "observation" not in td.keys() and PRIVILEGED_KEY not in td.keys()


def test_same_seed_same_rollout_and_set_seed(instances):
    def roll(env, seed):
        return env.rollout(8, RandomPolicy(seed=seed), break_when_any_done=False)

    a = roll(make(instances, seed=3), 1)
    b = roll(make(instances, seed=3), 1)
    assert (a == b).all()
    c = roll(make(instances, seed=4), 1)
    assert not torch.equal(a["next", PRIVILEGED_KEY, "tip"], c["next", PRIVILEGED_KEY, "tip"])
    # set_seed re-seeds the env's generator: same episodes as a fresh env with that seed
    env = make(instances, seed=99)
    roll(env, 1)
    env.set_seed(3)
    assert (roll(env, 1) == a).all()


def test_snapshot_and_restore_continue_exactly(instances):
    """A snapshot mid-episode, restored into another env built alike (a resumed run), continues bit for bit:
    the same drills, noise and auto-resets (horizon 6 < 10 steps)."""
    env = make(instances, seed=5)
    td = env.rollout(4, RandomPolicy(seed=0), break_when_any_done=False)[..., -1]["next"]
    snap = env.snapshot()
    want = env.rollout(10, RandomPolicy(seed=1), auto_reset=False, tensordict=td.clone(), break_when_any_done=False)
    other = make(instances, seed=123)
    other.reset()  # the state and generator it had are overwritten
    other.restore(snap)
    got = other.rollout(10, RandomPolicy(seed=1), auto_reset=False, tensordict=td.clone(), break_when_any_done=False)
    assert (got == want).all()
    with pytest.raises(ValueError, match="num_envs=4"):
        make(instances, n=4).restore(snap)


def test_truncation_at_horizon_and_autoreset(instances):
    env = make(instances, horizon=4)
    data = env.rollout(10, RandomPolicy(seed=0), break_when_any_done=False)
    trunc = data["next", "truncated"][..., 0]
    # done exactly at steps 4 and 8 (1-based) for every env; terminated never
    expected = torch.tensor([t in (3, 7) for t in range(10)]).expand(3, 10)
    assert torch.equal(trunc, expected)
    assert torch.equal(data["next", "done"][..., 0], expected)
    assert not data["next", "terminated"].any()
    # after the autoreset the root holds a fresh start: nothing cut, tip in air
    assert (data["penetration_mm"][:, 4] == 0).all() and (data["tip_region"][:, 4] == 0).all()


def test_partial_reset_touches_only_masked_envs(instances):
    env = make(instances, n=4, horizon=50)
    td = env.reset()
    for a in (0, 0, 8):  # forward twice, then a rotation: the poses move
        td["action"] = torch.full((4,), a, dtype=torch.int64)
        td = env.step(td)["next"]
    before = td.clone()
    state_before = env.state.clone()
    mask = torch.tensor([True, False, True, False])
    td["_reset"] = mask[:, None]
    out = env.reset(td)
    keep = ~mask
    for key in ("observation", "cost", "safe_distance", "penetration_mm", "damage_mm", "tip_region", "instance",
                (PRIVILEGED_KEY, "tip"), (PRIVILEGED_KEY, "rot")):
        assert torch.equal(out[key][keep], before[key][keep]), key
    assert torch.equal(env.state.step[keep], state_before.step[keep])
    assert (env.state.step[mask] == 0).all() and (env.state.step[keep] == 3).all()
    assert not torch.equal(out[PRIVILEGED_KEY, "tip"][mask], before[PRIVILEGED_KEY, "tip"][mask])


def test_reset_from_given_pose(instances):
    env = make(instances, n=2, horizon=50)
    d = torch.tensor(direction(), dtype=torch.float32)
    gs = instances[0].gs
    # on the GS axis, 30 mm behind the cancellous entry (y about 9.9: air, above the skin at 12)
    tip = (torch.tensor(gs.entry, dtype=torch.float32) - 30.0 * d).expand(2, 3)
    rot = frame_from_direction(d.expand(2, 3))
    td = env.reset(tip=tip, rot=rot)
    assert torch.allclose(td[PRIVILEGED_KEY, "tip"], tip) and torch.allclose(td[PRIVILEGED_KEY, "rot"], rot)
    assert (td["tip_region"] == 0).all()
    # safe distance along the GS: to the breakthrough past the tube's end, 30 + (L - 1) = 71 mm
    # (the true threshold lies within one axial slice, 0.9 mm, below the reported value)
    assert torch.all((td["safe_distance"] > 70.0 - 1.0) & (td["safe_distance"] < 72.5))


def test_bad_action(instances):
    env = make(instances)
    td = env.reset()
    td["action"] = torch.tensor([0, 11, 2])
    with pytest.raises(ValueError, match=r"0\.\.10.*\[11\]"):
        env.step(td)
    td["action"] = torch.tensor([0, -1, 2])
    with pytest.raises(ValueError, match="0..10"):
        env.step(td)
    td["action"] = torch.tensor([0.0, 1.0, 2.0])
    with pytest.raises(TypeError, match="integer"):
        env.step(td)
    with pytest.raises(ValueError, match="shape"):
        env._check_action(torch.zeros(3, 11, dtype=torch.int64))
    # a pose that became non-finite is caught before it is stepped again
    env._state.tip[2, 1] = math.inf
    td["action"] = torch.tensor([0, 1, 2])
    with pytest.raises(FloatingPointError, match=r"env\(s\) \[2\]"):
        env.step(td)


def test_bad_reset_mask(instances):
    env = make(instances)
    td = env.reset()
    td["_reset"] = torch.ones(3, 1, dtype=torch.int64)
    with pytest.raises(TypeError, match="bool"):
        env.reset(td)
    with pytest.raises(ValueError, match=r"shape \[3, 1\]"):
        env._reset_mask(TensorDict({"_reset": torch.ones(3, 2, dtype=torch.bool)}, batch_size=[3]))


def test_bad_reset_pose(instances):
    env = make(instances, n=2)
    env.reset()
    tip = torch.zeros(2, 3)
    tip[1, 0] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        env.reset(tip=tip)
    with pytest.raises(ValueError, match="rotation"):
        env.reset(rot=2.0 * torch.eye(3).expand(2, 3, 3))
    with pytest.raises(ValueError, match="shape"):
        env.reset(tip=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="instance"):
        env.reset(instance=torch.tensor([0, 5]))
    with pytest.raises(TypeError, match="unknown reset"):
        env.reset(pose=tip)


def test_zero_diameter_and_empty_instances():
    inst = tilted_pedicle()[0]
    gs = inst.gs
    bad = Instance(inst.human, inst.level, inst.side, inst.grid, inst.midline_x,
                   GoldStandard(gs.entry, gs.exit, gs.direction, gs.pw_mm, 0.0, gs.ideal_penetration_mm,
                                gs.ideal_damage_mm, gs.transverse_deg, gs.sagittal_deg))
    with pytest.raises(ValueError, match="tube/L3/left.*d_mm=0.0"):
        DrillEnv([bad], num_envs=2)
    with pytest.raises(ValueError, match="at least one Instance"):
        DrillEnv([], num_envs=2)
    with pytest.raises(ValueError, match="num_envs"):
        DrillEnv([inst], num_envs=0)


def test_step_before_reset(instances):
    env = make(instances)
    td = TensorDict({"action": torch.zeros(3, dtype=torch.int64)}, batch_size=[3])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(td)


def test_validate_off_skips_checks(instances):
    env = make(instances, validate=False)
    td = env.reset()
    td["action"] = torch.zeros(3, dtype=torch.int64)
    env.step(td)  # valid actions run the same way
    assert not env.validate


def test_device_argument(instances):
    env = make(instances, device="cpu")
    assert env.device == torch.device("cpu")
    td = env.rand_step(env.reset())
    assert all(v.device == torch.device("cpu") for v in td.values(True, True))
    assert env.to("cpu") is env
    if torch.cuda.is_available():  # pragma: no cover - exercised on a GPU machine
        genv = make(instances, device="cuda")
        gtd = genv.rollout(3, RandomPolicy(seed=0))
        assert gtd["observation"].device.type == "cuda"
        moved = make(instances).to("cuda")
        assert moved.rollout(3, RandomPolicy(seed=0))["next", "cost"].device.type == "cuda"


def test_sampler_argument_and_scaling(instances):
    from psp.sim import InstanceSampler

    env = make(instances, n=4, sampler=InstanceSampler([1.0], scale_range=(0.9, 1.1)))
    td = env.reset()
    k = env.state.scale
    assert ((k >= 0.9) & (k <= 1.1)).all() and not torch.allclose(k, torch.ones_like(k))
    # the privileged GS follows the scaling about the vertebra centre: entry' - exit' = k * (entry - exit)
    gs = instances[0].gs
    diff = td[PRIVILEGED_KEY, "gs_exit"] - td[PRIVILEGED_KEY, "gs_entry"]
    assert torch.allclose(diff, k * torch.tensor(gs.exit - gs.entry, dtype=torch.float32), atol=1e-4)
    # a callable instances -> sampler (a Hydra partial) is accepted
    env2 = make(instances, sampler=lambda insts: InstanceSampler.from_instances(insts, levels=["L3"]))
    assert env2.sampler.num_instances == 1
    with pytest.raises(TypeError, match="sampler"):
        make(instances, sampler="uniform")


def test_collector_batches_and_root_pairing(instances):
    env = make(instances, n=2, horizon=5)
    collector = Collector(env, RandomPolicy(seed=0), frames_per_batch=16, total_frames=16,
                          auto_register_policy_transforms=False)
    data = next(iter(collector))
    collector.shutdown()
    assert data.batch_size == (2, 8)
    # the root's safe_distance / cost belong to the root's observation: they are the previous
    # step's "next" values unless an episode restarted in between
    done = data["next", "done"][:, :-1, 0]
    for key in ("safe_distance", "cost", "observation"):
        root, nxt = data[key][:, 1:], data["next", key][:, :-1]
        same = (root == nxt).reshape(2, 7, -1).all(-1)
        assert same[~done].all(), key
    assert np.isfinite(data["next", "reward"].numpy()).all()
