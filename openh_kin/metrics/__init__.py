"""The paper's evaluation metrics, as pure numpy functions over arrays and trajectories.

* :mod:`openh_kin.metrics.state`: state errors (rigid, calibrated, orientation, jaw; Table 2);
* :mod:`openh_kin.metrics.motion`: motion indicators and their errors (path length, mean
  speed, log dimensionless jerk, jaw closures; Table 5);
* :mod:`openh_kin.metrics.classes`: motion classes from kinematics (the reference labels of
  motion segmentation) and the classifier's input features;
* :mod:`openh_kin.metrics.segment_scores`: temporal mAP, F1@k, edit score, frame accuracy.

Every public name of those modules is importable from here (``from openh_kin.metrics import
state_errors``); metrics take :class:`~openh_kin.trajectory.Trajectory` objects, re-exported as
``openh_kin.metrics.Trajectory``. Importing this package never imports torch: the MS-TCN
classifier is :mod:`openh_kin.models.mstcn`. docs/metrics.md gives every definition.
"""

from __future__ import annotations

from openh_kin.episode import MOTION_CLASSES
from openh_kin.metrics.classes import (
    FEATURE_NAMES,
    N_FEATURES,
    MotionThresholds,
    frame_derivatives,
    motion_classes,
    motion_features,
    smooth_short_runs,
    trajectory_classes,
)
from openh_kin.metrics.motion import (
    DEFAULT_HYSTERESIS_RAD,
    LDJ_MIN_FRAMES,
    MotionErrors,
    MotionIndicators,
    jaw_closures,
    jaw_threshold_from_training,
    jaw_threshold_from_trajectories,
    log_dimensionless_jerk,
    mean_speed_m_s,
    motion_errors,
    motion_indicators,
    path_length_m,
)
from openh_kin.metrics.segment_scores import (
    IGNORE,
    MAP_THRESHOLDS,
    DetectionAP,
    SegmentationScores,
    edit_score,
    f1_at_overlaps,
    frame_accuracy,
    segmentation_scores,
    segments,
    temporal_map,
)
from openh_kin.metrics.state import (
    CALIBRATION_S,
    RIGID_MIN_FRAMES,
    StateErrors,
    calibrated_mae_cm,
    calibration_masks,
    check_no_missing_predictions,
    jaw_mae_deg,
    kabsch,
    missing_prediction_frames,
    orientation_error_deg,
    orientation_mae_deg,
    rigid_mae_cm,
    state_errors,
)
from openh_kin.trajectory import Trajectory

__all__ = [
    "CALIBRATION_S",
    "DEFAULT_HYSTERESIS_RAD",
    "FEATURE_NAMES",
    "IGNORE",
    "LDJ_MIN_FRAMES",
    "MAP_THRESHOLDS",
    "MOTION_CLASSES",
    "N_FEATURES",
    "RIGID_MIN_FRAMES",
    "DetectionAP",
    "MotionErrors",
    "MotionIndicators",
    "MotionThresholds",
    "SegmentationScores",
    "StateErrors",
    "Trajectory",
    "calibrated_mae_cm",
    "calibration_masks",
    "check_no_missing_predictions",
    "edit_score",
    "f1_at_overlaps",
    "frame_accuracy",
    "frame_derivatives",
    "jaw_closures",
    "jaw_mae_deg",
    "jaw_threshold_from_training",
    "jaw_threshold_from_trajectories",
    "kabsch",
    "log_dimensionless_jerk",
    "mean_speed_m_s",
    "missing_prediction_frames",
    "motion_classes",
    "motion_errors",
    "motion_features",
    "motion_indicators",
    "orientation_error_deg",
    "orientation_mae_deg",
    "path_length_m",
    "rigid_mae_cm",
    "segmentation_scores",
    "segments",
    "smooth_short_runs",
    "state_errors",
    "temporal_map",
    "trajectory_classes",
]
