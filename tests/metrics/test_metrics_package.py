"""The openh_kin.metrics package: its public names, torch-free import, errors and one tolerance."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from metric_cases import make_trajectory, perturb, rng

from openh_kin import metrics as M
from openh_kin.errors import ArgumentError, FormatError
from openh_kin.quaternion import ZERO_NORM_TOL
from openh_kin.trajectory import Trajectory

# every public name of openh_kin.metrics before it became a package
OLD_NAMES = [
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


def test_old_public_names_are_re_exported_and_trajectory_is_the_one_type() -> None:
    for name in OLD_NAMES:
        assert name in M.__all__ and hasattr(M, name), name
    assert M.Trajectory is Trajectory
    for name in M.__all__:
        assert hasattr(M, name), name


def test_importing_metrics_never_imports_torch() -> None:
    code = (
        "import sys\n"
        "import openh_kin.metrics, openh_kin.metrics.classes, openh_kin.metrics.segment_scores\n"
        "import openh_kin.evaluate, openh_kin.predictions, openh_kin.report, openh_kin.plots\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
        "print(len(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == "0", out.stderr


@pytest.mark.parametrize(
    "call",
    [
        lambda t: M.log_dimensionless_jerk(t.position_m[0], t.timestamp_s, t.interval_id, 4),
        lambda t: M.log_dimensionless_jerk(
            t.position_m[0], t.timestamp_s, t.interval_id, combine="mean"
        ),
        lambda t: M.jaw_closures(t.jaw_rad[0], 0.5, -0.1),
        lambda t: M.motion_indicators([t], 0.5, min_frames=3),
        lambda t: M.motion_errors([t], [t], 0.5, combine="sum"),
        lambda t: M.jaw_threshold_from_training([t.jaw_rad], low_quantile=0.6),
        lambda t: M.MotionThresholds.from_training([t], idle_quantile=1.5),
        lambda t: M.MotionThresholds(
            jaw_rad=float("nan"), speed_idle_m_s=0.0, jaw_velocity_rad_s=1
        ),
    ],
)
def test_bad_parameters_raise_argument_error(call) -> None:  # type: ignore[no-untyped-def]
    tr = make_trajectory(rng(1), "e", 40)
    with pytest.raises(ArgumentError):
        call(tr)


def test_zero_quaternions_use_the_one_tolerance_and_are_named_as_such() -> None:
    g = rng(2)
    ref = make_trajectory(g, "e", 60)
    pred = perturb(g, ref)
    q = pred.quat_xyzw.copy()
    q[1, 40:44] = 0.0  # four zero quaternions
    q[1, 44] = 0.5 * ZERO_NORM_TOL * np.array([0.0, 0.0, 0.6, 0.8])  # below the tolerance
    q[1, 45] = 2.0 * ZERO_NORM_TOL * np.array([0.0, 0.0, 0.6, 0.8])  # above: a rotation
    pos = pred.position_m.copy()
    pos[1, 50] = np.nan
    bad = Trajectory("e", pred.timestamp_s, pos, q, pred.jaw_rad, pred.interval_id)
    assert M.missing_prediction_frames([bad], [ref]).tolist() == [[0, 6]]
    with pytest.raises(
        FormatError, match=r"arm psm2: 6 of 60 .*\(1 NaN position, 5 zero quaternion\)"
    ):
        M.state_errors([bad], [ref])
    e = M.orientation_error_deg(q[1], ref.quat_xyzw[1])
    assert np.isnan(e[40:45]).all() and np.isfinite(e[45])
    res = M.state_errors([bad], [ref], allow_missing=True)
    assert res.frames_missing["orientation_deg"].tolist() == [[0, 5]]
