import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def example_data() -> Path:
    """The real anatomy folder ($PSP_EXAMPLE_DATA); tests using it skip with a reason when unset."""
    root = os.environ.get("PSP_EXAMPLE_DATA")
    if not root:
        pytest.skip("PSP_EXAMPLE_DATA is unset: point it at shared/data to run the real-anatomy tests")
    path = Path(root)
    if not path.is_dir():
        pytest.skip(f"PSP_EXAMPLE_DATA={root} is not a folder")
    return path
