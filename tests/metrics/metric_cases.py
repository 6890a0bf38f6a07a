"""Shared trajectories of the metrics tests: random walks of both arms and perturbations.

Imported by basename (``from metric_cases import make_trajectory``): pytest puts this folder on
``sys.path`` for the test modules beside it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from openh_kin import metrics as M
from openh_kin.episode import Intervals


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def random_rigid(g: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return Rotation.random(random_state=int(g.integers(1 << 30))).as_matrix(), g.normal(size=3)


def make_trajectory(
    g: np.random.Generator, key: str, n: int, gaps: tuple[int, ...] = (), fps: float = 30.0
) -> M.Trajectory:
    t = np.arange(n) / fps
    for gap in gaps:
        t[gap:] += 0.5
    ids = Intervals.from_timestamps(t, fps).interval_id
    pos = np.cumsum(0.002 * g.normal(size=(2, n, 3)), axis=1) + np.array([0.0, 0.0, 0.1])
    q = Rotation.from_rotvec(np.cumsum(0.02 * g.normal(size=(2 * n, 3)), axis=0)).as_quat()
    jaw = 0.6 + 0.5 * np.sin(np.arange(n) / 7.0 + g.uniform(0, 6, size=(2, 1)))
    return M.Trajectory(key, t, pos, q.reshape(2, n, 4), jaw, ids)


def perturb(g: np.random.Generator, tr: M.Trajectory) -> M.Trajectory:
    n = tr.n_frames
    q = Rotation.from_quat(tr.quat_xyzw.reshape(-1, 4)) * Rotation.from_rotvec(
        0.05 * g.normal(size=(2 * n, 3))
    )
    return M.Trajectory(
        tr.key,
        tr.timestamp_s,
        tr.position_m + 0.001 * g.normal(size=tr.position_m.shape) + 0.002,
        q.as_quat().reshape(2, n, 4),
        tr.jaw_rad + 0.05 * g.normal(size=tr.jaw_rad.shape),
        tr.interval_id,
    )


def with_nan(tr: M.Trajectory, attr: str, arm: int | slice, frames: slice) -> M.Trajectory:
    vals = {k: getattr(tr, k).copy() for k in ("position_m", "quat_xyzw", "jaw_rad")}
    vals[attr][arm, frames] = np.nan
    return M.Trajectory(
        tr.key, tr.timestamp_s, vals["position_m"], vals["quat_xyzw"], vals["jaw_rad"],
        tr.interval_id,
    )  # fmt: skip
