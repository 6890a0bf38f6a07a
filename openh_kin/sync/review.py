"""Tracking review: which video frames of a clip to keep at its chosen offset.

The paper ("Open-H evaluation cohorts"): after tracking review, only intervals with landmark
coverage, visible motion and agreement with recorded states are retained. At the clip's offset
(:attr:`~openh_kin.sync.OffsetRecord.applied_offset`) every video frame is checked, in this
order; the first failing check is the frame's reason:

1. ``no_partner_state``: no recorded state is paired with the frame (beyond the ends or in a
   recording gap, :func:`~openh_kin.sync.apply_offsets`);
2. ``invalid_state``: a paired state of either arm is invalid. Open-H rows carry one timestamp
   for both arms, so "identical timestamps for both arms" holds for every row the reader
   accepts; what can fail is that one arm's state in that row is unusable;
3. ``low_coverage``: for either arm, the share of its six landmarks available, averaged over a
   centred window of ``window_s``, is below ``min_coverage``;
4. ``idle``: for either arm, the video does not show the motion the states predict. The
   landmarks the paired states predict (:func:`~openh_kin.sync.estimate.predictions_at`, the
   in-sample fit: smooth, noise-free) give the expected motion; the observed landmark motion
   over a centred window of ``motion_window_s`` is projected on it and divided by the detection
   noise (:func:`noise_scale`, from second differences of the tracks), a matched-filter
   statistic that is standard normal when the instrument does not visibly move
   (:func:`motion_statistic`); the arm is idle when it is below ``min_motion_significance``,
   when the predicted displacement over ``predicted_motion_s`` around the frame is below
   ``min_predicted_motion`` noise deviations (:func:`predicted_motion`; it keeps the window
   from spreading motion into neighbouring still frames), or when the recorded state is held
   over that span: tool tip within ``min_tip_motion_m``, rotation within ``min_rotation_rad``
   and jaw within ``min_jaw_motion_rad`` (:func:`state_motion`). A held arm still trembles, and
   its tremor is visible and agrees with the states, so the landmark tests alone count it as
   moving;
5. ``disagreement``: the held-out ridge prediction of the landmarks from the states
   (:func:`~openh_kin.sync.estimate.predictions_at`) is off by more than ``max_residual``
   (root mean square over the available coordinates of both arms, normalised units).

Kept frames form retained ``[start, stop)`` row ranges (split at recording gaps); ranges shorter
than ``min_interval_s`` are dropped too (``short_interval``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.episode import ARMS, Episode, find_runs
from openh_kin.errors import ArgumentError
from openh_kin.sync.align import apply_offsets
from openh_kin.sync.estimate import (
    SyncParams,
    landmark_targets,
    predictions_at,
    targets_per_arm,
)
from openh_kin.sync.records import DroppedRange

__all__ = [
    "REVIEW_REASONS",
    "ReviewParams",
    "ReviewResult",
    "motion_statistic",
    "noise_scale",
    "review_episode",
    "state_motion",
]

REVIEW_REASONS: tuple[str, ...] = (
    "no_partner_state",
    "invalid_state",
    "low_coverage",
    "idle",
    "disagreement",
    "short_interval",
)
"""Why a frame is dropped, in the order the checks run."""

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class ReviewParams:
    """Thresholds of the tracking review (defaults in ``docs/sync.md``).

    Attributes:
        window_s: Centred window of the coverage check (s).
        min_coverage: Least mean share of an arm's landmarks available over the window.
        motion_window_s: Centred window of the visible-motion test (s).
        min_motion_significance: Least motion statistic (:func:`motion_statistic`; 1 is what
            detection noise alone gives on average) for an arm to count as visibly moving.
        predicted_motion_s: Span of the predicted-motion check (s).
        min_predicted_motion: Least displacement of the landmarks the states predict over
            ``predicted_motion_s`` around the frame (:func:`predicted_motion`), in units of the
            detection noise.
        noise_floor: Least detection-noise deviation assumed (normalised image units), so
            noise-free landmarks do not make tremor significant.
        min_tip_motion_m: An arm whose recorded tool tip moves less than this (m) over
            ``predicted_motion_s`` around the frame, while its rotation and jaw also stay
            within theirs, holds its state: idle whatever the landmarks show
            (:func:`state_motion`; 0 turns the held-state test off).
        min_rotation_rad: Least rotation of the recorded tool over the span (rad).
        min_jaw_motion_rad: Least change of the recorded jaw angle over the span (rad).
        max_residual: Largest held-out prediction error of a frame (normalised units, RMS).
        min_interval_s: Shortest retained interval (s).
    """

    window_s: float = 0.3
    min_coverage: float = 0.2
    motion_window_s: float = 1.0
    min_motion_significance: float = 2.0
    predicted_motion_s: float = 0.3
    min_predicted_motion: float = 0.2
    noise_floor: float = 0.001
    min_tip_motion_m: float = 0.0002
    min_rotation_rad: float = 0.005
    min_jaw_motion_rad: float = 0.01
    max_residual: float = 0.1
    min_interval_s: float = 0.1

    def __post_init__(self) -> None:
        for name in (
            "window_s",
            "motion_window_s",
            "min_motion_significance",
            "predicted_motion_s",
            "min_predicted_motion",
            "noise_floor",
            "min_tip_motion_m",
            "min_rotation_rad",
            "min_jaw_motion_rad",
            "max_residual",
            "min_interval_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ArgumentError(f"review threshold {name}={v!r} must be finite and >= 0")
        if not 0 <= self.min_coverage <= 1:
            raise ArgumentError(
                f"review threshold min_coverage={self.min_coverage!r} not in [0, 1]"
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready thresholds."""
        return asdict(self)


@dataclass(frozen=True, eq=False)
class ReviewResult:
    """The review of one clip.

    Attributes:
        retained: Half-open row ranges kept.
        dropped: Dropped row ranges with their reasons (maximal runs of one reason).
        reason: ``(T,)`` the reason of each row, ``""`` where kept.
    """

    retained: tuple[tuple[int, int], ...]
    dropped: tuple[DroppedRange, ...]
    reason: NDArray[np.str_]

    @property
    def kept(self) -> BoolArray:
        """``(T,)`` rows kept."""
        return np.asarray(self.reason == "")


def _window_mean(x: FloatArray, ids: IntArray, half: int) -> FloatArray:
    """Centred moving mean of ``x`` ``(T, ...)`` over ``2 half + 1`` rows within runs of ``ids``."""
    out = np.empty_like(x)
    for s0, s1 in find_runs(ids):
        seg = x[s0:s1]
        c = np.concatenate([np.zeros((1, *seg.shape[1:])), np.cumsum(seg, axis=0)])
        i = np.arange(s1 - s0)
        lo = np.maximum(i - half, 0)
        hi = np.minimum(i + half + 1, s1 - s0)
        out[s0:s1] = (c[hi] - c[lo]) / (hi - lo).reshape(-1, *([1] * (seg.ndim - 1)))
    return out


def noise_scale(y: FloatArray, m: BoolArray, ids: IntArray) -> float:
    """Robust standard deviation of the detection noise of tracks ``y`` ``(T, D)`` (units of y).

    From the second differences ``y[t-1] - 2 y[t] + y[t+1]`` of each coordinate over three
    consecutive available frames of one recording interval (white noise of deviation ``s``
    gives second differences of deviation ``s * sqrt(6)``; smooth motion adds little):
    ``1.4826 * median(|d2|) / sqrt(6)``, pooled over the coordinates. NaN with no triple.
    """
    d2s = []
    for s0, s1 in find_runs(ids):
        if s1 - s0 < 3:
            continue
        seg, ms = y[s0:s1], m[s0:s1]
        ok = ms[:-2] & ms[1:-1] & ms[2:]
        d2 = seg[:-2] - 2.0 * seg[1:-1] + seg[2:]
        d2s.append(np.abs(d2[ok]))
    d = np.concatenate(d2s) if d2s else np.zeros(0)
    if d.size == 0:
        return float("nan")
    return float(1.4826 * np.median(d) / math.sqrt(6.0))


def predicted_motion(fitted: FloatArray, ids: IntArray, half: int) -> FloatArray:
    """``(T,)`` displacement of the fitted tracks ``(T, D)`` from ``half`` rows before to after.

    The Euclidean norm over the coordinates of ``fitted[t + half] - fitted[t - half]``, the
    rows clamped to the run of ``ids`` that holds ``t`` (units of the tracks).
    """
    out = np.zeros(fitted.shape[0])
    for s0, s1 in find_runs(ids):
        i = np.arange(s0, s1)
        lo, hi = np.maximum(i - half, s0), np.minimum(i + half, s1 - 1)
        out[s0:s1] = np.linalg.norm(fitted[hi] - fitted[lo], axis=1)
    return out


def state_motion(
    episode: Episode, arm: str, half: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """How far one arm's recorded state moves from ``half`` rows before each row to after.

    Over the rows of ``episode`` (a paired episode: :attr:`Aligned.episode
    <openh_kin.sync.align.Aligned>`), the span clamped to the row's recording interval.

    Returns:
        ``(T,)`` tool-tip displacement (m), rotation angle (rad) and jaw change (rad).
    """
    st = episode.arms[arm]
    ids = episode.intervals.interval_id
    t = episode.n_frames
    tip, rot, jaw = np.zeros(t), np.zeros(t), np.zeros(t)
    q = st.quat_xyzw / np.maximum(np.linalg.norm(st.quat_xyzw, axis=1, keepdims=True), 1e-12)
    for s0, s1 in find_runs(ids):
        i = np.arange(s0, s1)
        lo, hi = np.maximum(i - half, s0), np.minimum(i + half, s1 - 1)
        tip[s0:s1] = np.linalg.norm(st.position_m[hi] - st.position_m[lo], axis=1)
        dot = np.clip(np.abs(np.sum(q[hi] * q[lo], axis=1)), 0.0, 1.0)
        rot[s0:s1] = 2.0 * np.arccos(dot)
        jaw[s0:s1] = np.abs(st.jaw_rad[hi] - st.jaw_rad[lo])
    return tip, rot, jaw


def motion_statistic(
    observed: FloatArray,
    fitted: FloatArray,
    mask: BoolArray,
    ids: IntArray,
    half: int,
    sigma: float,
) -> FloatArray:
    """``(T,)`` matched-filter significance of the motion the states predict, in the video.

    Over the window of ``2 half + 1`` rows centred on each row (within its run of ``ids``;
    shifted inwards at the run's ends, the whole run when shorter), let ``f`` be the deviations
    of the fitted tracks (``fitted``: the landmarks the paired states predict) from their
    window means and ``o`` those of the observed landmarks, over the available values. The
    statistic is ``<o, f> / (sigma * |f|)``: the observed motion projected on the predicted one,
    in units of the detection noise. For an instrument that does not visibly move (whatever the
    states say) it is a standard normal; for one that moves as the states say it is about
    ``|f| / sigma`` (the predicted displacement over the noise). 0 where nothing is predicted.

    Args:
        observed: ``(T, D)`` landmark tracks (any value where ``mask`` is false).
        fitted: ``(T, D)`` tracks predicted from the states.
        mask: ``(T, D)`` availability.
        ids: ``(T,)`` run labels (windows never cross a change).
        half: Half-width of the window (rows).
        sigma: Detection-noise deviation (units of the tracks).
    """
    t = observed.shape[0]
    out = np.zeros(t)
    for s0, s1 in find_runs(ids):
        n = s1 - s0
        w = min(2 * half + 1, n)
        if w < 2:
            continue
        wt = np.lib.stride_tricks.sliding_window_view(
            mask[s0:s1].astype(np.float64), w, axis=0
        )  # (n-w+1, D, w)
        ob = np.lib.stride_tricks.sliding_window_view(
            np.where(mask[s0:s1], observed[s0:s1], 0.0), w, axis=0
        )
        ft = np.lib.stride_tricks.sliding_window_view(
            np.where(mask[s0:s1], fitted[s0:s1], 0.0), w, axis=0
        )
        cnt = np.maximum(wt.sum(axis=2, keepdims=True), 1.0)
        do = wt * (ob - (wt * ob).sum(axis=2, keepdims=True) / cnt)
        df = wt * (ft - (wt * ft).sum(axis=2, keepdims=True) / cnt)
        num = np.sum(do * df, axis=(1, 2))
        norm = np.sqrt(np.sum(df * df, axis=(1, 2)))
        with np.errstate(invalid="ignore", divide="ignore"):
            stat = np.where(norm > 0, num / (max(sigma, 1e-12) * norm), 0.0)
        start = np.clip(np.arange(n) - (w - 1) // 2, 0, n - w)  # the window of each row
        out[s0:s1] = stat[start]
    return out


def _ranges(
    reason: NDArray[np.str_], ids: IntArray
) -> tuple[tuple[tuple[int, int], ...], tuple[DroppedRange, ...]]:
    """Kept row ranges (split at recording gaps) and maximal dropped runs of one reason."""
    codes = {r: i for i, r in enumerate(("", *REVIEW_REASONS))}
    lab = np.array([codes[str(r)] for r in reason], dtype=np.int64)
    kept = tuple((int(a), int(b)) for a, b in find_runs(ids, lab == 0))
    dropped = tuple(
        DroppedRange(int(a), int(b), str(reason[a])) for a, b in find_runs(lab, lab != 0)
    )
    return kept, dropped


def review_episode(
    episode: Episode,
    landmarks: Mapping[str, NDArray[Any]] | None,
    offset_frames: float,
    params: ReviewParams | None = None,
    sync_params: SyncParams | None = None,
) -> ReviewResult:
    """Review one clip at ``offset_frames`` (see the module docstring).

    Args:
        episode: The recorded states.
        landmarks: The clip's landmark-store arrays, or ``None`` (every frame ``low_coverage``).
        offset_frames: The offset to review at (``OffsetRecord.applied_offset``).
        params: :class:`ReviewParams`.
        sync_params: Ridge settings of the agreement check (:class:`SyncParams`).
    """
    p = params or ReviewParams()
    t = episode.n_frames
    reason = np.full(t, "", dtype=object)
    al = apply_offsets(episode, offset_frames)
    has = np.zeros(t, dtype=bool)
    has[al.rows] = True
    reason[~has] = "no_partner_state"
    valid = np.zeros(t, dtype=bool)
    valid[al.rows] = al.episode.valid.all(axis=0)
    reason[(reason == "") & ~valid] = "invalid_state"
    if landmarks is None:
        reason[reason == ""] = "low_coverage"
        out0 = reason.astype(str)
        return ReviewResult(*_ranges(out0, episode.intervals.interval_id), out0)
    lm = np.asarray(landmarks["landmarks"], dtype=np.float64)
    av = np.asarray(landmarks["available"], dtype=bool) & np.all(np.isfinite(lm), axis=-1)
    ids = episode.intervals.interval_id
    half = max(1, round(p.window_s * episode.fps / 2))
    cover = _window_mean(av.mean(axis=2), ids, half)  # (T, A)
    reason[(reason == "") & np.any(cover < p.min_coverage, axis=1)] = "low_coverage"
    sp = sync_params or SyncParams()
    per_arm = targets_per_arm(sp.grippers)
    y, m = landmark_targets(landmarks, sp.grippers)
    f_rows, fit, f_obs, f_mask = predictions_at(
        episode, landmarks, offset_frames, sp, heldout=False
    )
    if f_rows.size:
        # runs of consecutive video rows within one recording interval
        brk = np.concatenate([[0], np.cumsum((np.diff(f_rows) != 1) | (np.diff(ids[f_rows]) != 0))])
        m_half = max(1, round(p.motion_window_s * episode.fps / 2))
        s_half = max(1, round(p.predicted_motion_s * episode.fps / 2))
        for a in range(lm.shape[1]):
            cols = slice(a * per_arm, (a + 1) * per_arm)
            sig = noise_scale(y[:, cols], m[:, cols], ids)
            sig = max(sig if math.isfinite(sig) else 0.0, p.noise_floor)
            stat = np.zeros(t)
            stat[f_rows] = motion_statistic(
                np.nan_to_num(f_obs[:, cols]), fit[:, cols], f_mask[:, cols], brk, m_half, sig
            )
            pm = np.zeros(t)
            pm[f_rows] = predicted_motion(fit[:, cols], brk, s_half) / sig
            still = (stat < p.min_motion_significance) | (pm < p.min_predicted_motion)
            if p.min_tip_motion_m > 0:  # the recorded state is held (tremor only)
                tip, rot, jaw = state_motion(al.episode, ARMS[a], s_half)
                held = np.zeros(t, dtype=bool)
                held[al.rows] = (
                    (tip < p.min_tip_motion_m)
                    & (rot < p.min_rotation_rad)
                    & (jaw < p.min_jaw_motion_rad)
                )
                still |= held
            reason[(reason == "") & still] = "idle"
    rows, pred, obs, mask = predictions_at(episode, landmarks, offset_frames, sp)
    res = np.full(t, np.inf)
    if rows.size:
        sq = np.where(mask, (pred - np.nan_to_num(obs)) ** 2, 0.0)
        cnt = mask.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(sq.sum(axis=1) / cnt)
        res[rows] = np.where(cnt > 0, rms, np.inf)
    reason[(reason == "") & ~(res <= p.max_residual)] = "disagreement"
    # retained runs within recording intervals, at least min_interval_s long
    keep = reason == ""
    min_len = max(1, math.ceil(p.min_interval_s * episode.fps - 1e-9))
    for s0, s1 in find_runs(ids, keep):
        if s1 - s0 < min_len:
            reason[s0:s1] = "short_interval"
    out = reason.astype(str)
    kept, dropped = _ranges(out, ids)
    return ReviewResult(kept, dropped, out)
