"""A small synthetic main cohort with its splits, gt landmark store and pixels feature store."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg-cache"))
    monkeypatch.delenv("OPENH_ROOT", raising=False)


@pytest.fixture(scope="session")
def stage1_inputs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """``(root, landmarks.h5, features.h5)`` of a 15-episode main cohort without gaps."""
    from train_fixtures import make_stores

    root = tmp_path_factory.mktemp("stage1")
    lm, ft = make_stores(root, episode_frames=(8, 14), gap_share=0.0)
    return root, lm, ft
