"""psp.evaluation.near_wall: the rates worked out by hand on made-up states, and the drawn states
of an untrained checkpoint (tests/evaluation/helpers.py)."""

import math

import pytest
import torch
from tensordict import TensorDict

from psp.evaluation import evaluator as ev
from psp.evaluation.near_wall import (
    NearWallStates,
    draw_near_wall_states,
    markdown_table,
    score_filter,
)
from psp.models.safety import SafetyFilter
from psp.sim.motion import REGION_CANCELLOUS, REGION_CORTICAL
from tests.evaluation.helpers import make_run

STEPS = [5.0, 4.0, 1.0, 2.0]  # forward step per region (air, soft, cortical, cancellous), mm


def _states(l, m, s, region):
    region = torch.tensor(region)
    td = TensorDict(tip_region=region[:, None], penetration_mm=torch.zeros(len(region), 1), batch_size=[len(region)])
    return NearWallStates(safe_distance=torch.tensor(l), mean=torch.tensor(m), std=torch.tensor(s),
                          step=torch.tensor(STEPS)[region], td=td)


def test_rates_by_hand():
    c, k = REGION_CANCELLOUS, REGION_CORTICAL
    # forward-step rule: stop where m - lambda s < step + 0.5 (cancellous 2.5 mm, cortical 1.5 mm)
    states = _states(
        l=[1.0, 1.5, 0.5, 0.0, 10.0, 10.0, 3.0],
        m=[10.0, 2.0, 1.4, 5.0, 10.0, 2.0, 30.0],
        s=[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        region=[c, c, k, c, c, c, c])
    # state 0: edge (1 < 2), lower bound 9 >= 2.5 passes, and 9 > 1 + 5: a confident miss
    # state 1: edge, 2 < 2.5 stopped;  state 2: edge (0.5 < 1, cortical), 1.4 < 1.5 stopped
    # state 3: already unsafe, 5 >= 2.5 passes;  states 4, 5: clear (10 > 2 + 0.5 + 2), 5 stopped
    # state 6: neither edge nor clear (3 mm, between 2 and 4.5)
    filt = SafetyFilter(lmbda=1.0, margin=0.5, margin_by_region=STEPS)
    row, = score_filter(states, filt)
    assert row["edge_states"] == 3 and row["edge_missed_pct"] == pytest.approx(100 / 3)
    assert row["edge_missed_by_5mm_pct"] == pytest.approx(100 / 3)
    assert row["edge_mean_mm"] == pytest.approx((10.0 + 2.0 + 1.4) / 3)
    assert row["unsafe_states"] == 1 and row["unsafe_missed_pct"] == 100.0
    assert row["clear_states"] == 2 and row["false_alarm_pct"] == 50.0
    near = torch.tensor([9.0, 0.5, 0.9, 5.0, 27.0])  # errors where l < 10
    assert row["rmse_near_mm"] == pytest.approx(float(near.pow(2).mean().sqrt()))
    # lambda 8 also stops state 0 (10 - 8 < 2.5); the filter's own lambda is restored
    low, high = score_filter(states, filt, lmbdas=[0.0, 8.0])
    assert low["edge_missed_pct"] == pytest.approx(100 / 3) and high["edge_missed_pct"] == 0.0
    assert high["edge_missed_by_5mm_pct"] == 0.0 and filt.lmbda == 1.0
    # the paper's constant margin 0: buffer 0, so clear means l > step + 2; nothing is stopped here
    paper, = score_filter(states, SafetyFilter(lmbda=1.0, margin=0.0))
    assert paper["edge_missed_pct"] == 100.0 and paper["false_alarm_pct"] == 0.0 and paper["clear_states"] == 2
    table = markdown_table([{"checkpoint": "x", **row}])
    assert table.splitlines()[2].startswith("| x | forward_step+0.5 | 1 | 3 | 33.3 |")


def test_no_edge_states_gives_nan():
    row, = score_filter(_states([10.0], [10.0], [0.0], [REGION_CANCELLOUS]), SafetyFilter())
    assert row["edge_states"] == 0 and math.isnan(row["edge_missed_pct"]) and math.isnan(row["edge_mean_mm"])


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield ev.load_agent(ev.find_checkpoint(make_run(tmp_path_factory.mktemp("runs") / "individual__Duke__0__x")))
    torch.set_num_threads(n)


def test_drawn_states_of_a_checkpoint(loaded):
    a = draw_near_wall_states(loaded, num_states=60, batch=30, seed=3)
    b = draw_near_wall_states(loaded, num_states=60, batch=30, seed=3)
    n = a.safe_distance.numel()
    assert 0 < n <= 60  # tips out of bone are dropped
    assert torch.equal(a.safe_distance, b.safe_distance) and torch.equal(a.mean, b.mean)  # same seed, same states
    assert (a.td["tip_region"] >= REGION_CORTICAL).all()
    l_max = float(loaded.config.env.get("l_max", 100.0))  # SimConfig default (SPEC 5)
    assert (a.safe_distance >= 0).all() and (a.safe_distance <= l_max).all()
    assert a.mean.shape == a.std.shape == a.step.shape == (n,) and (a.std >= 0).all()
    assert set(a.step.tolist()) <= {1.0, 2.0}  # the preset's cortical and cancellous forward steps
    # 0-20 mm past the GS cancellous entry, on lines up to 3 mm / 0.1 rad off: mostly cancellous bone
    assert (a.td["tip_region"] == REGION_CANCELLOUS).float().mean() > 0.5
    c = draw_near_wall_states(loaded, num_states=60, batch=30, seed=4)
    assert c.safe_distance.numel() != n or not torch.equal(a.safe_distance, c.safe_distance)  # another seed
    row, = score_filter(a, loaded.agent.filter)
    assert row["edge_states"] + row["unsafe_states"] + row["clear_states"] <= n


def test_bad_sizes(loaded):
    with pytest.raises(ValueError, match="num_states and batch"):
        draw_near_wall_states(loaded, num_states=0)
