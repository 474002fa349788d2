"""psp.training.trainer: checks before any work, and (slow) learning on an easy variant."""

from __future__ import annotations

import pytest
import torch

from psp.config import typed
from psp.training.trainer import start_trainer
from tests.config.helpers import compose_train


@pytest.mark.parametrize("override, key", [("algo.start_align=1.5", "algo.start_align"),
                                           ("algo.stop_frames=0", "algo.stop_frames")])
def test_out_of_range_algo_values_fail_at_start(tmp_path, override, key):
    cfg = typed(compose_train("+experiment=smoke", override))
    with pytest.raises(ValueError, match=key):
        start_trainer(cfg, tmp_path)


def _aligned_start_env(make_env_fn, gs_back_mm: float = 10.0, base_seed: int = 0):
    """Wrap psp.training.trainer.make_env: every reset starts on a GS axis in air, aligned with it.

    Per instance the start point is found by marching from the GS entry backwards along the
    GS direction in 1 mm steps until the label grid says air, then ``gs_back_mm`` further back.
    Each reset draws the instances uniformly from its own generator and passes instance, tip
    and rot to ``DrillEnv.reset`` (the simulator's documented start-pose override).
    """
    import numpy as np

    from psp.core.frames import frame_from_direction
    from psp.core.labels import AIR

    def make(cfg, instances, num_envs=None, seed=0, augment=False):
        env = make_env_fn(cfg, instances, num_envs=num_envs, seed=seed, augment=augment)
        tips, dirs = [], []
        for inst in env.instances:
            d = np.asarray(inst.gs.direction, dtype=np.float64)
            p = np.asarray(inst.gs.entry, dtype=np.float64)
            while inst.grid.label_at(p[None])[0] != AIR:
                p = p - d
            tips.append(p - gs_back_mm * d)
            dirs.append(d)
        tip = torch.tensor(np.stack(tips), dtype=torch.float32)
        rot = frame_from_direction(torch.tensor(np.stack(dirs), dtype=torch.float32))
        n = int(env.batch_size[0])
        g = torch.Generator().manual_seed(base_seed + int(seed))
        plain_reset = env._reset

        def reset(td=None, **kw):
            which = torch.randint(len(env.instances), (n,), generator=g)
            return plain_reset(td, **{"instance": which, "tip": tip[which], "rot": rot[which], **kw})

        env._reset = reset
        return env

    return make


@pytest.mark.slow
def test_learns_to_drill_safely_on_an_easy_variant(tmp_path, monkeypatch):
    """One instance (Duke L3 left), every start on the GS axis in air and aligned with it.

    "Safe penetration" = final penetration of trajectories that were never unsafe (unsafe
    ones count 0). A random policy never reaches bone (0 mm); the exploring initial policy
    reaches bone but drills on through it (unsafe, so about 0 too). After training the agent
    must stop in the bone: well above both.
    """
    from psp.evaluation.after_training import evaluate_after_training, summarize_run
    from psp.evaluation.rollout import rollout
    from psp.policies import make_policy
    from psp.training import trainer as T
    from psp.training.metrics import Metrics

    aligned = _aligned_start_env(T.make_env)
    monkeypatch.setattr(T, "make_env", aligned)
    cfg = typed(compose_train(
        "+experiment=individual", "human=Duke", "anatomy.levels=[L3]", "anatomy.sides=[left]",
        "env.num_envs=32", "env.horizon=100", "env.obs_cell=6.0", "env.obs_center=[20.0,0.0,0.0]",
        "algo.total_frames=98304", "algo.frames_per_batch=2048", "algo.minibatch_size=512",
        "algo.lr=3e-4", "evaluation.episodes=64", "evaluation.num_envs=32", "logger.mode=disabled",
        "logger.progress_bar=false", "checkpoint.every_batches=100",
    ))
    trainer = start_trainer(cfg, tmp_path)
    env = aligned(cfg, trainer.instances, num_envs=32, seed=7, augment=False)

    def summary(policy):
        traj = rollout(env, policy, 32, seed=7, deterministic=False, record_path=False, seed_chunks=False)
        return summarize_run(traj, 32, None, filtered=False)

    random_ = summary(make_policy("random", env))
    initial = summary(trainer.agent.policy(False))
    trainer.run(Metrics(tmp_path, cfg, "easy"))
    final_env = aligned(cfg, trainer.instances, num_envs=32, seed=cfg.episodes.validation.seed, augment=False)
    result = evaluate_after_training(cfg, trainer.agent, trainer.protocol, trainer.frames, env=final_env)
    result = result["without_filter"]
    gs = trainer.instances[0].gs.ideal_penetration_mm
    print(f"safe penetration: random {random_['safe_penetration_mm']:.1f} mm, initial "
          f"{initial['safe_penetration_mm']:.1f} mm, trained {result['safe_penetration_mm']:.1f} mm (GS {gs:.1f})")
    assert random_["penetration_mm"] < 1.0
    assert result["safe_penetration_mm"] > max(0.25 * gs, initial["safe_penetration_mm"] + 10.0)


# --- a non-finite loss or weight stops training; last.pt keeps the last good weights ---

SHORT = ("+experiment=smoke", "algo.total_frames=1536", "checkpoint.every_batches=1", "logger.mode=disabled",
         "logger.progress_bar=false")


def _short_trainer(tmp_path, *overrides):
    from psp.training.metrics import Metrics

    cfg = typed(compose_train(*SHORT, *overrides))
    return start_trainer(cfg, tmp_path), Metrics(tmp_path, cfg, "run")


def _finite_checkpoint(tmp_path) -> int:
    from psp.training.checkpoints import first_nonfinite, load_checkpoint

    state = load_checkpoint(tmp_path)  # refuses non-finite weights itself
    assert first_nonfinite(state["modules"].items()) is None
    return int(state["frames"])


@pytest.mark.parametrize("override, key", [("safety.lmbda=nan", "safety.lmbda"), ("safety.lmbda=inf", "safety.lmbda"),
                                           ("safety.lmbda=-1", "safety.lmbda"), ("safety.margin=nan", "safety.margin"),
                                           ("safety.eval_lmbdas=[1,inf]", r"safety.eval_lmbdas\[1\]")])
def test_non_finite_filter_values_fail_at_start(tmp_path, override, key):
    cfg = typed(compose_train("+experiment=smoke", override))
    with pytest.raises(ValueError, match=rf"{key}=.*refused.*finite"):
        start_trainer(cfg, tmp_path)


def test_a_nan_safety_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path):
    from psp.training.trainer import NonFiniteTrainingError

    trainer, metrics = _short_trainer(tmp_path)
    plain = trainer.safety_loss.forward
    calls = {"n": 0}

    def broken(td):  # the second batch's first safety minibatch returns a NaN loss
        out = plain(td)
        calls["n"] += 1
        if trainer.batches == 1:
            out["loss_safety"] = out["loss_safety"] * float("nan")
        return out

    trainer.safety_loss.forward = broken
    with pytest.raises(NonFiniteTrainingError) as err:
        trainer.run(metrics)
    msg = str(err.value)
    assert "\n" not in msg
    assert "'loss_safety'" in msg and "safety/loss" in msg and "at 1024 frames" in msg and "batch 2" in msg
    assert "last.pt keeps the last good weights" in msg and "safety.lr" in msg
    assert _finite_checkpoint(tmp_path) == 512  # batch 1's checkpoint, not overwritten


def test_a_nan_weight_stops_training_naming_the_parameter(tmp_path):
    from psp.training.trainer import NonFiniteTrainingError

    trainer, metrics = _short_trainer(tmp_path)
    step = trainer.optim.step
    calls = {"n": 0}

    def poisoned_step(*a, **kw):  # PPO's optimiser writes a NaN into the critic's last layer at the
        out = step(*a, **kw)  # first epoch's last minibatch (2 of 256 rows): every loss stays finite
        calls["n"] += 1
        if calls["n"] == 2:
            with torch.no_grad():
                list(trainer.agent.value.parameters())[-1].view(-1)[0] = float("nan")
        return out

    trainer.optim.step = poisoned_step
    with pytest.raises(NonFiniteTrainingError, match=r"parameter 'value\..*' holds NaN or inf at 512 frames "
                                                     r"\(batch 1, PPO epoch 1/2\); no checkpoint was written yet"):
        trainer.run(metrics)
    assert not (tmp_path / "checkpoints" / "last.pt").exists()


def test_diverging_safety_ensemble_stops_training(tmp_path):
    """The issue's case: safety.lr=1e6 without gradient clipping makes the ensemble NaN within a few
    batches; training stops with the key named and never checkpoints the broken ensemble."""
    from psp.training.trainer import NonFiniteTrainingError

    trainer, metrics = _short_trainer(tmp_path, "safety.lr=1e6", "safety.max_grad_norm=1e9")
    with pytest.raises(NonFiniteTrainingError, match=r"training stopped: .*(loss_safety|ensemble\.).*safety\.lr"):
        trainer.run(metrics)
    if (tmp_path / "checkpoints" / "last.pt").exists():
        _finite_checkpoint(tmp_path)
