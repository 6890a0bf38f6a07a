"""State errors of reconstructions: rigid, calibrated, orientation and jaw (paper, Table 2).

Everything here follows "Data and Evaluation" of the paper (sections "Position accuracy" and
"Orientation and jaw accuracy"); docs/metrics.md gives each definition with the paper's wording
and every choice made where the paper leaves a detail open.

Conventions:

* Single-arm functions take numpy arrays of **one arm** in SI units: positions ``(T, 3)``
  metres, quaternions ``(T, 4)`` scalar-last ``xyzw``, jaw angles ``(T,)`` radians, timestamps
  ``(T,)`` seconds. Outputs carry the unit the paper reports in their name (``_cm``, ``_deg``).
* The batched :func:`state_errors` takes :class:`~openh_kin.trajectory.Trajectory` lists (both
  arms of each episode) and is vectorised over every episode and arm.
* A metric that is undefined for its input (empty calibration or scoring interval, fewer than
  :data:`RIGID_MIN_FRAMES` scoring frames for the rigid fit) is ``nan``; :class:`StateErrors`
  counts the episodes left out. Nothing here warns.
* A quaternion with norm below :data:`openh_kin.quaternion.ZERO_NORM_TOL` is a *zero
  quaternion*: no orientation, never normalised into an arbitrary rotation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from openh_kin import quaternion
from openh_kin.episode import ARMS
from openh_kin.errors import FormatError
from openh_kin.metrics._common import (
    BoolArray,
    FloatArray,
    IntArray,
    as_float,
    as_mask,
    check_pairs,
    finite_rows,
    prediction_ok,
    same_length,
)
from openh_kin.quaternion import ZERO_NORM_TOL
from openh_kin.trajectory import Trajectory

__all__ = [
    "CALIBRATION_S",
    "RIGID_MIN_FRAMES",
    "StateErrors",
    "calibrated_mae_cm",
    "calibration_masks",
    "check_no_missing_predictions",
    "jaw_mae_deg",
    "kabsch",
    "missing_prediction_frames",
    "orientation_error_deg",
    "orientation_mae_deg",
    "rigid_mae_cm",
    "state_errors",
]

CALIBRATION_S = 1.0
"""Length of the calibration interval: frames with ``tau_t < tau_0 + 1 s`` (paper)."""

RIGID_MIN_FRAMES = 3
"""Fewest scoring frames for the rigid metric.

With one or two point pairs (or collinear ones) the Kabsch fit is degenerate: one frame always
scores exactly 0 cm and two score only their distance mismatch, so a short scoring interval
would look perfect. Arms with fewer scoring frames are excluded from the rigid column. With
three or more collinear frames the rotation about their line is not unique, but the minimum
error, which is what is reported, is.
"""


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
    xa = as_float(x, (3,), "x")
    ya = as_float(y, (3,), "y")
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
    ts = as_float(timestamp_s, (), "timestamp_s")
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
    p = as_float(pred_m, (3,), "pred_m")
    r = as_float(ref_m, (3,), "ref_m")
    same_length(p.shape[0], ref_m=r)
    s = as_mask(scoring_mask, p.shape[0], "scoring_mask") & finite_rows(p) & finite_rows(r)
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
    p = as_float(pred_m, (3,), "pred_m")
    r = as_float(ref_m, (3,), "ref_m")
    n = p.shape[0]
    same_length(n, ref_m=r)
    ok = finite_rows(p) & finite_rows(r)
    c = as_mask(calibration_mask, n, "calibration_mask") & ok
    s = as_mask(scoring_mask, n, "scoring_mask") & ok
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
        norm below :data:`~openh_kin.quaternion.ZERO_NORM_TOL` (a zero quaternion: no
        orientation was recorded or predicted).

    Raises:
        FormatError: Shapes do not match.
    """
    a = as_float(q_pred_xyzw, (4,), "q_pred_xyzw")
    b = as_float(q_ref_xyzw, (4,), "q_ref_xyzw")
    same_length(a.shape[0], q_ref_xyzw=b)
    return _orientation_error_deg(a, b)


def _orientation_error_deg(a: FloatArray, b: FloatArray) -> FloatArray:
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    ok = np.isfinite(na) & np.isfinite(nb) & (na >= ZERO_NORM_TOL) & (nb >= ZERO_NORM_TOL)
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
    s = as_mask(scoring_mask, e.shape[0], "scoring_mask") & np.isfinite(e)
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
    p = as_float(pred_rad, (), "pred_rad")
    r = as_float(ref_rad, (), "ref_rad")
    same_length(p.shape[0], ref_rad=r)
    s = as_mask(scoring_mask, p.shape[0], "scoring_mask") & np.isfinite(p) & np.isfinite(r)
    if not s.any():
        return math.nan
    return float(np.degrees(np.abs(p[s] - r[s]).mean()))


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


def missing_prediction_frames(preds: Sequence[Trajectory], refs: Sequence[Trajectory]) -> IntArray:
    """``(E, A)`` count of frames the reference can score but the prediction lacks.

    A frame is missing when the reference frame is valid and finite
    (:meth:`Trajectory.frame_ok`) and the prediction's position, quaternion (non-finite or
    zero norm) or jaw is unusable there, or the prediction marks it invalid.

    Raises:
        FormatError: Predictions and references do not pair up.
    """
    check_pairs(preds, refs)
    out = np.zeros((len(refs), len(ARMS)), dtype=np.int64)
    for i, (p, r) in enumerate(zip(preds, refs, strict=True)):
        pos, ori, jaw = prediction_ok(p)
        out[i] = (r.frame_ok() & ~(pos & ori & jaw)).sum(axis=1)
    return out


def _missing_reasons(p: Trajectory, r: Trajectory, arm: int) -> str:
    """What the prediction lacks on ``arm`` where the reference is usable, as counted words.

    Each missing frame is named by its first defect, in this order: marked invalid, NaN (or
    infinite) position, NaN quaternion, zero quaternion (norm below ``ZERO_NORM_TOL``), NaN jaw.
    """
    need = r.frame_ok()[arm]
    q = p.quat_xyzw[arm]
    nq = np.linalg.norm(q, axis=-1)
    left = need.copy()
    parts = []
    for label, bad in (
        ("marked invalid", ~p.valid[arm]),
        ("NaN position", ~np.all(np.isfinite(p.position_m[arm]), axis=-1)),
        ("NaN quaternion", ~np.all(np.isfinite(q), axis=-1)),
        ("zero quaternion", np.isfinite(nq) & (nq < ZERO_NORM_TOL)),
        ("NaN jaw", ~np.isfinite(p.jaw_rad[arm])),
    ):
        k = int((left & bad).sum())
        if k:
            parts.append(f"{k} {label}")
        left &= ~bad
    return ", ".join(parts)


def check_no_missing_predictions(
    preds: Sequence[Trajectory], refs: Sequence[Trajectory], *, method: str = "prediction"
) -> None:
    """Raise unless every frame the reference can score has a prediction.

    Raises:
        FormatError: Naming the method, the first episode and arm with missing frames, how many
            frames are missing there and why (NaN position, NaN or zero quaternion, NaN jaw,
            marked invalid), the total, and the ``allow_missing`` opt-in.
    """
    miss = missing_prediction_frames(preds, refs)
    if not miss.any():
        return
    i, a = (int(x) for x in np.argwhere(miss > 0)[0])
    usable = int(refs[i].frame_ok()[a].sum())
    n_bad = int((miss > 0).sum())
    raise FormatError(
        f"{method}: episode {refs[i].key} arm {ARMS[a]}: {int(miss[i, a])} of {usable} "
        f"reference frames have no prediction ({_missing_reasons(preds[i], refs[i], a)}); "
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
    check_pairs(preds, refs)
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
        p_pos[sl, :n], p_ori[sl, :n], p_jaw[sl, :n] = prediction_ok(p)
        if n:
            cal[sl, :n] = (r.timestamp_s < r.timestamp_s[0] + calibration_s)[None, :]
    # --- the reference alone: which arms define which metric (paper: nonempty C and S)
    rq_n = np.linalg.norm(rq, axis=-1)
    ref_ori = ok & (rq_n >= ZERO_NORM_TOL)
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
