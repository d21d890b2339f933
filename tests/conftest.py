"""Fixtures shared by the test modules. pytest finds them here; a module asks for one by name or
with ``pytestmark = pytest.mark.usefixtures(...)``."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread per test process: on the shared 2-core machine, OpenMP threads spinning
    against other processes made the language-model tests 2-3x slower. Behaviour does not depend on it."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
