"""psp.pipeline.intervals and the select rule: numbers worked out by hand."""

import math

import pytest

from psp.pipeline.intervals import bootstrap_mean, wilson
from psp.pipeline.select import choose


def test_wilson_by_hand():
    # k = 0, n = 10, z = 1.96: centre z^2/2n / (1 + z^2/n) = 0.19208 / 1.38415 = 0.13877, half-width the same:
    # (0, 27.75 %)
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(27.75, abs=0.01)
    # all safe: the upper end is 100 %, the lower one 1 - the k = 0 upper end
    lo, hi = wilson(1200, 1200)
    assert hi == 100.0 and lo == pytest.approx(100.0 - wilson(0, 1200)[1], abs=1e-9)
    assert lo == pytest.approx(99.68, abs=0.01)
    lo, hi = wilson(5, 10)  # symmetric about 50 %
    assert 50.0 - lo == pytest.approx(hi - 50.0)
    with pytest.raises(ValueError, match="successes"):
        wilson(3, 2)


def test_bootstrap_mean_is_reproducible_and_brackets_the_mean():
    x = [1.0, 2.0, 3.0, 4.0, 10.0]
    lo, hi = bootstrap_mean(x, seed=3)
    assert (lo, hi) == bootstrap_mean(x, seed=3)
    assert lo < 4.0 < hi and lo >= 1.0 and hi <= 10.0
    assert bootstrap_mean([5.0, 5.0]) == (5.0, 5.0)
    assert all(math.isnan(v) for v in bootstrap_mean([]))


def test_choose_takes_the_smallest_lambda_that_reaches_the_target():
    rows = [{"lmbda": 0.0, "safe_rate_pct": 97.0}, {"lmbda": 2.0, "safe_rate_pct": 100.0},
            {"lmbda": 4.0, "safe_rate_pct": 100.0}]
    assert choose(rows, 100.0) == (rows[1], True)
    assert choose(rows, 95.0) == (rows[0], True)
    # none reaches it: the safest, the smaller lambda on a tie, and the miss is reported
    assert choose(rows[:1] + [{"lmbda": 1.0, "safe_rate_pct": 98.0}, {"lmbda": 3.0, "safe_rate_pct": 98.0}],
                  100.0) == ({"lmbda": 1.0, "safe_rate_pct": 98.0}, False)
