"""Tiny synthetic cohorts for the perception tests, generated once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic Open-H root with a 3-episode main cohort (24-30 frames per episode)."""
    from openh_kin.synth import make_cohort

    root = tmp_path_factory.mktemp("perception-synth")
    make_cohort(root, "main", episodes=3, seed=3, episode_frames=(24, 30), gap_share=0.0)
    return root


@pytest.fixture(scope="session")
def gt_store(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The main cohort's landmark store from the ``gt`` segmenter with ground-truth depth."""
    from openh_kin.perception import run_landmarks

    out = tmp_path_factory.mktemp("perception-stores") / "gt.h5"
    return run_landmarks(synth_root, "main", out, segmenter="gt", depth="gt", progress=False)
