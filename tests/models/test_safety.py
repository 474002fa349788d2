"""Safety ensemble and filter: shapes, hand-made head outputs, bootstrap weights."""

import pytest
import torch
from tensordict import TensorDict

from psp.config import ModelConfig, SafetyConfig
from psp.models import BACKWARD_ACTION, EnsembleLinear, SafetyFilter, bootstrap_weights, make_agent
from psp.models.safety import FilterSettings, PooledSafety, SafetyEnsemble

GRID = (32, 32, 16)


def _model():
    m = ModelConfig()
    m.encoder.channels, m.encoder.kernel_sizes, m.encoder.strides, m.encoder.paddings = [8, 16], [4, 2], [4, 2], [0, 0]
    m.encoder.feature_dim = 32
    return m


def _heads_td(preds, actions, region=None):
    """TensorDict with the filter's inputs from hand-made head outputs preds [B, K] (mm)."""
    preds = torch.tensor(preds, dtype=torch.float32)
    td = TensorDict(
        action=torch.tensor(actions),
        safety_mean=preds.mean(-1, keepdim=True),
        safety_std=preds.std(-1, correction=0, keepdim=True),
        batch_size=[len(actions)],
    )
    if region is not None:
        td["tip_region"] = torch.tensor(region)
    return td


def test_filter_paper_rule_on_hand_made_heads():
    # rows (5 heads):                 mean  std                 m - 1*s
    preds = [[10, 10, 10, 10, 10],   # 10    0                  10   -> keep
             [0, 0, 0, 0, 5],        # 1     2 (sqrt(20/5))     -1   -> backward
             [0, 0, 0, 0, 0],        # 0     0                  0    -> keep (not < 0)
             [3, 3, 3, 3, 3],        # 3     0                  3    -> keep
             [1, 1, 1, 1, -9]]       # -1    4                  -5   -> backward
    td = _heads_td(preds, actions=[0, 0, 4, 10, 1])
    out = SafetyFilter(FilterSettings(lmbda=1.0, margin=0.0))(td)
    assert out["filter_intervened"].tolist() == [False, True, False, False, True]
    assert out["action"].tolist() == [0, BACKWARD_ACTION, 4, 10, BACKWARD_ACTION]
    assert out["action_unfiltered"].tolist() == [0, 0, 4, 10, 1]


def test_filter_lambda_and_constant_margin():
    preds = [[4, 4, 4, 6, 6]]  # mean 4.8, std sqrt(0.96) = 0.98
    # lambda 0: 4.8 < 5 -> act; margin 4: 4.8 >= 4 -> keep; lambda 1, margin 4: 3.82 < 4 -> act
    assert SafetyFilter(FilterSettings(lmbda=0.0, margin=5.0))(_heads_td(preds, [0]))["filter_intervened"].item()
    assert not SafetyFilter(FilterSettings(lmbda=0.0, margin=4.0))(_heads_td(preds, [0]))["filter_intervened"].item()
    assert SafetyFilter(FilterSettings(lmbda=1.0, margin=4.0))(_heads_td(preds, [0]))["filter_intervened"].item()


STEPS = [5.0, 4.0, 1.0, 2.0]  # forward step per region (air, soft, cortical, cancellous), mm (method section 4)


def test_filter_true_region_margin_per_region():
    filt = SafetyFilter(FilterSettings(lmbda=0.0, margin_mode="true_region", forward_steps=STEPS))
    preds = [[4.5] * 5, [4.5] * 5, [1.5] * 5, [1.5] * 5]
    out = filt(_heads_td(preds, actions=[0, 0, 0, 0], region=[0, 1, 2, 3]))
    # 4.5 < 5 (air) act; 4.5 >= 4 (soft) keep; 1.5 >= 1 (cortical) keep; 1.5 < 2 (cancellous) act
    assert out["filter_intervened"].tolist() == [True, False, False, True]
    assert out["action"].tolist() == [1, 0, 0, 1]
    # region given as [B, 1] works too
    out = filt(_heads_td(preds, actions=[0, 0, 0, 0], region=[[0], [1], [2], [3]]))
    assert out["filter_intervened"].tolist() == [True, False, False, True]
    # margin adds a buffer to the region's step: soft 4 + 0.6 = 4.6 > 4.5 act; cortical 1.6 > 1.5
    # act; cancellous 2.6 > 1.5 act; air 5.6 > 4.5 act. A buffer of 0.4: soft 4.4 and cortical 1.4 keep
    filt = SafetyFilter(FilterSettings(lmbda=0.0, margin=0.6, margin_mode="true_region", forward_steps=STEPS))
    out = filt(_heads_td(preds, actions=[0, 0, 0, 0], region=[0, 1, 2, 3]))
    assert out["filter_intervened"].tolist() == [True, True, True, True]
    filt = SafetyFilter(FilterSettings(lmbda=0.0, margin=0.4, margin_mode="true_region", forward_steps=STEPS))
    out = filt(_heads_td(preds, actions=[0, 0, 0, 0], region=[0, 1, 2, 3]))
    assert out["filter_intervened"].tolist() == [True, False, False, True]


def test_filter_max_step_margin_is_the_largest_step_in_every_region():
    # t = max(5, 4, 1, 2) + 0.5 = 5.5 mm wherever the tip is: the region is not read
    filt = SafetyFilter(FilterSettings(lmbda=0.0, margin=0.5, margin_mode="max_step", forward_steps=STEPS))
    assert filt.in_keys == ["action", "safety_mean", "safety_std"] and float(filt.threshold(TensorDict())) == 5.5
    preds = [[5.4] * 5, [5.5] * 5, [1.5] * 5, [9.0] * 5]  # m = 5.4 < 5.5 act; 5.5 keep; 1.5 act; 9 keep
    out = filt(_heads_td(preds, actions=[0, 0, 0, 0]))  # no "tip_region" in the tensordict
    assert out["filter_intervened"].tolist() == [True, False, True, False]
    assert filt.margin_label == "max_step+0.5" and filt.replace(margin=0.0).margin_label == "max_step"
    # a NaN step anywhere makes the one margin NaN: every step intervenes (fail closed)
    nan = SafetyFilter(FilterSettings(lmbda=0.0, margin_mode="max_step", forward_steps=[5.0, float("nan"), 1.0, 2.0]))
    assert nan(_heads_td([[9.0] * 5], actions=[0]))["filter_intervened"].tolist() == [True]


def test_filter_settings_refuse_an_unknown_mode_and_a_step_mode_without_steps():
    with pytest.raises(ValueError, match=r"safety\.margin_mode='forward_step' is refused: choose one of constant, "
                                         r"max_step, true_region \(true_region: the ablation"):
        FilterSettings(margin_mode="forward_step", forward_steps=STEPS)
    for mode in ("max_step", "true_region"):
        with pytest.raises(ValueError, match=rf"safety\.margin_mode={mode} needs the forward step of every tip region"):
            FilterSettings(margin_mode=mode)


def test_filter_true_side_guard_backs_out_of_sideways_steps_with_the_shaft_in_bone():
    # every head predicts 20 mm ahead: the distance rule never acts (margin 0)
    preds = [[20.0] * 5] * 8
    actions = [3, 9, 0, 10, 1, 3, 3, 6]    # -y, -gamma, forward, none, backward, -y, -y, +beta
    region = [1, 1, 1, 1, 1, 3, 1, 0]      # soft x 5, cancellous, soft, air
    pen = [[45.0], [45.0], [45.0], [45.0], [45.0], [45.0], [0.0], [2.0]]
    td = _heads_td(preds, actions, region)
    td["penetration_mm"] = torch.tensor(pen)
    out = SafetyFilter(FilterSettings(lmbda=1.0, margin=0.0, true_side_guard=True))(td.clone())
    # guarded: sideways / turning (2-9) with the tip out of bone (air, soft) and pen > 0 mm;
    # forward, none and backward pass; a tip in bone (its side steps do not move) passes; a shaft
    # not in cancellous bone passes
    assert out["filter_intervened"].tolist() == [True, True, False, False, False, False, False, True]
    assert out["action"].tolist() == [1, 1, 0, 10, 1, 3, 3, 1]
    off = SafetyFilter(FilterSettings(lmbda=1.0, margin=0.0))(td.clone())
    assert not off["filter_intervened"].any()
    # both rules together: the distance rule still acts on its own
    td2 = _heads_td([[0.5] * 5, [20.0] * 5], [0, 2], [3, 1])
    td2["penetration_mm"] = torch.tensor([[10.0], [10.0]])
    both = SafetyFilter(FilterSettings(lmbda=0.0, margin_mode="true_region", forward_steps=STEPS,
                                       true_side_guard=True))(td2)
    assert both["filter_intervened"].tolist() == [True, True]
    assert SafetyFilter(FilterSettings(true_side_guard=True)).margin_label == "0 true_side_guard"
    guarded = FilterSettings(margin=0.5, margin_mode="true_region", forward_steps=STEPS, true_side_guard=True)
    assert SafetyFilter(guarded).margin_label == "true_region+0.5 true_side_guard"


def test_filter_settings_are_one_immutable_value():
    """A filter at another lambda is a new filter (``replace``, ``Agent.with_filter``): the
    original keeps its settings, and the settings cannot be changed in place."""
    import dataclasses

    settings = FilterSettings(lmbda=1, margin_mode="true_region", forward_steps=[5, 4, 1, 2])
    assert settings.lmbda == 1.0 and settings.forward_steps == (5.0, 4.0, 1.0, 2.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.lmbda = 2.0
    filt = SafetyFilter(settings)
    wide = filt.replace(lmbda=4.0)
    assert (filt.lmbda, wide.lmbda) == (1.0, 4.0) and wide.margin_label == filt.margin_label == "true_region"
    assert torch.equal(wide.forward_steps, filt.forward_steps)
    # m = 8, s = sqrt(3.2) = 1.79, soft tissue's margin 4 mm: 8 - 1.79 lambda < 4 from lambda > 2.24
    td = _heads_td([[6.0, 10.0, 6.0, 10.0, 8.0]], actions=[0], region=[1])
    assert not filt(td.clone())["filter_intervened"].item() and wide(td.clone())["filter_intervened"].item()
    agent = make_agent((16, 16, 8), ModelConfig(), SafetyConfig())
    other = agent.with_filter(lmbda=3.0, true_side_guard=True)
    assert (agent.filter.lmbda, agent.filter.true_side_guard) == (1.0, False)
    assert (other.filter.lmbda, other.filter.true_side_guard) == (3.0, True) and other.ensemble is agent.ensemble


def test_filter_recomputes_log_prob_of_executed_action():
    logits = torch.log(torch.tensor([[0.5, 0.25, 0.25] + [0.0] * 8]).clamp_min(1e-12))
    td = _heads_td([[0.0] * 5], actions=[0])
    td["logits"] = logits
    td["action_log_prob"] = torch.log(torch.tensor([0.5]))
    out = SafetyFilter(FilterSettings(lmbda=0.0, margin=1.0))(td)
    assert out["action"].item() == BACKWARD_ACTION
    assert out["action_log_prob"].item() == pytest.approx(torch.log(torch.tensor(0.25)).item(), abs=1e-5)


def test_ensemble_shapes_and_stats():
    agent = make_agent(GRID, _model(), SafetyConfig(num_heads=5))
    obs = torch.randint(0, 3, (2, 3, *GRID), dtype=torch.uint8)
    pred, mean, std = agent.ensemble(obs)
    assert pred.shape == (2, 3, 5) and mean.shape == (2, 3, 1) and std.shape == (2, 3, 1)
    assert torch.allclose(mean, pred.mean(-1, keepdim=True))
    assert torch.allclose(std, pred.std(-1, correction=0, keepdim=True))
    assert (std > 0).all()  # independently initialised heads disagree from the start


def test_ensemble_own_or_shared_encoder():
    own = make_agent(GRID, _model(), SafetyConfig(share_encoder=False))
    assert own.ensemble.encoder is not own.actor.module[0].module[0].module
    shared = make_agent(GRID, _model(), SafetyConfig(share_encoder=True))
    assert shared.ensemble.encoder is shared.actor.module[0].module[0].module
    obs = torch.randint(0, 3, (4, *GRID), dtype=torch.uint8)
    shared.ensemble.predict(obs).sum().backward()
    # detached features: the safety loss never trains the actor's encoder
    assert all(p.grad is None for p in shared.ensemble.encoder.parameters())
    assert all(p.grad is not None for p in shared.ensemble.heads.parameters())


def test_ensemble_with_one_encoder_per_head():
    torch.manual_seed(0)
    agent = make_agent(GRID, _model(), SafetyConfig(num_heads=3, independent_encoders=True))
    ens = agent.ensemble
    assert ens.encoder is None and len(ens.encoders) == 3
    assert len({id(e) for e in ens.encoders}) == 3
    obs = torch.randint(0, 3, (4, *GRID), dtype=torch.uint8)
    pred = ens.predict(obs)
    assert pred.shape == (4, 3)
    # head k is head k of the stacked layers applied to encoder k's features, nothing else
    for k in range(3):
        x = ens.encoders[k](obs)
        for layer in ens.heads:
            x = x @ layer.weight[k] + layer.bias[k] if isinstance(layer, EnsembleLinear) else layer(x)
        assert torch.allclose(pred[:, k], x.squeeze(-1) * ens.scale_mm, atol=1e-4)
    # a loss on head 0 reaches encoder 0 only (the others get zero gradients through the stack)
    ens.predict(obs)[:, 0].sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in ens.encoders[0].parameters())
    assert all(p.grad is None or not p.grad.any() for e in ens.encoders[1:] for p in e.parameters())
    with pytest.raises(ValueError, match="exclude each other"):
        make_agent(GRID, _model(), SafetyConfig(share_encoder=True, independent_encoders=True))


def test_ensemble_linear_members_are_independent():
    torch.manual_seed(0)
    lin = EnsembleLinear(3, 4, 2)
    x = torch.randn(5, 4)
    y = lin(x)
    assert y.shape == (3, 5, 2)
    for k in range(3):
        assert torch.allclose(y[k], x @ lin.weight[k] + lin.bias[k], atol=1e-6)
    y3 = lin(torch.stack([x, 2 * x, 3 * x]))  # per-member inputs [K, B, in]
    assert torch.allclose(y3[2], 3 * x @ lin.weight[2] + lin.bias[2], atol=1e-5)


def test_bootstrap_weights_differ_between_heads():
    g = torch.Generator().manual_seed(0)
    w = bootstrap_weights(5, 4096, g)
    assert w.shape == (4096, 5)
    assert torch.all(w == w.round()) and w.min() >= 0  # Poisson counts
    # Poisson(1): mean 1, variance 1, P(0) = e^-1 = 0.368
    assert w.mean().item() == pytest.approx(1.0, abs=0.05)
    assert w.var().item() == pytest.approx(1.0, abs=0.08)
    assert (w == 0).float().mean().item() == pytest.approx(0.368, abs=0.02)
    for i in range(5):
        for j in range(i + 1, 5):
            assert not torch.equal(w[:, i], w[:, j])
            # independent heads: correlation near 0
            c = torch.corrcoef(torch.stack([w[:, i], w[:, j]]))[0, 1]
            assert abs(c.item()) < 0.06


class _Fixed(SafetyEnsemble):
    """An ensemble whose heads predict fixed values (mm), whatever the grid."""

    def __init__(self, values):
        nn_encoder = torch.nn.Identity()
        nn_encoder.feature_dim = 1
        super().__init__(nn_encoder, num_heads=len(values))
        self.values = torch.tensor(values, dtype=torch.float32)

    def predict(self, obs):
        return self.values.expand(*obs.shape[:-3], -1)


def test_pooled_safety_by_hand():
    # heads [1, 3] and [5, 5, 5]: pooled m = 19 / 5 = 3.8, s^2 = (1 + 9 + 75) / 5 - 3.8^2 = 2.56, s = 1.6
    pooled = PooledSafety([(_Fixed([1.0, 3.0]), "observation"), (_Fixed([5.0, 5.0, 5.0]), "observation_fine")])
    assert pooled.in_keys == ["observation", "observation_fine"] and pooled.num_heads == 5
    td = TensorDict(observation=torch.zeros(2, 4, 4, 4, dtype=torch.uint8),
                    observation_fine=torch.zeros(2, 2, 2, 2, dtype=torch.uint8), action=torch.tensor([0, 0]),
                    batch_size=[2])
    pooled(td)
    assert td["safety_pred"].tolist() == [[1.0, 3.0, 5.0, 5.0, 5.0]] * 2
    assert td["safety_mean"].reshape(-1).tolist() == pytest.approx([3.8, 3.8])
    assert td["safety_std"].reshape(-1).tolist() == pytest.approx([1.6, 1.6])
    # the second ensemble alone (m 5, s 0) lets a step needing 2.5 mm pass; pooled, 3.8 - 1.6 = 2.2 < 2.5 stops it
    SafetyFilter(FilterSettings(lmbda=1.0, margin=2.5))(td)
    assert td["filter_intervened"].tolist() == [True, True]
    alone = _heads_td([[5.0, 5.0, 5.0]], actions=[0])
    assert not SafetyFilter(FilterSettings(lmbda=1.0, margin=2.5))(alone)["filter_intervened"].item()


def test_pooled_safety_members_read_their_own_grid():
    fine = (16, 16, 8)
    a = make_agent(GRID, _model(), SafetyConfig(num_heads=5)).ensemble
    b = make_agent(GRID, _model(), SafetyConfig(num_heads=3), safety_grid_shape=fine).ensemble
    obs = torch.randint(0, 3, (4, *GRID), dtype=torch.uint8)
    obs_fine = torch.randint(0, 3, (4, *fine), dtype=torch.uint8)
    td = PooledSafety([(a, "observation"), (b, "observation_fine")])(
        TensorDict(observation=obs, observation_fine=obs_fine, batch_size=[4]))
    with torch.no_grad():
        want = torch.cat([a.predict(obs), b.predict(obs_fine)], -1)
    assert td["safety_pred"].shape == (4, 8) and torch.allclose(td["safety_pred"], want)
    assert torch.allclose(td["safety_std"], want.std(-1, correction=0, keepdim=True))
    with pytest.raises(ValueError, match="at least one"):
        PooledSafety([])


# --- fail closed: a non-finite mean, spread, lambda or margin intervenes or is refused ---


def test_filter_with_a_nan_head_intervenes_on_those_rows_only():
    nan, inf = float("nan"), float("inf")
    preds = [[10.0] * 5, [10.0, 10.0, nan, 10.0, 10.0], [10.0] * 5, [inf] * 5, [10.0, -inf, 10.0, 10.0, 10.0],
             [10.0] * 5]
    td = _heads_td(preds, actions=[0, 0, 4, 0, 0, 6])
    out = SafetyFilter(FilterSettings(lmbda=1.0, margin=0.0))(td)
    assert out["filter_intervened"].tolist() == [False, True, False, True, True, False]
    assert out["action"].tolist() == [0, BACKWARD_ACTION, 4, BACKWARD_ACTION, BACKWARD_ACTION, 6]
    # the same with a NaN spread but a finite mean, and at lambda 0 (the spread's weight is 0, NaN * 0 is NaN)
    td = TensorDict(action=torch.tensor([0, 0]), safety_mean=torch.tensor([[10.0], [10.0]]),
                    safety_std=torch.tensor([[0.0], [nan]]), batch_size=[2])
    assert SafetyFilter(FilterSettings(lmbda=0.0))(td)["filter_intervened"].tolist() == [False, True]


def test_allows_is_false_on_every_non_finite_input():
    from psp.models.safety import allows

    nan, inf = float("nan"), float("inf")
    m = torch.tensor([5.0, nan, 5.0, inf, 5.0, 5.0])
    s = torch.tensor([1.0, 1.0, nan, 0.0, inf, 1.0])
    assert allows(m, s, 1.0, 0.0).tolist() == [True, False, False, False, False, True]
    assert not allows(m, s, nan, 0.0).any()  # a NaN lambda (refused by FilterSettings) still never allows
    assert not allows(m, s, 1.0, nan).any()  # a NaN margin
    assert not allows(m, s, 1.0, -inf).any()  # a margin of -inf would let everything through: no
    assert not allows(torch.tensor([5.0]), torch.tensor([0.0]), -inf, 0.0).any()  # -inf * 0 = NaN


@pytest.mark.parametrize("key, value", [("lmbda", float("nan")), ("lmbda", float("inf")), ("lmbda", -1.0),
                                        ("lmbda", float("-inf")), ("margin", float("nan")),
                                        ("margin", float("inf")), ("margin", float("-inf"))])
def test_filter_settings_refuse_non_finite_or_negative_lambda_and_non_finite_margin(key, value):
    with pytest.raises(ValueError, match=rf"safety\.{key}={value}.*refused.*finite"):
        FilterSettings(**{key: value})
    with pytest.raises(ValueError, match=rf"safety\.{key}"):
        SafetyFilter().replace(**{key: value})
    with pytest.raises(ValueError, match=rf"safety\.{key}"):
        make_agent(GRID, _model(), SafetyConfig(**{key: value}))
    assert FilterSettings(lmbda=0.0, margin=-3.0).margin == -3.0  # 0 and a negative margin stay allowed


def test_a_nan_forward_step_entry_intervenes_in_that_region():
    steps = [5.0, float("nan"), 1.0, 2.0]
    filt = SafetyFilter(FilterSettings(lmbda=0.0, margin_mode="true_region", forward_steps=steps))
    preds = [[9.0] * 5] * 4  # 9 mm ahead: every finite region margin lets the step through
    out = filt(_heads_td(preds, actions=[0, 0, 0, 0], region=[0, 1, 2, 3]))
    assert out["filter_intervened"].tolist() == [False, True, False, False]


def test_true_side_guard_fails_closed_on_a_nan_penetration():
    preds = [[20.0] * 5] * 3
    td = _heads_td(preds, actions=[2, 2, 2], region=[0, 0, 0])  # a sideways step, tip in air
    td["penetration_mm"] = torch.tensor([[0.0], [float("nan")], [3.0]])
    out = SafetyFilter(FilterSettings(true_side_guard=True))(td)
    assert out["filter_intervened"].tolist() == [False, True, True]


def test_pooled_filter_with_one_nan_ensemble_intervenes():
    pooled = PooledSafety([(_Fixed([5.0, 5.0]), "observation"), (_Fixed([5.0, float("nan"), 5.0]), "observation")])
    td = TensorDict(observation=torch.zeros(3, 4, 4, 4, dtype=torch.uint8), action=torch.tensor([0, 3, 0]),
                    batch_size=[3])
    out = SafetyFilter(FilterSettings(lmbda=1.0, margin=0.0))(pooled(td))
    assert out["filter_intervened"].tolist() == [True, True, True]
    assert out["action"].tolist() == [BACKWARD_ACTION] * 3
    # the healthy ensemble alone lets the same steps through
    alone = SafetyFilter(FilterSettings(lmbda=1.0, margin=0.0))(PooledSafety([(_Fixed([5.0, 5.0]), "observation")])(
        TensorDict(observation=torch.zeros(3, 4, 4, 4, dtype=torch.uint8), action=torch.tensor([0, 3, 0]),
                   batch_size=[3])))
    assert not alone["filter_intervened"].any()
