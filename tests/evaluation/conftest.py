"""Fixtures shared by the evaluation tests."""

import pytest
import torch


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
    """A folder for untrained run folders (helpers.make_run), with one torch thread while the module runs."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield tmp_path_factory.mktemp("runs")
    torch.set_num_threads(n)
