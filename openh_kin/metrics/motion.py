"""Motion indicators and their errors: path length, mean speed, LDJ and jaw closures.

Everything here follows the paper's "Path length and motion indicators" (Table 5);
docs/metrics.md gives each definition with the paper's wording and every choice made where the
paper leaves a detail open.

Conventions:

* Single-arm functions take numpy arrays of **one arm** in SI units (positions ``(T, 3)``
  metres, jaw angles ``(T,)`` radians, timestamps ``(T,)`` seconds); outputs carry their unit in
  the name (``_m``, ``_m_s``; errors in ``_cm``, ``_cm_s``).
* A **gap** is either an interval boundary (``interval_id`` changes, or ``pair_mask`` is false)
  or a frame with a non-finite value. The two representations give identical results: a
  non-finite frame is dropped from every frame set and ends the continuous run it sits in, so
  motion pairs, jerk stencils and jaw-crossing detection never reach across it.
* An indicator that is undefined for its input (no motion pair, no interval of eight frames,
  ``L = 0`` or ``J = 0``) is ``nan``; :class:`MotionErrors` excludes such episodes and counts
  them. Nothing here warns.
* Batched helpers work on a list of :class:`~openh_kin.trajectory.Trajectory` and are
  vectorised over all episodes and arms at once (flattened frames with sequence ids), so a
  thousand episodes evaluate in well under a second.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from openh_kin.episode import ARMS, Intervals
from openh_kin.errors import ArgumentError, FormatError
from openh_kin.metrics._common import (
    BoolArray,
    FloatArray,
    IntArray,
    as_float,
    as_mask,
    check_pairs,
    finite_rows,
    interval_array,
    prediction_ok,
    run_ids,
    same_length,
    wsum,
)
from openh_kin.metrics.state import check_no_missing_predictions
from openh_kin.trajectory import Trajectory

__all__ = [
    "DEFAULT_HYSTERESIS_RAD",
    "LDJ_MIN_FRAMES",
    "MotionErrors",
    "MotionIndicators",
    "jaw_closures",
    "jaw_threshold_from_training",
    "jaw_threshold_from_trajectories",
    "log_dimensionless_jerk",
    "mean_speed_m_s",
    "motion_errors",
    "motion_indicators",
    "path_length_m",
]

LDJ_MIN_FRAMES = 8
"""Continuous intervals shorter than this are skipped by LDJ (paper: "at least eight frames")."""

DEFAULT_HYSTERESIS_RAD = math.radians(2.0)
"""Half-width of the jaw-closure hysteresis band (2 degrees); see :func:`jaw_closures`."""

LDJ_ZERO_TOL = 1e-10
"""Dimensionless jerk ``D^5 J / L^2`` at or below this counts as ``J = 0`` (LDJ undefined).

Floating-point rounding leaves a straight constant-velocity run with ``D^5 J / L^2`` near
``1e-20`` instead of 0; any real movement is many orders of magnitude above (minimum-jerk: 720).
"""

LDJ_COMBINE = ("duration_weighted", "pooled")
"""Ways the intervals of an episode combine into one LDJ (see :func:`log_dimensionless_jerk`)."""


def _check_params(
    *,
    min_frames: int | None = None,
    combine: str | None = None,
    hysteresis_rad: float | None = None,
) -> None:
    """Raise :class:`ArgumentError` for an LDJ or closure parameter out of range."""
    if min_frames is not None and min_frames < 5:
        raise ArgumentError(f"min_frames={min_frames} must be >= 5 (two jerk samples per interval)")
    if combine is not None and combine not in LDJ_COMBINE:
        raise ArgumentError(f"combine={combine!r} must be 'duration_weighted' or 'pooled'")
    if hysteresis_rad is not None and not hysteresis_rad >= 0:
        raise ArgumentError(f"hysteresis_rad={hysteresis_rad} must be >= 0")


# ---------------------------------------------------------------------------------------------
# flattened-run cores shared by the single-arm functions and the batched helpers
# ---------------------------------------------------------------------------------------------
def _path_and_time(
    p: FloatArray, t: FloatArray | None, pair_ok: BoolArray, pair_seq: IntArray, n_seq: int
) -> tuple[FloatArray, FloatArray, IntArray]:
    dist = np.linalg.norm(np.diff(p, axis=0), axis=1) if p.shape[0] > 1 else np.zeros(0)
    dist = np.where(pair_ok, dist, 0.0)
    length = wsum(pair_seq, weights=dist, minlength=n_seq)
    count = wsum(pair_seq, weights=pair_ok.astype(np.float64), minlength=n_seq)
    if t is None:
        dur = np.zeros(n_seq)
    else:
        dt = np.where(pair_ok, np.diff(t), 0.0)
        dur = wsum(pair_seq, weights=dt, minlength=n_seq)
    return length, dur, count.astype(np.int64)


def _ldj_runs(
    p: FloatArray, t: FloatArray, run: IntArray, n_runs: int, min_frames: int
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """Duration ``D``, integrated squared jerk ``J`` and path length ``L`` of every run.

    ``p (N, 3)``, ``t (N,)`` and ``run (N,)`` hold only kept frames, in order, with runs
    contiguous. Returns ``D, J, L (n_runs,)`` and ``eligible (n_runs,)`` (at least
    ``min_frames`` frames).

    Jerk: third divided differences ``j_k = 6 p[t_k, t_k+1, t_k+2, t_k+3]`` on the actual
    timestamps, placed at ``c_k = mean(t_k..t_k+3)`` where they are second-order accurate;
    windows never span two runs. ``J`` is the exact integral of ``|j(t)|^2`` for the piecewise-
    linear interpolant of the samples, extended linearly from the first (last) two samples to the
    run's first (last) timestamp, so the whole duration ``D = t_last - t_first`` is covered.
    """
    counts = np.bincount(run, minlength=n_runs) if run.size else np.zeros(n_runs, np.int64)
    eligible = counts >= min_frames
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    ends = starts + counts  # exclusive
    dur = np.zeros(n_runs)
    if n_runs:
        e = eligible
        dur[e] = t[ends[e] - 1] - t[starts[e]]
    # path length per run
    same1 = run[1:] == run[:-1]
    dist = np.where(same1, np.linalg.norm(np.diff(p, axis=0), axis=1), 0.0)
    length = wsum(run[:-1], weights=dist, minlength=n_runs) if run.size > 1 else dur * 0
    jerk_int = np.zeros(n_runs)
    n = p.shape[0]
    if n >= 4 and eligible.any():
        with np.errstate(divide="ignore", invalid="ignore"):
            dt1 = t[1:] - t[:-1]
            d1 = np.diff(p, axis=0) / np.where(same1, dt1, 1.0)[:, None]
            dt2 = t[2:] - t[:-2]
            d2 = np.diff(d1, axis=0) / np.where(dt2 > 0, dt2, 1.0)[:, None]
            dt3 = t[3:] - t[:-3]
            d3 = np.diff(d2, axis=0) / np.where(dt3 > 0, dt3, 1.0)[:, None]
        win = run[3:] == run[:-3]  # window k = frames k..k+3 inside one run
        jk = np.where(win[:, None], 6.0 * d3, 0.0)  # (N-3, 3)
        ck = (t[:-3] + t[1:-2] + t[2:-1] + t[3:]) / 4.0
        # interior pieces between consecutive samples of one run
        if jk.shape[0] > 1:
            pair = win[1:] & win[:-1] & (run[4:] == run[:-4])
            u, v = jk[:-1], jk[1:]
            h = ck[1:] - ck[:-1]
            piece = h * (np.sum(u * u, 1) + np.sum(u * v, 1) + np.sum(v * v, 1)) / 3.0
            piece = np.where(pair, piece, 0.0)
            jerk_int += wsum(run[:-4], weights=piece, minlength=n_runs)
        # end pieces: linear extrapolation of the jerk to the run's first and last timestamp
        r = np.flatnonzero(eligible)
        k0 = starts[r]
        k1 = ends[r] - 4  # last window of the run
        for first, second, edge in ((k0, k0 + 1, starts[r]), (k1, k1 - 1, ends[r] - 1)):
            j1, j2 = jk[first], jk[second]
            c1, c2 = ck[first], ck[second]
            te = t[edge]
            je = j1 + (j2 - j1) * ((te - c1) / (c2 - c1))[:, None]
            h = np.abs(c1 - te)
            jerk_int[r] += h * (np.sum(je * je, 1) + np.sum(je * j1, 1) + np.sum(j1 * j1, 1)) / 3.0
    return dur, jerk_int, length, eligible


def _ldj_from_runs(
    dur: FloatArray,
    jerk_int: FloatArray,
    length: FloatArray,
    eligible: BoolArray,
    run_seq: IntArray,
    n_seq: int,
    combine: str,
) -> FloatArray:
    out = np.full(n_seq, np.nan)
    if combine == "duration_weighted":
        dimless = np.zeros_like(dur)
        ok = eligible & (length > 0)
        dimless[ok] = dur[ok] ** 5 * jerk_int[ok] / length[ok] ** 2
        ok &= dimless > LDJ_ZERO_TOL
        ldj = np.zeros_like(dur)
        ldj[ok] = -np.log(dimless[ok])  # paper: LDJ = -log(D^5 J / L^2)
        wtot = wsum(run_seq[ok], weights=dur[ok], minlength=n_seq)
        vtot = wsum(run_seq[ok], weights=dur[ok] * ldj[ok], minlength=n_seq)
        has = wtot > 0
        out[has] = vtot[has] / wtot[has]
        return out
    if combine == "pooled":
        e = eligible
        d = wsum(run_seq[e], weights=dur[e], minlength=n_seq)
        j = wsum(run_seq[e], weights=jerk_int[e], minlength=n_seq)
        ln = wsum(run_seq[e], weights=length[e], minlength=n_seq)
        ok = ln > 0
        dimless = np.zeros(n_seq)
        dimless[ok] = d[ok] ** 5 * j[ok] / ln[ok] ** 2
        ok &= dimless > LDJ_ZERO_TOL
        out[ok] = -np.log(dimless[ok])
        return out
    raise ArgumentError(f"combine={combine!r} must be 'duration_weighted' or 'pooled'")


def _closures_flat(
    jaw: FloatArray, run: IntArray, seq: IntArray, n_seq: int, threshold: float, hyst: float
) -> FloatArray:
    """Schmitt-trigger downward crossings per sequence; ``jaw``, ``run``, ``seq`` kept frames."""
    n = jaw.shape[0]
    if n == 0:
        return np.zeros(n_seq)
    hi = threshold + hyst
    lo = threshold - hyst
    state = np.where(jaw > hi, 1, np.where(jaw < lo, -1, 0))
    first = np.ones(n, dtype=bool)
    first[1:] = run[1:] != run[:-1]
    init = np.where(jaw >= threshold, 1, -1)
    state = np.where(first & (state == 0), init, state)
    idx = np.where(state != 0, np.arange(n), 0)
    np.maximum.accumulate(idx, out=idx)  # forward fill; each run's first frame is decisive
    filled = state[idx]
    down = (filled[:-1] == 1) & (filled[1:] == -1) & (run[1:] == run[:-1])
    return wsum(seq[1:], weights=down.astype(np.float64), minlength=n_seq)


# ---------------------------------------------------------------------------------------------
# single-arm motion indicators (paper: "Path length and motion indicators")
# ---------------------------------------------------------------------------------------------
def _pairs(p: FloatArray, pair_mask: ArrayLike) -> BoolArray:
    n = p.shape[0]
    pm = as_mask(pair_mask, max(n - 1, 0), "pair_mask")
    fin = finite_rows(p)
    return pm & fin[:-1] & fin[1:] if n > 1 else pm


def path_length_m(position_m: ArrayLike, pair_mask: ArrayLike) -> float:
    """Path length ``L(P) = sum_{(i,j) in A} ||p_j - p_i||_2`` in metres.

    Args:
        position_m: ``(T, 3)`` positions, metres.
        pair_mask: ``(T-1,)`` bool, true where frames ``t, t+1`` are a motion pair (the set
            ``A``: consecutive frames inside one continuous interval, e.g.
            ``Intervals.pair_mask``). Pairs with a non-finite endpoint are dropped.

    Returns:
        Metres (0 when ``A`` is empty).
    """
    p = as_float(position_m, (3,), "position_m")
    ok = _pairs(p, pair_mask)
    if not ok.any():
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0)[ok], axis=1).sum())


def mean_speed_m_s(position_m: ArrayLike, timestamp_s: ArrayLike, pair_mask: ArrayLike) -> float:
    """Episode mean speed: path length over the time spanned by the same pairs, m/s.

    ``v = sum_{(i,j) in A} ||p_j - p_i|| / sum_{(i,j) in A} (tau_j - tau_i)``: distance travelled
    while recorded divided by the recorded moving time (gaps contribute neither).

    Returns:
        m/s; ``nan`` when ``A`` is empty or spans no time.
    """
    p = as_float(position_m, (3,), "position_m")
    ts = as_float(timestamp_s, (), "timestamp_s")
    same_length(p.shape[0], timestamp_s=ts)
    ok = _pairs(p, pair_mask)
    if not ok.any():
        return math.nan
    dt = float(np.diff(ts)[ok].sum())
    if not dt > 0:
        return math.nan
    return float(np.linalg.norm(np.diff(p, axis=0)[ok], axis=1).sum()) / dt


def log_dimensionless_jerk(
    position_m: ArrayLike,
    timestamp_s: ArrayLike,
    interval_id: ArrayLike | Intervals,
    min_frames: int = LDJ_MIN_FRAMES,
    *,
    combine: str = "duration_weighted",
) -> float:
    """Log dimensionless jerk ``LDJ = -ln(D^5 J / L^2)`` of one arm over an episode.

    Per continuous interval of at least ``min_frames`` frames (non-finite frames split
    intervals): ``D`` its duration ``tau_last - tau_first``, ``L`` its path length, ``J`` the
    integral of the squared jerk magnitude, from third divided differences on the actual
    (possibly non-uniform) timestamps (see docs/metrics.md for the stencil). An interval is
    defined when ``L > 0`` and ``J > 0``.

    Args:
        position_m: ``(T, 3)`` positions, metres.
        timestamp_s: ``(T,)`` strictly increasing within each interval, seconds.
        interval_id: ``(T,)`` integer interval of each frame (or an :class:`Intervals`); a change
            of value is a gap.
        min_frames: Shortest interval used (paper: 8; at least 5 for the stencil).
        combine: How the intervals of an episode combine: ``"duration_weighted"`` (default,
            the ``D``-weighted mean of the per-interval LDJ) or ``"pooled"`` (one LDJ from the
            summed ``D``, ``J`` and ``L`` of the eligible intervals). Identical for an episode
            with one eligible interval.

    Returns:
        Natural-log LDJ (dimensionless); ``nan`` when no interval is eligible and defined.

    Raises:
        ArgumentError: ``min_frames < 5`` or an unknown ``combine``.
        FormatError: Shapes do not match, or timestamps do not increase inside an interval.
    """
    _check_params(min_frames=min_frames, combine=combine)
    p = as_float(position_m, (3,), "position_m")
    ts = as_float(timestamp_s, (), "timestamp_s")
    n = p.shape[0]
    same_length(n, timestamp_s=ts)
    ids = interval_array(interval_id, n)
    ok = finite_rows(p) & np.isfinite(ts)
    run = run_ids(np.zeros(n, dtype=np.int64), ids, ok)
    keep = run >= 0
    pk, tk, rk = p[keep], ts[keep], run[keep]
    _check_increasing(tk, rk)
    n_runs = int(rk[-1]) + 1 if rk.size else 0
    d, j, ln, el = _ldj_runs(pk, tk, rk, n_runs, min_frames)
    return float(_ldj_from_runs(d, j, ln, el, np.zeros(n_runs, np.int64), 1, combine)[0])


def _check_increasing(t: FloatArray, run: IntArray) -> None:
    if t.size > 1:
        same = run[1:] == run[:-1]
        bad = same & ~(np.diff(t) > 0)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise FormatError(
                f"timestamps must increase inside an interval; kept frames {i} and {i + 1} have "
                f"{t[i]:.9g} s and {t[i + 1]:.9g} s; repair the clock or split the interval"
            )


def jaw_closures(
    jaw_rad: ArrayLike,
    threshold_rad: float,
    hysteresis_rad: float = DEFAULT_HYSTERESIS_RAD,
    *,
    interval_id: ArrayLike | Intervals | None = None,
) -> int:
    """Number of jaw closures: downward crossings of ``threshold_rad`` with hysteresis.

    A Schmitt trigger per continuous interval (non-finite frames split intervals): the jaw is
    *open* after a frame above ``threshold + hysteresis``, *closed* after a frame below
    ``threshold - hysteresis``, and keeps its state in between; the first frame of an interval
    is open when ``>= threshold``, else closed. Each open-to-closed transition inside an
    interval is one closure; nothing is counted across a gap.

    Args:
        jaw_rad: ``(T,)`` jaw angles, radians.
        threshold_rad: Training-derived threshold (:func:`jaw_threshold_from_training`).
        hysteresis_rad: Half-width of the band (>= 0); 0 counts every crossing of the threshold.
        interval_id: Optional ``(T,)`` interval ids (or :class:`Intervals`); default one interval.

    Returns:
        Closure count.
    """
    _check_params(hysteresis_rad=hysteresis_rad)
    jaw = as_float(jaw_rad, (), "jaw_rad")
    n = jaw.shape[0]
    ids = np.zeros(n, np.int64) if interval_id is None else interval_array(interval_id, n)
    ok = np.isfinite(jaw)
    run = run_ids(np.zeros(n, dtype=np.int64), ids, ok)
    keep = run >= 0
    c = _closures_flat(
        jaw[keep], run[keep], np.zeros(int(keep.sum()), np.int64), 1, threshold_rad, hysteresis_rad
    )
    return int(c[0])


def jaw_threshold_from_training(
    jaw_rad: Sequence[ArrayLike] | NDArray[Any],
    *,
    low_quantile: float = 0.05,
    high_quantile: float = 0.95,
) -> float:
    """Training-derived jaw threshold: midpoint of the robust jaw-angle range, radians.

    ``(Q(low) + Q(high)) / 2`` of all finite training jaw angles (both arms, every frame,
    pooled), with quantiles 0.05 and 0.95 by default so a few outliers do not move it.

    Args:
        jaw_rad: Training jaw angles: one array or a list of arrays of any shape.
        low_quantile: Lower quantile in ``[0, 0.5)``.
        high_quantile: Upper quantile in ``(0.5, 1]``.

    Raises:
        FormatError: No finite training value.
        ArgumentError: Quantiles out of range.
    """
    if not (0.0 <= low_quantile < 0.5 < high_quantile <= 1.0):
        raise ArgumentError(
            f"need 0 <= low_quantile < 0.5 < high_quantile <= 1, got {low_quantile}, "
            f"{high_quantile}"
        )
    if isinstance(jaw_rad, np.ndarray):
        flat = jaw_rad.astype(np.float64).ravel()
    else:
        parts = [np.asarray(a, dtype=np.float64).ravel() for a in jaw_rad]
        flat = np.concatenate(parts) if parts else np.zeros(0)
    flat = flat[np.isfinite(flat)]
    if flat.size == 0:
        raise FormatError("no finite training jaw angle to derive the closure threshold from")
    lo, hi = np.quantile(flat, [low_quantile, high_quantile])
    return float(0.5 * (lo + hi))


def jaw_threshold_from_trajectories(
    trajectories: Sequence[Trajectory],
    *,
    low_quantile: float = 0.05,
    high_quantile: float = 0.95,
) -> float:
    """:func:`jaw_threshold_from_training` over every valid frame with a finite jaw angle.

    The one definition of the training frames behind the closure threshold: both arms of every
    trajectory, frames where ``valid`` is true and the jaw angle is finite (position and
    timestamp do not matter). ``MotionThresholds.from_training`` and ``openh-kin evaluate
    --no-segmentation`` both use it, so the threshold does not depend on that flag.

    Raises:
        FormatError: No such frame.
    """
    jaws = [np.asarray(tr.jaw_rad[tr.valid], dtype=np.float64) for tr in trajectories]
    return jaw_threshold_from_training(jaws, low_quantile=low_quantile, high_quantile=high_quantile)


@dataclass(frozen=True)
class _Flat:
    """Concatenated frames of ``E x A`` sequences (sequence ``s = e * A + a``)."""

    seq: IntArray
    t: FloatArray
    interval: IntArray
    n_seq: int

    @classmethod
    def of(cls, trajs: Sequence[Trajectory]) -> _Flat:
        a = len(ARMS)
        lens = np.array([tr.n_frames for tr in trajs], dtype=np.int64)
        seq = (
            np.concatenate([np.repeat(np.arange(a) + i * a, n) for i, n in enumerate(lens)])
            if lens.size
            else np.zeros(0, np.int64)
        )
        t = (
            np.concatenate([np.tile(tr.timestamp_s, a) for tr in trajs])
            if lens.size
            else np.zeros(0)
        )
        iv = (
            np.concatenate([np.tile(tr.interval_id, a) for tr in trajs])
            if lens.size
            else np.zeros(0, np.int64)
        )
        return cls(seq.astype(np.int64), t, iv.astype(np.int64), len(trajs) * a)


def _cat(trajs: Sequence[Trajectory], attr: str, tail: tuple[int, ...]) -> FloatArray:
    if not trajs:
        return np.zeros((0, *tail))
    return np.concatenate([getattr(tr, attr).reshape(-1, *tail) for tr in trajs])


@dataclass(frozen=True)
class MotionIndicators:
    """Per-episode, per-arm motion indicators of one set of trajectories; ``nan`` undefined.

    Attributes:
        keys: ``(E,)`` episode keys.
        path_m: ``(E, A)`` path length, metres.
        speed_m_s: ``(E, A)`` mean speed, m/s.
        ldj: ``(E, A)`` log dimensionless jerk.
        closures: ``(E, A)`` jaw closure counts (``nan`` for an arm with no frame).
    """

    keys: tuple[str, ...]
    path_m: FloatArray
    speed_m_s: FloatArray
    ldj: FloatArray
    closures: FloatArray


def motion_indicators(
    trajs: Sequence[Trajectory],
    jaw_threshold_rad: float,
    *,
    frame_masks: Sequence[BoolArray] | None = None,
    hysteresis_rad: float = DEFAULT_HYSTERESIS_RAD,
    min_frames: int = LDJ_MIN_FRAMES,
    combine: str = "duration_weighted",
) -> MotionIndicators:
    """Path length, mean speed, LDJ and jaw closures of every episode and arm, vectorised.

    Equal to calling :func:`path_length_m`, :func:`mean_speed_m_s`,
    :func:`log_dimensionless_jerk` and :func:`jaw_closures` per arm with the trajectory's
    intervals, after dropping frames that are invalid, non-finite or false in ``frame_masks``.

    Args:
        trajs: Trajectories.
        jaw_threshold_rad: Training-derived closure threshold.
        frame_masks: Optional ``(A, T)`` masks per trajectory of the frames to use
            (:func:`motion_errors` passes the reference's valid, finite frames); default every
            valid frame.
        hysteresis_rad: Closure hysteresis, see :func:`jaw_closures`.
        min_frames: Shortest LDJ interval, see :func:`log_dimensionless_jerk`.
        combine: LDJ interval combination, see :func:`log_dimensionless_jerk`.
    """
    _check_params(min_frames=min_frames, combine=combine, hysteresis_rad=hysteresis_rad)
    a = len(ARMS)
    e = len(trajs)
    keys = tuple(tr.key for tr in trajs)
    if frame_masks is not None and len(frame_masks) != e:
        raise ArgumentError(f"{len(frame_masks)} frame masks for {e} trajectories")
    fl = _Flat.of(trajs)
    p = _cat(trajs, "position_m", (3,))
    jaw = _cat(trajs, "jaw_rad", ())
    valid = np.concatenate([tr.valid.reshape(-1) for tr in trajs]) if e else np.zeros(0, bool)
    if frame_masks is not None:
        fm = [np.asarray(m, dtype=bool) for m in frame_masks]
        for tr, m in zip(trajs, fm, strict=True):
            if m.shape != (a, tr.n_frames):
                raise ArgumentError(
                    f"{tr.key}: frame mask {m.shape}, expected ({a}, {tr.n_frames})"
                )
        valid = valid & np.concatenate([m.reshape(-1) for m in fm])
    base = valid & np.isfinite(fl.t)
    # positions: path, speed, LDJ
    pos_ok = base & finite_rows(p)
    run = run_ids(fl.seq, fl.interval, pos_ok)
    keep = run >= 0
    pk, tk, rk, sk = p[keep], fl.t[keep], run[keep], fl.seq[keep]
    _check_increasing(tk, rk)
    n_runs = int(rk[-1]) + 1 if rk.size else 0
    if pk.shape[0] > 1:
        pair_ok = rk[1:] == rk[:-1]
        length, dur, npairs = _path_and_time(pk, tk, pair_ok, sk[:-1], fl.n_seq)
    else:
        length, dur, npairs = np.zeros(fl.n_seq), np.zeros(fl.n_seq), np.zeros(fl.n_seq, np.int64)
    speed = np.full(fl.n_seq, np.nan)
    has = (npairs > 0) & (dur > 0)
    speed[has] = length[has] / dur[has]
    d, j, ln, el = _ldj_runs(pk, tk, rk, n_runs, min_frames)
    run_seq = np.zeros(n_runs, dtype=np.int64)
    if n_runs:
        run_seq[rk] = sk
    ldj = _ldj_from_runs(d, j, ln, el, run_seq, fl.n_seq, combine)
    # jaw closures
    jaw_ok = base & np.isfinite(jaw)
    jrun = run_ids(fl.seq, fl.interval, jaw_ok)
    jk = jrun >= 0
    clos = _closures_flat(
        jaw[jk], jrun[jk], fl.seq[jk], fl.n_seq, jaw_threshold_rad, hysteresis_rad
    )
    frames = np.bincount(fl.seq[jk], minlength=fl.n_seq)
    clos = np.where(frames > 0, clos, np.nan)
    return MotionIndicators(
        keys=keys,
        path_m=length.reshape(e, a),
        speed_m_s=speed.reshape(e, a),
        ldj=ldj.reshape(e, a),
        closures=clos.reshape(e, a),
    )


@dataclass(frozen=True)
class MotionErrors:
    """Per-episode absolute errors of the arm-averaged motion indicators.

    The reference indicators and the reference-defined episodes come from the reference alone
    (every valid, finite reference frame), identically for every method.

    Attributes:
        keys: ``(E,)`` episode keys.
        path_cm, speed_cm_s, ldj, closures: ``(E,)`` ``|mean_a x^_a - mean_a x_a|`` over the arms
            where the reference defines the indicator; ``nan`` where the reference defines it on
            no arm (not a reference-defined episode) or the prediction is undefined on one of
            those arms.
        reference_defined: ``{indicator: (E,) bool}``.
        prediction_undefined: ``{indicator: (E,) bool}``: reference-defined, prediction not.
        frames_missing: ``{indicator: (E, A) int}``: valid, finite reference frames where the
            prediction lacks what the indicator needs (position for path, speed and LDJ; jaw
            for closures); they are left out of the prediction's indicator only (0 unless
            computed with ``allow_missing=True``).
        reference, prediction: The indicators themselves.
    """

    keys: tuple[str, ...]
    path_cm: FloatArray
    speed_cm_s: FloatArray
    ldj: FloatArray
    closures: FloatArray
    reference_defined: dict[str, BoolArray]
    prediction_undefined: dict[str, BoolArray]
    frames_missing: dict[str, IntArray]
    reference: MotionIndicators
    prediction: MotionIndicators

    METRICS = ("path_cm", "speed_cm_s", "ldj", "closures")

    def mean(self, metric: str) -> float:
        """MAE over reference-defined episodes where the prediction is defined."""
        v = getattr(self, metric)
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else math.nan

    def n_reference_defined(self, metric: str) -> int:
        """Episodes where the reference defines ``metric`` (the same for every method)."""
        return int(self.reference_defined[metric].sum())

    def n_scored(self, metric: str) -> int:
        """Episodes that enter :meth:`mean`."""
        return int(np.isfinite(getattr(self, metric)).sum())

    def n_prediction_undefined(self, metric: str) -> int:
        """Reference-defined episodes left out because the prediction is undefined there."""
        return int(self.prediction_undefined[metric].sum())

    def n_frames_missing(self, metric: str) -> int:
        """Reference frames left out of this method's indicator (prediction missing)."""
        return int(self.frames_missing[metric].sum())


def motion_errors(
    preds: Sequence[Trajectory],
    refs: Sequence[Trajectory],
    jaw_threshold_rad: float,
    *,
    hysteresis_rad: float = DEFAULT_HYSTERESIS_RAD,
    min_frames: int = LDJ_MIN_FRAMES,
    combine: str = "duration_weighted",
    allow_missing: bool = False,
) -> MotionErrors:
    """Episode errors of path length (cm), mean speed (cm/s), LDJ and closure count.

    The reference indicators use every frame where the reference is valid and finite, inside
    its intervals, whatever the prediction (paper: "LDJ errors use the same reference-defined
    episodes for all methods"). The prediction is evaluated on the same timestamps and
    intervals, on the same frames (paper: "using the same intervals and arm aggregation").
    Per episode, each indicator is averaged over the arms where the reference defines it, for
    prediction and reference alike, and the absolute difference is the episode's error (path
    length and speed converted to cm).

    Missing predictions (see :func:`missing_prediction_frames`) raise unless
    ``allow_missing``; with it, a missing frame leaves the prediction's indicator only (it opens
    a gap there, so the prediction's path, speed, LDJ and closures cover less than the
    reference's) and is counted in :attr:`MotionErrors.frames_missing`.

    Raises:
        FormatError: Pairs do not match, timestamps do not increase inside an interval, or a
            prediction is missing frames and ``allow_missing`` is false.
    """
    check_pairs(preds, refs)
    if not allow_missing:
        check_no_missing_predictions(preds, refs)
    ref_masks = [r.frame_ok() for r in refs]
    pred_masks = []
    miss_pos = []
    miss_jaw = []
    for p, rm in zip(preds, ref_masks, strict=True):
        pos, _, jaw = prediction_ok(p)
        # position and jaw are checked per indicator inside motion_indicators
        pred_masks.append(rm & p.valid)
        miss_pos.append((rm & ~pos).sum(axis=1))
        miss_jaw.append((rm & ~jaw).sum(axis=1))
    # the prediction is evaluated on the reference's timestamps and intervals
    preds_on_ref = [
        Trajectory(
            p.key,
            r.timestamp_s,
            p.position_m,
            p.quat_xyzw,
            p.jaw_rad,
            r.interval_id,
            np.ones_like(r.valid),
        )
        for p, r in zip(preds, refs, strict=True)
    ]
    kw: dict[str, Any] = {
        "hysteresis_rad": hysteresis_rad,
        "min_frames": min_frames,
        "combine": combine,
    }
    ri = motion_indicators(refs, jaw_threshold_rad, frame_masks=ref_masks, **kw)
    pi = motion_indicators(preds_on_ref, jaw_threshold_rad, frame_masks=pred_masks, **kw)
    a = len(ARMS)
    mp = np.asarray(miss_pos, dtype=np.int64).reshape(-1, a)
    mj = np.asarray(miss_jaw, dtype=np.int64).reshape(-1, a)
    out: dict[str, FloatArray] = {}
    ref_def: dict[str, BoolArray] = {}
    pred_undef: dict[str, BoolArray] = {}
    missing: dict[str, IntArray] = {}
    for name, attr, scale in (
        ("path_cm", "path_m", 100.0),
        ("speed_cm_s", "speed_m_s", 100.0),
        ("ldj", "ldj", 1.0),
        ("closures", "closures", 1.0),
    ):
        rv = getattr(ri, attr)
        pv = getattr(pi, attr)
        # path length is defined when the arm has a motion pair (then the speed is finite)
        arm_def = np.isfinite(ri.speed_m_s) if name == "path_cm" else np.isfinite(rv)
        rd = np.asarray(arm_def.any(axis=1), dtype=bool)
        pv_def = np.isfinite(pi.speed_m_s) if name == "path_cm" else np.isfinite(pv)
        bad = np.asarray((arm_def & ~pv_def).any(axis=1) & rd, dtype=bool)
        n = np.maximum(arm_def.sum(axis=1), 1)
        rmean = np.where(arm_def, rv, 0.0).sum(axis=1) / n
        pmean = np.where(arm_def & np.isfinite(pv), pv, 0.0).sum(axis=1) / n
        err = np.where(rd & ~bad, scale * np.abs(pmean - rmean), np.nan)
        out[name] = err
        ref_def[name] = rd
        pred_undef[name] = bad
        m = mj if name == "closures" else mp
        missing[name] = np.where(arm_def, m, 0).astype(np.int64)
    return MotionErrors(
        keys=ri.keys,
        path_cm=out["path_cm"],
        speed_cm_s=out["speed_cm_s"],
        ldj=out["ldj"],
        closures=out["closures"],
        reference_defined=ref_def,
        prediction_undefined=pred_undef,
        frames_missing=missing,
        reference=ri,
        prediction=pi,
    )
