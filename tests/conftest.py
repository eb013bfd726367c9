"""Fixtures shared by the test modules, and the ``integration`` marker's meaning.

``integration`` (registered in pyproject.toml) marks every test that starts OS processes, a
Zenoh router or a long training run, and the heavy ieee123 OPF validations;
``python -m pytest -m "not integration"`` runs the rest.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest


@pytest.fixture
def one_thread() -> Iterator[None]:
    """One torch intra-op thread for the test (``pytestmark = pytest.mark.usefixtures(...)``
    in the torch-heavy modules): on this shared machine one thread is several times faster
    than two contended ones."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
