"""Names and layouts of what perception writes: landmarks, ``x^mask`` (46) and ``x^depth`` (41).

This module imports nothing heavy, so the landmark store (``openh_kin.io.stores``) and the
dataset can use the layouts without pulling in OpenCV or scipy.

Conventions (used by every perception array):

* **Image coordinates** ``u`` are normalised: ``u = ((col + 0.5) / W, (row + 0.5) / H)`` for the
  pixel at ``(row, col)``, so ``[0, 1]^2`` covers the image rectangle, ``x`` right, ``y`` down
  (the paper's ``u^img``). *Image-centred* coordinates are ``c = u - 0.5`` (in ``[-0.5, 0.5]``).
* **Pixel distances** are in pixels (isotropic) and are normalised by the image diagonal
  ``sqrt(W^2 + H^2)`` where a descriptor reports a length.
* **Arms** are ordered ``("psm1", "psm2")``; landmarks in :data:`LANDMARK_NAMES` order.

The tables :data:`MASK_DESC_LAYOUT` and :data:`DEPTH_DESC_LAYOUT` give every descriptor entry's
name, unit and how it is computed; ``docs/perception.md`` prints the same tables (a test checks
that they agree).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = [
    "ARMS",
    "DEPTH_DESC_LAYOUT",
    "DEPTH_DESC_NAMES",
    "DEPTH_DIFF_PAIRS",
    "LANDMARK_NAMES",
    "MASK_DESC_LAYOUT",
    "MASK_DESC_NAMES",
    "PART_NAMES",
    "DescEntry",
]

ARMS: tuple[str, str] = ("psm1", "psm2")
"""Arm order of every ``(..., 2, ...)`` perception array."""

LANDMARK_NAMES: tuple[str, ...] = (
    "centroid",
    "distal",
    "entry",
    "wrist",
    "left_gripper",
    "right_gripper",
)
"""The six landmarks per instrument (paper, Method, "Instrument segmentation and landmarks")."""

PART_NAMES: tuple[str, ...] = ("shaft", "wrist", "left_gripper", "right_gripper")
"""Part ids 1..4 of an instance's part map (0: no part), as in the synthetic labels."""


class DescEntry(NamedTuple):
    """One entry of a descriptor: name, unit and how it is computed."""

    name: str
    unit: str
    how: str


_LM_COORD = "normalised coordinate minus 0.5"

MASK_DESC_LAYOUT: tuple[DescEntry, ...] = (
    # -- instrument extent
    DescEntry("area", "fraction of image", "mask pixels / (W H)"),
    DescEntry("bbox_width", "fraction of W", "bounding-box width (columns spanned) / W"),
    DescEntry("bbox_height", "fraction of H", "bounding-box height (rows spanned) / H"),
    DescEntry(
        "border_fraction",
        "fraction of border",
        "mask pixels on the image's outermost rows and columns / (2W + 2H - 4)",
    ),
    DescEntry("fill_ratio", "1", "mask pixels / bounding-box pixels"),
    # -- principal axis
    DescEntry("centroid_x", "image-centred", "mask centroid x, " + _LM_COORD),
    DescEntry("centroid_y", "image-centred", "mask centroid y, " + _LM_COORD),
    DescEntry("entry_x", "image-centred", "entry endpoint of the principal axis, x"),
    DescEntry("entry_y", "image-centred", "entry endpoint of the principal axis, y"),
    DescEntry("distal_x", "image-centred", "distal endpoint of the principal axis, x"),
    DescEntry("distal_y", "image-centred", "distal endpoint of the principal axis, y"),
    DescEntry("axis_dx", "1", "unit vector entry -> distal in pixels, x component"),
    DescEntry("axis_dy", "1", "unit vector entry -> distal in pixels, y component"),
    DescEntry(
        "axis_length", "fraction of diagonal", "distance entry to distal in pixels / diagonal"
    ),
    DescEntry(
        "major_std", "fraction of diagonal", "sqrt of the larger PCA eigenvalue (pixels) / diagonal"
    ),
    DescEntry(
        "minor_std",
        "fraction of diagonal",
        "sqrt of the smaller PCA eigenvalue (pixels) / diagonal",
    ),
    DescEntry("elongation", "1", "1 - minor_std / major_std"),
    # -- entry point
    DescEntry(
        "entry_on_border",
        "0/1",
        "1 when the mask touches the image border (entry on it), 0 for the nearest-to-border "
        "fallback",
    ),
    DescEntry("entry_left", "0/1", "entry side one-hot: left border (x = 0)"),
    DescEntry("entry_right", "0/1", "entry side one-hot: right border (x = 1)"),
    DescEntry("entry_top", "0/1", "entry side one-hot: top border (y = 0)"),
    DescEntry("entry_bottom", "0/1", "entry side one-hot: bottom border (y = 1)"),
    # -- region geometry
    DescEntry("shaft_area", "fraction of mask", "shaft part pixels / mask pixels"),
    DescEntry("wrist_area", "fraction of mask", "wrist part pixels / mask pixels"),
    DescEntry("wrist_x", "image-centred", "wrist region centroid x (the wrist landmark)"),
    DescEntry("wrist_y", "image-centred", "wrist region centroid y"),
    DescEntry("left_gripper_area", "fraction of mask", "left gripper pixels / mask pixels"),
    DescEntry("left_gripper_x", "image-centred", "left gripper centroid x (landmark)"),
    DescEntry("left_gripper_y", "image-centred", "left gripper centroid y"),
    DescEntry("right_gripper_area", "fraction of mask", "right gripper pixels / mask pixels"),
    DescEntry("right_gripper_x", "image-centred", "right gripper centroid x (landmark)"),
    DescEntry("right_gripper_y", "image-centred", "right gripper centroid y"),
    DescEntry(
        "jaw_opening",
        "fraction of diagonal",
        "distance between the two gripper centroids in pixels / diagonal",
    ),
    DescEntry(
        "jaw_angle",
        "rad",
        "angle at the wrist centroid between the two gripper centroids, in [0, pi]",
    ),
    DescEntry(
        "wrist_to_distal", "fraction of diagonal", "distance wrist to distal in pixels / diagonal"
    ),
    # -- segmentation scores
    DescEntry("score", "1", "the instance's segmentation score (0 when no instrument)"),
    DescEntry("part_fraction", "fraction of mask", "mask pixels that carry a part label"),
    DescEntry("n_instances", "count", "instances the segmenter returned in the frame"),
    # -- availability
    DescEntry("present", "0/1", "1 when an instrument is assigned to the arm"),
    *(
        DescEntry(f"available_{n}", "0/1", f"1 when the {n} landmark is available")
        for n in LANDMARK_NAMES
    ),
    DescEntry("available_shaft", "0/1", "1 when the instance has shaft part pixels"),
)
"""``x^mask``: instrument extent, axis, region geometry, segmentation scores, availability."""

MASK_DESC_NAMES: tuple[str, ...] = tuple(e.name for e in MASK_DESC_LAYOUT)
"""Names of the 46 entries of ``x^mask`` (``mask_desc[..., i]``)."""

_DIFFS = (
    ("distal", "entry"),
    ("centroid", "entry"),
    ("wrist", "centroid"),
    ("distal", "wrist"),
    ("left_gripper", "wrist"),
    ("right_gripper", "wrist"),
)

DEPTH_DESC_LAYOUT: tuple[DescEntry, ...] = (
    *(
        DescEntry(
            f"depth_{n}",
            "depth source unit",
            f"median depth of instrument-mask pixels within the sampling radius of the {n} "
            "landmark",
        )
        for n in LANDMARK_NAMES
    ),
    *(DescEntry(f"ratio_{n}", "1", f"depth_{n} / median image depth") for n in LANDMARK_NAMES),
    *(DescEntry(f"diff_{a}_{b}", "1", f"ratio_{a} - ratio_{b}") for a, b in _DIFFS),
    DescEntry(
        "instrument_p10",
        "1",
        "10th percentile of the instrument's mask depths / image median",
    ),
    DescEntry("instrument_median", "1", "median of the instrument's mask depths / image median"),
    DescEntry(
        "instrument_p90",
        "1",
        "90th percentile of the instrument's mask depths / image median",
    ),
    DescEntry(
        "background_median", "1", "median depth of non-instrument pixels / median image depth"
    ),
    DescEntry("image_median", "depth source unit", "median depth of the whole image"),
    *(
        DescEntry(f"ratio_x_{n}", "1", f"ratio_{n} times the {n} landmark's image-centred x")
        for n in LANDMARK_NAMES
    ),
    *(
        DescEntry(f"ratio_y_{n}", "1", f"ratio_{n} times the {n} landmark's image-centred y")
        for n in LANDMARK_NAMES
    ),
    *(
        DescEntry(f"depth_available_{n}", "0/1", f"1 when depth_{n} is defined")
        for n in LANDMARK_NAMES
    ),
)
"""``x^depth``: landmark depths, ratios to median image depth, interlandmark differences,
instrument and scene statistics, depth-coordinate products, availability indicators."""

DEPTH_DESC_NAMES: tuple[str, ...] = tuple(e.name for e in DEPTH_DESC_LAYOUT)
"""Names of the 41 entries of ``x^depth`` (``depth_desc[..., i]``)."""

DEPTH_DIFF_PAIRS: tuple[tuple[str, str], ...] = _DIFFS
"""Landmark pairs ``(a, b)`` of the ``diff_a_b`` entries of ``x^depth``."""

if len(MASK_DESC_NAMES) != 46 or len(DEPTH_DESC_NAMES) != 41:  # pragma: no cover - layout guard
    raise RuntimeError(
        f"descriptor layouts have {len(MASK_DESC_NAMES)} and {len(DEPTH_DESC_NAMES)} entries; "
        "the paper's are 46 and 41"
    )
