"""Synthetic Open-H leaves with ground truth (``openh-kin synth``).

Two dVRK-like instruments move in phases of the paper's five motion classes, are rendered by a
pinhole camera over textured tissue, and are written as real LeRobot leaves through
:class:`~openh_kin.io.lerobot.LeafWriter`, with a known video-to-kinematics offset per episode,
recording gaps, optional format quirks, an HDF5 ground-truth sidecar per leaf (part labels,
depth, the six landmarks, visibility, motion classes, geometry) and a JSON manifest per cohort.
See ``docs/synthetic.md``.
"""

from __future__ import annotations

from openh_kin.synth.camera import PinholeCamera
from openh_kin.synth.generate import (
    GENERATOR_VERSION,
    MANIFEST_SCHEMA,
    MANIFEST_SCHEMA_VERSION,
    QUIRKS,
    Manifest,
    SynthConfig,
    load_manifest,
    make_cohort,
    manifest_path,
)
from openh_kin.synth.ground_truth import (
    LANDMARK_NAMES,
    EpisodeGroundTruth,
    GroundTruth,
)
from openh_kin.synth.kinematics import MOTION_CLASSES
from openh_kin.synth.presets import COHORT_NAMES
from openh_kin.synth.render import LABEL_NAMES, PART_NAMES

__all__ = [
    "COHORT_NAMES",
    "GENERATOR_VERSION",
    "LABEL_NAMES",
    "LANDMARK_NAMES",
    "MANIFEST_SCHEMA",
    "MANIFEST_SCHEMA_VERSION",
    "MOTION_CLASSES",
    "PART_NAMES",
    "QUIRKS",
    "EpisodeGroundTruth",
    "GroundTruth",
    "Manifest",
    "PinholeCamera",
    "SynthConfig",
    "load_manifest",
    "make_cohort",
    "manifest_path",
]
