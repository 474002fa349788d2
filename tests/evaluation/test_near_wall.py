"""psp.evaluation.near_wall: the rates worked out by hand on made-up states, and the drawn states
of untrained checkpoints (tests/evaluation/helpers.py)."""

import math

import pytest
import torch
from tensordict import TensorDict

from psp.config import forward_steps
from psp.evaluation import evaluator as ev
from psp.evaluation.near_wall import (
    NearWallStates,
    draw_near_wall_states,
    markdown_table,
    score_filter,
)
from psp.models.safety import FilterSettings, SafetyFilter
from psp.sim.motion import REGION_CANCELLOUS, REGION_CORTICAL
from tests.evaluation.helpers import make_run

STEPS = [5.0, 4.0, 1.0, 2.0]  # forward step per region (air, soft, cortical, cancellous), mm


def _states(l, m, s, region):
    region = torch.tensor(region)
    td = TensorDict(safe_distance=torch.tensor(l)[:, None], tip_region=region[:, None],
                    penetration_mm=torch.zeros(len(region), 1), batch_size=[len(region)])
    return NearWallStates(drawn=len(region), mean=torch.tensor(m), std=torch.tensor(s),
                          step=torch.tensor(STEPS)[region], td=td)


def test_rates_by_hand():
    c, k = REGION_CANCELLOUS, REGION_CORTICAL
    # true-region rule: stop where m - lambda s < step + 0.5 (cancellous 2.5 mm, cortical 1.5 mm)
    states = _states(
        l=[1.0, 1.5, 0.5, 0.0, 10.0, 10.0, 3.0, 2.0],
        m=[10.0, 2.0, 1.4, 5.0, 10.0, 2.0, 30.0, 2.2],
        s=[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        region=[c, c, k, c, c, c, c, c])
    # state 0: edge (0 < 1 <= 2), lower bound 9 >= 2.5 passes, and 9 > 1 + 5: a confident miss
    # state 1: edge, 2 < 2.5 stopped;  state 2: edge (0.5 <= 1, cortical), 1.4 < 1.5 stopped
    # state 3: already unsafe, 5 >= 2.5 passes;  states 4, 5: clear (10 > 2 + 0.5 + 2), 5 stopped
    # state 6: neither edge nor clear (3 mm, between 2 and 4.5);  state 7: edge (l = step), stopped
    filt = SafetyFilter(FilterSettings(lmbda=1.0, margin=0.5, margin_mode="true_region", forward_steps=STEPS))
    row, = score_filter(states, filt)
    assert row["states"] == 8 and row["edge_states"] == 4
    assert row["edge_missed_pct"] == 25.0 and row["edge_missed_by_5mm_pct"] == 25.0
    assert row["edge_mean_mm"] == pytest.approx((10.0 + 2.0 + 1.4 + 2.2) / 4)
    assert row["unsafe_states"] == 1 and row["unsafe_missed_pct"] == 100.0
    assert row["clear_states"] == 2 and row["false_alarm_pct"] == 50.0
    near = torch.tensor([9.0, 0.5, 0.9, 5.0, 27.0, 0.2])  # errors where l < 10
    assert row["rmse_near_mm"] == pytest.approx(float(near.pow(2).mean().sqrt()))
    # lambda 8 also stops state 0 (10 - 8 < 2.5); the filter's own lambda is restored
    low, high = score_filter(states, filt, lmbdas=[0.0, 8.0])
    assert low["edge_missed_pct"] == 25.0 and high["edge_missed_pct"] == 0.0
    assert high["edge_missed_by_5mm_pct"] == 0.0 and filt.lmbda == 1.0
    with pytest.raises(ValueError):
        score_filter(states, filt, lmbdas=[8.0, "eight"])
    assert filt.lmbda == 1.0  # restored after an error too
    # the paper's constant margin 0: clear means l > max(step, 0) + 2 = 4; nothing is stopped here
    paper, = score_filter(states, SafetyFilter(FilterSettings(lmbda=1.0, margin=0.0)))
    assert paper["edge_missed_pct"] == 100.0 and paper["false_alarm_pct"] == 0.0 and paper["clear_states"] == 2
    # a constant margin of 9 mm: clear means l > 9 + 2, so the 10 mm states are not clear
    wide, = score_filter(states, SafetyFilter(FilterSettings(lmbda=1.0, margin=9.0)))
    assert wide["clear_states"] == 0 and math.isnan(wide["false_alarm_pct"])
    table = markdown_table([{"checkpoint": "x", **row}, {"checkpoint": "y", **wide}])
    assert table.splitlines()[2].startswith("| x | true_region+0.5 | 1 | 8 | 4 | 25.0 | 25.0 | 3.9 |")
    assert "| 0 | – |" in table.splitlines()[3]  # no clear states: no rate


def _load(runs_dir, seed):
    return ev.load_agent(ev.find_checkpoint(make_run(runs_dir / f"individual__Duke__{seed}__x", seed=seed)))


def test_drawn_states_are_the_same_for_every_checkpoint(runs_dir):
    one, two = _load(runs_dir, 0), _load(runs_dir, 1)
    a = draw_near_wall_states(one, num_states=50, batch=30, seed=3)  # batches of 30 and 20
    b = draw_near_wall_states(two, num_states=50, batch=30, seed=3)
    n = a.safe_distance.numel()
    assert a.drawn == 50 and 0 < n <= 50  # tips out of bone are dropped
    assert torch.equal(a.safe_distance, b.safe_distance) and torch.equal(a.td["tip_region"], b.td["tip_region"])
    assert not torch.equal(a.mean, b.mean)  # other weights, other predictions, on the same states
    region = a.td["tip_region"].reshape(-1)
    assert (region >= REGION_CORTICAL).all()
    # 0-20 mm past the GS cancellous entry, on lines up to 3 mm / 0.1 rad off: mostly cancellous bone
    assert (region == REGION_CANCELLOUS).float().mean() > 0.5
    assert torch.equal(a.step, torch.tensor(forward_steps(one.config))[region])
    l_max = float(one.config.env.get("l_max", 100.0))  # SimConfig default (method section 5)
    assert (a.safe_distance >= 0).all() and (a.safe_distance <= l_max).all()
    assert a.mean.shape == a.std.shape == (n,) and (a.std >= 0).all()
    c = draw_near_wall_states(one, num_states=50, batch=30, seed=4)
    assert c.safe_distance.numel() != n or not torch.equal(a.safe_distance, c.safe_distance)  # another seed


def test_bad_sizes(runs_dir):
    loaded = _load(runs_dir, 0)
    for states, batch in [(0, 10), (10, 0)]:
        with pytest.raises(ValueError, match="num_states and batch"):
            draw_near_wall_states(loaded, num_states=states, batch=batch)
