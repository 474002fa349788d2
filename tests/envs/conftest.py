import pytest
import torch


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Small batched sims run 10-30x slower with two intra-op threads on a loaded 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
