"""Constant-velocity Rauch-Tung-Striebel (RTS) smoothing: the paper's "validation-selected RTS".

Each coordinate is an independent linear-Gaussian state ``[x, ẋ]`` with the constant-velocity
(white-acceleration) model, discretised with the actual frame spacing ``Δ = τ_{t+1} - τ_t``
(non-uniform steps are fine):

* ``F = [[1, Δ], [0, 1]]``, ``Q = q [[Δ³/3, Δ²/2], [Δ²/2, Δ]]`` with ``q`` the
  white-acceleration spectral density (``process_noise``, unit²/s³);
* measurement ``z_t = x_t + v_t``, ``v_t ~ N(0, r)`` (``measurement_noise``, unit²);
* prior ``[z_0, 0]`` with covariance ``diag(κ r, κ r / Δ̄²)``, ``Δ̄`` the interval's median
  step and ``κ = prior_scale`` (default ``1e4``): a nearly diffuse prior that is invariant to
  the units of the data.

Every recording interval is filtered and smoothed on its own (the filter restarts at each gap).
Quaternions (``xyzw``) are made sign-continuous with :func:`openh_kin.quaternion.
align_hemisphere`, their four components are smoothed with the same model, and the result is
renormalised; the output is sign-continuous, not necessarily the input's sign. Everything here
is numpy float64 and vectorised over sequences, coordinates and noise settings.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin import quaternion as quat
from openh_kin.episode import Intervals, find_runs

__all__ = [
    "RTSSelection",
    "cv_rts_smooth",
    "cv_rts_smooth_quaternion",
    "select_rts_params",
]

FloatArray = NDArray[np.float64]
IntervalsLike = Intervals | NDArray[np.bool_] | None
"""An :class:`~openh_kin.episode.Intervals`, a ``(T-1,)`` pair mask, or ``None`` (no gaps)."""

_CHUNK_BYTES = 256 * 2**20  # memory for the stored filter states of one chunk of settings


def _runs(intervals: IntervalsLike, n_frames: int) -> NDArray[np.int64]:
    if intervals is None:
        iv = Intervals.single(n_frames)
    elif isinstance(intervals, Intervals):
        iv = intervals
    else:
        pm = np.asarray(intervals, dtype=bool)
        if pm.shape != (max(n_frames - 1, 0),):
            raise ValueError(f"pair_mask must have shape ({n_frames - 1},), got {pm.shape}")
        iv = Intervals.from_pair_mask(pm) if n_frames else Intervals.single(0)
    if iv.n_frames != n_frames:
        raise ValueError(f"intervals cover {iv.n_frames} frames, the values have {n_frames}")
    return find_runs(iv.interval_id)


@dataclass
class _Packed:
    """Sequences (interval x coordinate) packed into rows of equal length ``L``."""

    z: FloatArray  # (N, L) measurements, 0 past the end
    dt: FloatArray  # (N, L) step from the previous frame, 0 at t = 0 and past the end
    length: NDArray[np.int64]  # (N,)
    # where row n came from: (item index, start, stop, flat column index)
    origin: list[tuple[int, int, int, int]]


def _pack(items: Sequence[tuple[FloatArray, FloatArray, NDArray[np.int64]]]) -> _Packed:
    """``items``: (values (T, C) float64, timestamps (T,), runs (R, 2)) per sequence set."""
    rows: list[tuple[int, int, int, int]] = []
    for i, (vals, _, runs) in enumerate(items):
        for start, stop in runs.tolist():
            rows.extend((i, start, stop, c) for c in range(vals.shape[1]))
    n = len(rows)
    big = max((stop - start for _, start, stop, _ in rows), default=0)
    z = np.zeros((n, big))
    dt = np.zeros((n, big))
    length = np.zeros(n, dtype=np.int64)
    for j, (i, start, stop, c) in enumerate(rows):
        vals, ts, _ = items[i]
        m = stop - start
        z[j, :m] = vals[start:stop, c]
        dt[j, 1:m] = np.diff(ts[start:stop])
        length[j] = m
    return _Packed(z, dt, length, rows)


def _cv_rts_packed(p: _Packed, q: FloatArray, r: FloatArray, prior_scale: float) -> FloatArray:
    """Smoothed positions ``(G, N, L)`` for ``G`` noise settings ``q, r`` (each ``(G,)``)."""
    n, big = p.z.shape
    g = q.shape[0]
    out = np.zeros((g, n, big))
    if n == 0 or big == 0:
        return out
    chunk = max(1, int(_CHUNK_BYTES // max(5 * 8 * n * big, 1)))
    for lo in range(0, g, chunk):
        out[lo : lo + chunk] = _cv_rts_chunk(p, q[lo : lo + chunk], r[lo : lo + chunk], prior_scale)
    return out


def _cv_rts_chunk(p: _Packed, q_: FloatArray, r_: FloatArray, prior_scale: float) -> FloatArray:
    z, dt_all, length = p.z, p.dt, p.length
    n, big = z.shape
    q = q_[:, None]  # (G, 1)
    r = r_[:, None]
    # Median step of each interval (1 for single frames) scales the prior velocity variance.
    steps = np.where(np.arange(big)[None, :] >= 1, dt_all, np.nan)
    steps = np.where(np.arange(big)[None, :] < length[:, None], steps, np.nan)
    med = np.ones(n)
    has = length > 1
    if has.any():
        med[has] = np.nanmedian(steps[has], axis=1)
    med = np.where(med > 0, med, 1.0)
    kappa = prior_scale * r  # (G, 1)
    # Filtered means and covariances at every step (needed by the backward pass).
    mf0 = np.empty((big, q.shape[0], n))
    mf1 = np.empty_like(mf0)
    pf00 = np.empty_like(mf0)
    pf01 = np.empty_like(mf0)
    pf11 = np.empty_like(mf0)
    m0 = np.broadcast_to(z[:, 0], (q.shape[0], n)).copy()
    m1 = np.zeros_like(m0)
    c00 = np.broadcast_to(kappa, m0.shape).copy()
    c01 = np.zeros_like(m0)
    c11 = kappa / med[None, :] ** 2 + np.zeros_like(m0)
    for t in range(big):
        if t > 0:  # predict with the actual step Δ = τ_t - τ_{t-1}
            dt = dt_all[:, t][None, :]
            m0 = m0 + dt * m1
            c00 = c00 + 2.0 * dt * c01 + dt * dt * c11 + q * dt**3 / 3.0
            c01 = c01 + dt * c11 + q * dt**2 / 2.0
            c11 = c11 + q * dt
        # update with z_t (H = [1, 0])
        s = c00 + r
        k0 = c00 / s
        k1 = c01 / s
        innov = z[:, t][None, :] - m0
        m0 = m0 + k0 * innov
        m1 = m1 + k1 * innov
        c11 = c11 - k1 * c01
        c01 = c01 - k0 * c01
        c00 = c00 - k0 * c00
        mf0[t], mf1[t], pf00[t], pf01[t], pf11[t] = m0, m1, c00, c01, c11
    # RTS backward pass: m^s_t = m_t + G_t (m^s_{t+1} - F m_t), G_t = P_t Fᵀ (P^-_{t+1})⁻¹.
    out = np.empty((q.shape[0], n, big))
    s0, s1 = mf0[big - 1].copy(), mf1[big - 1].copy()
    out[:, :, big - 1] = s0
    for t in range(big - 2, -1, -1):
        dt = dt_all[:, t + 1][None, :]
        a00, a01, a10, a11 = pf00[t], pf01[t], pf01[t], pf11[t]
        pp00 = a00 + 2.0 * dt * a01 + dt * dt * a11 + q * dt**3 / 3.0
        pp01 = a01 + dt * a11 + q * dt**2 / 2.0
        pp11 = a11 + q * dt
        b00, b01, b10, b11 = a00 + dt * a01, a01, a10 + dt * a11, a11  # P_t Fᵀ
        det = pp00 * pp11 - pp01 * pp01
        g00 = (b00 * pp11 - b01 * pp01) / det
        g01 = (b01 * pp00 - b00 * pp01) / det
        g10 = (b10 * pp11 - b11 * pp01) / det
        g11 = (b11 * pp00 - b10 * pp01) / det
        e0 = s0 - (mf0[t] + dt * mf1[t])
        e1 = s1 - mf1[t]
        inside = (t + 1 < length)[None, :]
        s0 = np.where(inside, mf0[t] + g00 * e0 + g01 * e1, mf0[t])
        s1 = np.where(inside, mf1[t] + g10 * e0 + g11 * e1, mf1[t])
        out[:, :, t] = s0
    return out


def _check_noise(name: str, x: FloatArray) -> None:
    if x.size == 0 or not np.all(np.isfinite(x)) or np.any(x <= 0):
        raise ValueError(f"{name} must be finite and > 0, got {x.tolist()}")


def _prepare(
    values: NDArray[Any], timestamp_s: NDArray[Any], intervals: IntervalsLike
) -> tuple[FloatArray, FloatArray, NDArray[np.int64], tuple[int, ...]]:
    """Values ``(T,)`` or ``(..., T, K)`` -> ``(T, C)`` float64, timestamps, runs, shape."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim == 0:
        raise ValueError("values must be (T,) or (..., T, K)")
    shape = x.shape
    xt = x[:, None] if x.ndim == 1 else np.moveaxis(x, -2, 0).reshape(shape[-2], -1)
    t = xt.shape[0]
    ts = np.asarray(timestamp_s, dtype=np.float64)
    if ts.shape != (t,):
        raise ValueError(f"timestamp_s must have shape ({t},), got {ts.shape}")
    runs = _runs(intervals, t)
    joined = np.ones(max(t - 1, 0), dtype=bool)
    joined[(runs[1:, 0] - 1)] = False
    d = np.diff(ts)
    if not np.all(np.isfinite(ts)) or np.any(d[joined] < 0):
        raise ValueError(
            "timestamp_s must be finite and non-decreasing inside each interval "
            f"(first bad step after frame {int(np.argmax(~(d >= 0) & joined)) if t > 1 else 0}); "
            "repair the clock first (openh_kin.episode.repair_timestamps)"
        )
    if not np.all(np.isfinite(xt)):
        raise ValueError("values must be finite; mask or interpolate missing frames first")
    return np.ascontiguousarray(xt), ts, runs, shape


def _rows_by_item(p: _Packed, n_items: int) -> list[list[int]]:
    rows: list[list[int]] = [[] for _ in range(n_items)]
    for j, (i, *_rest) in enumerate(p.origin):
        rows[i].append(j)
    return rows


def _unpack(
    p: _Packed, sm: FloatArray, rows: list[int], shape: tuple[int, ...], n_cols: int
) -> FloatArray:
    """Rows ``rows`` of ``sm`` ``(N, L)`` (one item's) back into the item's original shape."""
    t = shape[-2] if len(shape) > 1 else shape[0]
    flat = np.zeros((t, n_cols))
    for j in rows:
        _, start, stop, c = p.origin[j]
        flat[start:stop, c] = sm[j, : stop - start]
    if len(shape) == 1:
        return flat[:, 0]
    lead = (*shape[:-2], shape[-1])
    return np.asarray(np.moveaxis(flat.reshape(t, *lead), 0, -2), dtype=np.float64)


def cv_rts_smooth(
    values: NDArray[Any],
    timestamp_s: NDArray[Any],
    *,
    process_noise: float,
    measurement_noise: float,
    intervals: IntervalsLike = None,
    prior_scale: float = 1e4,
) -> FloatArray:
    """Constant-velocity RTS smoothing of positions or jaw angles, interval by interval.

    Args:
        values: ``(T,)`` or ``(..., T, K)`` measurements (e.g. ``(T, 3)`` metres, ``(A, T, 3)``
            for both arms, ``(T,)`` jaw radians); every coordinate is smoothed independently.
        timestamp_s: ``(T,)`` seconds, non-decreasing inside each interval.
        process_noise: ``q`` > 0, white-acceleration spectral density (unit²/s³).
        measurement_noise: ``r`` > 0, measurement variance (unit²).
        intervals: :class:`~openh_kin.episode.Intervals`, a ``(T-1,)`` pair mask, or ``None``.
        prior_scale: ``κ`` of the initial covariance (see the module docstring).

    Returns:
        Smoothed values, float64, same shape as ``values``.

    Raises:
        ValueError: Non-positive noise, shapes that do not fit, non-finite values or
            decreasing timestamps inside an interval.
    """
    qa = np.atleast_1d(np.asarray(process_noise, dtype=np.float64))
    ra = np.atleast_1d(np.asarray(measurement_noise, dtype=np.float64))
    _check_noise("process_noise", qa)
    _check_noise("measurement_noise", ra)
    xt, ts, runs, shape = _prepare(values, timestamp_s, intervals)
    p = _pack([(xt, ts, runs)])
    sm = _cv_rts_packed(p, qa[:1], ra[:1], prior_scale)[0]
    return _unpack(p, sm, _rows_by_item(p, 1)[0], shape, xt.shape[1])


def _quat_prepare(q_xyzw: NDArray[Any]) -> FloatArray:
    qa = np.asarray(q_xyzw, dtype=np.float64)
    if qa.ndim < 2 or qa.shape[-1] != 4:
        raise ValueError(f"quaternions must be (..., T, 4) xyzw, got shape {qa.shape}")
    return np.asarray(quat.align_hemisphere(quat.normalize(qa)), dtype=np.float64)


def cv_rts_smooth_quaternion(
    q_xyzw: NDArray[Any],
    timestamp_s: NDArray[Any],
    *,
    process_noise: float,
    measurement_noise: float,
    intervals: IntervalsLike = None,
    prior_scale: float = 1e4,
) -> FloatArray:
    """Smooth unit quaternions by component, then renormalise.

    The sequence is normalised and made sign-continuous (``<q_t, q_{t-1}> >= 0``), each of the
    four components is smoothed by :func:`cv_rts_smooth` with the same noise, and the result is
    normalised again. Suitable for the small frame-to-frame rotations of surgical video.

    Args:
        q_xyzw: ``(..., T, 4)`` quaternions (xyzw, any signs).
        timestamp_s: ``(T,)`` seconds.
        process_noise: ``q`` > 0 (component units²/s³).
        measurement_noise: ``r`` > 0 (component units²).
        intervals: Intervals, ``(T-1,)`` pair mask or ``None``.
        prior_scale: ``κ`` of the initial covariance.

    Returns:
        ``(..., T, 4)`` unit quaternions, float64, sign-continuous along ``T``.

    Raises:
        ValueError: As :func:`cv_rts_smooth`.
    """
    aligned = _quat_prepare(q_xyzw)
    sm = cv_rts_smooth(
        aligned,
        timestamp_s,
        process_noise=process_noise,
        measurement_noise=measurement_noise,
        intervals=intervals,
        prior_scale=prior_scale,
    )
    return np.asarray(quat.normalize(sm), dtype=np.float64)


@dataclass(frozen=True)
class RTSSelection:
    """Result of :func:`select_rts_params`.

    Attributes:
        process_noise: Selected ``q``.
        measurement_noise: Selected ``r``.
        score: Criterion value of the selected setting (lower is better).
        table: ``(G, 3)`` float64 rows ``(q, r, score)`` for every grid setting, in grid order
            (``q`` outer, ``r`` inner).
        per_episode: ``(G, E)`` criterion of every setting on every validation episode.
        criterion: Name of the criterion.
    """

    process_noise: float
    measurement_noise: float
    score: float
    table: FloatArray
    per_episode: FloatArray
    criterion: str


ScoreFn = Callable[[FloatArray, FloatArray, int], float]
"""``score(smoothed, reference, episode_index) -> float``, lower is better."""


def _mean_abs_error(smoothed: FloatArray, reference: FloatArray, _: int) -> float:
    return float(np.mean(np.abs(smoothed - reference)))


def _mean_angle_error(smoothed: FloatArray, reference: FloatArray, _: int) -> float:
    return float(np.mean(quat.geodesic_angle(smoothed, reference)))


def select_rts_params(
    predictions: Sequence[NDArray[Any]],
    references: Sequence[NDArray[Any]],
    timestamps: Sequence[NDArray[Any]],
    intervals: Sequence[IntervalsLike] | None = None,
    *,
    process_noise_grid: Sequence[float],
    measurement_noise_grid: Sequence[float],
    quaternion: bool = False,
    score: ScoreFn | None = None,
    prior_scale: float = 1e4,
) -> RTSSelection:
    """Choose RTS noise by grid search on validation episodes ("validation-selected RTS").

    Every setting ``(q, r)`` of the grid smooths every validation prediction (all settings and
    episodes in one vectorised pass). The criterion is, by default, the mean over episodes of
    the per-episode mean absolute error against the reference, over all frames and coordinates
    (units of the data), or of the mean geodesic angle in radians for quaternions; pass
    ``score`` to use another (e.g. the paper's aligned metrics). Ties keep the first setting in
    grid order. Select position, orientation and jaw separately.

    Args:
        predictions: Per episode, ``(T,)`` / ``(..., T, K)`` predicted states (``(..., T, 4)``
            xyzw with ``quaternion=True``).
        references: Recorded states of the same shapes.
        timestamps: Per episode ``(T,)`` seconds.
        intervals: Per episode Intervals / pair mask / ``None``; ``None`` for no gaps anywhere.
        process_noise_grid: Candidate ``q`` values (> 0).
        measurement_noise_grid: Candidate ``r`` values (> 0).
        quaternion: Smooth quaternions (:func:`cv_rts_smooth_quaternion`).
        score: Optional criterion ``score(smoothed, reference, episode_index)``, lower better.
        prior_scale: ``κ`` of the initial covariance.

    Returns:
        :class:`RTSSelection` with the choice and the whole table.

    Raises:
        ValueError: Empty inputs, mismatched lengths or shapes, non-positive grid values.
    """
    n_ep = len(predictions)
    if n_ep == 0 or len(references) != n_ep or len(timestamps) != n_ep:
        raise ValueError(
            f"need as many references ({len(references)}) and timestamps ({len(timestamps)}) "
            f"as predictions ({n_ep}), and at least one episode"
        )
    ivs: Sequence[IntervalsLike] = [None] * n_ep if intervals is None else intervals
    if len(ivs) != n_ep:
        raise ValueError(f"got {len(ivs)} intervals for {n_ep} episodes")
    qg = np.asarray(process_noise_grid, dtype=np.float64).reshape(-1)
    rg = np.asarray(measurement_noise_grid, dtype=np.float64).reshape(-1)
    _check_noise("process_noise_grid", qg)
    _check_noise("measurement_noise_grid", rg)
    q_all = np.repeat(qg, rg.size)
    r_all = np.tile(rg, qg.size)
    items = []
    shapes = []
    refs = []
    for e in range(n_ep):
        pred = _quat_prepare(predictions[e]) if quaternion else np.asarray(predictions[e])
        ref = np.asarray(references[e], dtype=np.float64)
        if ref.shape != pred.shape:
            raise ValueError(
                f"episode {e}: reference shape {ref.shape} != prediction shape {pred.shape}"
            )
        xt, ts, runs, shape = _prepare(pred, timestamps[e], ivs[e])
        items.append((xt, ts, runs))
        shapes.append(shape)
        refs.append(ref)
    p = _pack(items)
    sm = _cv_rts_packed(p, q_all, r_all, prior_scale)
    crit: ScoreFn
    if score is not None:
        crit, name = score, getattr(score, "__name__", "custom")
    elif quaternion:
        crit, name = _mean_angle_error, "mean geodesic angle (rad)"
    else:
        crit, name = _mean_abs_error, "mean absolute error"
    per_ep = np.zeros((q_all.size, n_ep))
    rows = _rows_by_item(p, n_ep)
    for gi in range(q_all.size):
        for e in range(n_ep):
            out = _unpack(p, sm[gi], rows[e], shapes[e], items[e][0].shape[1])
            if quaternion:
                out = np.asarray(quat.normalize(out), dtype=np.float64)
            per_ep[gi, e] = crit(out, refs[e], e)
    mean = per_ep.mean(axis=1)
    best = int(np.argmin(mean))
    table = np.stack([q_all, r_all, mean], axis=1)
    return RTSSelection(
        process_noise=float(q_all[best]),
        measurement_noise=float(r_all[best]),
        score=float(mean[best]),
        table=table,
        per_episode=per_ep,
        criterion=name,
    )
