"""Fixtures of the dataset tests: one small synthetic main cohort (real leaves, gaps, offsets)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from openh_kin.splits import make_splits
from openh_kin.synth import make_cohort

SYNTH = {
    "episodes": 15,
    "resolution": (64, 36),
    "codec": "libx264",
    "episode_frames": (40, 70),
    "gap_share": 0.4,
    "seed": 3,
}
"""The cohort every dataset test reads: 15 episodes over the main cohort's three settings."""


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Statistics caches of a test go under its tmp_path, never under the user's ~/.cache."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg-cache"))
    monkeypatch.delenv("OPENH_ROOT", raising=False)


@pytest.fixture(scope="session")
def synth_main(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A read-only synthetic main cohort with its splits file at ``<root>/splits/main.json``."""
    root = tmp_path_factory.mktemp("synth_main")
    make_cohort(root, "main", **SYNTH)  # type: ignore[arg-type]
    make_splits(root, "main").save(root / "splits" / "main.json")
    return root


@pytest.fixture
def synth_copy(synth_main: Path, tmp_path: Path) -> Path:
    """A private copy of :func:`synth_main` that a test may modify."""
    dst = tmp_path / "root"
    shutil.copytree(synth_main, dst)
    return dst
