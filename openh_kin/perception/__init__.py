"""Instrument perception: masks -> instruments -> arms (entry point, tracking) -> landmarks.

Video frames go through a segmenter (:mod:`~openh_kin.perception.segmenters`) into instrument
instances without arm identity; :mod:`~openh_kin.perception.geometry` computes each instance's
principal axis, entry point and six landmarks; :mod:`~openh_kin.perception.tracking` assigns
instances to PSM1/PSM2 by image entry point and keeps identities over time;
:mod:`~openh_kin.perception.descriptors` builds the paper's 46-value mask descriptor and 41-value
depth descriptor; :func:`run_landmarks` writes everything into a landmark store
(:mod:`openh_kin.io.stores`). See ``docs/perception.md``.

The layouts (:data:`LANDMARK_NAMES`, :data:`MASK_DESC_NAMES`, :data:`DEPTH_DESC_NAMES`) are
imported eagerly and are dependency-free; everything else is imported on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

from openh_kin.io.landmark_layout import (
    ARMS,
    DEPTH_DESC_LAYOUT,
    DEPTH_DESC_NAMES,
    LANDMARK_NAMES,
    MASK_DESC_LAYOUT,
    MASK_DESC_NAMES,
    PART_NAMES,
)

_LAZY = {
    "Instance": "openh_kin.perception.segmenters",
    "Segmenter": "openh_kin.perception.segmenters",
    "make_segmenter": "openh_kin.perception.segmenters",
    "InstanceGeometry": "openh_kin.perception.geometry",
    "instance_geometry": "openh_kin.perception.geometry",
    "ArmTracker": "openh_kin.perception.tracking",
    "entry_side": "openh_kin.perception.tracking",
    "mask_descriptor": "openh_kin.perception.descriptors",
    "depth_descriptor": "openh_kin.perception.descriptors",
    "make_depth_source": "openh_kin.perception.depth",
    "run_landmarks": "openh_kin.perception.pipeline",
    "merge_stores": "openh_kin.perception.pipeline",
}
"""Public names imported on first use (OpenCV, scipy and transformers stay unloaded)."""


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'openh_kin.perception' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


__all__ = [
    "ARMS",
    "DEPTH_DESC_LAYOUT",
    "DEPTH_DESC_NAMES",
    "LANDMARK_NAMES",
    "MASK_DESC_LAYOUT",
    "MASK_DESC_NAMES",
    "PART_NAMES",
    *sorted(_LAZY),
]
