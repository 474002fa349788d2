import torch

from psp.sim import OUTPUT_KEYS, SimConfig, Simulator
from tests.sim.synthetic import slab_anatomy


def test_reset_and_step_shapes():
    sim = Simulator(slab_anatomy(), SimConfig())
    g = torch.Generator().manual_seed(0)
    state, out = sim.initial_state(5, g)
    assert set(OUTPUT_KEYS) <= set(out)
    for _ in range(3):
        state, out = sim.step(state, torch.zeros(5, dtype=torch.int64), g)
    for k in OUTPUT_KEYS:
        assert out[k].shape == (5,), k
    assert out["observation"].shape == (5, 32, 32, 16) and out["observation"].dtype == torch.uint8
    assert (out["step"] == 3).all()
