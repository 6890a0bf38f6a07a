"""A tiny synthetic cohort with gaps, its stores and a stage-1 visual store (shared by tests)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

TINY: dict[str, Any] = {
    "d_model": 16,
    "n_heads": 2,
    "n_blocks": 1,
    "d_ff": 32,
    "obs_hidden": 16,
    "motion_hidden": 16,
    "refine_channels": 8,
    "refine_motion_hidden": 8,
    "displacement_channels": 8,
    "displacement_motion_hidden": 8,
    "time_frequencies": 2,
    "pair_time_frequencies": 2,
}
"""Model overrides that keep a training step in milliseconds."""


def make_stores(root: Path, **cohort: Any) -> tuple[Path, Path]:
    """A 15-episode main cohort under ``root`` (``cohort``: more ``make_cohort`` arguments),
    its splits, the gt landmark store and the ``pixels`` feature store; ``(landmarks, features)``.
    """
    from openh_kin.features import extract_features
    from openh_kin.perception import run_landmarks
    from openh_kin.splits import make_splits
    from openh_kin.synth import make_cohort

    make_cohort(root, "main", episodes=15, seed=3, resolution=(64, 36), codec="libx264", **cohort)
    make_splits(root, "main").save(root / "splits" / "main.json")
    lm = run_landmarks(root, "main", root / "landmarks.h5", segmenter="gt", progress=False)
    ft = extract_features(
        root, "main", root / "features.h5", backbone="pixels", image_size=(32, 64), progress=False
    )
    return Path(lm), Path(ft)


def make_inputs(root: Path) -> dict[str, Path]:
    """Cohort (15 episodes of 2-3 s at 10 fps, with gaps), splits, stores and visual store."""
    from openh_kin.models.visual import VisualConfig
    from openh_kin.train.stage1 import Stage1Config, train_stage1

    lm, ft = make_stores(root, episode_frames=(20, 30), fps=10.0)
    res = train_stage1(
        root,
        "main",
        1,
        features=ft,
        landmarks=lm,
        out_dir=root / "stage1",
        config=Stage1Config(max_epochs=2, batch_size=64, network=VisualConfig(sigma=0.1)),
        progress=False,
    )
    return {"root": root, "landmarks": lm, "features": ft, "visual": res.store}
