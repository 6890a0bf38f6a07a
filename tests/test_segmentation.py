"""openh_kin.segmentation: a deprecated import shim over openh_kin.metrics and models.mstcn.

The tests of what it re-exports live in tests/metrics/test_classes.py,
tests/metrics/test_segment_scores.py and tests/models/test_mstcn.py.
"""

from __future__ import annotations

import importlib
import sys

import pytest

from openh_kin import metrics
from openh_kin.models import mstcn

# every public name of openh_kin.segmentation before the split (and trajectory_classes)
OLD_NAMES = [
    "IGNORE",
    "MOTION_CLASSES",
    "MSTCN",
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
    "SEGMENTER_SCHEMA",
]


def test_shim_warns_and_re_exports_the_same_objects() -> None:
    sys.modules.pop("openh_kin.segmentation", None)
    with pytest.warns(DeprecationWarning, match=r"openh_kin\.models\.mstcn"):
        seg = importlib.import_module("openh_kin.segmentation")
    for name in OLD_NAMES:
        new = getattr(metrics, name, None) or getattr(mstcn, name)
        assert getattr(seg, name) is new, name
