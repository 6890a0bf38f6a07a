"""Shared helpers of the leaf tests (reader, writer, metadata, statistics)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

VERSIONS = ["v2.1", "v3.0"]
STATE = "observation.state"
CAM = "observation.images.endoscope.left"


def f32(a: np.ndarray) -> np.ndarray:
    """What a float32 column gives back as float64."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def data_file(leaf: Path, episode: int = 0) -> Path:
    return leaf / f"data/chunk-000/episode_{episode:06d}.parquet"


def v3_data_file(leaf: Path) -> Path:
    return leaf / "data/chunk-000/file-000.parquet"
