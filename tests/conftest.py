"""Shared pytest fixtures. The data factories themselves live in ``tests/factories.py``.

Import helpers with ``from factories import ...`` (never ``from conftest import ...``, which
breaks as soon as another test folder has its own ``conftest.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from factories import BuiltLeaf, write_leaf


@pytest.fixture
def make_leaf(tmp_path: Path) -> Callable[..., BuiltLeaf]:
    """Factory writing tiny leaves into fresh folders under ``tmp_path``."""
    counter = [0]

    def factory(*, name: str = "leaf", **kwargs: Any) -> BuiltLeaf:
        counter[0] += 1
        return write_leaf(tmp_path / f"w{counter[0]}" / name, **kwargs)

    return factory
