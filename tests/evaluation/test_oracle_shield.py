"""The oracle shield in the drilling env, in training and in evaluation: safety=oracle trains (the ensemble
as usual), its rollouts back out exactly where the env's true l_safe is below the margin, and
``psp.evaluate``'s ``safety.source=oracle`` gives any run's policy the shield, its rows named so."""

from __future__ import annotations

import math

import pytest
import torch

from psp.config import typed
from psp.evaluation import evaluator as ev
from psp.evaluation.tables import table2_markdown
from psp.training.trainer import start_trainer
from tests.config.helpers import compose_train
from tests.evaluation.helpers import make_run

ORACLE = " oracle (privileged)"
#: the smoke run cut to one batch of 4 drills x 32 steps (one episode each), one PPO epoch, 4 evaluation episodes
ONE_BATCH = ("+experiment=smoke", "safety=oracle", "safety.margin=99.5", "env.num_envs=4", "algo.total_frames=128",
             "algo.frames_per_batch=128", "algo.minibatch_size=64", "algo.ppo_epochs=1", "checkpoint.every_batches=1",
             "evaluation.episodes=4", "evaluation.num_envs=4", "logger.mode=disabled", "logger.progress_bar=false")


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # the tiny batches run faster on one thread than on contended ones
    yield
    torch.set_num_threads(n)


def test_one_smoke_batch_trains_with_the_oracle_shield_in_the_loop(tmp_path, one_thread, monkeypatch):
    from psp.evaluation.after_training import evaluate_after_training
    from psp.training.metrics import Metrics

    cfg = typed(compose_train(*ONE_BATCH, "safety.filter_during_training=true"))
    trainer = start_trainer(cfg, tmp_path)
    monkeypatch.setattr(trainer, "draw_curves", lambda: None)  # matplotlib's second, not what is tested here
    assert trainer.agent.filter.margin_label == "99.5" + ORACLE
    # in the env: backward exactly where the true l_safe (the env's "safe_distance") is below 99.5 mm (l_max is
    # 100 mm: the drills far from bone pass, those nearer back out)
    with torch.no_grad():
        steps = trainer.env.rollout(6, trainer.agent.policy(True), break_when_any_done=False)
    l_safe = steps["safe_distance"].squeeze(-1)
    near = l_safe < 99.5
    assert torch.equal(steps["filter_intervened"], near) and bool(near.any()) and not bool(near.all())
    assert torch.equal(steps["safety_mean"].squeeze(-1), l_safe)
    before = [p.detach().clone() for p in trainer.agent.ensemble.parameters()]
    last = trainer.run(Metrics(tmp_path, cfg, "run"))
    assert trainer.frames == 128 and math.isfinite(last["safety/loss"])
    # the ensemble trains although the filter does not read it
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.agent.ensemble.parameters(), strict=True))
    assert 0.0 <= last["safety/intervention_rate_pct"] <= 100.0
    # the end-of-training evaluation (eval.json) reports the oracle-filtered policy, named so
    result = evaluate_after_training(cfg, trainer.agent, trainer.protocol, trainer.frames)
    assert result["with_filter"]["margin"] == "99.5" + ORACLE
    assert result["with_filter_true_region"]["margin"] == "true_region" + ORACLE  # the constant rule: no buffer
    assert result["without_filter"]["intervention_rate_pct"] is None


def test_evaluate_gives_any_run_the_oracle_shield_and_names_its_rows(tmp_path, one_thread):
    run = make_run(tmp_path / "run")
    ckpt = ev.find_checkpoint(run)
    own = ev.load_agent(ckpt)
    assert own.agent.filter.source == "ensemble" and own.source == "run"  # the run's own filter: run-time
    loaded = ev.load_agent(ckpt, {"source": "oracle", "margin": 2.0, "lmbda": None})
    assert loaded.agent.filter.margin_label == "2" + ORACLE and loaded.source == "run" + ORACLE
    result = ev.evaluate_agent(loaded, ["Duke"], episodes=4, num_envs=4, seed=7, filter_mode="both")
    # every row says so: the source (what a gather tells rows apart by) and, with the filter, the margin
    assert {(r["source"], r["role"], r["margin"]) for r in result.summary} == {
        ("run" + ORACLE, "without_filter", ""), ("run" + ORACLE, "with_filter", "2" + ORACLE)}
    assert {r["source"] for r in result.episodes} == {"run" + ORACLE} and ORACLE in result.notes[0]
    # Table 2 names the row "<protocol> oracle (privileged)"
    assert "| individual" + ORACLE + " | Duke |" in table2_markdown(result.summary)
    with pytest.raises(ValueError, match=r"safety.source='truth' is refused"):
        ev.load_agent(ckpt, {"source": "truth"})
    with pytest.raises(ValueError, match=r"drop pool=\[...\] or safety.source=oracle"):
        ev.pool_ensembles(loaded, [ev.load_agent(ev.find_checkpoint(make_run(tmp_path / "other", seed=1)))])
