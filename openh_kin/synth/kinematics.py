"""Kinematics of two synthetic dVRK PSMs, generated as sequences of motion phases.

Conventions (stated once here, tested in ``tests/synth/test_kinematics.py``):

* Everything is in the camera frame of :mod:`openh_kin.synth.camera` (``x`` right, ``y`` down,
  ``z`` forward), metres and radians. For the JHU leaves this *is* the PSM base frame; Hamlyn-style
  leaves report states in a per-arm base frame (see :func:`base_transform`).
* An instrument is a straight shaft from its remote centre of motion (RCM, a fixed point outside
  the view) to the wrist pitch axis ``wrist_m``; a wrist link of ``wrist_length_m`` from there to
  the jaw hinge ``hinge_m`` (rotated by the wrist *pitch*); two jaws of ``jaw_length_m`` that
  rotate about the hinge (yaw) axis, each by half the jaw angle.
* Tool frame ``R_tool = [x y z]``: ``z`` points distally along the closed jaws, ``y`` is the jaw
  hinge axis, the *left* jaw opens towards ``+x`` and the *right* jaw towards ``-x``; each jaw's
  axis starts ``jaw_offset_m`` beside the hinge on its side, so closed jaws lie side by side.
  The recorded position is the dVRK tool-tip point ``hinge + tip_offset_m z``, the recorded
  orientation is ``R_tool`` as an ``xyzw`` quaternion; the recorded jaw is the jaw angle
  (negative values mean the jaws squeeze: they are drawn closed).
* Motion classes are the paper's five ("Motion segmentation"): ``0`` idle, ``1`` open-jaw motion,
  ``2`` jaw closing, ``3`` closed-jaw motion, ``4`` jaw opening. The class of a sample is the
  phase that generated it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from openh_kin import quaternion as quat
from openh_kin.episode import MOTION_CLASSES
from openh_kin.synth.camera import PinholeCamera

if TYPE_CHECKING:
    from openh_kin.trajectory import Trajectory

__all__ = [
    "CLOSED_MOTION",
    "CLOSING",
    "IDLE",
    "MOTION_CLASSES",
    "OPENING",
    "OPEN_MOTION",
    "ArmTrajectory",
    "InstrumentModel",
    "MotionStats",
    "Phase",
    "Workspace",
    "base_transform",
    "instrument_geometry",
    "minimum_jerk",
    "sample_phases",
    "simulate_arm",
]

FloatArray = NDArray[np.float64]

IDLE, OPEN_MOTION, CLOSING, CLOSED_MOTION, OPENING = range(5)


@dataclass(frozen=True)
class InstrumentModel:
    """Dimensions of an EndoWrist-like 8 mm gripper instrument, metres.

    Attributes:
        shaft_radius_m: Shaft radius.
        wrist_radius_m: Wrist (pitch-to-yaw link) radius.
        wrist_length_m: Pitch axis to jaw hinge (9.1 mm on dVRK 8 mm tools).
        jaw_length_m: Hinge to jaw tip.
        jaw_radius_base_m: Jaw half-thickness at the hinge.
        jaw_radius_tip_m: Jaw half-thickness at the tip.
        jaw_offset_m: Each jaw's axis starts this far from the hinge along ``+x`` (left) or
            ``-x`` (right), so that closed jaws lie side by side.
        tip_offset_m: Hinge to the recorded tool-tip point along the tool ``z`` axis.
    """

    shaft_radius_m: float = 0.0042
    wrist_radius_m: float = 0.0036
    wrist_length_m: float = 0.0091
    jaw_length_m: float = 0.0102
    jaw_radius_base_m: float = 0.0021
    jaw_radius_tip_m: float = 0.0010
    jaw_offset_m: float = 0.0015
    tip_offset_m: float = 0.0102


@dataclass(frozen=True)
class MotionStats:
    """Statistics of the phase process of one leaf (one "setting" or task).

    Attributes:
        speed_cm_s: Range of the mean wrist speed of a motion phase, cm/s (uniform).
        idle_s: Range of idle durations, seconds.
        motion_s: Range of motion-phase durations, seconds.
        jaw_s: Range of jaw closing/opening durations, seconds.
        drift_cm_s: Range of the slow wrist drift during jaw closing/opening, cm/s.
        open_jaw_rad: Range of the jaw angle held while open.
        closed_jaw_rad: Range of the jaw angle held while closed (negative: squeezing).
        after_idle: Probabilities of (motion, jaw change) after an idle phase.
        after_motion: Probabilities of (idle, jaw change, another motion) after a motion phase.
        after_jaw: Probabilities of (motion, idle, reverse jaw change) after a jaw change.
        p_exit: Probability that a motion phase takes the instrument out of the view.
        roll_rad: Largest roll change about the shaft from the episode's base roll.
        wrist_rad: Largest wrist pitch and yaw magnitude.
        p_reorient: Probability that a motion phase also changes roll, pitch and yaw.
        tremor_m: Standard deviation of the smooth positional tremor.
        curvature: Largest sideways bulge of a motion path as a fraction of its length.
    """

    speed_cm_s: tuple[float, float] = (0.5, 3.0)
    idle_s: tuple[float, float] = (0.3, 1.5)
    motion_s: tuple[float, float] = (0.6, 2.4)
    jaw_s: tuple[float, float] = (0.25, 0.6)
    drift_cm_s: tuple[float, float] = (0.0, 0.25)
    open_jaw_rad: tuple[float, float] = (0.5, 1.25)
    closed_jaw_rad: tuple[float, float] = (-0.3, 0.02)
    after_idle: tuple[float, float] = (0.6, 0.4)
    after_motion: tuple[float, float, float] = (0.35, 0.45, 0.2)
    after_jaw: tuple[float, float, float] = (0.6, 0.3, 0.1)
    p_exit: float = 0.06
    roll_rad: float = 0.9
    wrist_rad: float = 0.55
    p_reorient: float = 0.7
    tremor_m: float = 3.0e-5
    curvature: float = 0.25


@dataclass(frozen=True)
class Workspace:
    """Where wrist targets are drawn, in normalised image coordinates and depth.

    ``u = x / (z tan(hfov/2))`` is -1 at the left image border and +1 at the right one; ``v``
    likewise for ``y`` with the vertical field of view. Arms in ``ARMS`` order.

    Attributes:
        depth_m: Range of wrist depth ``z``.
        u_range: Per arm ``(lo, hi)`` range of ``u`` (PSM1 right, PSM2 left by default).
        v_range: Range of ``v``.
        exit_uv: Per arm ``(u, v)`` target when the instrument leaves the view.
        rcm_m: Per arm nominal RCM position in the camera frame.
        rcm_jitter_m: Standard deviation of the per-episode RCM perturbation.
    """

    depth_m: tuple[float, float] = (0.06, 0.13)
    u_range: tuple[tuple[float, float], tuple[float, float]] = ((-0.45, 0.85), (-0.85, 0.45))
    v_range: tuple[float, float] = (-0.75, 0.75)
    exit_uv: tuple[tuple[float, float], tuple[float, float]] = ((1.45, 0.0), (-1.45, 0.0))
    rcm_m: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (0.085, -0.015, -0.035),
        (-0.085, -0.015, -0.035),
    )
    rcm_jitter_m: float = 0.008


@dataclass(frozen=True)
class Phase:
    """One motion phase: class id and half-open sample range ``[start, stop)``."""

    motion_class: int
    start: int
    stop: int


@dataclass(frozen=True, eq=False)
class ArmTrajectory:
    """Sampled kinematics and geometry of one instrument, camera frame, ``N`` samples.

    Attributes:
        rcm_m: ``(3,)`` remote centre of motion.
        wrist_m: ``(N, 3)`` wrist pitch axis point (shaft end).
        hinge_m: ``(N, 3)`` jaw hinge.
        jaw_bases_m: ``(N, 2, 3)`` left and right jaw axis starts (next to the hinge).
        jaw_tips_m: ``(N, 2, 3)`` left and right jaw tips.
        tip_m: ``(N, 3)`` recorded tool-tip position.
        rotation: ``(N, 3, 3)`` tool frame ``R_tool`` (columns x, y, z).
        quat_xyzw: ``(N, 4)`` ``R_tool`` as hemisphere-continuous xyzw quaternions.
        jaw_rad: ``(N,)`` jaw angle.
        motion_class: ``(N,)`` uint8 class id of the generating phase.
        phases: The phases, in order.
    """

    rcm_m: FloatArray
    wrist_m: FloatArray
    hinge_m: FloatArray
    jaw_bases_m: FloatArray
    jaw_tips_m: FloatArray
    tip_m: FloatArray
    rotation: FloatArray
    quat_xyzw: FloatArray
    jaw_rad: FloatArray
    motion_class: NDArray[np.uint8]
    phases: tuple[Phase, ...] = field(default=())

    @property
    def n_samples(self) -> int:
        """Number of samples ``N``."""
        return int(self.wrist_m.shape[0])


def minimum_jerk(n: int) -> FloatArray:
    """Minimum-jerk profile ``10 s^3 - 15 s^4 + 6 s^5`` at ``n`` samples, ``s = (i + 1) / n``.

    The first sample after a phase start has moved a little; the last one is exactly 1, so
    consecutive phases join without a repeated sample.
    """
    s = np.arange(1, n + 1, dtype=np.float64) / max(n, 1)
    return np.asarray(s**3 * (10.0 - 15.0 * s + 6.0 * s * s))


def _uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def sample_phases(
    rng: np.random.Generator, n_samples: int, fps: float, stats: MotionStats
) -> tuple[list[Phase], bool]:
    """Draw a phase sequence covering ``n_samples`` samples at ``fps``.

    Returns:
        The phases (the last one may run past ``n_samples``; callers truncate) and whether the
        jaw starts open.
    """
    jaw_open = bool(rng.random() < 0.5)
    start_open = jaw_open
    cls = int(rng.choice([IDLE, OPEN_MOTION if jaw_open else CLOSED_MOTION]))
    phases: list[Phase] = []
    t = 0
    while t < n_samples:
        if cls == IDLE:
            dur = _uniform(rng, stats.idle_s)
        elif cls in (OPEN_MOTION, CLOSED_MOTION):
            dur = _uniform(rng, stats.motion_s)
        else:
            dur = _uniform(rng, stats.jaw_s)
        n = max(2, round(dur * fps))
        phases.append(Phase(cls, t, t + n))
        t += n
        if cls == CLOSING:
            jaw_open = False
        elif cls == OPENING:
            jaw_open = True
        motion = OPEN_MOTION if jaw_open else CLOSED_MOTION
        change = CLOSING if jaw_open else OPENING
        if cls == IDLE:
            cls = int(rng.choice([motion, change], p=_probs(stats.after_idle)))
        elif cls in (OPEN_MOTION, CLOSED_MOTION):
            cls = int(rng.choice([IDLE, change, motion], p=_probs(stats.after_motion)))
        else:
            cls = int(rng.choice([motion, IDLE, change], p=_probs(stats.after_jaw)))
    return phases, start_open


def _probs(p: Sequence[float]) -> FloatArray:
    a = np.asarray(p, dtype=np.float64)
    if np.any(a < 0) or a.sum() <= 0:
        raise ValueError(f"transition probabilities {list(p)} must be non-negative, not all 0")
    return np.asarray(a / a.sum())


def _to_uvz(p: FloatArray, tx: float, ty: float) -> tuple[float, float, float]:
    z = float(p[2])
    return float(p[0]) / (z * tx), float(p[1]) / (z * ty), z


def _from_uvz(u: float, v: float, z: float, tx: float, ty: float) -> FloatArray:
    return np.array([u * z * tx, v * z * ty, z])


def _in_box(p: FloatArray, arm: int, ws: Workspace, tx: float, ty: float) -> bool:
    u, v, z = _to_uvz(p, tx, ty)
    lo, hi = ws.u_range[arm]
    return (
        ws.depth_m[0] <= z <= ws.depth_m[1]
        and lo <= u <= hi
        and ws.v_range[0] <= v <= ws.v_range[1]
    )


def _random_box_point(
    rng: np.random.Generator, arm: int, ws: Workspace, tx: float, ty: float
) -> FloatArray:
    lo, hi = ws.u_range[arm]
    return _from_uvz(
        _uniform(rng, (lo, hi)), _uniform(rng, ws.v_range), _uniform(rng, ws.depth_m), tx, ty
    )


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> FloatArray:
    """Gaussian-smoothed white noise along axis 0, unit standard deviation."""
    from scipy.ndimage import gaussian_filter1d

    raw = rng.standard_normal(shape)
    sm = gaussian_filter1d(raw, sigma, axis=0, mode="reflect")
    sd = float(np.std(sm))
    return np.asarray(sm / sd) if sd > 0 else np.asarray(sm)


def simulate_arm(
    rng: np.random.Generator,
    n_samples: int,
    fps: float,
    *,
    arm: int,
    camera: PinholeCamera,
    workspace: Workspace,
    stats: MotionStats,
    instrument: InstrumentModel,
    rcm_m: NDArray[Any] | None = None,
) -> ArmTrajectory:
    """Sample ``n_samples`` frames of one arm's motion at ``fps``.

    Args:
        rng: The episode's generator for this arm.
        n_samples: Samples to generate (episode rows plus margins for offsets and lag).
        fps: Sampling rate, frames per second.
        arm: 0 for PSM1, 1 for PSM2 (selects the workspace side and RCM).
        camera: Camera whose field of view defines the visible workspace.
        workspace: Target volume and RCM placement.
        stats: Phase statistics.
        instrument: Instrument dimensions.
        rcm_m: Override of the RCM ``(3,)``; default is the workspace RCM plus jitter.

    Returns:
        The trajectory with geometry (:func:`instrument_geometry`).
    """
    if n_samples < 2:
        raise ValueError(f"n_samples={n_samples} must be at least 2")
    tx = (camera.width / 2.0) / camera.fx
    ty = (camera.height / 2.0) / camera.fy
    if rcm_m is None:
        rcm = np.asarray(workspace.rcm_m[arm], dtype=np.float64) + rng.normal(
            0.0, workspace.rcm_jitter_m, 3
        )
    else:
        rcm = np.asarray(rcm_m, dtype=np.float64).reshape(3)
    phases, jaw_open = sample_phases(rng, n_samples, fps, stats)
    total = phases[-1].stop
    wrist = np.empty((total, 3))
    angles = np.empty((total, 3))  # roll, pitch, yaw
    jaw = np.empty(total)
    cls = np.empty(total, dtype=np.uint8)
    pos = _random_box_point(rng, arm, workspace, tx, ty)
    base_roll = _uniform(rng, (-math.pi, math.pi))
    ang = np.array(
        [
            base_roll + _uniform(rng, (-stats.roll_rad, stats.roll_rad)),
            _uniform(rng, (-stats.wrist_rad, stats.wrist_rad)),
            _uniform(rng, (-stats.wrist_rad, stats.wrist_rad)),
        ]
    )
    j = _uniform(rng, stats.open_jaw_rad if jaw_open else stats.closed_jaw_rad)
    goal: FloatArray | None = None
    for ph in phases:
        n = ph.stop - ph.start
        m = minimum_jerk(n)
        sl = slice(ph.start, ph.stop)
        cls[sl] = ph.motion_class
        if ph.motion_class == IDLE:
            wrist[sl] = pos
            angles[sl] = ang
            jaw[sl] = j
            continue
        if ph.motion_class in (OPEN_MOTION, CLOSED_MOTION):
            target, goal = _motion_target(rng, pos, n / fps, arm, workspace, stats, tx, ty, goal)
            d = target - pos
            length = float(np.linalg.norm(d))
            bulge = np.zeros(3)
            if length > 1e-6:
                side = np.cross(d / length, rng.standard_normal(3))
                nside = float(np.linalg.norm(side))
                if nside > 1e-9:
                    bulge = side / nside * length * _uniform(rng, (-1.0, 1.0)) * stats.curvature
            wrist[sl] = pos + m[:, None] * d + np.sin(math.pi * m)[:, None] * bulge
            new_ang = ang.copy()
            if rng.random() < stats.p_reorient:
                new_ang = np.array(
                    [
                        base_roll + _uniform(rng, (-stats.roll_rad, stats.roll_rad)),
                        _uniform(rng, (-stats.wrist_rad, stats.wrist_rad)),
                        _uniform(rng, (-stats.wrist_rad, stats.wrist_rad)),
                    ]
                )
            angles[sl] = ang + m[:, None] * (new_ang - ang)
            jaw[sl] = j
            pos, ang = target, new_ang
            continue
        # jaw closing / opening: the jaw moves, the wrist drifts slowly
        new_j = _uniform(
            rng, stats.closed_jaw_rad if ph.motion_class == CLOSING else stats.open_jaw_rad
        )
        drift = rng.standard_normal(3)
        drift *= (
            _uniform(rng, stats.drift_cm_s)
            / 100.0
            * (n / fps)
            / max(float(np.linalg.norm(drift)), 1e-12)
        )
        target = pos + drift
        if not _in_box(target, arm, workspace, tx, ty):
            target = pos
        wrist[sl] = pos + m[:, None] * (target - pos)
        angles[sl] = ang
        jaw[sl] = j + m * (new_j - j)
        pos, j = target, new_j
    wrist = wrist[:n_samples]
    angles = angles[:n_samples]
    jaw = jaw[:n_samples]
    cls = cls[:n_samples]
    # smooth tremor on the wrist and a little jaw noise (idle phases are never perfectly still)
    wrist = wrist + stats.tremor_m * _smooth_noise(rng, (n_samples, 3), sigma=3.0)
    jaw = jaw + 0.003 * _smooth_noise(rng, (n_samples,), sigma=3.0)
    kept = tuple(
        Phase(p.motion_class, p.start, min(p.stop, n_samples))
        for p in phases
        if p.start < n_samples
    )
    return instrument_geometry(rcm, wrist, angles, jaw, cls, instrument, phases=kept)


def _motion_target(
    rng: np.random.Generator,
    pos: FloatArray,
    duration_s: float,
    arm: int,
    ws: Workspace,
    stats: MotionStats,
    tx: float,
    ty: float,
    goal: FloatArray | None,
) -> tuple[FloatArray, FloatArray | None]:
    """Where a motion phase of ``duration_s`` seconds ends, and the goal still pending.

    Leaving the view (probability ``p_exit``) and coming back are goals pursued over as many
    phases as the sampled speeds need, so every phase keeps a realistic speed.
    """
    dist = _uniform(rng, stats.speed_cm_s) / 100.0 * duration_s
    if goal is None:
        if not _in_box(pos, arm, ws, tx, ty):  # out of view: come back
            goal = _random_box_point(rng, arm, ws, tx, ty)
        elif rng.random() < stats.p_exit:
            u, v = ws.exit_uv[arm]
            goal = _from_uvz(u, v + _uniform(rng, (-0.3, 0.3)), float(pos[2]), tx, ty)
    if goal is not None:
        d = goal - pos
        nd = float(np.linalg.norm(d))
        if nd <= dist:
            return np.asarray(goal), None
        return np.asarray(pos + d * (dist / nd)), goal
    for _ in range(24):
        direction = rng.standard_normal(3) * np.array([1.0, 1.0, 0.5])
        direction /= max(float(np.linalg.norm(direction)), 1e-12)
        cand = pos + dist * direction
        if _in_box(cand, arm, ws, tx, ty):
            return np.asarray(cand), None
    target = _random_box_point(rng, arm, ws, tx, ty)
    d = target - pos
    nd = float(np.linalg.norm(d))
    return np.asarray(target if nd <= dist else pos + d * (dist / nd)), None


def _rot_x(a: FloatArray) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2
    )


def _rot_y(a: FloatArray) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2
    )


def _rot_z(a: FloatArray) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def _min_rotation(a: FloatArray, b: FloatArray) -> FloatArray:
    """``(N, 3, 3)`` smallest rotations taking unit vector ``a`` ``(3,)`` to unit vectors ``b``."""
    v = np.cross(a[None, :], b)
    c = b @ a
    vx = np.zeros((b.shape[0], 3, 3))
    vx[:, 0, 1], vx[:, 0, 2] = -v[:, 2], v[:, 1]
    vx[:, 1, 0], vx[:, 1, 2] = v[:, 2], -v[:, 0]
    vx[:, 2, 0], vx[:, 2, 1] = -v[:, 1], v[:, 0]
    k = 1.0 / np.maximum(1.0 + c, 1e-9)
    return np.asarray(np.eye(3)[None] + vx + (vx @ vx) * k[:, None, None])


def instrument_geometry(
    rcm_m: NDArray[Any],
    wrist_m: NDArray[Any],
    angles_rad: NDArray[Any],
    jaw_rad: NDArray[Any],
    motion_class: NDArray[Any],
    instrument: InstrumentModel,
    *,
    phases: tuple[Phase, ...] = (),
) -> ArmTrajectory:
    """Geometry of an instrument from its RCM, wrist points and joint-like angles.

    Args:
        rcm_m: ``(3,)`` remote centre of motion.
        wrist_m: ``(N, 3)`` wrist pitch axis points.
        angles_rad: ``(N, 3)`` roll about the shaft, wrist pitch, wrist yaw.
        jaw_rad: ``(N,)`` jaw angle (drawn as ``max(jaw, 0)``).
        motion_class: ``(N,)`` class ids.
        instrument: Dimensions.
        phases: Phases to keep on the result.

    Returns:
        The :class:`ArmTrajectory`. The shaft frame is the base frame ``B`` (fixed per RCM, its
        ``z`` from the RCM towards the camera-frame point ``(0, 0, 0.1)``) carried to the shaft
        direction by the smallest rotation, then rolled about the shaft; ``R_tool = R_shaft
        R_x(pitch) R_y(yaw)``.
    """
    rcm = np.asarray(rcm_m, dtype=np.float64)
    w = np.asarray(wrist_m, dtype=np.float64)
    ang = np.asarray(angles_rad, dtype=np.float64)
    jr = np.asarray(jaw_rad, dtype=np.float64)
    shaft = w - rcm[None, :]
    shaft /= np.linalg.norm(shaft, axis=1, keepdims=True)
    s_c = np.array([0.0, 0.0, 0.1]) - rcm
    s_c /= np.linalg.norm(s_c)
    x_c = np.cross(s_c, np.array([0.0, 1.0, 0.0]))
    if np.linalg.norm(x_c) < 1e-6:
        x_c = np.cross(s_c, np.array([1.0, 0.0, 0.0]))
    x_c /= np.linalg.norm(x_c)
    base = np.stack([x_c, np.cross(s_c, x_c), s_c], axis=1)
    r_shaft = _min_rotation(s_c, shaft) @ base[None] @ _rot_z(ang[:, 0])
    r_mid = r_shaft @ _rot_x(ang[:, 1])
    hinge = w + instrument.wrist_length_m * r_mid[:, :, 2]
    r_tool = r_mid @ _rot_y(ang[:, 2])
    half = np.maximum(jr, 0.0) / 2.0
    local = np.stack(
        [
            np.stack([np.sin(half), np.zeros_like(half), np.cos(half)], -1),
            np.stack([-np.sin(half), np.zeros_like(half), np.cos(half)], -1),
        ],
        axis=1,
    )  # (N, 2, 3) in the tool frame
    jaw_dirs = np.einsum("nij,nkj->nki", r_tool, local)
    side = np.stack([r_tool[:, :, 0], -r_tool[:, :, 0]], axis=1)  # (N, 2, 3): +x left, -x right
    jaw_bases = hinge[:, None, :] + instrument.jaw_offset_m * side
    jaw_tips = jaw_bases + instrument.jaw_length_m * jaw_dirs
    tip = hinge + instrument.tip_offset_m * r_tool[:, :, 2]
    q = quat.align_hemisphere(quat.from_matrix(r_tool))
    return ArmTrajectory(
        rcm_m=rcm,
        wrist_m=w,
        hinge_m=hinge,
        jaw_bases_m=jaw_bases,
        jaw_tips_m=jaw_tips,
        tip_m=tip,
        rotation=r_tool,
        quat_xyzw=np.asarray(q, dtype=np.float64),
        jaw_rad=jr,
        motion_class=np.asarray(motion_class, dtype=np.uint8),
        phases=phases,
    )


def base_transform(
    rng: np.random.Generator, *, max_angle_rad: float, max_shift_m: float
) -> FloatArray:
    """A random rigid ``(4, 4)`` camera-to-base transform ``p_base = R p_cam + t``.

    Used for leaves whose states are not in the camera frame (external cameras): the rotation has
    a uniformly random axis and an angle up to ``max_angle_rad``; each translation component is
    uniform in ``[-max_shift_m, max_shift_m]``.
    """
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    rot = quat.to_matrix(quat.from_rotvec(axis * rng.uniform(0.0, max_angle_rad)))
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = rng.uniform(-max_shift_m, max_shift_m, 3)
    return out


def simulate_trajectory(
    rng: np.random.Generator,
    key: str,
    n_frames: int,
    fps: float = 30.0,
    *,
    gap_at: int | None = None,
    gap_s: float = 0.4,
    camera: PinholeCamera | None = None,
) -> Trajectory:
    """Both arms' synthetic phase kinematics as a :class:`~openh_kin.trajectory.Trajectory`.

    Kinematics only (no rendering): :func:`simulate_arm` for PSM1 then PSM2 with the default
    workspace, motion statistics and instrument, and a 320x180, 60 degree camera unless one is
    given. Used by tests and benchmarks that need recorded-like motion without a leaf.

    Args:
        rng: Random generator (consumed in arm order).
        key: Episode key of the trajectory.
        n_frames: Frames ``T``.
        fps: Frame rate (Hz).
        gap_at: When given, a recording gap of ``gap_s`` seconds opens before this frame.
        gap_s: Length of that gap, seconds.
        camera: Camera the RCMs are placed for.

    Returns:
        A trajectory with ``(2, T, 3)`` tip positions (m), ``(2, T, 4)`` xyzw quaternions,
        ``(2, T)`` jaw angles (rad) and gap-aware interval ids.
    """
    from openh_kin.episode import Intervals
    from openh_kin.trajectory import Trajectory as _Trajectory

    cam = camera if camera is not None else PinholeCamera.from_fov(320, 180, 60.0)
    t = np.arange(n_frames) / fps
    if gap_at is not None:
        t[gap_at:] += gap_s
    arms = [
        simulate_arm(
            rng,
            n_frames,
            fps,
            arm=a,
            camera=cam,
            workspace=Workspace(),
            stats=MotionStats(),
            instrument=InstrumentModel(),
        )
        for a in range(2)
    ]
    return _Trajectory(
        key,
        t,
        np.stack([a.tip_m for a in arms]),
        np.stack([a.quat_xyzw for a in arms]),
        np.stack([a.jaw_rad for a in arms]),
        Intervals.from_timestamps(t, fps).interval_id,
    )
