"""Leave-one-clip-out pooled landmark regression: the second pass of ``openh-sync estimate``.

A clip's own regression (:mod:`openh_kin.sync.estimate`) must learn the state-to-image map from
the clip itself, and most of the information about the offset goes into those coefficients: a
time shift is nearly a change of coefficients when the velocities lie in the span of the
features (docs/benchmarks.md, "Sync"). The clips of one recording setup share that map (the
camera, the instrument, the camera-to-base transform), so it can be learned from **the other
clips** of the group and held fixed for this one: leave-one-clip-out cross-validated landmark
prediction. With thousands of frames behind it the pooled map can be rich enough for the
perspective division (:data:`POOL_FEATURES`), and with the map fixed the score curve of a clip
is sharp.

The pass (``pool`` in :class:`~openh_kin.sync.estimate.SyncParams`):

1. every clip the first pass estimated adds its sufficient statistics at its first-pass offset
   (:func:`pool_stats`: per target coordinate the Gram of the features and their cross product
   with the landmarks, centred within the clip, so each clip keeps its own intercept) to the
   totals of its group (``pool="leaf"``: one group per leaf; ``"cohort"``: one group);
2. for every clip of a group with at least ``pool_min_clips`` contributors, the map is the ridge
   fit of the totals **minus the clip's own statistics** (:func:`pooled_estimate`), and the
   clip's curve is the mean over coordinates of the log variance of the held-out residuals
   (landmarks minus the map's prediction from the paired states, the clip's intercept refitted
   per candidate) over the same candidates and the same kind of common frame set as the first
   pass; the argmin is checked on a narrow curve scored on more frames and refined to
   sub-frame on interpolated features;
3. the pooled estimate replaces the first pass's result (status ``estimated``, reason
   ``pooled``) when the map fits the clip (``misfit``: the median over coordinates of the
   pooled residual variance over the clip's own in-sample residual variance at most
   ``pool_max_misfit``), the minimum is clearly better than any other more than
   ``ambiguity_exclusion`` frames away (``evidence``: the mean over coordinates of
   ``n/2 * (log var(rival) - log var(best))``, a log-likelihood ratio per coordinate, at least
   ``pool_min_evidence``), it is not within ``boundary_margin`` frames of the search edge, and
   the narrow curve agrees within a frame. Otherwise the first pass's record stands, with the
   pooled diagnostics next to it. A clip of another setup (a moved camera, another base) does
   not fit the map and keeps its own estimate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin import quaternion as quat
from openh_kin.episode import ARMS, Episode
from openh_kin.sync.align import clock_lookup, recording_clock
from openh_kin.sync.estimate import (
    SyncParams,
    _row_ok,
    _standardise,
    arm_features,
    landmark_targets,
    targets_per_arm,
)
from openh_kin.sync.records import OffsetRecord
from openh_kin.sync.ridge import mask_groups

__all__ = [
    "POOL_FEATURES",
    "PoolStats",
    "PooledEstimate",
    "combine_pooled",
    "group_test",
    "pool_features",
    "pool_groups",
    "pool_stats",
    "pooled_estimate",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_AX = ("x", "y", "z")
POOL_FEATURES: tuple[str, ...] = (
    *(f"p{a}" for a in _AX),
    *(f"r{i}{j}" for i in range(3) for j in range(3)),
    "jaw",
    *(f"p{_AX[i]}_p{_AX[j]}" for i in range(3) for j in range(i, 3)),
    *(f"p{a}_a{b}" for a in _AX for b in _AX),
    "jaw_jaw",
    *(f"jaw_r{i}1" for i in range(3)),
    *(f"jaw_r{i}2" for i in range(3)),
    *(f"jaw_jaw_r{i}1" for i in range(3)),
    *(f"jaw_jaw_r{i}2" for i in range(3)),
)
"""Features of the pooled map, per arm (41): position ``p*`` (m), rotation-matrix entries
``r_ij``, jaw (rad); the quadratic products of the position and the products of the position
with the tool axis ``a*`` (third rotation column), a second-order expansion of the perspective
division of points along the instrument; the jaw squared and the jaw and squared jaw times the
second and third rotation columns (the grippers open about the hinge: their body offsets move by
``sin(jaw/2)`` along the second column and ``cos(jaw/2)`` along the third). In any rigid base
frame ``p_cam = A p + b`` and ``a_cam = A a``, so the span is the same as in the camera frame."""


def pool_features(
    position_m: NDArray[Any], quat_xyzw: NDArray[Any], jaw_rad: NDArray[Any]
) -> list[FloatArray]:
    """Per arm ``(T, 41)`` :data:`POOL_FEATURES` of the states of ``A`` arms.

    Args:
        position_m: ``(A, T, 3)`` tool-tip positions (m).
        quat_xyzw: ``(A, T, 4)`` orientations.
        jaw_rad: ``(A, T)`` jaw angles (rad).
    """
    out = []
    for a in range(len(ARMS)):
        p = np.asarray(position_m[a], dtype=np.float64)
        r = np.asarray(quat.to_matrix(np.asarray(quat_xyzw[a], dtype=np.float64)))
        j = np.asarray(jaw_rad[a], dtype=np.float64)[:, None]
        ax = r[:, :, 2]
        iu, ju = np.triu_indices(3)
        cols = [
            p,
            r.reshape(-1, 9),
            j,
            p[:, iu] * p[:, ju],
            (p[:, :, None] * ax[:, None, :]).reshape(-1, 9),
            j**2,
            r[:, :, 1] * j,
            r[:, :, 2] * j,
            r[:, :, 1] * j**2,
            r[:, :, 2] * j**2,
        ]
        out.append(np.concatenate(cols, axis=1))
    return out


@dataclass
class PoolStats:
    """Sufficient statistics of the pooled map, summed over clips (one group).

    Attributes:
        gram: ``(A, D, F, F)`` per arm and target coordinate, ``sum (x - x_c)(x - x_c)^T`` over
            the frames where the coordinate is available, centred within each clip ``c``.
        cross: ``(A, D, F)`` ``sum (x - x_c)(y - y_c)``.
        count: ``(A, D)`` frames.
        clips: Clips summed.
    """

    gram: FloatArray
    cross: FloatArray
    count: FloatArray
    clips: int

    def __add__(self, other: PoolStats) -> PoolStats:
        return PoolStats(
            self.gram + other.gram,
            self.cross + other.cross,
            self.count + other.count,
            self.clips + other.clips,
        )

    def __sub__(self, other: PoolStats) -> PoolStats:
        return PoolStats(
            self.gram - other.gram,
            self.cross - other.cross,
            self.count - other.count,
            self.clips - other.clips,
        )

    def coefficients(self, penalty: float, min_frames: int) -> tuple[FloatArray, BoolArray]:
        """``(A, D, F)`` ridge coefficients and ``(A, D)`` which are fitted.

        Features are scaled by the root of their summed squares (standardised), the penalty is
        relative to that scale (``penalty`` times the identity on the unit-diagonal Gram). A
        coordinate with fewer than ``min_frames`` frames is not fitted.
        """
        g, c = self.gram, self.cross
        f = g.shape[-1]
        diag = np.einsum("adii->adi", g)
        sc = np.sqrt(np.maximum(diag, 0.0))
        used = sc > 1e-12
        sc = np.where(used, sc, 1.0)
        gs = g / (sc[..., :, None] * sc[..., None, :])
        gs = np.where(used[..., :, None] & used[..., None, :], gs, 0.0) + penalty * np.eye(f)
        beta = np.linalg.solve(gs, (c / sc)[..., None])[..., 0] / sc
        beta = np.where(used, beta, 0.0)
        fitted = (self.count >= min_frames) & used.any(axis=-1)
        return beta, fitted


@dataclass
class _Clip:
    feats: list[FloatArray]  # per arm (T, F)
    y: FloatArray  # (T, 2 D)
    m: BoolArray  # (T, 2 D)
    clock: IntArray
    ok: BoolArray
    has_lm: BoolArray
    fps: float
    per_arm: int


def _clip(episode: Episode, landmarks: Mapping[str, NDArray[Any]], params: SyncParams) -> _Clip:
    y, m = landmark_targets(landmarks, params.grippers)
    feats = pool_features(episode.position_m, episode.quat_xyzw, episode.jaw_rad)
    ok = _row_ok(episode)
    feats = [np.where(ok[:, None], f, 0.0) for f in feats]
    return _Clip(
        feats,
        y,
        m,
        recording_clock(episode),
        ok,
        np.asarray(m.any(axis=1), dtype=bool),
        float(episode.fps),
        targets_per_arm(params.grippers),
    )


POOL_RIGID_LANDMARKS: tuple[int, ...] = (1, 3, 4, 5)
"""Landmarks (``openh_kin.perception.LANDMARK_NAMES`` order) on the instrument's rigid distal
part: distal, wrist and the two grippers. The centroid and the entry point depend on where the
shaft crosses the image border and on the remote centre of motion of the scene, which the
pooled map cannot know: they are scored (the log criterion discounts what is poorly predicted)
but left out of the misfit test."""


def _rigid_columns(per_arm: int, arms: int) -> BoolArray:
    """``(arms * per_arm,)`` which target columns belong to :data:`POOL_RIGID_LANDMARKS`."""
    if per_arm == 2 * 6:  # grippers="sides": (landmark, coord)
        lm = np.repeat(np.arange(6), 2)
    else:  # "midpoint": four landmarks' coordinates, then the gripper midpoint and distance
        lm = np.concatenate([np.repeat(np.arange(4), 2), np.full(per_arm - 8, 4)])
    return np.tile(np.isin(lm, POOL_RIGID_LANDMARKS), arms)


def _partners(c: _Clip, k: NDArray[Any]) -> tuple[IntArray, BoolArray]:
    rows = clock_lookup(c.clock, c.clock[None, :] + np.asarray(k, dtype=np.int64)[:, None])
    valid = (rows >= 0) & c.ok[np.maximum(rows, 0)]
    return np.maximum(rows, 0), valid


def pool_groups(key: str, mode: str) -> tuple[str, ...]:
    """The pooling groups of an episode key, in order of preference.

    ``"auto"``: its leaf (``"leaf:<leaf path>"``), then the whole cohort (``"cohort"``);
    ``"leaf"`` / ``"cohort"``: only that one; ``"none"``: no group.
    """
    leaf = "leaf:" + key.rsplit("/", 1)[0]
    return {"auto": (leaf, "cohort"), "leaf": (leaf,), "cohort": ("cohort",)}.get(mode, ())


def _stats_of(c: _Clip, rows: IntArray, valid: BoolArray) -> PoolStats:
    na, d = len(c.feats), c.per_arm
    f = c.feats[0].shape[1]
    gram = np.zeros((na, d, f, f))
    cross = np.zeros((na, d, f))
    count = np.zeros((na, d))
    for a in range(na):
        x = c.feats[a][rows]
        cols = slice(a * d, (a + 1) * d)
        w = (c.m[:, cols] & valid[:, None]).astype(np.float64)  # (T, D)
        n = w.sum(axis=0)
        y = np.where(w > 0, c.y[:, cols], 0.0)
        sx = w.T @ x  # (D, F)
        sy = (w * y).sum(axis=0)
        sxx = np.empty((d, f, f))  # once per availability pattern (a landmark's two coordinates)
        for same in mask_groups(w > 0):
            sxx[same] = (x * w[:, same[0], None]).T @ x
        sxy = (w * y).T @ x
        nz = np.maximum(n, 1.0)
        gram[a] = sxx - sx[:, :, None] * sx[:, None, :] / nz[:, None, None]
        cross[a] = sxy - sx * (sy / nz)[:, None]
        count[a] = n
    return PoolStats(gram, cross, count, 1)


def pool_stats(
    episode: Episode,
    landmarks: Mapping[str, NDArray[Any]],
    offset_frames: int,
    params: SyncParams | None = None,
) -> PoolStats:
    """One clip's :class:`PoolStats` with its states paired at ``offset_frames`` (whole frames).

    (Training the map at the clips' sub-frame offsets instead was measured and did not lower
    the sub-frame error: docs/benchmarks.md.)
    """
    p = params or SyncParams()
    c = _clip(episode, landmarks, p)
    rows, valid = _partners(c, np.array([offset_frames]))
    return _stats_of(c, rows[0], valid[0] & c.has_lm)


@dataclass(frozen=True)
class PooledEstimate:
    """The pooled model's estimate of one clip.

    Attributes:
        accepted: Whether it replaces the first pass's record.
        reason: ``"pooled"`` when accepted, else why not (``pooled_misfit``,
            ``pooled_ambiguous``, ``pooled_boundary``, ``pooled_unstable``,
            ``pooled_too_few_frames``, ``pooled_no_targets``).
        offset_frames: Integer argmin (frames).
        offset_subframe: Sub-frame offset (frames).
        misfit: Median pooled-over-own residual variance ratio (``nan`` when not scored).
        evidence: Log-likelihood ratio per coordinate of the best rival (``inf`` when there
            is no rival).
        offsets: ``(K,)`` candidates of the curve.
        error: ``(K,)`` geometric mean over coordinates of the held-out residual variance.
        frames_used: Frames of the curve.
        clips: Clips behind the map.
    """

    accepted: bool
    reason: str
    offset_frames: int = 0
    offset_subframe: float = 0.0
    misfit: float = math.nan
    evidence: float = math.nan
    offsets: tuple[int, ...] = ()
    error: tuple[float, ...] = ()
    frames_used: int = 0
    clips: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready diagnostics (non-finite numbers as ``None``)."""

        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "accepted": self.accepted,
            "reason": self.reason,
            "offset_frames": int(self.offset_frames),
            "offset_subframe": float(self.offset_subframe),
            "misfit": num(self.misfit),
            "evidence": num(self.evidence),
            "frames_used": int(self.frames_used),
            "clips": int(self.clips),
            "curve": {"offsets": list(self.offsets), "cv_error": [num(e) for e in self.error]},
        }


def _residual_var(
    c: _Clip,
    fitted: BoolArray,
    pred_of: Any,
    frames: IntArray,
    min_frames: int,
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Residual variances of the map's predictions over ``K`` candidate pairings.

    ``pred_of(a)`` gives the map's ``(K, N, D)`` predictions of arm ``a``'s targets at
    ``frames`` under each pairing (the map is linear, so predicting each recorded row once and
    pairing the predictions equals predicting from paired features).

    Returns:
        ``(K, A D)`` variances (the clip's intercept refitted per candidate), ``(A D,)`` frame
        counts and ``(A D,)`` used coordinates.
    """
    d = c.per_arm
    out: list[FloatArray] = []
    cnt: list[FloatArray] = []
    use: list[BoolArray] = []
    for a in range(len(c.feats)):
        cols = slice(a * d, (a + 1) * d)
        m = c.m[frames, cols]
        r = c.y[frames, cols][None] - pred_of(a)
        w = m.astype(np.float64)  # (N, D)
        n = w.sum(axis=0)
        wr = w[None] * r
        s1 = wr.sum(axis=1)
        s2 = (wr * r).sum(axis=1)
        nz = np.maximum(n, 1.0)
        var = s2 / nz - (s1 / nz) ** 2
        out.append(np.maximum(var, 1e-300))
        cnt.append(n)
        use.append(fitted[a] & (n >= min_frames))
    return np.concatenate(out, axis=1), np.concatenate(cnt), np.concatenate(use)


def _own_var(
    c: _Clip,
    episode_feats: list[FloatArray],
    rows: IntArray,
    frames: IntArray,
    penalty: float,
) -> FloatArray:
    """``(A D,)`` in-sample residual variance of the clip's own ``axis`` ridge fit at a pairing.

    ``NaN`` for a coordinate with too few frames (at most the features plus two).
    """
    d = c.per_arm
    out = np.full(len(c.feats) * d, np.nan)
    for a, f in enumerate(episode_feats):
        x = _standardise(f[rows], np.ones(rows.size, dtype=bool))
        if x is None:
            continue
        q = x.shape[1]
        cols = slice(a * d, (a + 1) * d)
        w = c.m[frames, cols].astype(np.float64)  # (N, D)
        n = w.sum(axis=0)
        y = np.where(w > 0, c.y[frames, cols], 0.0)
        reg = np.broadcast_to(np.eye(q), (d, q, q)) * (penalty * n)[:, None, None]
        reg[:, 0, 0] = 1e-9 * n
        g = np.matmul((w.T[:, :, None] * x[None]).transpose(0, 2, 1), x) + reg
        ok = n > q + 2
        beta = np.zeros((d, q))
        if ok.any():
            beta[ok] = np.linalg.solve(g[ok], ((w * y).T @ x)[ok][..., None])[..., 0]
        r = y - x @ beta.T
        var = (w * r * r).sum(axis=0) / np.maximum(n, 1.0)
        out[cols] = np.where(ok, var, np.nan)
    return out


def _lr(
    c: _Clip,
    pred: list[FloatArray],
    fitted: BoolArray,
    use: BoolArray,
    cand: IntArray,
    p: SyncParams,
) -> FloatArray | None:
    """``(K,)`` mean log-likelihood per coordinate (up to a constant) of each of ``cand``.

    Scored on the frames pairable for all of ``cand``; ``None`` when fewer than ``min_frames``
    are.
    """
    rows, valid = _partners(c, cand)
    frames = np.flatnonzero(c.has_lm & valid.all(axis=0)).astype(np.int64)
    if frames.size < p.min_frames:
        return None
    rk = rows[:, frames]
    var, cnt, use2 = _residual_var(c, fitted, lambda a: pred[a][rk], frames, p.min_target_frames)
    use2 &= use
    if not use2.any():
        return None
    return np.asarray((-0.5 * cnt[use2][None] * np.log(var[:, use2])).mean(axis=1))


def _evidence(
    c: _Clip,
    pred: list[FloatArray],
    fitted: BoolArray,
    use: BoolArray,
    cand: IntArray,
    score: FloatArray,
    i: int,
    n_curve: int,
    p: SyncParams,
) -> float:
    """How much better the best candidate is than its best rival.

    A log-likelihood ratio per coordinate: every local minimum of the curve more than
    ``ambiguity_exclusion`` frames from the best is compared with it on the frames pairable for
    the two neighbourhoods only (``+-1`` frame each), which are many more than the whole
    curve's; ``inf`` without rivals.
    """
    best = int(cand[i])
    ev = math.inf
    for j in range(cand.size):
        if abs(int(cand[j]) - best) <= p.ambiguity_exclusion:
            continue
        left = score[j - 1] if j > 0 else math.inf
        right = score[j + 1] if j + 1 < cand.size else math.inf
        if not (score[j] <= left and score[j] <= right):
            continue
        r = int(cand[j])
        pair = np.array([best - 1, best, best + 1, r - 1, r, r + 1], dtype=np.int64)
        ll = _lr(c, pred, fitted, use, pair, p)
        if ll is None:  # too few frames for the pair: the whole curve decides, on its frames
            ev = min(ev, 0.5 * n_curve * float(score[j] - score[i]))
            continue
        ev = min(ev, float(ll[1] - ll[3:].max()))
    return ev


def pooled_estimate(
    episode: Episode,
    landmarks: Mapping[str, NDArray[Any]],
    totals: PoolStats,
    own_offset: int | None,
    params: SyncParams | None = None,
) -> PooledEstimate:
    """Estimate one clip's offset with the map learned from the other clips of its group.

    Args:
        episode: The clip's recorded states.
        landmarks: Its landmark-store arrays.
        totals: :class:`PoolStats` of the group (this clip included when it contributed).
        own_offset: The offset (whole frames) at which this clip added its
            :func:`pool_stats` to ``totals`` (they are subtracted: leave-one-clip-out), or
            ``None`` when it did not contribute.
        params: :class:`~openh_kin.sync.estimate.SyncParams` (the ``pool_*`` fields and the
            search range, ``boundary_margin``, ``ambiguity_exclusion``, ``min_frames``).
    """
    p = params or SyncParams()
    c = _clip(episode, landmarks, p)
    if own_offset is not None:
        rows0, valid0 = _partners(c, np.array([own_offset]))
        others = totals - _stats_of(c, rows0[0], valid0[0] & c.has_lm)
    else:
        others = totals
    beta, fitted = others.coefficients(p.pool_penalty, p.min_target_frames * 4)
    if not fitted.any():
        return PooledEstimate(False, "pooled_no_targets", clips=others.clips)
    pred = [c.feats[a] @ beta[a].T for a in range(len(c.feats))]  # (T, D) per arm
    fps = c.fps
    k_max = max(1, math.floor(p.max_offset_s * fps + 1e-9))
    k_min = max(1, min(k_max, math.ceil(p.min_range_s * fps - 1e-9)))
    r_use = None
    for r in range(k_max, k_min - 1, -1):
        cand = np.arange(-r, r + 1, dtype=np.int64)
        rows, valid = _partners(c, cand)
        common = c.has_lm & valid.all(axis=0)
        if common.sum() >= max(p.min_frames, p.pool_min_frame_share * c.has_lm.sum()):
            r_use = r
            break
    if r_use is None:
        return PooledEstimate(False, "pooled_too_few_frames", clips=others.clips)
    frames = np.flatnonzero(common).astype(np.int64)
    rk = rows[:, frames]
    var, _, use = _residual_var(c, fitted, lambda a: pred[a][rk], frames, p.min_target_frames)
    rigid = _rigid_columns(c.per_arm, len(c.feats))
    if not use.any():
        return PooledEstimate(False, "pooled_no_targets", clips=others.clips)
    logv = np.log(var[:, use])
    score = logv.mean(axis=1)
    i = int(np.argmin(score))
    best = int(cand[i])
    err = tuple(float(np.exp(s)) for s in score)
    offs = tuple(int(x) for x in cand)
    evidence = _evidence(c, pred, fitted, use, cand, score, i, int(frames.size), p)
    base = PooledEstimate(
        False,
        "pooled_boundary",
        best,
        float(best),
        evidence=evidence,
        offsets=offs,
        error=err,
        frames_used=int(frames.size),
        clips=others.clips,
    )
    if abs(best) >= r_use - p.boundary_margin:
        return base
    # the narrow curve around the argmin, on the frames pairable for it (more frames)
    h = p.pool_local_frames
    cand2 = np.arange(max(-k_max, best - h), min(k_max, best + h) + 1, dtype=np.int64)
    rows2, valid2 = _partners(c, cand2)
    frames2 = np.flatnonzero(c.has_lm & valid2.all(axis=0)).astype(np.int64)
    rk2 = rows2[:, frames2]
    var2, _, use2 = _residual_var(c, fitted, lambda a: pred[a][rk2], frames2, p.min_target_frames)
    use2 &= use
    score2 = np.log(var2[:, use2]).mean(axis=1)
    j = int(np.argmin(score2))
    k2 = int(cand2[j])
    # sub-frame: the curve of linearly interpolated paired features on a fine grid
    sub = float(k2)
    if 0 < j < cand2.size - 1:
        grid = np.linspace(-1.0, 1.0, 21)
        lo, hi = rk2[j - 1], rk2[j + 1]
        mid = rk2[j]

        def x_fine(a: int) -> FloatArray:  # the predictions of linearly interpolated features
            f = pred[a]
            wl = np.clip(-grid, 0.0, 1.0)[:, None, None]
            wh = np.clip(grid, 0.0, 1.0)[:, None, None]
            return np.asarray(f[mid][None] * (1.0 - wl - wh) + f[lo][None] * wl + f[hi][None] * wh)

        var3, _, _ = _residual_var(c, fitted, x_fine, frames2, p.min_target_frames)
        s3 = np.log(var3[:, use2]).mean(axis=1)
        g = int(np.argmin(s3))
        v = float(grid[g])
        if 0 < g < grid.size - 1:
            den = s3[g - 1] - 2.0 * s3[g] + s3[g + 1]
            if den > 0:
                v += float(np.clip(0.5 * (s3[g - 1] - s3[g + 1]) / den, -0.5, 0.5)) * (
                    grid[1] - grid[0]
                )
        sub = k2 + v
    feats_axis = arm_features(episode.position_m, episode.quat_xyzw, episode.jaw_rad, "axis")
    own_var = _own_var(c, feats_axis, rk2[j], frames2, min(p.penalties))
    mf = use2 & rigid if (use2 & rigid).any() else use2
    ratio = var2[j][mf] / own_var[mf]
    ratio = ratio[np.isfinite(ratio)]
    misfit = float(np.median(ratio)) if ratio.size else math.nan
    est = replace(base, offset_frames=round(sub), offset_subframe=sub, misfit=misfit)
    if abs(k2 - best) > 1:
        return replace(est, reason="pooled_unstable")
    if not (misfit <= p.pool_max_misfit):
        return replace(est, reason="pooled_misfit")
    if not evidence >= p.pool_min_evidence:
        return replace(est, reason="pooled_ambiguous")
    return replace(est, accepted=True, reason="pooled")


def group_test(
    estimates: Mapping[str, tuple[str, PooledEstimate]], max_group_misfit: float
) -> tuple[set[str], dict[str, float]]:
    """Which groups hold one setup, by the median misfit over the clips estimated with them.

    A map averaged over several setups (per-scene base frames, a moved camera), or learned from
    too few clips for its features, misfits most clips of its group, though some only mildly;
    a group whose median ``misfit`` is at most ``max_group_misfit`` passes.

    Args:
        estimates: ``{key: (group, estimate)}``.
        max_group_misfit: The threshold.

    Returns:
        ``(passing groups, {group: median misfit})``.
    """
    by_group: dict[str, list[float]] = {}
    for g, e in estimates.values():
        by_group.setdefault(g, []).append(e.misfit if math.isfinite(e.misfit) else math.inf)
    medians = {g: float(np.median(v)) for g, v in by_group.items()}
    return {g for g, m in medians.items() if m <= max_group_misfit}, medians


def combine_pooled(
    entry: Mapping[str, Any],
    pooled: PooledEstimate | None,
    fps: float,
    group: str | None = None,
    medians: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """The offsets-file entry after the pooled pass.

    ``entry`` is the first pass's entry (an :class:`~openh_kin.sync.records.OffsetRecord`
    dict with its diagnostics). When the pooled estimate is accepted it becomes the record
    (status ``estimated``, reason ``pooled``, its curve and errors) and the first pass's
    offset, status and reason move under ``first_pass``; either way the pooled diagnostics
    (the group whose map was used and the groups' median misfits) are stored under
    ``pooled``. ``pooled=None``: no group held one setup (reason ``pooled_group_misfit``).
    """
    out = dict(entry)
    groups = {g: (float(m) if math.isfinite(m) else None) for g, m in (medians or {}).items()}
    if pooled is None:
        out["pooled"] = {"accepted": False, "reason": "pooled_group_misfit", "groups": groups}
        return out
    out["pooled"] = {**pooled.to_dict(), "group": group, "groups": groups}
    if not pooled.accepted:
        return out
    offs, err = pooled.offsets, pooled.error
    at = {o: e for o, e in zip(offs, err, strict=True)}
    rec = OffsetRecord(
        offset_frames=pooled.offset_frames,
        offset_subframe=pooled.offset_subframe,
        offset_s=pooled.offset_subframe / fps,
        status="estimated",
        reason="pooled",
        cv_error_at_offset=at.get(pooled.offset_frames),
        cv_error_at_zero=at.get(0),
        frames_used=pooled.frames_used,
        curve_offsets=tuple(float(o) for o in offs),
        curve_cv_error=err,
    )
    out["first_pass"] = {
        k: entry[k] for k in ("offset_frames", "offset_subframe", "status", "reason") if k in entry
    }
    out.update(rec.to_dict())
    return out
