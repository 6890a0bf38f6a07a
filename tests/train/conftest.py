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
    """``(root, landmarks.h5, features.h5)`` of a 15-episode main cohort."""
    from openh_kin.features import extract_features
    from openh_kin.perception import run_landmarks
    from openh_kin.splits import make_splits
    from openh_kin.synth import make_cohort

    root = tmp_path_factory.mktemp("stage1")
    make_cohort(
        root,
        "main",
        episodes=15,
        seed=3,
        resolution=(64, 36),
        codec="libx264",
        episode_frames=(8, 14),
        gap_share=0.0,
    )
    make_splits(root, "main").save(root / "splits" / "main.json")
    lm = run_landmarks(root, "main", root / "landmarks.h5", segmenter="gt", progress=False)
    ft = extract_features(
        root, "main", root / "features.h5", backbone="pixels", image_size=(32, 64), progress=False
    )
    return root, lm, ft
