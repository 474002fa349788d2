"""The oracle shield (safety.source=oracle): the paper's rule m - lmbda * s >= margin allows, with the
simulator's true l_safe as m and 0 as s, so it replaces exactly the actions whose true l_safe is below
the margin (equality allows), and a NaN l_safe intervenes (fails closed)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from psp.config import ModelConfig, SafetyConfig
from psp.models import BACKWARD_ACTION, OracleSafety, make_agent
from psp.models.safety import FilterSettings
from psp.sim.config import MOTION_SCALE

STEPS = [float(row[0]) for row in MOTION_SCALE]  # forward step per tip region: 5, 4, 1, 2 mm
GRID = (16, 16, 8)
NAN = float("nan")


def _agent(**safety):
    return make_agent(GRID, ModelConfig(), SafetyConfig(**safety), margin_by_region=STEPS)


def _step(agent, l_safe: list[float]) -> TensorDict:
    """The filtered policy on len(l_safe) drills with an empty observation and those true l_safe (mm)."""
    n = len(l_safe)
    td = TensorDict(observation=torch.zeros(n, *GRID, dtype=torch.uint8),
                    safe_distance=torch.tensor(l_safe).unsqueeze(-1), batch_size=[n])
    with torch.no_grad():
        return agent.policy(True)(td)


@pytest.mark.parametrize("lmbda", [0.0, 1.0, 4.0])  # the spread is 0: lambda changes nothing
def test_it_replaces_exactly_the_actions_whose_true_l_safe_is_below_the_margin(lmbda):
    # margin 0.5 mm: 0 and 0.49 < 0.5 back out; 0.5 - lmbda * 0 = 0.5 >= 0.5 is allowed (equality allows),
    # 0.51 and 3 pass; NaN fails every comparison: backward
    out = _step(_agent(source="oracle", margin=0.5, lmbda=lmbda), [0.0, 0.49, 0.5, 0.51, 3.0, NAN])
    replaced = [True, True, False, False, False, True]
    assert out["filter_intervened"].tolist() == replaced
    want = torch.where(torch.tensor(replaced), torch.tensor(BACKWARD_ACTION), out["action_unfiltered"])
    assert torch.equal(out["action"], want)
    # what the filter read: m = the true l_safe, s = 0 (the ensemble did not run)
    assert out["safety_mean"].squeeze(-1)[:5].tolist() == pytest.approx([0.0, 0.49, 0.5, 0.51, 3.0])
    assert out["safety_std"].abs().sum() == 0 and "safety_pred" not in out.keys()


def test_with_max_step_the_margin_is_the_largest_step_plus_the_buffer():
    # max(5, 4, 1, 2) + 0.5 = 5.5 mm: 5.4 backs out, 5.5 and 5.6 pass
    out = _step(_agent(source="oracle", margin=0.5, margin_mode="max_step"), [5.4, 5.5, 5.6])
    assert out["filter_intervened"].tolist() == [True, False, False]


def test_it_reads_safe_distance_and_not_the_ensemble():
    agent = _agent(source="oracle", margin=0.5)
    assert "safe_distance" in {k if isinstance(k, str) else tuple(k) for k in agent.policy(True).in_keys}
    with pytest.raises(KeyError, match="safe_distance"):
        agent.policy(True)(TensorDict(observation=torch.zeros(2, *GRID, dtype=torch.uint8), batch_size=[2]))
    with torch.no_grad():  # a broken ensemble: its own filter backs out of everything, the oracle's does not
        for p in agent.ensemble.parameters():
            p.fill_(NAN)
    assert _step(agent, [0.0, 2.0])["filter_intervened"].tolist() == [True, False]
    assert _step(agent.with_filter(source="ensemble"), [0.0, 2.0])["filter_intervened"].tolist() == [True, True]


def test_its_name_says_oracle_privileged_and_variants_keep_it():
    agent = _agent(source="oracle", margin=0.5)
    assert agent.filter.margin_label == "0.5 oracle (privileged)"
    assert agent.with_filter(lmbda=2.0).filter.margin_label == "0.5 oracle (privileged)"
    assert agent.with_filter(margin_mode="max_step").filter.margin_label == "max_step+0.5 oracle (privileged)"
    assert agent.with_filter(source="ensemble").filter.margin_label == "0.5"
    assert _agent().filter.source == "ensemble" and _agent().filter.margin_label == "0"


def test_at_margin_0_it_never_intervenes_the_true_l_safe_is_never_negative():
    # l_safe lies in [0, l_max]: 0 - lmbda * 0 >= 0 everywhere, so the paper's margin 0 lets every step through
    assert _step(_agent(source="oracle"), [0.0, 0.3, 80.0])["filter_intervened"].tolist() == [False] * 3


def test_an_unknown_source_is_refused_naming_the_key():
    with pytest.raises(ValueError, match=r"safety.source='truth' is refused: choose one of ensemble, oracle"):
        FilterSettings(source="truth")


def test_the_oracle_module_is_the_true_l_safe_plus_its_noise():
    td = TensorDict(safe_distance=torch.tensor([[3.0], [0.0], [NAN]]), batch_size=[3])
    exact = OracleSafety(0.0)(td.clone())
    assert exact["safety_mean"][:2].tolist() == [[3.0], [0.0]] and exact["safety_mean"][2].isnan().all()
    assert exact["safety_std"].tolist() == [[0.0], [0.0], [0.0]]
    a, b = OracleSafety(2.0, seed=5)(td.clone()), OracleSafety(2.0, seed=5)(td.clone())
    assert torch.equal(a["safety_mean"][:2], b["safety_mean"][:2]) and a["safety_std"].tolist() == [[2.0]] * 3
    assert not torch.equal(a["safety_mean"][:2], exact["safety_mean"][:2])
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        OracleSafety(NAN)
