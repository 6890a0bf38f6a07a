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
4. ``idle``: for either arm, the landmarks move less than ``min_motion`` (normalised image units;
   the mean over the arm's available landmarks of the distance between the mean positions in the
   first and the second half of the window): an instrument that does not visibly move;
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

from openh_kin.episode import Episode, find_runs
from openh_kin.errors import ArgumentError
from openh_kin.sync.align import apply_offsets
from openh_kin.sync.estimate import SyncParams, predictions_at
from openh_kin.sync.records import DroppedRange

__all__ = ["REVIEW_REASONS", "ReviewParams", "ReviewResult", "review_episode"]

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
        window_s: Centred window of the coverage and motion checks (s).
        min_coverage: Least mean share of an arm's landmarks available over the window.
        min_motion: Least landmark displacement over the window (normalised image units).
        max_residual: Largest held-out prediction error of a frame (normalised units, RMS).
        min_interval_s: Shortest retained interval (s).
    """

    window_s: float = 0.5
    min_coverage: float = 0.5
    min_motion: float = 0.006
    max_residual: float = 0.03
    min_interval_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("window_s", "min_motion", "max_residual", "min_interval_s"):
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


def _motion(lm: FloatArray, av: BoolArray, ids: IntArray, half: int) -> FloatArray:
    """``(T, A)`` landmark displacement over the centred window (see the module docstring)."""
    t = lm.shape[0]
    out = np.zeros((t, lm.shape[1]))
    val = np.where(av[..., None], lm, 0.0)
    w = av.astype(np.float64)[..., None]
    for s0, s1 in find_runs(ids):
        cv = np.concatenate([np.zeros((1, *val.shape[1:])), np.cumsum(val[s0:s1], axis=0)])
        cw = np.concatenate([np.zeros((1, *w.shape[1:])), np.cumsum(w[s0:s1], axis=0)])
        n = s1 - s0
        i = np.arange(n)
        a, b, c = np.maximum(i - half, 0), i, np.minimum(i + half + 1, n)
        s1v, s1w = cv[b + 1] - cv[a], cw[b + 1] - cw[a]  # first half incl. the frame
        s2v, s2w = cv[c] - cv[b], cw[c] - cw[b]  # second half incl. the frame
        ok = (s1w[..., 0] > 0) & (s2w[..., 0] > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.linalg.norm(s2v / np.maximum(s2w, 1e-12) - s1v / np.maximum(s1w, 1e-12), axis=-1)
        d = np.where(ok, d, np.nan)  # (n, A, L)
        with np.errstate(invalid="ignore"):
            cnt = np.sum(ok, axis=-1)
            out[s0:s1] = np.where(cnt > 0, np.nansum(d, axis=-1) / np.maximum(cnt, 1), 0.0)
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
    motion = _motion(lm, av, ids, half)
    reason[(reason == "") & np.any(motion < p.min_motion, axis=1)] = "idle"
    rows, pred, obs, mask = predictions_at(episode, landmarks, offset_frames, sync_params)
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
