"""The paper's reconstruction metrics and motion indicators, as pure functions over arrays.

Everything here follows "Data and Evaluation" of the paper (sections "Position accuracy",
"Orientation and jaw accuracy", "Path length and motion indicators"); docs/metrics.md gives each
definition with the paper's wording and every choice made where the paper leaves a detail open.

Conventions:

* Inputs are numpy arrays of **one arm** in SI units: positions ``(T, 3)`` metres, quaternions
  ``(T, 4)`` scalar-last ``xyzw``, jaw angles ``(T,)`` radians, timestamps ``(T,)`` seconds.
  Outputs carry the unit the paper reports in their name (``_cm``, ``_deg``, ``_m``, ``_m_s``).
* A **gap** is either an interval boundary (``interval_id`` changes, or ``pair_mask`` is false)
  or a frame with a non-finite value. The two representations give identical results: a
  non-finite frame is dropped from every frame set and ends the continuous run it sits in, so
  motion pairs, jerk stencils and jaw-crossing detection never reach across it.
* A metric that is undefined for its input (empty scoring interval, no motion pair, no
  interval of eight frames, ``L = 0`` or ``J = 0``) is returned as ``nan``; the aggregators
  (:func:`state_errors`, :func:`motion_errors`) exclude such episodes and count them. No
  function here warns.
* Batched helpers work on a list of :class:`Trajectory` (both arms of one episode) and are
  vectorised over all episodes and arms at once (flattened frames with sequence ids), so a
  thousand episodes evaluate in well under a second.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from openh_kin import quaternion
from openh_kin.episode import ARMS, Episode, Intervals
from openh_kin.errors import FormatError

__all__ = [
    "CALIBRATION_S",
    "DEFAULT_HYSTERESIS_RAD",
    "LDJ_MIN_FRAMES",
    "RIGID_MIN_FRAMES",
    "MotionErrors",
    "MotionIndicators",
    "StateErrors",
    "Trajectory",
    "calibrated_mae_cm",
    "calibration_masks",
    "check_no_missing_predictions",
    "jaw_closures",
    "jaw_mae_deg",
    "jaw_threshold_from_training",
    "jaw_threshold_from_trajectories",
    "kabsch",
    "log_dimensionless_jerk",
    "mean_speed_m_s",
    "missing_prediction_frames",
    "motion_errors",
    "motion_indicators",
    "orientation_error_deg",
    "orientation_mae_deg",
    "path_length_m",
    "rigid_mae_cm",
    "state_errors",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

CALIBRATION_S = 1.0
"""Length of the calibration interval: frames with ``tau_t < tau_0 + 1 s`` (paper)."""

LDJ_MIN_FRAMES = 8
"""Continuous intervals shorter than this are skipped by LDJ (paper: "at least eight frames")."""

RIGID_MIN_FRAMES = 3
"""Fewest scoring frames for the rigid metric.

With one or two point pairs (or collinear ones) the Kabsch fit is degenerate: one frame always
scores exactly 0 cm and two score only their distance mismatch, so a short scoring interval
would look perfect. Arms with fewer scoring frames are excluded from the rigid column. With
three or more collinear frames the rotation about their line is not unique, but the minimum
error, which is what is reported, is.
"""

DEFAULT_HYSTERESIS_RAD = math.radians(2.0)
"""Half-width of the jaw-closure hysteresis band (2 degrees); see :func:`jaw_closures`."""

LDJ_ZERO_TOL = 1e-10
"""Dimensionless jerk ``D^5 J / L^2`` at or below this counts as ``J = 0`` (LDJ undefined).

Floating-point rounding leaves a straight constant-velocity run with ``D^5 J / L^2`` near
``1e-20`` instead of 0; any real movement is many orders of magnitude above (minimum-jerk: 720).
"""


# ---------------------------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------------------------
def _as_float(a: ArrayLike, shape_tail: tuple[int, ...], name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = "(T" + "".join(f", {s}" for s in shape_tail) + ")"
        raise FormatError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def _as_mask(a: ArrayLike, n: int, name: str) -> BoolArray:
    m = np.asarray(a)
    if m.dtype != np.bool_:
        raise FormatError(f"{name} must be a boolean mask, got dtype {m.dtype}")
    if m.shape != (n,):
        raise FormatError(f"{name} must have shape ({n},), got {m.shape}")
    return m


def _same_length(n: int, **arrays: NDArray[Any]) -> None:
    for name, a in arrays.items():
        if a.shape[0] != n:
            raise FormatError(f"{name} has {a.shape[0]} frames, expected {n}")


def _finite_rows(a: FloatArray) -> BoolArray:
    if a.ndim == 1:
        return np.isfinite(a)
    return np.asarray(np.all(np.isfinite(a), axis=tuple(range(1, a.ndim))), dtype=bool)


def _wsum(index: IntArray, *, weights: NDArray[Any], minlength: int) -> FloatArray:
    """``np.bincount`` with weights, typed: per-bin sums of ``weights``, length ``minlength``."""
    return np.asarray(np.bincount(index, weights=weights, minlength=minlength), dtype=np.float64)


def _interval_array(interval_id: ArrayLike | Intervals, n: int) -> IntArray:
    if isinstance(interval_id, Intervals):
        ids = interval_id.interval_id
    else:
        ids = np.asarray(interval_id)
        if not np.issubdtype(ids.dtype, np.integer):
            raise FormatError(f"interval_id must be integers, got dtype {ids.dtype}")
    if ids.shape != (n,):
        raise FormatError(f"interval_id must have shape ({n},), got {ids.shape}")
    return ids.astype(np.int64, copy=False)


# ---------------------------------------------------------------------------------------------
# Kabsch alignment and state metrics (paper: "Position accuracy")
# ---------------------------------------------------------------------------------------------
def _kabsch_batch(x: FloatArray, y: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Weighted Kabsch for ``B`` point sets: ``x, y (B, N, 3)``, weights ``w (B, N)`` in {0, 1}.

    Returns ``R (B, 3, 3)`` and ``t (B, 3)`` with ``R x + t ≈ y``. A set with zero total weight
    gets the identity and zero translation.
    """
    n = w.sum(axis=1)
    safe = np.where(n > 0, n, 1.0)
    x0 = np.where(w[..., None] > 0, x, 0.0)
    y0 = np.where(w[..., None] > 0, y, 0.0)
    mx = np.einsum("bn,bnk->bk", w, x0) / safe[:, None]
    my = np.einsum("bn,bnk->bk", w, y0) / safe[:, None]
    xc = (x0 - mx[:, None, :]) * w[..., None]
    yc = (y0 - my[:, None, :]) * w[..., None]
    h = np.einsum("bni,bnj->bij", xc, yc)  # H = sum (x - mx)(y - my)^T
    u, _, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    d = np.where(np.linalg.det(v @ np.swapaxes(u, -1, -2)) < 0, -1.0, 1.0)
    dm = np.zeros((h.shape[0], 3, 3))
    dm[:, 0, 0] = 1.0
    dm[:, 1, 1] = 1.0
    dm[:, 2, 2] = d
    r = v @ dm @ np.swapaxes(u, -1, -2)  # R = V D U^T
    r[n <= 0] = np.eye(3)
    t = my - np.einsum("bij,bj->bi", r, mx)  # t = my - R mx
    t[n <= 0] = 0.0
    return r, t


def kabsch(x: ArrayLike, y: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Least-squares rotation and translation (no scale) mapping points ``x`` onto ``y``.

    Centres both sets, ``H = sum (x_i - mx)(y_i - my)^T = U S V^T``,
    ``R = V diag(1, 1, sign det(V U^T)) U^T`` (a proper rotation, never a reflection) and
    ``t = my - R mx``, so ``R @ x_i + t`` is the closest rigid image of ``x_i`` to ``y_i``
    (Kabsch 1976; paper, "Position accuracy"). For fewer than three non-collinear points the
    rotation is not unique; one minimiser is returned.

    Args:
        x: ``(N, 3)`` points to move.
        y: ``(N, 3)`` target points, same order.

    Returns:
        ``R`` ``(3, 3)`` and ``t`` ``(3,)``.

    Raises:
        FormatError: Shapes differ or are not ``(N, 3)``, ``N = 0``, or a value is not finite.
    """
    xa = _as_float(x, (3,), "x")
    ya = _as_float(y, (3,), "y")
    if xa.shape != ya.shape:
        raise FormatError(f"x and y must have the same shape, got {xa.shape} and {ya.shape}")
    if xa.shape[0] == 0:
        raise FormatError("kabsch needs at least one point pair, got 0")
    if not (np.all(np.isfinite(xa)) and np.all(np.isfinite(ya))):
        raise FormatError("kabsch got non-finite points; drop those frames first")
    r, t = _kabsch_batch(xa[None], ya[None], np.ones((1, xa.shape[0])))
    return r[0], t[0]


def calibration_masks(
    timestamp_s: ArrayLike, calibration_s: float = CALIBRATION_S
) -> tuple[BoolArray, BoolArray]:
    """Calibration interval ``C`` (``tau_t < tau_0 + 1 s``) and scoring interval ``S`` (the rest).

    ``tau_0`` is the episode's first timestamp.

    Args:
        timestamp_s: ``(T,)`` seconds.
        calibration_s: Length of ``C`` in seconds (paper: 1).

    Returns:
        ``(C, S)``, two ``(T,)`` boolean masks that partition the frames.
    """
    ts = _as_float(timestamp_s, (), "timestamp_s")
    if ts.size == 0:
        return np.zeros(0, dtype=bool), np.zeros(0, dtype=bool)
    c = ts < ts[0] + calibration_s
    return c, ~c


def _mae_cm(pred: FloatArray, ref: FloatArray, mask: BoolArray) -> float:
    # paper eq. (Position accuracy): E_p = 100 / (3|S|) sum_{t in S} ||p~_t - p_t||_1
    n = int(mask.sum())
    if n == 0:
        return math.nan
    return float(100.0 * np.abs(pred[mask] - ref[mask]).sum() / (3.0 * n))


def rigid_mae_cm(pred_m: ArrayLike, ref_m: ArrayLike, scoring_mask: ArrayLike) -> float:
    """Coordinate MAE in cm after Kabsch rotation + translation of the prediction on ``S``.

    The rigid transform is fitted on the scoring frames only and applied to them;
    ``E = 100 / (3|S|) sum_{t in S} ||R p^_t + t - p_t||_1``.

    Args:
        pred_m: ``(T, 3)`` predicted positions, metres.
        ref_m: ``(T, 3)`` recorded positions, metres.
        scoring_mask: ``(T,)`` bool, the scoring interval ``S``.

    Returns:
        MAE in centimetres; ``nan`` when fewer than :data:`RIGID_MIN_FRAMES` (3) scoring frames
        have finite prediction and reference (with one or two, the fit is degenerate: one frame
        scores exactly 0). With collinear frames the rotation is not unique; the minimum error
        returned is.

    Raises:
        FormatError: Shapes do not match.
    """
    p = _as_float(pred_m, (3,), "pred_m")
    r = _as_float(ref_m, (3,), "ref_m")
    _same_length(p.shape[0], ref_m=r)
    s = _as_mask(scoring_mask, p.shape[0], "scoring_mask") & _finite_rows(p) & _finite_rows(r)
    if int(s.sum()) < RIGID_MIN_FRAMES:
        return math.nan
    rot, t = _kabsch_batch(p[None, s], r[None, s], np.ones((1, int(s.sum()))))
    aligned = p[s] @ rot[0].T + t[0]
    return _mae_cm(aligned, r[s], np.ones(aligned.shape[0], dtype=bool))


def calibrated_mae_cm(
    pred_m: ArrayLike, ref_m: ArrayLike, calibration_mask: ArrayLike, scoring_mask: ArrayLike
) -> float:
    """Coordinate MAE in cm on ``S`` after subtracting the mean prediction residual on ``C``.

    ``p~_t = p^_t - mean_{c in C}(p^_c - p_c)``; translation only.

    Args:
        pred_m: ``(T, 3)`` predicted positions, metres.
        ref_m: ``(T, 3)`` recorded positions, metres.
        calibration_mask: ``(T,)`` bool, the calibration interval ``C``.
        scoring_mask: ``(T,)`` bool, the scoring interval ``S``.

    Returns:
        MAE in centimetres; ``nan`` when ``C`` or ``S`` has no frame with finite prediction and
        reference.

    Raises:
        FormatError: Shapes do not match.
    """
    p = _as_float(pred_m, (3,), "pred_m")
    r = _as_float(ref_m, (3,), "ref_m")
    n = p.shape[0]
    _same_length(n, ref_m=r)
    ok = _finite_rows(p) & _finite_rows(r)
    c = _as_mask(calibration_mask, n, "calibration_mask") & ok
    s = _as_mask(scoring_mask, n, "scoring_mask") & ok
    if not c.any() or not s.any():
        return math.nan
    offset = (p[c] - r[c]).mean(axis=0)
    return _mae_cm(p - offset, r, s)


def orientation_error_deg(q_pred_xyzw: ArrayLike, q_ref_xyzw: ArrayLike) -> FloatArray:
    """Per-frame orientation error ``(360/π) arccos(|<q^_t, q_t>|)`` in degrees, ``(T,)``.

    Both quaternions are normalised first; the sign of either is irrelevant. The value is
    computed as ``(360/π) atan2(|vec(q^* ⊗ q)|, |scalar(q^* ⊗ q)|)``, which equals the paper's
    ``arccos`` form for unit quaternions and keeps full precision near 0 and 180 degrees.

    Args:
        q_pred_xyzw: ``(T, 4)`` predicted quaternions, scalar last.
        q_ref_xyzw: ``(T, 4)`` recorded quaternions, scalar last.

    Returns:
        ``(T,)`` degrees in ``[0, 180]``; ``nan`` where either quaternion is non-finite or has
        norm below ``1e-12`` (an invalid recorded state).

    Raises:
        FormatError: Shapes do not match.
    """
    a = _as_float(q_pred_xyzw, (4,), "q_pred_xyzw")
    b = _as_float(q_ref_xyzw, (4,), "q_ref_xyzw")
    _same_length(a.shape[0], q_ref_xyzw=b)
    return _orientation_error_deg(a, b)


def _orientation_error_deg(a: FloatArray, b: FloatArray) -> FloatArray:
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    ok = np.isfinite(na) & np.isfinite(nb) & (na > 1e-12) & (nb > 1e-12)
    ua = np.where(ok[..., None], a, 0.0) / np.where(ok, na, 1.0)[..., None]
    ub = np.where(ok[..., None], b, 0.0) / np.where(ok, nb, 1.0)[..., None]
    # (360/π) arccos|<q^, q>| = degrees of the geodesic angle 2 atan2(|vec(q^* ⊗ q)|, |w|)
    ang = np.degrees(quaternion.geodesic_angle(ua, ub))
    return np.where(ok, ang, np.nan)


def orientation_mae_deg(
    q_pred_xyzw: ArrayLike, q_ref_xyzw: ArrayLike, scoring_mask: ArrayLike
) -> float:
    """Mean of :func:`orientation_error_deg` over the scoring frames with a defined error.

    Returns ``nan`` when no scoring frame has a defined error.
    """
    e = orientation_error_deg(q_pred_xyzw, q_ref_xyzw)
    s = _as_mask(scoring_mask, e.shape[0], "scoring_mask") & np.isfinite(e)
    return float(e[s].mean()) if s.any() else math.nan


def jaw_mae_deg(pred_rad: ArrayLike, ref_rad: ArrayLike, scoring_mask: ArrayLike) -> float:
    """Jaw-angle MAE on the scoring interval, converted to degrees.

    Args:
        pred_rad: ``(T,)`` predicted jaw angles, radians.
        ref_rad: ``(T,)`` recorded jaw angles, radians.
        scoring_mask: ``(T,)`` bool, the scoring interval ``S``.

    Returns:
        Degrees; ``nan`` when no scoring frame has finite prediction and reference.
    """
    p = _as_float(pred_rad, (), "pred_rad")
    r = _as_float(ref_rad, (), "ref_rad")
    _same_length(p.shape[0], ref_rad=r)
    s = _as_mask(scoring_mask, p.shape[0], "scoring_mask") & np.isfinite(p) & np.isfinite(r)
    if not s.any():
        return math.nan
    return float(np.degrees(np.abs(p[s] - r[s]).mean()))


# ---------------------------------------------------------------------------------------------
# flattened-run cores shared by the single-arm functions and the batched helpers
# ---------------------------------------------------------------------------------------------
def _run_ids(seq_id: IntArray, interval_id: IntArray, ok: BoolArray) -> IntArray:
    """Global run id per frame (``-1`` for excluded frames) of concatenated sequences.

    A run is a maximal stretch of ``ok`` frames of one sequence and one interval.
    """
    n = ok.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    start = ok.copy()
    start[1:] &= ~(ok[:-1] & (seq_id[1:] == seq_id[:-1]) & (interval_id[1:] == interval_id[:-1]))
    run = np.cumsum(start) - 1
    return np.where(ok, run, -1).astype(np.int64)


def _path_and_time(
    p: FloatArray, t: FloatArray | None, pair_ok: BoolArray, pair_seq: IntArray, n_seq: int
) -> tuple[FloatArray, FloatArray, IntArray]:
    dist = np.linalg.norm(np.diff(p, axis=0), axis=1) if p.shape[0] > 1 else np.zeros(0)
    dist = np.where(pair_ok, dist, 0.0)
    length = _wsum(pair_seq, weights=dist, minlength=n_seq)
    count = _wsum(pair_seq, weights=pair_ok.astype(np.float64), minlength=n_seq)
    if t is None:
        dur = np.zeros(n_seq)
    else:
        dt = np.where(pair_ok, np.diff(t), 0.0)
        dur = _wsum(pair_seq, weights=dt, minlength=n_seq)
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
    length = _wsum(run[:-1], weights=dist, minlength=n_runs) if run.size > 1 else dur * 0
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
            jerk_int += _wsum(run[:-4], weights=piece, minlength=n_runs)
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
        wsum = _wsum(run_seq[ok], weights=dur[ok], minlength=n_seq)
        vsum = _wsum(run_seq[ok], weights=dur[ok] * ldj[ok], minlength=n_seq)
        has = wsum > 0
        out[has] = vsum[has] / wsum[has]
        return out
    if combine == "pooled":
        e = eligible
        d = _wsum(run_seq[e], weights=dur[e], minlength=n_seq)
        j = _wsum(run_seq[e], weights=jerk_int[e], minlength=n_seq)
        ln = _wsum(run_seq[e], weights=length[e], minlength=n_seq)
        ok = ln > 0
        dimless = np.zeros(n_seq)
        dimless[ok] = d[ok] ** 5 * j[ok] / ln[ok] ** 2
        ok &= dimless > LDJ_ZERO_TOL
        out[ok] = -np.log(dimless[ok])
        return out
    raise ValueError(f"combine={combine!r} must be 'duration_weighted' or 'pooled'")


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
    return _wsum(seq[1:], weights=down.astype(np.float64), minlength=n_seq)


# ---------------------------------------------------------------------------------------------
# single-arm motion indicators (paper: "Path length and motion indicators")
# ---------------------------------------------------------------------------------------------
def _pairs(p: FloatArray, pair_mask: ArrayLike) -> BoolArray:
    n = p.shape[0]
    pm = _as_mask(pair_mask, max(n - 1, 0), "pair_mask")
    fin = _finite_rows(p)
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
    p = _as_float(position_m, (3,), "position_m")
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
    p = _as_float(position_m, (3,), "position_m")
    ts = _as_float(timestamp_s, (), "timestamp_s")
    _same_length(p.shape[0], timestamp_s=ts)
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
        ValueError: ``min_frames < 5`` or an unknown ``combine``.
        FormatError: Shapes do not match, or timestamps do not increase inside an interval.
    """
    if min_frames < 5:
        raise ValueError(f"min_frames={min_frames} must be >= 5 (two jerk samples per interval)")
    if combine not in ("duration_weighted", "pooled"):
        raise ValueError(f"combine={combine!r} must be 'duration_weighted' or 'pooled'")
    p = _as_float(position_m, (3,), "position_m")
    ts = _as_float(timestamp_s, (), "timestamp_s")
    n = p.shape[0]
    _same_length(n, timestamp_s=ts)
    ids = _interval_array(interval_id, n)
    ok = _finite_rows(p) & np.isfinite(ts)
    run = _run_ids(np.zeros(n, dtype=np.int64), ids, ok)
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
    if not hysteresis_rad >= 0:
        raise ValueError(f"hysteresis_rad={hysteresis_rad} must be >= 0")
    jaw = _as_float(jaw_rad, (), "jaw_rad")
    n = jaw.shape[0]
    ids = np.zeros(n, np.int64) if interval_id is None else _interval_array(interval_id, n)
    ok = np.isfinite(jaw)
    run = _run_ids(np.zeros(n, dtype=np.int64), ids, ok)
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
        ValueError: Quantiles out of range.
    """
    if not (0.0 <= low_quantile < 0.5 < high_quantile <= 1.0):
        raise ValueError(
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


# ---------------------------------------------------------------------------------------------
# batched, both arms: trajectories, state errors, motion indicators and their errors
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Trajectory:
    """States of both arms over one episode (a reference or a reconstruction).

    Attributes:
        key: Episode key.
        timestamp_s: ``(T,)`` seconds.
        position_m: ``(A, T, 3)`` metres, arms in ``ARMS`` order.
        quat_xyzw: ``(A, T, 4)`` scalar-last quaternions.
        jaw_rad: ``(A, T)`` radians.
        interval_id: ``(T,)`` int64 recording intervals (a change is a gap).
        valid: ``(A, T)`` bool; false frames are excluded (as if non-finite).
    """

    key: str
    timestamp_s: FloatArray
    position_m: FloatArray
    quat_xyzw: FloatArray
    jaw_rad: FloatArray
    interval_id: IntArray
    valid: BoolArray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))

    def __post_init__(self) -> None:
        ts = np.asarray(self.timestamp_s, dtype=np.float64)
        t = ts.shape[0]
        a = len(ARMS)
        p = np.asarray(self.position_m, dtype=np.float64)
        q = np.asarray(self.quat_xyzw, dtype=np.float64)
        j = np.asarray(self.jaw_rad, dtype=np.float64)
        ids = _interval_array(self.interval_id, t)
        v = np.asarray(self.valid, dtype=bool)
        if v.size == 0:
            v = np.ones((a, t), dtype=bool)
        if p.shape != (a, t, 3) or q.shape != (a, t, 4) or j.shape != (a, t) or v.shape != (a, t):
            raise FormatError(
                f"{self.key}: expected position (2,{t},3), quat (2,{t},4), jaw (2,{t}), valid "
                f"(2,{t}); got {p.shape}, {q.shape}, {j.shape}, {v.shape}"
            )
        for name, val in (
            ("timestamp_s", ts),
            ("position_m", p),
            ("quat_xyzw", q),
            ("jaw_rad", j),
            ("interval_id", ids),
            ("valid", v),
        ):
            object.__setattr__(self, name, val)

    @classmethod
    def from_episode(cls, episode: Episode) -> Trajectory:
        """The recorded states of an :class:`~openh_kin.episode.Episode`."""
        return cls(
            key=episode.key,
            timestamp_s=episode.timestamp_s,
            position_m=episode.position_m,
            quat_xyzw=episode.quat_xyzw,
            jaw_rad=episode.jaw_rad,
            interval_id=episode.intervals.interval_id,
            valid=episode.valid,
        )

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.timestamp_s.shape[0])

    def frame_ok(self) -> BoolArray:
        """``(A, T)``: valid and every value finite."""
        return np.asarray(
            self.valid
            & np.all(np.isfinite(self.position_m), axis=-1)
            & np.all(np.isfinite(self.quat_xyzw), axis=-1)
            & np.isfinite(self.jaw_rad)
            & np.isfinite(self.timestamp_s)[None, :],
            dtype=bool,
        )


def _check_pairs(preds: Sequence[Trajectory], refs: Sequence[Trajectory]) -> None:
    if len(preds) != len(refs):
        raise FormatError(f"{len(preds)} predictions for {len(refs)} reference episodes")
    for p, r in zip(preds, refs, strict=True):
        if p.n_frames != r.n_frames:
            raise FormatError(
                f"{r.key}: prediction has {p.n_frames} frames, reference {r.n_frames}; "
                "predictions must use the reference's frames and timestamps"
            )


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
class StateErrors:
    """Per-episode, per-arm state errors; ``nan`` where undefined.

    Which arms and episodes are scored is decided by the reference alone, identically for every
    method; a prediction can only lose frames or episodes, and every loss is counted here.

    Attributes:
        keys: ``(E,)`` episode keys.
        rigid_cm, calibrated_cm, orientation_deg, jaw_deg: ``(E, A)``; ``nan`` where the
            reference does not define the metric or the prediction has no frame to score.
        included: ``(E,)`` bool: the reference has an arm with non-empty calibration and scoring
            intervals (paper: "State metrics require nonempty calibration and scoring
            intervals").
        reference_defined: ``{metric: (E, A) bool}``: the reference defines the metric on this
            arm (the arm has reference frames in ``C`` and ``S``; the rigid metric also needs
            at least :data:`RIGID_MIN_FRAMES` scoring frames).
        prediction_undefined: ``{metric: (E,) bool}``: a reference-defined episode where the
            prediction leaves the metric undefined on a reference-defined arm (every frame it
            needs is missing); such episodes are left out of :meth:`mean` and counted.
        frames_scored: ``{metric: (E, A) int}``: scoring frames that entered the metric.
        frames_missing: ``{metric: (E, A) int}``: reference-usable frames of the metric's
            intervals (``S``; ``C`` and ``S`` for ``calibrated_cm``) on reference-defined arms
            where the prediction is missing (non-finite, zero quaternion, or invalid). Always
            0 unless the errors were computed with ``allow_missing=True``.
    """

    keys: tuple[str, ...]
    rigid_cm: FloatArray
    calibrated_cm: FloatArray
    orientation_deg: FloatArray
    jaw_deg: FloatArray
    included: BoolArray
    reference_defined: dict[str, BoolArray]
    prediction_undefined: dict[str, BoolArray]
    frames_scored: dict[str, IntArray]
    frames_missing: dict[str, IntArray]

    METRICS = ("rigid_cm", "calibrated_cm", "orientation_deg", "jaw_deg")

    def episode(self, metric: str) -> FloatArray:
        """``(E,)`` mean of ``metric`` over the reference-defined arms.

        ``nan`` for an episode the reference does not define, or where the prediction leaves a
        reference-defined arm undefined (:attr:`prediction_undefined`).
        """
        v = np.where(self.reference_defined[metric], getattr(self, metric), np.nan)
        out = _nanmean_rows(v)
        out[self.prediction_undefined[metric]] = np.nan
        return out

    def mean(self, metric: str) -> float:
        """Mean over scored episodes of the arm-averaged ``metric`` (paper's aggregation)."""
        e = self.episode(metric)
        e = e[np.isfinite(e)]
        return float(e.mean()) if e.size else math.nan

    @property
    def n_excluded(self) -> int:
        """Episodes without a non-empty calibration and scoring interval (reference)."""
        return int((~self.included).sum())

    def n_reference_defined(self, metric: str) -> int:
        """Episodes where the reference defines ``metric`` on at least one arm."""
        return int(self.reference_defined[metric].any(axis=1).sum())

    def n_scored(self, metric: str) -> int:
        """Episodes that enter :meth:`mean`."""
        return int(np.isfinite(self.episode(metric)).sum())

    def n_prediction_undefined(self, metric: str) -> int:
        """Reference-defined episodes left out because the prediction is undefined there."""
        return int(self.prediction_undefined[metric].sum())

    def n_frames_missing(self, metric: str) -> int:
        """Reference-usable frames excluded because the prediction is missing."""
        return int(self.frames_missing[metric].sum())


def _nanmean_rows(v: FloatArray) -> FloatArray:
    fin = np.isfinite(v)
    n = fin.sum(axis=-1)
    s = np.where(fin, v, 0.0).sum(axis=-1)
    out = np.full(v.shape[:-1], np.nan)
    out[n > 0] = s[n > 0] / n[n > 0]
    return out


def _prediction_ok(p: Trajectory) -> tuple[BoolArray, BoolArray, BoolArray]:
    """``(A, T)`` masks of frames where the prediction has a position, orientation and jaw."""
    nq = np.linalg.norm(p.quat_xyzw, axis=-1)
    pos = p.valid & np.all(np.isfinite(p.position_m), axis=-1)
    ori = p.valid & np.isfinite(nq) & (nq > 1e-12)
    jaw = p.valid & np.isfinite(p.jaw_rad)
    return pos, ori, jaw


def missing_prediction_frames(preds: Sequence[Trajectory], refs: Sequence[Trajectory]) -> IntArray:
    """``(E, A)`` count of frames the reference can score but the prediction lacks.

    A frame is missing when the reference frame is valid and finite
    (:meth:`Trajectory.frame_ok`) and the prediction's position, quaternion (non-finite or
    zero norm) or jaw is unusable there, or the prediction marks it invalid.

    Raises:
        FormatError: Predictions and references do not pair up.
    """
    _check_pairs(preds, refs)
    out = np.zeros((len(refs), len(ARMS)), dtype=np.int64)
    for i, (p, r) in enumerate(zip(preds, refs, strict=True)):
        pos, ori, jaw = _prediction_ok(p)
        out[i] = (r.frame_ok() & ~(pos & ori & jaw)).sum(axis=1)
    return out


def check_no_missing_predictions(
    preds: Sequence[Trajectory], refs: Sequence[Trajectory], *, method: str = "prediction"
) -> None:
    """Raise unless every frame the reference can score has a prediction.

    Raises:
        FormatError: Naming the method, the first episode and arm with missing frames, how many
            frames are missing there and in total, and the ``allow_missing`` opt-in.
    """
    miss = missing_prediction_frames(preds, refs)
    if not miss.any():
        return
    i, a = (int(x) for x in np.argwhere(miss > 0)[0])
    usable = int(refs[i].frame_ok()[a].sum())
    n_bad = int((miss > 0).sum())
    raise FormatError(
        f"{method}: episode {refs[i].key} arm {ARMS[a]}: {int(miss[i, a])} of {usable} "
        f"reference frames have no prediction (NaN position, quaternion or jaw); "
        f"{int(miss.sum())} frames over {n_bad} episode arms in all. Predict every frame, or "
        "pass allow_missing=True (openh-kin evaluate --allow-missing) to score the predicted "
        "frames only; the exclusions are then counted and shown per method and column"
    )


def state_errors(
    preds: Sequence[Trajectory],
    refs: Sequence[Trajectory],
    *,
    calibration_s: float = CALIBRATION_S,
    allow_missing: bool = False,
) -> StateErrors:
    """Rigid, calibrated, orientation and jaw errors of every episode and arm, vectorised.

    The reference alone decides what is scored: an **arm** is reference-defined when the
    reference has valid, finite frames in both its calibration interval ``C`` and scoring
    interval ``S`` (by timestamp); the rigid metric also needs at least
    :data:`RIGID_MIN_FRAMES` such scoring frames (fewer make the Kabsch fit degenerate). An
    **episode** is included when at least one arm is reference-defined.

    Missing predictions (a reference-usable frame where the prediction's position, quaternion or
    jaw is non-finite, the quaternion is zero, or the prediction is invalid) raise unless
    ``allow_missing``; with it, those frames leave the metric that needs them, are counted in
    :attr:`StateErrors.frames_missing`, and an arm left with no frame to score makes the episode
    :attr:`StateErrors.prediction_undefined` for that metric.

    Args:
        preds: Reconstructions, one per reference, same frames.
        refs: Recorded trajectories.
        calibration_s: Calibration interval length (paper: 1 s).
        allow_missing: Score the predicted frames only instead of raising.

    Returns:
        :class:`StateErrors` with ``(E, A)`` arrays.

    Raises:
        FormatError: Pairs do not match, or a prediction is missing frames and
            ``allow_missing`` is false.
    """
    _check_pairs(preds, refs)
    if not allow_missing:
        check_no_missing_predictions(preds, refs)
    a = len(ARMS)
    e = len(refs)
    keys = tuple(r.key for r in refs)
    metrics = StateErrors.METRICS
    if e == 0:
        z = np.zeros((0, a))
        zb = np.zeros((0, a), dtype=bool)
        zi = np.zeros((0, a), dtype=np.int64)
        return StateErrors(
            keys,
            z,
            z,
            z,
            z,
            np.zeros(0, dtype=bool),
            {m: zb for m in metrics},
            {m: np.zeros(0, dtype=bool) for m in metrics},
            {m: zi for m in metrics},
            {m: zi for m in metrics},
        )
    t_max = max(r.n_frames for r in refs)
    b = e * a
    shape = (b, t_max)
    pp = np.zeros((*shape, 3))
    rp = np.zeros((*shape, 3))
    pq = np.zeros((*shape, 4))
    rq = np.zeros((*shape, 4))
    pj = np.zeros(shape)
    rj = np.zeros(shape)
    ok = np.zeros(shape, dtype=bool)
    cal = np.zeros(shape, dtype=bool)
    p_pos = np.zeros(shape, dtype=bool)
    p_ori = np.zeros(shape, dtype=bool)
    p_jaw = np.zeros(shape, dtype=bool)
    for i, (p, r) in enumerate(zip(preds, refs, strict=True)):
        n = r.n_frames
        sl = slice(i * a, (i + 1) * a)
        pp[sl, :n] = p.position_m
        rp[sl, :n] = r.position_m
        pq[sl, :n] = p.quat_xyzw
        rq[sl, :n] = r.quat_xyzw
        pj[sl, :n] = p.jaw_rad
        rj[sl, :n] = r.jaw_rad
        ok[sl, :n] = r.frame_ok()
        p_pos[sl, :n], p_ori[sl, :n], p_jaw[sl, :n] = _prediction_ok(p)
        if n:
            cal[sl, :n] = (r.timestamp_s < r.timestamp_s[0] + calibration_s)[None, :]
    # --- the reference alone: which arms define which metric (paper: nonempty C and S)
    rq_n = np.linalg.norm(rq, axis=-1)
    ref_ori = ok & (rq_n > 1e-12)
    arm_in = (ok & cal).any(axis=1) & (ok & ~cal).any(axis=1)
    ref_def = {
        "rigid_cm": arm_in & ((ok & ~cal).sum(axis=1) >= RIGID_MIN_FRAMES),
        "calibrated_cm": arm_in,
        "orientation_deg": arm_in & (ref_ori & ~cal).any(axis=1),
        "jaw_deg": arm_in,
    }
    # --- the frames each metric scores: reference usable and prediction present
    pos_ok = ok & p_pos
    pp = np.where(pos_ok[..., None], pp, 0.0)
    rp = np.where(pos_ok[..., None], rp, 0.0)
    c_mask = pos_ok & cal
    s_mask = pos_ok & ~cal
    n_s = s_mask.sum(axis=1)
    n_c = c_mask.sum(axis=1)
    # rigid: Kabsch rotation + translation fitted on S (paper, "Position accuracy")
    rot, tr = _kabsch_batch(pp, rp, s_mask.astype(np.float64))
    aligned = np.einsum("bij,btj->bti", rot, pp) + tr[:, None, :]
    abs_r = np.where(s_mask[..., None], np.abs(aligned - rp), 0.0).sum(axis=(1, 2))
    rigid = np.full(b, np.nan)
    sel = ref_def["rigid_cm"] & (n_s >= RIGID_MIN_FRAMES)
    rigid[sel] = 100.0 * abs_r[sel] / (3.0 * n_s[sel])
    # calibrated: subtract the mean prediction residual on C
    off = np.where(c_mask[..., None], pp - rp, 0.0).sum(axis=1) / np.maximum(n_c, 1)[:, None]
    abs_c = np.where(s_mask[..., None], np.abs(pp - off[:, None, :] - rp), 0.0).sum(axis=(1, 2))
    calib = np.full(b, np.nan)
    sel = ref_def["calibrated_cm"] & (n_s > 0) & (n_c > 0)
    calib[sel] = 100.0 * abs_c[sel] / (3.0 * n_s[sel])
    # orientation and jaw on S, independent of position alignment
    oe = _orientation_error_deg(pq, rq)
    o_mask = ref_ori & p_ori & ~cal
    n_o = o_mask.sum(axis=1)
    orient = np.full(b, np.nan)
    sel = ref_def["orientation_deg"] & (n_o > 0)
    orient[sel] = np.where(o_mask, oe, 0.0).sum(axis=1)[sel] / n_o[sel]
    j_mask = ok & p_jaw & ~cal
    n_j = j_mask.sum(axis=1)
    jaw = np.full(b, np.nan)
    jsum = np.where(j_mask, np.abs(np.where(j_mask, pj - rj, 0.0)), 0.0).sum(axis=1)
    sel = ref_def["jaw_deg"] & (n_j > 0)
    jaw[sel] = np.degrees(jsum[sel] / n_j[sel])
    values = {"rigid_cm": rigid, "calibrated_cm": calib, "orientation_deg": orient, "jaw_deg": jaw}
    scored = {"rigid_cm": n_s, "calibrated_cm": n_s, "orientation_deg": n_o, "jaw_deg": n_j}
    missing = {
        "rigid_cm": ok & ~cal & ~p_pos,
        "calibrated_cm": ok & ~p_pos,
        "orientation_deg": ref_ori & ~cal & ~p_ori,
        "jaw_deg": ok & ~cal & ~p_jaw,
    }
    pred_undef: dict[str, BoolArray] = {}
    n_scored: dict[str, IntArray] = {}
    n_missing: dict[str, IntArray] = {}
    for m in metrics:
        rd = ref_def[m]
        pred_undef[m] = np.asarray(
            (rd & ~np.isfinite(values[m])).reshape(e, a).any(axis=1), dtype=bool
        )
        n_scored[m] = np.where(rd, scored[m], 0).reshape(e, a).astype(np.int64)
        n_missing[m] = np.where(rd, missing[m].sum(axis=1), 0).reshape(e, a).astype(np.int64)
    included = np.asarray(arm_in.reshape(e, a).any(axis=1), dtype=bool)
    return StateErrors(
        keys=keys,
        rigid_cm=rigid.reshape(e, a),
        calibrated_cm=calib.reshape(e, a),
        orientation_deg=orient.reshape(e, a),
        jaw_deg=jaw.reshape(e, a),
        included=included,
        reference_defined={m: v.reshape(e, a) for m, v in ref_def.items()},
        prediction_undefined=pred_undef,
        frames_scored=n_scored,
        frames_missing=n_missing,
    )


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
    if min_frames < 5:
        raise ValueError(f"min_frames={min_frames} must be >= 5 (two jerk samples per interval)")
    if combine not in ("duration_weighted", "pooled"):
        raise ValueError(f"combine={combine!r} must be 'duration_weighted' or 'pooled'")
    if not hysteresis_rad >= 0:
        raise ValueError(f"hysteresis_rad={hysteresis_rad} must be >= 0")
    a = len(ARMS)
    e = len(trajs)
    keys = tuple(tr.key for tr in trajs)
    if frame_masks is not None and len(frame_masks) != e:
        raise FormatError(f"{len(frame_masks)} frame masks for {e} trajectories")
    fl = _Flat.of(trajs)
    p = _cat(trajs, "position_m", (3,))
    jaw = _cat(trajs, "jaw_rad", ())
    valid = np.concatenate([tr.valid.reshape(-1) for tr in trajs]) if e else np.zeros(0, bool)
    if frame_masks is not None:
        fm = [np.asarray(m, dtype=bool) for m in frame_masks]
        for tr, m in zip(trajs, fm, strict=True):
            if m.shape != (a, tr.n_frames):
                raise FormatError(f"{tr.key}: frame mask {m.shape}, expected ({a}, {tr.n_frames})")
        valid = valid & np.concatenate([m.reshape(-1) for m in fm])
    base = valid & np.isfinite(fl.t)
    # positions: path, speed, LDJ
    pos_ok = base & _finite_rows(p)
    run = _run_ids(fl.seq, fl.interval, pos_ok)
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
    jrun = _run_ids(fl.seq, fl.interval, jaw_ok)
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
    _check_pairs(preds, refs)
    if not allow_missing:
        check_no_missing_predictions(preds, refs)
    ref_masks = [r.frame_ok() for r in refs]
    pred_masks = []
    miss_pos = []
    miss_jaw = []
    for p, rm in zip(preds, ref_masks, strict=True):
        pos, _, jaw = _prediction_ok(p)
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
