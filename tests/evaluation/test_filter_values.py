"""psp.evaluate's filter overrides: a non-finite or negative lambda, or a non-finite margin, is refused
before any checkpoint is read, with the key named (the filter fails closed)."""

from __future__ import annotations

import pytest

from psp.evaluation import evaluator as ev
from tests.evaluation.helpers import make_run


@pytest.mark.parametrize("override, key", [("safety.lmbda=nan", r"safety\.lmbda=nan"),
                                           ("safety.lmbda=inf", r"safety\.lmbda=inf"),
                                           ("safety.lmbda=-1", r"safety\.lmbda=-1"),
                                           ("safety.margin=nan", r"safety\.margin=nan"),
                                           ("safety.margin=-inf", r"safety\.margin=-inf"),
                                           ("lambdas=[0,nan]", r"lambdas\[1\]=nan")])
def test_evaluate_refuses_bad_filter_overrides_at_start(tmp_path, override, key):
    from psp.evaluation.app import run_from_config
    from tests.test_evaluate import _compose

    missing = tmp_path / "no_such_run"  # refused before the run folder is even looked at
    with pytest.raises(ValueError, match=rf"{key}.* is refused: the filter needs a finite number"):
        run_from_config(_compose(f"run={missing}", override), tmp_path / "out")
    assert not missing.exists()


def test_load_agent_refuses_a_nan_lambda_override(tmp_path):
    run = make_run(tmp_path / "run")
    with pytest.raises(ValueError, match=r"safety\.lmbda=nan"):
        ev.load_agent(run / "checkpoints" / "last.pt", {"lmbda": float("nan")})
    assert ev.load_agent(run / "checkpoints" / "last.pt", {"lmbda": 0.0}).agent.filter.lmbda == 0.0


def test_load_agent_takes_the_run_time_max_step_margin_and_refuses_an_unknown_mode(tmp_path):
    ckpt = make_run(tmp_path / "run") / "checkpoints" / "last.pt"
    filt = ev.load_agent(ckpt, {"margin_mode": "max_step", "margin": 0.5}).agent.filter
    # the default motion table's forward steps are 5, 4, 1, 2 mm: t = 5 + 0.5 wherever the tip is
    assert filt.margin_label == "max_step+0.5" and float(filt.threshold(None)) == 5.5
    assert filt.in_keys == ["action", "safety_mean", "safety_std"]
    with pytest.raises(ValueError, match=r"safety\.margin_mode='forward_step' is refused: choose one of "
                                         r"constant, max_step, true_region"):
        ev.load_agent(ckpt, {"margin_mode": "forward_step"})


def _old_names(safety: dict) -> dict:
    """A safety section as runs before the renames wrote it: forward_step and side_guard."""
    safety = {k: v for k, v in safety.items() if k != "true_side_guard"}
    return {**safety, "margin_mode": "forward_step", "margin": 0.5, "side_guard": True}


def test_an_old_run_folder_under_the_earlier_filter_names_loads_as_the_true_state_ablation(tmp_path, caplog):
    import logging

    from omegaconf import OmegaConf

    from psp.config import typed
    from psp.training.checkpoints import load_checkpoint, save_checkpoint

    run = make_run(tmp_path / "run")
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    state["config"]["safety"] = _old_names(state["config"]["safety"])
    save_checkpoint(run, "last", state)
    saved = OmegaConf.load(run / "config.yaml")
    saved.safety = _old_names(OmegaConf.to_container(saved.safety))
    (run / "config.yaml").write_text(OmegaConf.to_yaml(saved))
    with caplog.at_level(logging.INFO, logger="psp.config"):
        loaded = ev.load_agent(run / "checkpoints" / "last.pt")
    assert loaded.agent.filter.margin_label == "true_region+0.5 true_side_guard"
    assert loaded.agent.filter.in_keys == ["action", "safety_mean", "safety_std", "tip_region", "penetration_mm"]
    assert "side_guard" not in loaded.config.safety and loaded.config.safety.margin_mode == "true_region"
    notes = [r.getMessage() for r in caplog.records if r.name == "psp.config"]
    assert any("safety.margin_mode=forward_step read as safety.margin_mode=true_region" in n for n in notes)
    assert any("safety.side_guard=True read as safety.true_side_guard" in n for n in notes)
    cfg = typed(OmegaConf.load(run / "config.yaml"))  # the run folder's config.yaml, as resume reads it
    assert (cfg.safety.margin_mode, cfg.safety.true_side_guard) == ("true_region", True)
    saved.safety.true_side_guard = False  # both names: refused, naming both keys
    with pytest.raises(ValueError, match=r"both safety\.side_guard .* and safety\.true_side_guard"):
        typed(saved)
