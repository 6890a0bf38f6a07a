from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from openh_kin import quaternion as quat
from openh_kin.synth.camera import PinholeCamera
from openh_kin.synth.kinematics import (
    CLOSED_MOTION,
    CLOSING,
    IDLE,
    OPEN_MOTION,
    OPENING,
    ArmTrajectory,
    InstrumentModel,
    MotionStats,
    Workspace,
    minimum_jerk,
    sample_phases,
    simulate_arm,
)

FPS = 30.0
CAM = PinholeCamera.from_fov(320, 180, 60.0)
INS = InstrumentModel()
STATS = MotionStats()


def _arm(seed: int, arm: int = 0, n: int = 900) -> ArmTrajectory:
    return simulate_arm(
        np.random.default_rng(seed),
        n,
        FPS,
        arm=arm,
        camera=CAM,
        workspace=Workspace(),
        stats=STATS,
        instrument=INS,
    )


@pytest.fixture(scope="module")
def trajs() -> list[ArmTrajectory]:
    return [_arm(s, arm=s % 2) for s in range(8)]


def test_minimum_jerk_profile() -> None:
    m = minimum_jerk(30)
    assert m[-1] == pytest.approx(1.0)
    assert np.all(np.diff(m) > 0)
    # symmetric bell of velocity: peak speed 1.875 x mean at mid-phase
    v = np.diff(np.concatenate([[0.0], m])) * 30
    assert v.max() == pytest.approx(1.875, rel=0.02)


def test_phases_tile_and_alternate_consistently() -> None:
    for seed in range(20):
        phases, start_open = sample_phases(np.random.default_rng(seed), 600, FPS, STATS)
        assert phases[0].start == 0 and phases[-1].stop >= 600
        assert all(a.stop == b.start for a, b in itertools.pairwise(phases))
        jaw_open = start_open
        for ph in phases:  # motion classes must agree with the jaw state
            if ph.motion_class == OPEN_MOTION:
                assert jaw_open
            elif ph.motion_class == CLOSED_MOTION:
                assert not jaw_open
            elif ph.motion_class == CLOSING:
                assert jaw_open
                jaw_open = False
            elif ph.motion_class == OPENING:
                assert not jaw_open
                jaw_open = True


def test_every_class_occurs_and_jaw_matches_class(trajs: list[ArmTrajectory]) -> None:
    cls = np.concatenate([t.motion_class for t in trajs])
    jaw = np.concatenate([t.jaw_rad for t in trajs])
    assert set(np.unique(cls)) == {IDLE, OPEN_MOTION, CLOSING, CLOSED_MOTION, OPENING}
    assert jaw.min() >= -0.32 and jaw.max() <= 1.27
    assert np.all(jaw[cls == OPEN_MOTION] > 0.45)
    assert np.all(jaw[cls == CLOSED_MOTION] < 0.05)


def test_speeds_per_class(trajs: list[ArmTrajectory]) -> None:
    means: dict[int, list[float]] = {IDLE: [], OPEN_MOTION: [], CLOSED_MOTION: []}
    for tr in trajs:
        for ph in tr.phases:
            if ph.motion_class in means and ph.stop - ph.start > 10 and ph.stop < tr.n_samples:
                seg = tr.wrist_m[ph.start - 1 : ph.stop]
                path = np.linalg.norm(np.diff(seg, axis=0), axis=1).sum()
                means[ph.motion_class].append(100 * path / ((ph.stop - ph.start) / FPS))
    idle = np.array(means[IDLE])
    moving = np.array(means[OPEN_MOTION] + means[CLOSED_MOTION])
    assert idle.max() < 0.15  # cm/s: tremor only
    # phases moving less than asked (a target clipped to the workspace) are rare
    assert np.median(moving) > 0.8 and np.quantile(moving, 0.9) < 3.6
    assert moving.max() < 4.0


def test_geometry_is_consistent_with_the_orientation(trajs: list[ArmTrajectory]) -> None:
    tr = trajs[0]
    # quaternions are unit, continuous and equal the tool frame (scipy oracle)
    np.testing.assert_allclose(np.linalg.norm(tr.quat_xyzw, axis=1), 1.0, atol=1e-12)
    assert np.all(np.sum(tr.quat_xyzw[1:] * tr.quat_xyzw[:-1], axis=1) > 0)
    np.testing.assert_allclose(Rotation.from_quat(tr.quat_xyzw).as_matrix(), tr.rotation, atol=1e-9)
    z = quat.rotate(tr.quat_xyzw, np.array([0.0, 0.0, 1.0]))
    x = quat.rotate(tr.quat_xyzw, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(tr.tip_m, tr.hinge_m + INS.tip_offset_m * z, atol=1e-12)
    np.testing.assert_allclose(
        np.linalg.norm(tr.hinge_m - tr.wrist_m, axis=1), INS.wrist_length_m, atol=1e-12
    )
    # jaws: left opens to +x, right to -x, by half the (non-negative) jaw angle each
    for side, sign in ((0, 1.0), (1, -1.0)):
        np.testing.assert_allclose(
            tr.jaw_bases_m[:, side], tr.hinge_m + sign * INS.jaw_offset_m * x, atol=1e-12
        )
        d = (tr.jaw_tips_m[:, side] - tr.jaw_bases_m[:, side]) / INS.jaw_length_m
        cos = np.sum(d * z, axis=1)
        np.testing.assert_allclose(cos, np.cos(np.maximum(tr.jaw_rad, 0) / 2), atol=1e-9)
        assert np.all(sign * np.sum(d * x, axis=1) >= -1e-12)
    # the wrist bends the tool axis away from the shaft by at most pitch and yaw
    shaft = tr.wrist_m - tr.rcm_m
    shaft /= np.linalg.norm(shaft, axis=1, keepdims=True)
    bend = np.arccos(np.clip(np.sum(shaft * z, axis=1), -1, 1))
    assert bend.max() <= np.sqrt(2) * STATS.wrist_rad + 1e-9


def test_instruments_stay_mostly_in_view_and_come_from_their_side(
    trajs: list[ArmTrajectory],
) -> None:
    for tr, arm in zip(trajs, [s % 2 for s in range(8)], strict=True):
        assert not CAM.in_view(tr.rcm_m[None])[0]  # the RCM is outside the view
        assert (tr.rcm_m[0] > 0) == (arm == 0)  # PSM1 enters from the right
        frac = CAM.in_view(tr.hinge_m).mean()
        assert frac > 0.6
        z = tr.hinge_m[:, 2]
        assert z.min() > 0.045 and z.max() < 0.16
    # instruments leave the view and come back
    seen = np.stack([CAM.in_view(tr.hinge_m) for tr in trajs]).astype(int)
    steps = np.diff(seen, axis=1)
    assert (steps == -1).sum() >= 2 and (steps == 1).sum() >= 2


def test_same_seed_same_trajectory() -> None:
    a, b = _arm(5, n=200), _arm(5, n=200)
    np.testing.assert_array_equal(a.tip_m, b.tip_m)
    np.testing.assert_array_equal(a.quat_xyzw, b.quat_xyzw)
    assert not np.array_equal(a.tip_m, _arm(6, n=200).tip_m)
