"""Shared pytest fixtures. The data factories themselves live in ``tests/factories.py``.

Import helpers with ``from factories import ...`` (never ``from conftest import ...``, which
breaks as soon as another test folder has its own ``conftest.py``).

``OPENH_REQUIRE_LEROBOT=1`` (set by ``.ci/lerobot-envs``) makes the lerobot interop runs unable
to pass by skipping: lerobot that cannot be found stops the session at once, and a lerobot test
module (file name containing ``lerobot``) skipped as a whole while ``LeRobotDataset`` cannot be
imported (its ``pytest.importorskip("lerobot...")`` failed) is reported as a collection error.
Skips with lerobot working keep their reason: single cases (the other lerobot version's format,
torchcodec without system FFmpeg) and modules meant for the other version
(``tests/test_convert_lerobot.py`` under lerobot 0.3.3).
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
import sys
from collections.abc import Callable, Generator
from pathlib import Path
from typing import Any

import pytest
from factories import BuiltLeaf, write_leaf

REQUIRE_LEROBOT = os.environ.get("OPENH_REQUIRE_LEROBOT", "") == "1"


def pytest_configure(config: pytest.Config) -> None:
    """With ``OPENH_REQUIRE_LEROBOT=1``, stop at once when lerobot is not installed."""
    if REQUIRE_LEROBOT and importlib.util.find_spec("lerobot") is None:
        raise pytest.UsageError(
            f"OPENH_REQUIRE_LEROBOT=1 but lerobot is not installed in {sys.executable}; run in "
            "a lerobot venv (bash .ci/lerobot-envs, docs/lerobot.md) or unset OPENH_REQUIRE_LEROBOT"
        )


@functools.cache
def _lerobot_import_error() -> str | None:
    """Why ``lerobot.datasets.lerobot_dataset`` does not import here, or None when it does."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # as the lerobot test modules do
    try:
        importlib.import_module("lerobot.datasets.lerobot_dataset")
    except Exception as exc:  # any failure: the point is to report it
        return f"{type(exc).__name__}: {exc}"
    return None


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(
    collector: pytest.Collector,
) -> Generator[None, pytest.CollectReport, pytest.CollectReport]:
    """With ``OPENH_REQUIRE_LEROBOT=1``, a lerobot test module skipped as a whole because
    lerobot does not import is an error."""
    report = yield
    if (
        REQUIRE_LEROBOT
        and report.skipped
        and isinstance(collector, pytest.Module)
        and "lerobot" in collector.path.name
        and (error := _lerobot_import_error()) is not None
    ):
        why = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = (
            f"OPENH_REQUIRE_LEROBOT=1: {collector.path.name} was skipped as a whole ({why}) "
            f"and lerobot.datasets.lerobot_dataset does not import ({error}); it must in this venv"
        )
    return report


@pytest.fixture
def make_leaf(tmp_path: Path) -> Callable[..., BuiltLeaf]:
    """Factory writing tiny leaves into fresh folders under ``tmp_path``."""
    counter = [0]

    def factory(*, name: str = "leaf", **kwargs: Any) -> BuiltLeaf:
        counter[0] += 1
        return write_leaf(tmp_path / f"w{counter[0]}" / name, **kwargs)

    return factory
