"""Tests of openh_kin.metrics.classes: derivatives, motion classes, short runs, thresholds."""

from __future__ import annotations

import numpy as np
import pytest
from motion_cases import phase_trajectory

from openh_kin import metrics as S
from openh_kin.errors import FormatError
from openh_kin.metrics import Trajectory

# ------------------------------------------------------------------------------ motion classes
THR = S.MotionThresholds(
    jaw_rad=0.45, speed_idle_m_s=0.002, jaw_velocity_rad_s=0.5, min_run_frames=1
)


def test_motion_classes_from_kinematics() -> None:
    fps = 30.0
    t = np.arange(60) / fps
    pos = np.zeros((60, 3))
    pos[10:30, 0] = np.linspace(0, 0.02, 20)  # 3 cm/s
    pos[30:, 0] = 0.02
    jaw = np.full(60, 0.9)
    jaw[40:50] = np.linspace(0.9, 0.0, 10)  # 2.7 rad/s closing
    jaw[50:] = 0.0
    lab = S.motion_classes(pos, jaw, t, None, THR)
    assert (lab[:8] == 0).all()  # idle, open
    assert (lab[12:28] == 1).all()  # open-jaw motion
    assert (lab[33:39] == 0).all()
    assert (lab[41:49] == 2).all()  # closing
    assert (lab[52:] == 0).all()
    opening = S.motion_classes(pos[::-1].copy(), jaw[::-1].copy(), t, None, THR)
    assert (opening[11:19] == 4).all()
    moving_closed = S.motion_classes(pos, np.zeros(60), t, None, THR)
    assert (moving_closed[12:28] == 3).all()
    pos_nan = pos.copy()
    pos_nan[20] = np.nan
    assert S.motion_classes(pos_nan, jaw, t, None, THR)[20] == S.IGNORE


def test_frame_derivatives_never_cross_a_gap() -> None:
    t = np.array([0.0, 0.1, 0.2, 1.0, 1.1])
    p = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [100, 0, 0], [101, 0, 0.0]])
    v, _ = S.frame_derivatives(p, np.zeros(5), t, [0, 0, 0, 1, 1])
    np.testing.assert_allclose(v[:, 0], [10, 10, 10, 10, 10])
    single = S.frame_derivatives(p[:1], np.zeros(1), t[:1])[0]
    np.testing.assert_allclose(single, 0.0)
    with pytest.raises(FormatError, match="increase"):
        S.frame_derivatives(p, np.zeros(5), np.zeros(5))


def test_smooth_short_runs() -> None:
    lab = np.array([0, 0, 0, 0, 1, 0, 0, 0, 2, 2, 3, 3, 3, 3])
    out = S.smooth_short_runs(lab, 3)
    # [1] merges into the zeros; then [2, 2] joins the longer neighbour (8 zeros vs 4 threes)
    assert out.tolist() == [0] * 10 + [3] * 4
    # left neighbour wins ties; a short run alone in its interval stays
    assert S.smooth_short_runs([0, 0, 0, 1, 2, 2, 2], 2).tolist() == [0, 0, 0, 0, 2, 2, 2]
    assert S.smooth_short_runs([1, 1, 0, 0, 0], 3, interval_id=[0, 0, 1, 1, 1]).tolist() == [
        1,
        1,
        0,
        0,
        0,
    ]
    assert S.smooth_short_runs([0, -1, 0, 0], 2).tolist() == [0, -1, 0, 0]
    assert S.smooth_short_runs(lab, 1).tolist() == lab.tolist()


def test_thresholds_from_training_and_round_trip() -> None:
    g = np.random.default_rng(7)
    trajs = [phase_trajectory(g, f"e{i}") for i in range(6)]
    th = S.MotionThresholds.from_training(trajs)
    allj = np.concatenate([tr.jaw_rad.ravel() for tr in trajs])
    lo, hi = np.quantile(allj, [0.05, 0.95])
    assert th.jaw_rad == pytest.approx((lo + hi) / 2)
    assert 0 < th.speed_idle_m_s < 0.05 and th.jaw_velocity_rad_s >= 0.05
    assert S.MotionThresholds.from_dict(th.to_dict()) == th
    with pytest.raises(FormatError):
        S.MotionThresholds.from_dict({"jaw_rad": 1.0})
    with pytest.raises(FormatError, match="usable"):
        S.MotionThresholds.from_training([])
    labels = S.trajectory_classes(trajs[0], th)
    assert labels.shape == (2, 150) and set(np.unique(labels)) <= set(range(5))


def test_jaw_threshold_uses_the_same_frames_with_and_without_segmentation() -> None:
    from openh_kin.metrics import jaw_threshold_from_training, jaw_threshold_from_trajectories

    g = np.random.default_rng(11)
    trajs = [phase_trajectory(g, f"e{i}", n=90) for i in range(3)]
    # valid frames with a finite jaw but no position (e.g. a dropped pose message): their jaw
    # angles must count in both code paths; make them extreme so a difference would show
    pos = trajs[0].position_m.copy()
    jaw = trajs[0].jaw_rad.copy()
    pos[:, 10:40] = np.nan
    jaw[:, 10:40] = 3.0
    valid = np.ones((2, 90), dtype=bool)
    valid[1, 50:60] = False  # invalid frames count in neither
    jaw[1, 50:60] = -5.0
    trajs[0] = Trajectory(
        "e0", trajs[0].timestamp_s, pos, trajs[0].quat_xyzw, jaw, trajs[0].interval_id, valid
    )
    th = S.MotionThresholds.from_training(trajs)
    no_seg = jaw_threshold_from_trajectories(trajs)
    # the expression ``openh-kin evaluate --no-segmentation`` used before it called the helper
    direct = jaw_threshold_from_training([t.jaw_rad[t.valid] for t in trajs])
    assert th.jaw_rad == no_seg == direct
