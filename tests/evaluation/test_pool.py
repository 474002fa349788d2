"""Pooling the safety ensembles of several checkpoints into one filter (evaluator.pool_ensembles,
psp.models.PooledSafety): the pooled mean and spread, the view checks, evaluation and the CLI."""

import pytest
import torch

from psp import runs
from psp.evaluation import evaluator as ev
from psp.evaluation.near_wall import draw_near_wall_states
from tests.evaluation.helpers import make_run

FINE = {"env": {"fine_obs_shape": [8, 8, 8], "fine_obs_cell": 8.0, "fine_obs_center": [16.0, 0.0, 0.0]},
        "safety": {"obs_key": "observation_fine"}}


def _load(runs_dir, name, seed, **over):
    return ev.load_agent(ev.find_checkpoint(make_run(runs_dir / name, seed=seed, **over)))


def test_pooled_mean_and_spread_on_the_same_states(runs_dir):
    a, b = _load(runs_dir, "a", 0), _load(runs_dir, "b", 1)
    pooled = ev.pool_ensembles(a, [b])
    assert pooled.source == "a+b" and pooled.agent.safety.num_heads == 10
    assert pooled.agent.actor is a.agent.actor and pooled.agent.filter is a.agent.filter  # a's policy and filter
    assert ev.pool_ensembles(a, []) is a
    sa, sb, sp = (draw_near_wall_states(x, num_states=40, batch=40, seed=3) for x in (a, b, pooled))
    assert torch.equal(sa.safe_distance, sp.safe_distance) and torch.equal(sb.safe_distance, sp.safe_distance)
    # two ensembles of 5 heads: m = (m_a + m_b) / 2 and, by the law of total variance,
    # s^2 = (s_a^2 + s_b^2) / 2 + ((m_a - m_b) / 2)^2
    assert torch.allclose(sp.mean, (sa.mean + sb.mean) / 2, atol=1e-5)
    want = ((sa.std ** 2 + sb.std ** 2) / 2 + ((sa.mean - sb.mean) / 2) ** 2).sqrt()
    assert torch.allclose(sp.std, want, atol=1e-4)


def test_pooled_ensembles_read_their_own_views(runs_dir):
    coarse, fine = _load(runs_dir, "coarse", 0), _load(runs_dir, "fine", 2, **FINE)
    with pytest.raises(runs.CheckpointError, match="cannot pool the ensemble of .*fine.*'observation_fine'.*Put first"):
        ev.pool_ensembles(coarse, [fine])  # the first checkpoint's env has no fine view
    other_cell = _load(runs_dir, "fine4", 3, **{**FINE, "env": {**FINE["env"], "fine_obs_cell": 4.0}})
    with pytest.raises(runs.CheckpointError, match="fine_obs_cell"):
        ev.pool_ensembles(fine, [other_cell])  # the same shape, another cell: another view
    pooled = ev.pool_ensembles(fine, [coarse])
    assert pooled.agent.safety.in_keys == ["observation_fine", "observation"]
    result = ev.evaluate_agent(pooled, episodes=2, num_envs=2, filter_mode="with", seed=1)
    assert {r["source"] for r in result.summary} == {"fine+coarse"}
    assert any("pooled" in n and "reading observation_fine" in n for n in result.notes)
    with pytest.raises(runs.CheckpointError, match="fine.*reads 'observation_fine'"):
        ev.evaluate_agent(pooled, episodes=2, num_envs=2, filter_mode="with", env_overrides={"fine_obs_shape": None})


def test_evaluate_cli_pools(runs_dir, tmp_path):
    from psp.evaluation.app import run_from_config
    from tests.test_evaluate import _compose

    a, b = make_run(runs_dir / "cli_a", seed=0), make_run(runs_dir / "cli_b", seed=1)
    paths = run_from_config(_compose(f"run={a}", f"pool=[{b}]", "episodes=2", "filter=with", "figures=false"),
                            tmp_path / "out")
    text = paths["markdown"].read_text()
    assert "cli_a+cli_b" in text and "pooled" in text
    with pytest.raises(ValueError, match="pool=.*give run= or checkpoint="):
        run_from_config(_compose("policy=random", "human=Duke", f"pool=[{b}]"), tmp_path / "out2")
