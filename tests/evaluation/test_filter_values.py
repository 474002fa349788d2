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
