"""Motion classes from kinematics: the reference labels of the paper's motion segmentation.

The paper ("Motion segmentation") labels every frame of each arm as idle, open-jaw motion, jaw
closing, closed-jaw motion or jaw opening from recorded kinematics, with thresholds derived from
the fold's training episodes. This module does that labelling and builds the classifier's input
features; it is numpy only (the MS-TCN classifier itself is :mod:`openh_kin.models.mstcn`).
docs/metrics.md states every choice made here.

Conventions:

* Labels are ``int64`` indices into :data:`~openh_kin.episode.MOTION_CLASSES`;
  :data:`~openh_kin.metrics.segment_scores.IGNORE` (``-1``) marks frames without a label.
* Derivatives, label runs and feature sequences never cross a recording gap or a non-finite
  frame: each continuous run of an arm (:func:`~openh_kin.episode.find_runs`) stands alone.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from openh_kin.episode import ARMS, Intervals, find_runs
from openh_kin.errors import ArgumentError, FormatError
from openh_kin.metrics._common import (
    FloatArray,
    IntArray,
    change_labels,
    interval_array,
    run_ids,
)
from openh_kin.metrics.motion import DEFAULT_HYSTERESIS_RAD, jaw_threshold_from_trajectories
from openh_kin.metrics.segment_scores import IGNORE
from openh_kin.trajectory import Trajectory

__all__ = [
    "FEATURE_NAMES",
    "N_FEATURES",
    "MotionThresholds",
    "frame_derivatives",
    "motion_classes",
    "motion_features",
    "smooth_short_runs",
    "trajectory_classes",
]

N_FEATURES = 6
FEATURE_NAMES: tuple[str, ...] = ("vx_m_s", "vy_m_s", "vz_m_s", "speed_m_s", "jaw_rad", "jaw_rad_s")
"""Per-frame classifier inputs of one arm (before normalisation)."""


def frame_derivatives(
    position_m: ArrayLike,
    jaw_rad: ArrayLike,
    timestamp_s: ArrayLike,
    interval_id: ArrayLike | Intervals | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Per-frame velocity ``(T, 3)`` m/s and jaw velocity ``(T,)`` rad/s inside continuous runs.

    Secant differences on the actual timestamps: ``(x_{t+1} - x_{t-1}) / (tau_{t+1} - tau_{t-1})``
    inside a run, one-sided at its ends, 0 for a run of one frame, never across a gap or a
    non-finite frame (a frame is usable when its position, jaw and timestamp are finite).
    Unusable frames get ``nan``.
    """
    p = np.asarray(position_m, dtype=np.float64)
    j = np.asarray(jaw_rad, dtype=np.float64)
    ts = np.asarray(timestamp_s, dtype=np.float64)
    n = ts.shape[0]
    if p.shape != (n, 3) or j.shape != (n,):
        raise FormatError(f"expected position (T,3), jaw (T,), T={n}; got {p.shape}, {j.shape}")
    ids = interval_array(interval_id, n)
    ok = np.all(np.isfinite(p), axis=1) & np.isfinite(j) & np.isfinite(ts)
    run = run_ids(np.zeros(n, dtype=np.int64), ids, ok)
    x = np.concatenate([p, j[:, None]], axis=1)
    idx = np.arange(n)
    has_prev = np.zeros(n, dtype=bool)
    has_next = np.zeros(n, dtype=bool)
    has_prev[1:] = (run[1:] == run[:-1]) & ok[1:]
    has_next[:-1] = has_prev[1:]
    lo = np.where(has_prev, idx - 1, idx)
    hi = np.where(has_next, idx + 1, idx)
    dt = ts[hi] - ts[lo]
    xs = np.where(ok[:, None], x, 0.0)
    num = xs[hi] - xs[lo]
    moving = ok & (hi != lo)
    if np.any(moving & ~(dt > 0)):
        k = int(np.flatnonzero(moving & ~(dt > 0))[0])
        raise FormatError(f"timestamps must increase inside an interval (frame {k}: dt={dt[k]})")
    d = np.zeros_like(x)
    d[moving] = num[moving] / dt[moving, None]
    d[~ok] = np.nan
    return d[:, :3], d[:, 3]


@dataclass(frozen=True)
class MotionThresholds:
    """Training-derived thresholds that define the motion classes and jaw closures.

    Attributes:
        jaw_rad: Open/closed jaw threshold (also the closure threshold), radians.
        speed_idle_m_s: Speed below which a frame without jaw motion is idle, m/s.
        jaw_velocity_rad_s: ``|jaw velocity|`` above which the jaw is closing or opening.
        min_run_frames: Label runs shorter than this are merged into a neighbour (1: off).
        hysteresis_rad: Jaw-closure hysteresis half-width, radians.
        source: How the values were derived (quantiles, frame counts), for the record.
    """

    jaw_rad: float
    speed_idle_m_s: float
    jaw_velocity_rad_s: float
    min_run_frames: int = 3
    hysteresis_rad: float = DEFAULT_HYSTERESIS_RAD
    source: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("jaw_rad", "speed_idle_m_s", "jaw_velocity_rad_s", "hysteresis_rad"):
            if not math.isfinite(getattr(self, name)):
                raise ArgumentError(f"MotionThresholds.{name}={getattr(self, name)} is not finite")
        if self.min_run_frames < 1:
            raise ArgumentError(f"min_run_frames={self.min_run_frames} must be >= 1")

    @classmethod
    def from_training(
        cls,
        trajectories: Sequence[Trajectory],
        *,
        idle_quantile: float = 0.25,
        jaw_velocity_quantile: float = 0.85,
        jaw_low_quantile: float = 0.05,
        jaw_high_quantile: float = 0.95,
        min_speed_m_s: float = 1e-4,
        min_jaw_velocity_rad_s: float = 0.05,
        min_run_frames: int = 3,
        hysteresis_rad: float = DEFAULT_HYSTERESIS_RAD,
    ) -> MotionThresholds:
        """Derive thresholds from recorded training kinematics (both arms, every valid frame).

        * ``jaw_rad``: midpoint of the ``jaw_low_quantile``..``jaw_high_quantile`` jaw range
          of every valid frame with a finite jaw angle
          (:func:`~openh_kin.metrics.jaw_threshold_from_trajectories`; identical to the
          threshold ``openh-kin evaluate --no-segmentation`` uses).
        * speed and jaw-velocity quantiles: every valid frame whose derivatives are finite.
        * ``speed_idle_m_s``: the ``idle_quantile`` of per-frame speed, at least
          ``min_speed_m_s``.
        * ``jaw_velocity_rad_s``: the ``jaw_velocity_quantile`` of ``|jaw velocity|``, at least
          ``min_jaw_velocity_rad_s`` (so a jaw that rarely moves does not turn noise into
          closing and opening).

        Raises:
            FormatError: No usable training frame.
            ArgumentError: A quantile outside ``(0, 1)``.
        """
        for q in (idle_quantile, jaw_velocity_quantile):
            if not 0.0 < q < 1.0:
                raise ArgumentError(f"quantile {q} must be in (0, 1)")
        speeds: list[FloatArray] = []
        jvel: list[FloatArray] = []
        for tr in trajectories:
            for a in range(len(ARMS)):
                pos = np.where(tr.valid[a][:, None], tr.position_m[a], np.nan)
                jaw = np.where(tr.valid[a], tr.jaw_rad[a], np.nan)
                v, w = frame_derivatives(pos, jaw, tr.timestamp_s, tr.interval_id)
                ok = np.isfinite(w)
                speeds.append(np.linalg.norm(v[ok], axis=1))
                jvel.append(np.abs(w[ok]))
        sp = np.concatenate(speeds) if speeds else np.zeros(0)
        if sp.size == 0:
            raise FormatError("no usable training frame to derive motion thresholds from")
        # the same frames as ``openh-kin evaluate --no-segmentation`` uses: every valid frame
        # with a finite jaw angle, whatever its position or timestamp
        jaw_thr = jaw_threshold_from_trajectories(
            trajectories, low_quantile=jaw_low_quantile, high_quantile=jaw_high_quantile
        )
        speed_thr = max(float(np.quantile(sp, idle_quantile)), min_speed_m_s)
        jv_thr = max(
            float(np.quantile(np.concatenate(jvel), jaw_velocity_quantile)), min_jaw_velocity_rad_s
        )
        return cls(
            jaw_rad=jaw_thr,
            speed_idle_m_s=speed_thr,
            jaw_velocity_rad_s=jv_thr,
            min_run_frames=min_run_frames,
            hysteresis_rad=hysteresis_rad,
            source={
                "n_trajectories": len(trajectories),
                "n_frames": int(sp.size),
                "idle_quantile": idle_quantile,
                "jaw_velocity_quantile": jaw_velocity_quantile,
                "jaw_low_quantile": jaw_low_quantile,
                "jaw_high_quantile": jaw_high_quantile,
                "min_speed_m_s": min_speed_m_s,
                "min_jaw_velocity_rad_s": min_jaw_velocity_rad_s,
            },
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        d = asdict(self)
        d["source"] = dict(self.source)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MotionThresholds:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(
                jaw_rad=float(d["jaw_rad"]),
                speed_idle_m_s=float(d["speed_idle_m_s"]),
                jaw_velocity_rad_s=float(d["jaw_velocity_rad_s"]),
                min_run_frames=int(d["min_run_frames"]),
                hysteresis_rad=float(d["hysteresis_rad"]),
                source=dict(d.get("source", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise FormatError(f"bad motion thresholds {dict(d)!r}: {exc}") from exc


def smooth_short_runs(
    labels: ArrayLike, min_run_frames: int, *, interval_id: ArrayLike | Intervals | None = None
) -> IntArray:
    """Merge label runs shorter than ``min_run_frames`` into a neighbouring run.

    Repeatedly takes the shortest short run (the earliest on a tie) that has a neighbour inside
    its interval and relabels it with the longer neighbouring run's label (the left one on a
    tie); a short run alone in its interval stays. :data:`IGNORE` frames and interval
    boundaries separate runs and are never relabelled.

    Returns:
        ``(T,)`` int64 labels.
    """
    lab: IntArray = np.array(labels, dtype=np.int64)
    n = lab.shape[0]
    if min_run_frames <= 1 or n == 0:
        return lab
    ids = interval_array(interval_id, n)
    runs = [
        [s, e, int(lab[s]), int(ids[s])] for s, e in find_runs(change_labels(lab, ids)).tolist()
    ]
    while True:
        best = -1
        for k, (s, e, lb, iv) in enumerate(runs):
            if lb == IGNORE or e - s >= min_run_frames:
                continue
            left = k > 0 and runs[k - 1][3] == iv and runs[k - 1][2] != IGNORE
            right = k + 1 < len(runs) and runs[k + 1][3] == iv and runs[k + 1][2] != IGNORE
            if (left or right) and (best < 0 or e - s < runs[best][1] - runs[best][0]):
                best = k
        if best < 0:
            break
        s, e, _, iv = runs[best]
        left_len = (
            runs[best - 1][1] - runs[best - 1][0]
            if best > 0 and runs[best - 1][3] == iv and runs[best - 1][2] != IGNORE
            else -1
        )
        right_len = (
            runs[best + 1][1] - runs[best + 1][0]
            if best + 1 < len(runs) and runs[best + 1][3] == iv and runs[best + 1][2] != IGNORE
            else -1
        )
        if left_len >= right_len:
            runs[best - 1][1] = e
            del runs[best]
            k = best - 1
        else:
            runs[best + 1][0] = s
            del runs[best]
            k = best
        # merge equal neighbours created by the relabelling
        if k + 1 < len(runs) and runs[k + 1][2] == runs[k][2] and runs[k + 1][3] == runs[k][3]:
            runs[k][1] = runs[k + 1][1]
            del runs[k + 1]
        if k > 0 and runs[k - 1][2] == runs[k][2] and runs[k - 1][3] == runs[k][3]:
            runs[k - 1][1] = runs[k][1]
            del runs[k]
    out = np.empty(n, dtype=np.int64)
    for s, e, lb, _ in runs:
        out[s:e] = lb
    return out


def motion_classes(
    position_m: ArrayLike,
    jaw_rad: ArrayLike,
    timestamp_s: ArrayLike,
    interval_id: ArrayLike | Intervals | None,
    thresholds: MotionThresholds,
) -> IntArray:
    """Per-frame motion class of one arm from its kinematics, ``(T,)`` int64.

    With speed ``v = |velocity|`` and jaw velocity ``w`` from :func:`frame_derivatives` and the
    thresholds of ``thresholds``, in this order of precedence:

    1. ``w < -jaw_velocity_rad_s``: jaw closing; 2. ``w > jaw_velocity_rad_s``: jaw opening;
    3. ``v < speed_idle_m_s``: idle; 4. jaw ``>= jaw_rad``: open-jaw motion;
    5. otherwise closed-jaw motion.

    Then runs shorter than ``min_run_frames`` are merged (:func:`smooth_short_runs`). Frames
    with a non-finite state are :data:`IGNORE`.
    """
    j = np.asarray(jaw_rad, dtype=np.float64)
    v, w = frame_derivatives(position_m, j, timestamp_s, interval_id)
    ok = np.isfinite(w)
    speed = np.linalg.norm(np.where(ok[:, None], v, 0.0), axis=1)
    ws = np.where(ok, w, 0.0)
    th = thresholds
    lab = np.where(
        ws < -th.jaw_velocity_rad_s,
        2,
        np.where(
            ws > th.jaw_velocity_rad_s,
            4,
            np.where(speed < th.speed_idle_m_s, 0, np.where(j >= th.jaw_rad, 1, 3)),
        ),
    ).astype(np.int64)
    lab[~ok] = IGNORE
    return smooth_short_runs(
        lab, th.min_run_frames, interval_id=interval_array(interval_id, lab.shape[0])
    )


def trajectory_classes(trajectory: Trajectory, thresholds: MotionThresholds) -> IntArray:
    """``(A, T)`` motion classes of both arms (invalid frames are :data:`IGNORE`)."""
    out = []
    for a in range(len(ARMS)):
        ok = trajectory.valid[a]
        pos = np.where(ok[:, None], trajectory.position_m[a], np.nan)
        jaw = np.where(ok, trajectory.jaw_rad[a], np.nan)
        out.append(
            motion_classes(pos, jaw, trajectory.timestamp_s, trajectory.interval_id, thresholds)
        )
    return np.stack(out)


def motion_features(trajectory: Trajectory) -> tuple[list[FloatArray], list[tuple[int, int, int]]]:
    """Classifier input sequences of a trajectory: one per continuous run of each arm.

    Features per frame (:data:`FEATURE_NAMES`): velocity (3, m/s), speed (m/s), jaw (rad) and
    jaw velocity (rad/s) from :func:`frame_derivatives`. Runs are split at gaps and at invalid
    or non-finite frames.

    Returns:
        ``(features, where)``: ``features[k]`` is ``(T_k, 6)``; ``where[k] = (arm, start,
        stop)`` its frame range.
    """
    feats: list[FloatArray] = []
    where: list[tuple[int, int, int]] = []
    for a in range(len(ARMS)):
        ok = trajectory.valid[a]
        pos = np.where(ok[:, None], trajectory.position_m[a], np.nan)
        jaw = np.where(ok, trajectory.jaw_rad[a], np.nan)
        v, w = frame_derivatives(pos, jaw, trajectory.timestamp_s, trajectory.interval_id)
        good = np.isfinite(w)
        f = np.concatenate(
            [v, np.linalg.norm(v, axis=1, keepdims=True), jaw[:, None], w[:, None]], axis=1
        )
        for s, e in find_runs(trajectory.interval_id, good).tolist():
            feats.append(f[s:e])
            where.append((a, s, e))
    return feats, where
