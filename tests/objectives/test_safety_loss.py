"""SafetyEnsembleLoss: bootstrap-weighted MSE worked out by hand."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from psp.models.safety import SafetyEnsemble
from psp.objectives import WEIGHTS_KEY, SafetyEnsembleLoss


class _ConstEncoder(nn.Module):
    """A stand-in GridEncoder with feature_dim 1 whose feature is 1 for every sample."""

    feature_dim = 1

    def forward(self, obs):
        return torch.ones(*obs.shape[:-3], 1)


def _ensemble(outputs_mm, scale_mm=10.0):
    """Ensemble whose head k predicts outputs_mm[k] for every input (one linear layer, w=0)."""
    ens = SafetyEnsemble(_ConstEncoder(), num_heads=len(outputs_mm), hidden=[], scale_mm=scale_mm)
    lin = ens.heads[0]
    with torch.no_grad():
        lin.weight.zero_()
        lin.bias.copy_(torch.tensor(outputs_mm).view(-1, 1, 1) / scale_mm)
    return ens


def test_weighted_mse_by_hand():
    ens = _ensemble([2.0, 4.0], scale_mm=10.0)
    target = torch.tensor([[1.0], [3.0], [5.0]])  # mm
    td = TensorDict(observation=torch.zeros(3, 2, 2, 2, dtype=torch.uint8), safe_distance=target,
                    batch_size=[3])
    # head 0 (pred 2): squared errors 1, 1, 9; head 1 (pred 4): 9, 1, 1
    td[WEIGHTS_KEY] = torch.tensor([[1.0, 0.0], [2.0, 1.0], [0.0, 3.0]])
    # head 0: (1*1 + 2*1 + 0*9) / 3 = 1;  head 1: (0*9 + 1*1 + 3*1) / 4 = 1
    # loss = mean(1, 1) / scale^2 = 1 / 100
    out = SafetyEnsembleLoss(ens)(td)
    assert out["loss_safety"].item() == pytest.approx(0.01)
    # unweighted MSE over heads and samples: (1 + 1 + 9 + 9 + 1 + 1) / 6 = 22 / 6
    assert out["mse_mm2"].item() == pytest.approx(22 / 6)
    assert out["mean_mm"].tolist() == [3.0, 3.0, 3.0]
    assert out["std_per_sample_mm"].tolist() == [1.0, 1.0, 1.0]


def test_zero_weight_samples_do_not_train_a_head():
    ens = _ensemble([2.0, 4.0], scale_mm=10.0)
    td = TensorDict(observation=torch.zeros(2, 2, 2, 2, dtype=torch.uint8),
                    safe_distance=torch.tensor([0.0, 100.0]), batch_size=[2])
    td[WEIGHTS_KEY] = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # head 0 sees sample 0 only
    SafetyEnsembleLoss(ens)(td)["loss_safety"].backward()
    g = ens.heads[0].bias.grad.flatten()
    # d/db0 of (pred0 - 0)^2 / 2 heads / 100 with pred0 = 10 b0: 2 * 2 * 10 / 2 / 100 = 0.2 (positive: push down)
    assert g[0].item() == pytest.approx(0.2)
    # head 1 sees only the 100 mm sample: 2 * (4 - 100) * 10 / 2 / 100 = -9.6
    assert g[1].item() == pytest.approx(-9.6)


def test_weights_are_drawn_when_absent_and_differ_per_head():
    ens = _ensemble([0.0] * 5)
    loss = SafetyEnsembleLoss(ens, seed=3)
    w = loss.draw_weights(1000)
    assert w.shape == (1000, 5)
    assert len({tuple(w[:, k].tolist()) for k in range(5)}) == 5
    # same seed, same draws (reproducible bootstrap)
    assert torch.equal(SafetyEnsembleLoss(ens, seed=3).draw_weights(1000), w)
    td = TensorDict(observation=torch.zeros(4, 2, 2, 2, dtype=torch.uint8), safe_distance=torch.ones(4, 1),
                    batch_size=[4])
    assert torch.isfinite(loss(td)["loss_safety"])


def test_expectile_weights_over_and_under_prediction_by_hand():
    """tau = 0.2: an over-prediction's square counts 2(1 - 0.2) = 1.6, an under-prediction's 2 * 0.2
    = 0.4; tau = 0.5 is plain MSE (both 1)."""
    ens = _ensemble([2.0, 4.0], scale_mm=10.0)
    td = TensorDict(observation=torch.zeros(2, 2, 2, 2, dtype=torch.uint8),
                    safe_distance=torch.tensor([1.0, 3.0]), batch_size=[2])
    td[WEIGHTS_KEY] = torch.ones(2, 2)
    # head 0 (pred 2): +1 over sample 0 (1.6 * 1), -1 under sample 1 (0.4 * 1) -> (1.6 + 0.4) / 2 = 1.0
    # head 1 (pred 4): +3 over (1.6 * 9 = 14.4), +1 over (1.6 * 1) -> (14.4 + 1.6) / 2 = 8.0
    # loss = mean(1.0, 8.0) / 100 = 0.045;  MSE: head 0 (1 + 1) / 2 = 1, head 1 (9 + 1) / 2 = 5 -> 0.03
    assert SafetyEnsembleLoss(ens, expectile=0.2)(td)["loss_safety"].item() == pytest.approx(0.045)
    out = SafetyEnsembleLoss(ens, expectile=0.5)(td)
    assert out["loss_safety"].item() == pytest.approx(0.03)
    assert out["mse_mm2"].item() == pytest.approx(3.0)  # the logged MSE stays the plain one
    with pytest.raises(ValueError, match="safety.expectile must lie strictly between 0 and 1"):
        SafetyEnsembleLoss(ens, expectile=1.0)


def test_expectile_below_half_fits_below_the_mean():
    """Targets 0 and 10 mm equally often: MSE fits 5 mm; the 0.2-expectile m solves
    0.2 (10 - m) = 0.8 m, m = 2 mm."""
    torch.manual_seed(0)
    ens = _ensemble([5.0, 5.0], scale_mm=10.0)
    td = TensorDict(observation=torch.zeros(2, 2, 2, 2, dtype=torch.uint8),
                    safe_distance=torch.tensor([0.0, 10.0]), batch_size=[2])
    td[WEIGHTS_KEY] = torch.ones(2, 2)
    loss = SafetyEnsembleLoss(ens, expectile=0.2)
    opt = torch.optim.SGD(ens.parameters(), lr=0.5)
    for _ in range(300):
        opt.zero_grad()
        loss(td)["loss_safety"].backward()
        opt.step()
    assert loss(td)["mean_mm"].tolist() == pytest.approx([2.0, 2.0], abs=1e-3)


def test_quantile_pinball_by_hand():
    """q = 0.2, scale 10 mm: an over-prediction by d costs 2 (1 - 0.2) d = 1.6 d, an under-prediction
    2 * 0.2 d = 0.4 d, divided by the scale (not its square: the loss is linear in mm)."""
    ens = _ensemble([2.0, 4.0], scale_mm=10.0)
    td = TensorDict(observation=torch.zeros(2, 2, 2, 2, dtype=torch.uint8),
                    safe_distance=torch.tensor([1.0, 3.0]), batch_size=[2])
    td[WEIGHTS_KEY] = torch.tensor([[1.0, 1.0], [3.0, 1.0]])
    # head 0 (pred 2, weights 1, 3): over 1 by 1 (1.6), under 3 by 1 (0.4 * 3 = 1.2) -> 2.8 / 4 = 0.7
    # head 1 (pred 4, weights 1, 1): over by 3 (4.8), over by 1 (1.6) -> 6.4 / 2 = 3.2
    # loss = mean(0.7, 3.2) / 10 = 0.195
    out = SafetyEnsembleLoss(ens, quantile=0.2)(td)
    assert out["loss_safety"].item() == pytest.approx(0.195)
    assert out["mse_mm2"].item() == pytest.approx(3.0)  # logging stays the plain MSE
    # q = 0.5 is the mean absolute error: head 0 (1 + 3) / 4 = 1, head 1 (3 + 1) / 2 = 2 -> 1.5 / 10
    assert SafetyEnsembleLoss(ens, quantile=0.5)(td)["loss_safety"].item() == pytest.approx(0.15)
    with pytest.raises(ValueError, match="safety.quantile must lie strictly between 0 and 1"):
        SafetyEnsembleLoss(ens, quantile=0.0)
    with pytest.raises(ValueError, match="both set"):
        SafetyEnsembleLoss(ens, quantile=0.1, expectile=0.1)


def test_quantile_lands_on_the_near_states_where_the_expectile_does_not():
    """One view, l_safe 2 mm in 10 % of the states and 25 mm in 90 %. The 0.05-quantile is 2 mm
    (0.05 < 10 %); the 0.05-expectile m solves 0.05 * 0.9 (25 - m) = 0.95 * 0.1 (m - 2), m = 9.4 mm."""
    ens_q = _ensemble([10.0, 10.0], scale_mm=30.0)
    ens_e = _ensemble([10.0, 10.0], scale_mm=30.0)
    y = torch.tensor([2.0] + [25.0] * 9)
    td = TensorDict(observation=torch.zeros(10, 2, 2, 2, dtype=torch.uint8), safe_distance=y, batch_size=[10])
    td[WEIGHTS_KEY] = torch.ones(10, 2)
    fits = {}
    for name, ens, kw, lr, steps in (("q", ens_q, {"quantile": 0.05}, 0.02, 3000),
                                     ("e", ens_e, {"expectile": 0.05}, 2.0, 2000)):
        loss = SafetyEnsembleLoss(ens, **kw)
        opt = torch.optim.SGD(ens.parameters(), lr=lr)
        for _ in range(steps):
            opt.zero_grad()
            loss(td)["loss_safety"].backward()
            opt.step()
        fits[name] = loss(td)["mean_mm"][0].item()
    m_e = (0.05 * 0.9 * 25 + 0.95 * 0.1 * 2) / (0.05 * 0.9 + 0.95 * 0.1)
    assert m_e == pytest.approx(9.39, abs=0.01)
    assert fits["e"] == pytest.approx(m_e, abs=0.05)
    assert fits["q"] == pytest.approx(2.0, abs=0.1)
