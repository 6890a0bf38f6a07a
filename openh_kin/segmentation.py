"""Motion classes from kinematics, the paper's MS-TCN motion segmenter, and its scores.

The paper ("Motion segmentation") labels every frame of each arm as idle, open-jaw motion,
jaw closing, closed-jaw motion or jaw opening from recorded kinematics, trains one two-stage
MS-TCN with residual logit refinement per fold on recorded training kinematics, and applies it
with identical preprocessing, normalisation and decoding to every reconstruction; it reports
temporal mAP over IoU thresholds {0.1, ..., 0.5}. docs/metrics.md states every choice made here.

Conventions:

* Labels are ``int64`` class indices into :data:`MOTION_CLASSES`; :data:`IGNORE` (``-1``)
  marks frames without a label (non-finite or invalid states). A label sequence is one arm of
  one episode.
* A segment is a maximal run of equal labels, half-open ``(label, start, stop)`` in frame
  indices; segments never contain :data:`IGNORE` frames and never cross an interval boundary
  (pass ``interval_id``), so a gap represented as NaN frames or as an interval boundary gives
  the same segments.
* The classifier sees each continuous run of an arm (split at gaps and invalid frames) as its
  own sequence: temporal convolutions never reach across a gap.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import ArrayLike, NDArray
from torch import nn

from openh_kin.episode import ARMS, MOTION_CLASSES, Intervals
from openh_kin.errors import FormatError
from openh_kin.metrics import DEFAULT_HYSTERESIS_RAD, Trajectory, jaw_threshold_from_trajectories

__all__ = [
    "IGNORE",
    "MOTION_CLASSES",
    "MSTCN",
    "DetectionAP",
    "MSTCNConfig",
    "MotionSegmenter",
    "MotionThresholds",
    "SegmentationScores",
    "edit_score",
    "f1_at_overlaps",
    "frame_accuracy",
    "frame_derivatives",
    "motion_classes",
    "motion_features",
    "ms_tcn_loss",
    "segmentation_scores",
    "segments",
    "smooth_short_runs",
    "temporal_map",
    "train_segmenter",
    "training_keys_hash",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


IGNORE = -1
"""Label of a frame without a class (non-finite or invalid state)."""

MAP_THRESHOLDS: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5)
"""Temporal IoU thresholds averaged by the paper's temporal mAP."""

SEGMENTER_SCHEMA = "openh_kin.motion_segmenter"
SEGMENTER_SCHEMA_VERSION = 2
N_FEATURES = 6
FEATURE_NAMES: tuple[str, ...] = ("vx_m_s", "vy_m_s", "vz_m_s", "speed_m_s", "jaw_rad", "jaw_rad_s")
"""Per-frame classifier inputs of one arm (before normalisation)."""


# ---------------------------------------------------------------------------------------------
# per-frame derivatives and motion classes
# ---------------------------------------------------------------------------------------------
def _runs(ok: BoolArray, interval_id: IntArray) -> IntArray:
    """Run id per frame (``-1`` where not ok): maximal ok stretches inside one interval."""
    n = ok.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    start = ok.copy()
    start[1:] &= ~(ok[:-1] & (interval_id[1:] == interval_id[:-1]))
    return np.where(ok, np.cumsum(start) - 1, -1).astype(np.int64)


def _intervals(interval_id: ArrayLike | Intervals | None, n: int) -> IntArray:
    if interval_id is None:
        return np.zeros(n, dtype=np.int64)
    ids = interval_id.interval_id if isinstance(interval_id, Intervals) else np.asarray(interval_id)
    if ids.shape != (n,) or not np.issubdtype(ids.dtype, np.integer):
        raise FormatError(f"interval_id must be ({n},) integers, got {ids.shape} {ids.dtype}")
    return ids.astype(np.int64, copy=False)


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
    ids = _intervals(interval_id, n)
    ok = np.all(np.isfinite(p), axis=1) & np.isfinite(j) & np.isfinite(ts)
    run = _runs(ok, ids)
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
                raise FormatError(f"MotionThresholds.{name}={getattr(self, name)} is not finite")
        if self.min_run_frames < 1:
            raise FormatError(f"min_run_frames={self.min_run_frames} must be >= 1")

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
        """
        for q in (idle_quantile, jaw_velocity_quantile):
            if not 0.0 < q < 1.0:
                raise ValueError(f"quantile {q} must be in (0, 1)")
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
    ids = _intervals(interval_id, n)
    start = np.ones(n, dtype=bool)
    start[1:] = (lab[1:] != lab[:-1]) | (ids[1:] != ids[:-1])
    b = np.flatnonzero(start)
    runs = [[int(s), int(e), int(lab[s]), int(ids[s])] for s, e in zip(b, [*b[1:], n], strict=True)]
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
        lab, th.min_run_frames, interval_id=_intervals(interval_id, lab.shape[0])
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


# ---------------------------------------------------------------------------------------------
# segments and scores
# ---------------------------------------------------------------------------------------------
def segments(
    labels: ArrayLike,
    *,
    interval_id: ArrayLike | Intervals | None = None,
    ignore_label: int = IGNORE,
) -> list[tuple[int, int, int]]:
    """Maximal runs of equal labels as half-open ``(label, start, stop)`` frame ranges.

    Frames labelled ``ignore_label`` belong to no segment; a change of ``interval_id`` ends a
    segment even when the label continues.

    Example:
        ``segments([0, 0, 1, 1, 1, 0])`` is ``[(0, 0, 2), (1, 2, 5), (0, 5, 6)]``.
    """
    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise FormatError(f"labels must be 1-D, got shape {lab.shape}")
    n = lab.shape[0]
    if n == 0:
        return []
    ids = _intervals(interval_id, n)
    start = np.ones(n, dtype=bool)
    start[1:] = (lab[1:] != lab[:-1]) | (ids[1:] != ids[:-1])
    b = np.flatnonzero(start)
    e = np.concatenate([b[1:], [n]])
    return [
        (int(lab[s]), int(s), int(t)) for s, t in zip(b, e, strict=True) if lab[s] != ignore_label
    ]


def _check_sequences(
    preds: Sequence[Any], refs: Sequence[ArrayLike], interval_ids: Sequence[Any] | None
) -> list[Any]:
    if len(preds) != len(refs):
        raise FormatError(f"{len(preds)} predicted sequences for {len(refs)} references")
    if interval_ids is None:
        return [None] * len(refs)
    if len(interval_ids) != len(refs):
        raise FormatError(f"{len(interval_ids)} interval arrays for {len(refs)} references")
    return list(interval_ids)


@dataclass(frozen=True)
class DetectionAP:
    """Temporal detection AP (ActivityNet procedure) of a set of labelled sequences.

    Attributes:
        thresholds: ``(K,)`` temporal IoU thresholds.
        ap: ``(K, C)`` AP per threshold and class in ``[0, 1]``; ``nan`` for a class with no
            reference segment (excluded from the mean, as ActivityNet builds its classes from
            the ground truth).
        n_reference: ``(C,)`` reference segments per class.
        n_predicted: ``(C,)`` predicted segments per class.
    """

    thresholds: tuple[float, ...]
    ap: FloatArray
    n_reference: IntArray
    n_predicted: IntArray

    @property
    def map_per_threshold(self) -> FloatArray:
        """``(K,)`` mean AP over the classes that have reference segments."""
        has = self.n_reference > 0
        if not has.any():
            return np.full(len(self.thresholds), np.nan)
        return np.asarray(self.ap[:, has].mean(axis=1), dtype=np.float64)

    @property
    def mean(self) -> float:
        """Temporal mAP: the mean over thresholds of the class-mean AP, in ``[0, 1]``."""
        m = self.map_per_threshold
        return float(m.mean()) if np.all(np.isfinite(m)) else math.nan


def _segment_iou(start: int, stop: int, starts: IntArray, stops: IntArray) -> FloatArray:
    inter = np.clip(np.minimum(stop, stops) - np.maximum(start, starts), 0, None)
    union = (stop - start) + (stops - starts) - inter
    return np.asarray(inter / union, dtype=np.float64)


def _interpolated_ap(tp: FloatArray, fp: FloatArray, npos: int) -> float:
    """All-point interpolated AP (VOC 2011 / ActivityNet) of ranked tp/fp flags."""
    if tp.size == 0 or npos == 0:
        return 0.0
    ctp = np.cumsum(tp)
    cfp = np.cumsum(fp)
    rec = ctp / npos
    prec = ctp / (ctp + cfp)
    mprec = np.concatenate([[0.0], prec, [0.0]])
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mprec = np.maximum.accumulate(mprec[::-1])[::-1]
    idx = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[idx] - mrec[idx - 1]) * mprec[idx]))


def temporal_map(
    predictions: Sequence[tuple[ArrayLike, ArrayLike]],
    references: Sequence[ArrayLike],
    thresholds: Sequence[float] = MAP_THRESHOLDS,
    *,
    interval_ids: Sequence[ArrayLike | Intervals | None] | None = None,
    n_classes: int = len(MOTION_CLASSES),
) -> DetectionAP:
    """Temporal mAP of predicted segments against reference segments over many sequences.

    Each predicted segment (:func:`segments` of the predicted labels) is scored by the mean
    predicted probability of its class over its frames. Per class, predictions of all sequences
    are ranked by decreasing score (ties keep input order: sequence, then time); each is a true
    positive when, among the reference segments of its sequence and class not yet matched at
    this threshold, the one with the highest IoU (the earliest on a tie) has IoU >= threshold;
    otherwise a false positive. AP is the all-point interpolated area under precision-recall;
    classes without reference segments are excluded; mAP averages classes, then thresholds.

    Args:
        predictions: Per sequence ``(labels (T,), probabilities (T, C))``.
        references: Per sequence reference labels ``(T,)``.
        thresholds: Temporal IoU thresholds.
        interval_ids: Optional per-sequence interval ids; segments end at gaps.
        n_classes: Number of classes ``C``.

    Returns:
        :class:`DetectionAP`.
    """
    ivs = _check_sequences(predictions, references, interval_ids)
    thr = tuple(float(x) for x in thresholds)
    # reference segments, grouped by (class, sequence)
    ref_by: dict[tuple[int, int], tuple[IntArray, IntArray]] = {}
    n_ref = np.zeros(n_classes, dtype=np.int64)
    preds_by_class: list[list[tuple[float, int, int, int]]] = [[] for _ in range(n_classes)]
    for i, ((plab, prob), rlab, iv) in enumerate(zip(predictions, references, ivs, strict=True)):
        pl = np.asarray(plab)
        pr = np.asarray(prob, dtype=np.float64)
        rl = np.asarray(rlab)
        if pl.shape != rl.shape or pr.shape != (*pl.shape, n_classes):
            raise FormatError(
                f"sequence {i}: labels {pl.shape}, probabilities {pr.shape}, reference "
                f"{rl.shape}; expected (T,), (T, {n_classes}), (T,)"
            )
        bucket: dict[int, list[tuple[int, int]]] = {}
        for lb, s, e in segments(rl, interval_id=iv):
            _check_label(lb, n_classes, i)
            bucket.setdefault(lb, []).append((s, e))
        for lb, se in bucket.items():
            arr = np.asarray(se, dtype=np.int64)
            ref_by[(lb, i)] = (arr[:, 0], arr[:, 1])
            n_ref[lb] += len(se)
        for lb, s, e in segments(pl, interval_id=iv):
            _check_label(lb, n_classes, i)
            preds_by_class[lb].append((float(pr[s:e, lb].mean()), i, s, e))
    ap = np.full((len(thr), n_classes), np.nan)
    n_pred = np.array([len(p) for p in preds_by_class], dtype=np.int64)
    for c in range(n_classes):
        if n_ref[c] == 0:
            continue
        plist = preds_by_class[c]
        order = sorted(range(len(plist)), key=lambda k: -plist[k][0])  # stable
        tp = np.zeros((len(thr), len(plist)))
        fp = np.zeros((len(thr), len(plist)))
        locked: dict[int, NDArray[np.bool_]] = {}
        for rank, k in enumerate(order):
            _, i, s, e = plist[k]
            gt = ref_by.get((c, i))
            if gt is None:
                fp[:, rank] = 1
                continue
            iou = _segment_iou(s, e, gt[0], gt[1])
            lk = locked.setdefault(i, np.zeros((len(thr), iou.size), dtype=bool))
            for ti, th in enumerate(thr):
                cand = np.where(~lk[ti] & (iou >= th), iou, -1.0)
                j = int(np.argmax(cand))
                if cand[j] >= 0:
                    tp[ti, rank] = 1
                    lk[ti, j] = True
                else:
                    fp[ti, rank] = 1
        for ti in range(len(thr)):
            ap[ti, c] = _interpolated_ap(tp[ti], fp[ti], int(n_ref[c]))
    return DetectionAP(thresholds=thr, ap=ap, n_reference=n_ref, n_predicted=n_pred)


def _check_label(label: int, n_classes: int, seq: int) -> None:
    if not 0 <= label < n_classes:
        raise FormatError(f"sequence {seq}: label {label} outside 0..{n_classes - 1}")


def f1_at_overlaps(
    predictions: Sequence[ArrayLike],
    references: Sequence[ArrayLike],
    overlaps: Sequence[float] = (0.10, 0.25, 0.50),
    *,
    interval_ids: Sequence[ArrayLike | Intervals | None] | None = None,
) -> dict[float, float]:
    """MS-TCN segmental F1@k in percent, micro-averaged over sequences.

    For each predicted segment, the reference segment with the highest IoU (0 for a different
    label; the earliest on a tie) is found; a hit when that IoU ``>= k`` and that reference
    segment is not yet hit, else a false positive; unmatched reference segments are false
    negatives. TP, FP and FN are summed over sequences; ``F1 = 2PR/(P+R)`` (0 when undefined).
    There is no background class: all motion classes count.
    """
    ivs = _check_sequences(predictions, references, interval_ids)
    tot = {float(k): np.zeros(3) for k in overlaps}
    for p, r, iv in zip(predictions, references, ivs, strict=True):
        ps = segments(p, interval_id=iv)
        rs = segments(r, interval_id=iv)
        rl = np.array([x[0] for x in rs], dtype=np.int64)
        rst = np.array([x[1] for x in rs], dtype=np.int64)
        ren = np.array([x[2] for x in rs], dtype=np.int64)
        for k, acc in tot.items():
            hits = np.zeros(len(rs), dtype=bool)
            tp = fp = 0
            for lb, s, e in ps:
                if not rs:
                    fp += 1
                    continue
                iou = _segment_iou(s, e, rst, ren) * (rl == lb)
                j = int(np.argmax(iou))
                if iou[j] >= k and not hits[j]:
                    tp += 1
                    hits[j] = True
                else:
                    fp += 1
            acc += (tp, fp, len(rs) - int(hits.sum()))
    out: dict[float, float] = {}
    for k, (n_tp, n_fp, n_fn) in tot.items():
        prec = n_tp / (n_tp + n_fp) if n_tp + n_fp > 0 else 0.0
        rec = n_tp / (n_tp + n_fn) if n_tp + n_fn > 0 else 0.0
        out[k] = 100.0 * 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return out


def _levenshtein(a: Sequence[int], b: Sequence[int]) -> int:
    prev = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        cur = [i] + [0] * len(b)
        for j, y in enumerate(b, 1):
            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (x != y))
        prev = cur
    return prev[-1]


def edit_score(
    predictions: Sequence[ArrayLike],
    references: Sequence[ArrayLike],
    *,
    interval_ids: Sequence[ArrayLike | Intervals | None] | None = None,
) -> float:
    """MS-TCN segmental edit score in percent, averaged over sequences.

    Per sequence ``(1 - lev(P, Y) / max(|P|, |Y|)) * 100`` of the segment label sequences
    ``P`` (predicted) and ``Y`` (reference); sequences without a reference segment are skipped.
    Returns ``nan`` when none remains.
    """
    ivs = _check_sequences(predictions, references, interval_ids)
    scores = []
    for p, r, iv in zip(predictions, references, ivs, strict=True):
        ps = [x[0] for x in segments(p, interval_id=iv)]
        rs = [x[0] for x in segments(r, interval_id=iv)]
        if not rs:
            continue
        scores.append((1.0 - _levenshtein(ps, rs) / max(len(ps), len(rs))) * 100.0)
    return float(np.mean(scores)) if scores else math.nan


def frame_accuracy(predictions: Sequence[ArrayLike], references: Sequence[ArrayLike]) -> float:
    """Percentage of labelled reference frames whose predicted label is equal (micro)."""
    _check_sequences(predictions, references, None)
    correct = total = 0
    for p, r in zip(predictions, references, strict=True):
        pa, ra = np.asarray(p), np.asarray(r)
        if pa.shape != ra.shape:
            raise FormatError(f"prediction {pa.shape} and reference {ra.shape} differ")
        m = ra != IGNORE
        correct += int(np.sum(pa[m] == ra[m]))
        total += int(m.sum())
    return 100.0 * correct / total if total else math.nan


@dataclass(frozen=True)
class SegmentationScores:
    """All segmentation scores of one method (percentages)."""

    map: float
    map_per_threshold: dict[float, float]
    ap_per_class: dict[str, float]
    f1: dict[float, float]
    edit: float
    accuracy: float
    n_sequences: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def segmentation_scores(
    predictions: Sequence[tuple[ArrayLike, ArrayLike]],
    references: Sequence[ArrayLike],
    *,
    interval_ids: Sequence[ArrayLike | Intervals | None] | None = None,
    thresholds: Sequence[float] = MAP_THRESHOLDS,
) -> SegmentationScores:
    """Temporal mAP, F1@{10,25,50}, edit and frame accuracy, all in percent."""
    det = temporal_map(predictions, references, thresholds, interval_ids=interval_ids)
    labels = [p[0] for p in predictions]
    per_class = {
        MOTION_CLASSES[c]: float(100.0 * np.mean(det.ap[:, c]))
        for c in range(len(MOTION_CLASSES))
        if det.n_reference[c] > 0
    }
    return SegmentationScores(
        map=100.0 * det.mean,
        map_per_threshold={
            t: 100.0 * float(m) for t, m in zip(det.thresholds, det.map_per_threshold, strict=True)
        },
        ap_per_class=per_class,
        f1=f1_at_overlaps(labels, references, interval_ids=interval_ids),
        edit=edit_score(labels, references, interval_ids=interval_ids),
        accuracy=frame_accuracy(labels, references),
        n_sequences=len(references),
    )


# ---------------------------------------------------------------------------------------------
# MS-TCN
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MSTCNConfig:
    """Architecture and training settings of the motion segmenter.

    Defaults follow MS-TCN (Abu Farha and Gall 2019) with the paper's two stages: 10 dilated
    residual layers per stage (dilation ``2^i``, kernel 3), 64 channels, dropout 0.5, loss
    weight 0.15 and clamp 16 for the smoothing term, Adam. Learning rate 3e-3, batch 32 and 15
    epochs keep training of a 300-episode fold within two minutes on two CPU cores
    (``tools/bench_segmentation.py``); MS-TCN itself used 5e-4, batch 1 and 50 epochs.
    """

    n_stages: int = 2
    n_layers: int = 10
    n_channels: int = 64
    kernel_size: int = 3
    dropout: float = 0.5
    residual_refinement: bool = True
    smooth_weight: float = 0.15
    smooth_clamp: float = 16.0
    learning_rate: float = 3e-3
    epochs: int = 15
    batch_size: int = 32
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_stages < 1 or self.n_layers < 1 or self.n_channels < 1:
            raise FormatError(f"MSTCNConfig needs positive sizes, got {self}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise FormatError(f"kernel_size={self.kernel_size} must be odd")


class _DilatedResidual(nn.Module):
    def __init__(self, dilation: int, channels: int, kernel: int, dropout: float) -> None:
        super().__init__()
        pad = dilation * (kernel - 1) // 2
        self.conv_dilated = nn.Conv1d(channels, channels, kernel, padding=pad, dilation=dilation)
        self.conv_1x1 = nn.Conv1d(channels, channels, 1)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.dropout(self.conv_1x1(F.relu(self.conv_dilated(x))))
        return (x + out) * mask


class _Stage(nn.Module):
    def __init__(self, cfg: MSTCNConfig, in_dim: int, n_classes: int) -> None:
        super().__init__()
        self.conv_in = nn.Conv1d(in_dim, cfg.n_channels, 1)
        self.layers = nn.ModuleList(
            _DilatedResidual(2**i, cfg.n_channels, cfg.kernel_size, cfg.dropout)
            for i in range(cfg.n_layers)
        )
        self.conv_out = nn.Conv1d(cfg.n_channels, n_classes, 1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        # masking the input projection too makes padded and unpadded sequences agree exactly
        out: torch.Tensor = self.conv_in(x) * mask
        for layer in self.layers:
            out = layer(out, mask)
        logits: torch.Tensor = self.conv_out(out) * mask
        return logits


class MSTCN(nn.Module):
    """Multi-stage temporal convolutional network with residual logit refinement.

    Stage 1 maps features ``(B, D, T)`` to logits ``z_1``; stage ``s > 1`` reads
    ``softmax(z_{s-1})`` and, with ``residual_refinement`` (the paper's reading used here),
    outputs ``z_s = z_{s-1} + f_s(softmax(z_{s-1}))``; without it, ``z_s = f_s(...)`` as in the
    original MS-TCN. ``mask (B, 1, T)`` is 1 on real frames; padded frames never influence real
    ones (every layer's input is zero outside the sequence).
    """

    def __init__(self, cfg: MSTCNConfig, in_dim: int, n_classes: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.stage1 = _Stage(cfg, in_dim, n_classes)
        self.stages = nn.ModuleList(
            _Stage(cfg, n_classes, n_classes) for _ in range(cfg.n_stages - 1)
        )

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Logits of every stage, ``(S, B, C, T)``."""
        z = self.stage1(x * mask, mask)
        outs = [z]
        for stage in self.stages:
            delta = stage(F.softmax(z, dim=1) * mask, mask)
            z = z + delta if self.cfg.residual_refinement else delta
            outs.append(z)
        return torch.stack(outs)


def ms_tcn_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    *,
    smooth_weight: float = 0.15,
    clamp: float = 16.0,
) -> torch.Tensor:
    """MS-TCN loss summed over stages: cross-entropy + weight x truncated MSE smoothing.

    For each stage's logits ``(B, C, T)``: cross-entropy over frames with ``target >= 0``, plus
    ``smooth_weight * mean(clamp((log_softmax(z_t) - log_softmax(z_{t-1}).detach())^2, 0,
    clamp))`` over classes and pairs of real consecutive frames (the mean runs over real pairs
    only, so padding does not dilute it).

    Args:
        logits: ``(S, B, C, T)``.
        target: ``(B, T)`` int64 labels, ``-1`` for padding or unlabelled frames.
        mask: ``(B, 1, T)`` float, 1 on real frames.
        smooth_weight: Weight of the smoothing term (MS-TCN: 0.15).
        clamp: Upper clamp of the squared log-probability differences (MS-TCN: 16).
    """
    total = logits.new_zeros(())
    pair = mask[:, :, 1:] * mask[:, :, :-1]
    n_pair = pair.sum() * logits.shape[2]
    for z in logits:
        total = total + F.cross_entropy(z, target, ignore_index=IGNORE)
        if logits.shape[-1] > 1:
            d = F.log_softmax(z[:, :, 1:], dim=1) - F.log_softmax(z.detach()[:, :, :-1], dim=1)
            sq = torch.clamp(d * d, min=0.0, max=clamp) * pair
            total = total + smooth_weight * sq.sum() / n_pair.clamp_min(1.0)
    return total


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
        run = _runs(good, trajectory.interval_id)
        f = np.concatenate(
            [v, np.linalg.norm(v, axis=1, keepdims=True), jaw[:, None], w[:, None]], axis=1
        )
        for r in range(int(run.max()) + 1 if run.size and run.max() >= 0 else 0):
            idx = np.flatnonzero(run == r)
            s, e = int(idx[0]), int(idx[-1]) + 1
            feats.append(f[s:e])
            where.append((a, s, e))
    return feats, where


def _pad(
    seqs: Sequence[FloatArray], labels: Sequence[IntArray] | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    t = max(s.shape[0] for s in seqs)
    x = np.zeros((len(seqs), seqs[0].shape[1], t), dtype=np.float32)
    m = np.zeros((len(seqs), 1, t), dtype=np.float32)
    y = np.full((len(seqs), t), IGNORE, dtype=np.int64)
    for i, s in enumerate(seqs):
        x[i, :, : s.shape[0]] = s.T
        m[i, 0, : s.shape[0]] = 1.0
        if labels is not None:
            y[i, : s.shape[0]] = labels[i]
    return torch.from_numpy(x), torch.from_numpy(m), torch.from_numpy(y)


class MotionSegmenter:
    """A trained motion classifier: MS-TCN + input normalisation + the thresholds it learnt.

    Create with :func:`train_segmenter` or :meth:`load`; apply with :meth:`predict`. The same
    instance evaluates every reconstruction with identical preprocessing (:func:`motion_features`),
    normalisation (training mean and standard deviation) and decoding (per-frame argmax of the
    last stage).
    """

    def __init__(
        self,
        model: MSTCN,
        feature_mean: FloatArray,
        feature_std: FloatArray,
        thresholds: MotionThresholds,
        history: Sequence[float] = (),
        provenance: Mapping[str, Any] | None = None,
    ) -> None:
        self.model = model.eval()
        self.provenance: dict[str, Any] = dict(provenance or {})
        self.config = model.cfg
        self.feature_mean = np.asarray(feature_mean, dtype=np.float64)
        self.feature_std = np.asarray(feature_std, dtype=np.float64)
        self.thresholds = thresholds
        self.history = list(history)

    def _normalise(self, f: FloatArray) -> FloatArray:
        return (f - self.feature_mean) / self.feature_std

    @torch.no_grad()
    def predict(
        self, trajectories: Sequence[Trajectory], *, batch_size: int = 64
    ) -> list[list[tuple[IntArray, FloatArray]]]:
        """Per trajectory, per arm: ``(labels (T,), probabilities (T, C))``.

        Frames outside every run (invalid or non-finite) get :data:`IGNORE` and ``nan``.
        """
        self.model.eval()
        n_c = len(MOTION_CLASSES)
        out: list[list[tuple[IntArray, FloatArray]]] = []
        jobs: list[tuple[int, int, int, int, FloatArray]] = []
        for i, tr in enumerate(trajectories):
            out.append(
                [
                    (
                        np.full(tr.n_frames, IGNORE, dtype=np.int64),
                        np.full((tr.n_frames, n_c), np.nan),
                    )
                    for _ in ARMS
                ]
            )
            feats, where = motion_features(tr)
            jobs.extend(
                (i, a, s, e, self._normalise(f)) for f, (a, s, e) in zip(feats, where, strict=True)
            )
        order = sorted(range(len(jobs)), key=lambda k: jobs[k][4].shape[0])
        for b in range(0, len(order), batch_size):
            chunk = [jobs[k] for k in order[b : b + batch_size]]
            x, m, _ = _pad([c[4] for c in chunk], None)
            prob = F.softmax(self.model(x, m)[-1], dim=1).numpy().astype(np.float64)
            for k, (i, a, s, e, _f) in enumerate(chunk):
                p = prob[k, :, : e - s].T
                out[i][a][1][s:e] = p
                out[i][a][0][s:e] = np.argmax(p, axis=1)
        return out

    # -- persistence ----------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str], *, force: bool = False) -> Path:
        """Write the classifier (schema, version, config, thresholds, normalisation, weights).

        Atomic; an existing file is replaced only with ``force``. Load with :meth:`load`.
        """
        from openh_kin.files import atomic_path, package_version

        payload = {
            "schema": SEGMENTER_SCHEMA,
            "schema_version": SEGMENTER_SCHEMA_VERSION,
            "openh_kin_version": package_version(),
            "classes": list(MOTION_CLASSES),
            "feature_names": list(FEATURE_NAMES),
            "config": asdict(self.config),
            "thresholds": _jsonable(self.thresholds.to_dict()),
            "feature_mean": torch.from_numpy(self.feature_mean.copy()),
            "feature_std": torch.from_numpy(self.feature_std.copy()),
            "history": [float(h) for h in self.history],
            "provenance": _jsonable(dict(self.provenance)),
            "state_dict": self.model.state_dict(),
        }
        with atomic_path(path, force=force) as tmp:
            torch.save(payload, tmp)
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> MotionSegmenter:
        """Read a classifier written by :meth:`save`.

        Raises:
            DatasetNotFoundError: No such file.
            FormatError: Not a motion-segmenter file, or a newer schema version.
        """
        from openh_kin.errors import DatasetNotFoundError

        p = Path(path)
        if not p.is_file():
            raise DatasetNotFoundError(f"motion segmenter {p} does not exist")
        try:
            d = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises several unrelated types for a bad file
            raise FormatError(f"{p} is not a readable motion-segmenter file: {exc}") from exc
        if not isinstance(d, dict) or d.get("schema") != SEGMENTER_SCHEMA:
            raise FormatError(f"{p}: not a {SEGMENTER_SCHEMA} file")
        ver = d.get("schema_version")
        if not isinstance(ver, int) or ver > SEGMENTER_SCHEMA_VERSION:
            raise FormatError(
                f"{p}: schema_version {ver!r} is newer than this openh-kin reads "
                f"({SEGMENTER_SCHEMA_VERSION}); upgrade openh-kin"
            )
        if tuple(d["classes"]) != MOTION_CLASSES or tuple(d["feature_names"]) != FEATURE_NAMES:
            raise FormatError(f"{p}: classes or features differ from this openh-kin's")
        cfg = MSTCNConfig(**d["config"])
        model = MSTCN(cfg, N_FEATURES, len(MOTION_CLASSES))
        model.load_state_dict(d["state_dict"])
        return cls(
            model,
            d["feature_mean"].numpy(),
            d["feature_std"].numpy(),
            MotionThresholds.from_dict(d["thresholds"]),
            d.get("history", []),
            d.get("provenance") or {},  # schema version 1 recorded none
        )

    def check_provenance(
        self,
        *,
        cohort: str,
        fold: int,
        splits_checksum: str,
        training_keys: Sequence[str],
        source: str = "the motion segmenter",
    ) -> None:
        """Check that this classifier was trained on exactly this fold's training episodes.

        Compares the recorded ``cohort``, ``fold``, ``splits_checksum`` and
        ``training_keys_sha256`` (:func:`training_keys_hash`) with the given ones.

        Raises:
            SplitError: A value differs, or the classifier records no provenance (written by
                :meth:`save` before schema version 2, or built by hand); the message names
                each mismatch.
        """
        from openh_kin.errors import SplitError

        want = {
            "cohort": cohort,
            "fold": int(fold),
            "splits_checksum": splits_checksum,
            "training_keys_sha256": training_keys_hash(training_keys),
        }
        if not self.provenance:
            raise SplitError(
                f"{source} records no cohort, fold or splits checksum, so it cannot be checked "
                "against this fold (its training data may include this fold's test episodes); "
                "retrain it with this version, or pass --allow-foreign-segmenter to use it anyway"
            )
        bad = [
            f"{k} {self.provenance.get(k)!r} (this evaluation: {v!r})"
            for k, v in want.items()
            if self.provenance.get(k) != v
        ]
        if bad:
            raise SplitError(
                f"{source} was trained for a different fold or training set: "
                + "; ".join(bad)
                + ". A classifier trained on another fold may have seen this fold's test "
                "episodes; retrain it for this fold, or pass --allow-foreign-segmenter to use it "
                "anyway"
            )


def training_keys_hash(keys: Sequence[str]) -> str:
    """``sha256:`` hex digest of the sorted, newline-joined episode keys (order-independent)."""
    import hashlib

    text = "\n".join(sorted(str(k) for k in keys))
    return "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def train_segmenter(
    trajectories: Sequence[Trajectory],
    thresholds: MotionThresholds,
    config: MSTCNConfig | None = None,
    *,
    log: Callable[[int, float], None] | None = None,
    provenance: Mapping[str, Any] | None = None,
) -> MotionSegmenter:
    """Train the MS-TCN on recorded training kinematics; deterministic for a given seed.

    Targets are :func:`motion_classes` of the recorded states; inputs
    :func:`motion_features`, normalised by the training mean and standard deviation (floored at
    ``1e-8``). Training runs ``config.epochs`` epochs of Adam on shuffled mini-batches of runs
    with :func:`ms_tcn_loss`, under ``torch.random.fork_rng`` seeded with ``config.seed`` (the
    global RNG state is left as it was).

    Args:
        trajectories: Recorded training trajectories of one fold.
        thresholds: Motion thresholds derived from the same training data.
        config: Architecture and optimisation settings.
        log: Optional ``log(epoch, mean_loss)`` callback.
        provenance: Where the training data came from, saved with the classifier and checked
            by :meth:`MotionSegmenter.check_provenance` (``openh-kin evaluate`` records
            ``cohort``, ``fold``, ``splits_checksum`` and ``training_keys_sha256``).

    Raises:
        FormatError: No usable training run.
    """
    cfg = config or MSTCNConfig()
    seqs: list[FloatArray] = []
    labels: list[IntArray] = []
    for tr in trajectories:
        cls = trajectory_classes(tr, thresholds)
        feats, where = motion_features(tr)
        for f, (a, s, e) in zip(feats, where, strict=True):
            seqs.append(f)
            labels.append(cls[a, s:e])
    if not seqs:
        raise FormatError("no usable training run to train the motion segmenter on")
    allf = np.concatenate(seqs)
    mean = allf.mean(axis=0)
    std = np.maximum(allf.std(axis=0), 1e-8)
    normed = [(s - mean) / std for s in seqs]
    rng = np.random.default_rng(cfg.seed)
    history: list[float] = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = MSTCN(cfg, N_FEATURES, len(MOTION_CLASSES))
        opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
        model.train()
        for epoch in range(cfg.epochs):
            perm = rng.permutation(len(normed))
            total = 0.0
            for b in range(0, len(perm), cfg.batch_size):
                idx = perm[b : b + cfg.batch_size]
                x, m, y = _pad([normed[i] for i in idx], [labels[i] for i in idx])
                opt.zero_grad()
                loss = ms_tcn_loss(
                    model(x, m), y, m, smooth_weight=cfg.smooth_weight, clamp=cfg.smooth_clamp
                )
                loss.backward()  # type: ignore[no-untyped-call]
                opt.step()
                total += float(loss.item()) * len(idx)
            history.append(total / len(normed))
            if log is not None:
                log(epoch, history[-1])
    return MotionSegmenter(
        copy.deepcopy(model).eval(), mean, std, thresholds, history, provenance=provenance
    )
