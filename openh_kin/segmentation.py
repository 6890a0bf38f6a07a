"""Deprecated: motion segmentation moved to :mod:`openh_kin.metrics` and :mod:`openh_kin.models`.

* motion classes and classifier features: :mod:`openh_kin.metrics.classes`;
* segment scores (temporal mAP, F1@k, edit, accuracy): :mod:`openh_kin.metrics.segment_scores`;
* the MS-TCN classifier: :mod:`openh_kin.models.mstcn`.

This module re-exports every name it had and warns (``DeprecationWarning``) on import; it will
be removed in the next minor version. Importing it imports torch (through the classifier).
"""

from __future__ import annotations

import warnings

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
from openh_kin.models.mstcn import (
    MSTCN,
    SEGMENTER_SCHEMA,
    SEGMENTER_SCHEMA_VERSION,
    MotionSegmenter,
    MSTCNConfig,
    ms_tcn_loss,
    train_segmenter,
    training_keys_hash,
)

warnings.warn(
    "openh_kin.segmentation is deprecated: import motion classes from openh_kin.metrics "
    "(openh_kin.metrics.classes), segment scores from openh_kin.metrics "
    "(openh_kin.metrics.segment_scores) and the MS-TCN classifier from openh_kin.models.mstcn",
    DeprecationWarning,
    stacklevel=2,
)

__all__ = [
    "FEATURE_NAMES",
    "IGNORE",
    "MAP_THRESHOLDS",
    "MOTION_CLASSES",
    "MSTCN",
    "N_FEATURES",
    "SEGMENTER_SCHEMA",
    "SEGMENTER_SCHEMA_VERSION",
    "DetectionAP",
    "MSTCNConfig",
    "MotionSegmenter",
    "MotionThresholds",
    "SegmentationScores",
    "edit_score",
    "f1_at_overlaps",
    "frame_accuracy",
    "frame_derivatives",
    "motion_classes",
    "motion_features",
    "ms_tcn_loss",
    "segmentation_scores",
    "segments",
    "smooth_short_runs",
    "temporal_map",
    "train_segmenter",
    "training_keys_hash",
    "trajectory_classes",
]
