"""Reference and predicted trajectories for the evaluation tests (random walks, noise).

Import with ``from evaluation_cases import noisy, trajectory`` (``tests/`` is on ``sys.path``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from openh_kin.episode import Intervals
from openh_kin.trajectory import Trajectory


def trajectory(g: np.random.Generator, key: str, n: int = 90, gap: int | None = None) -> Trajectory:
    t = np.arange(n) / 30.0
    if gap is not None:
        t[gap:] += 0.3
    pos = np.cumsum(0.001 * g.normal(size=(2, n, 3)), axis=1) + np.array([0.0, 0.0, 0.1])
    q = Rotation.from_rotvec(np.cumsum(0.02 * g.normal(size=(2 * n, 3)), 0)).as_quat()
    jaw = 0.5 + 0.5 * np.sin(np.arange(n) / 6.0 + g.uniform(0, 6, (2, 1)))
    return Trajectory(
        key, t, pos, q.reshape(2, n, 4), jaw, Intervals.from_timestamps(t, 30.0).interval_id
    )


def noisy(g: np.random.Generator, tr: Trajectory, scale: float) -> Trajectory:
    n = tr.n_frames
    q = Rotation.from_quat(tr.quat_xyzw.reshape(-1, 4)) * Rotation.from_rotvec(
        scale * g.normal(size=(2 * n, 3))
    )
    return Trajectory(
        tr.key,
        tr.timestamp_s,
        tr.position_m + 0.01 * scale * g.normal(size=tr.position_m.shape),
        q.as_quat().reshape(2, n, 4),
        tr.jaw_rad + scale * g.normal(size=tr.jaw_rad.shape),
        tr.interval_id,
    )


def write_cohort(
    folder: Path, *, name: str = "evaltest", leaf: str = "leafA", manifest: str | None = None
) -> Path:
    """A one-leaf k-fold cohort definition file (3 folds, grouped by episode)."""
    cohort = {
        "name": name,
        "description": "test",
        "policy": "kfold",
        "n_folds": 3,
        "val_every": 5,
        "grouping": "episode",
        "balance": "none",
        "camera_key": None,
        "leaves": [{"path": leaf, "stratum": "s1"}],
        "episode_manifest": manifest,
        "paper": {},
    }
    path = folder / f"{name}.json"
    path.write_text(json.dumps(cohort), encoding="utf-8")
    return path


def gap_fold(
    built: Any, folder: Path, *, gap_episode: int = 2
) -> tuple[Path, Path, str, int, np.ndarray]:
    """Splits of a leaf under an interval manifest, for the frame-index semantics of manifests.

    Every episode keeps frame indices ``[0, 20)`` and ``[40, 60)``. Episode ``gap_episode`` has a
    recording gap after row 30 (its frame index then jumps from 30 to 34), so its retained rows
    are ``0..19`` and ``37..56``, not the rows ``0..19`` and ``40..59`` a row-slicing reading
    keeps.

    Returns:
        ``(root, splits file, key of the gap episode, its test fold, its retained rows)``.
    """
    from openh_kin.splits import make_splits

    keys = [f"leafA/episode_{e.episode_index:06d}" for e in built.episodes]
    manifest = folder / "keep.json"
    manifest.write_text(json.dumps({"episodes": {k: [[0, 20], [40, 60]] for k in keys}}))
    cohort = write_cohort(folder, manifest="keep.json")
    root = built.path.parent
    splits = make_splits(root, cohort, n_folds=3, seed=0)
    path = splits.save(folder / "splits.json")
    key = keys[gap_episode]
    fold = splits.episodes[key].fold
    assert fold is not None
    return root, path, key, fold, np.r_[0:20, 37:57]
