"""x^mask (46) and x^depth (41): values against hand computations, NaN and indicator rules."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from openh_kin.perception import DEPTH_DESC_NAMES, LANDMARK_NAMES, MASK_DESC_NAMES
from openh_kin.perception.descriptors import (
    FrameDepth,
    depth_descriptor,
    frame_depth,
    mask_descriptor,
)
from openh_kin.perception.geometry import instance_geometry

W, H = 320, 180
M = {n: i for i, n in enumerate(MASK_DESC_NAMES)}
D = {n: i for i, n in enumerate(DEPTH_DESC_NAMES)}


def tool() -> tuple[np.ndarray, np.ndarray]:
    """A tool from the right border: shaft, wrist, two open jaws."""
    mask = np.zeros((H, W), np.uint8)
    parts = np.zeros((H, W), np.uint8)
    cv2.line(parts, (W + 10, 90), (200, 90), 1, 11)
    cv2.line(parts, (199, 90), (180, 90), 2, 9)
    cv2.line(parts, (179, 87), (160, 75), 3, 3)
    cv2.line(parts, (179, 93), (160, 105), 4, 3)
    mask = parts > 0
    return mask, parts


def test_mask_descriptor_values() -> None:
    mask, parts = tool()
    g = instance_geometry(mask, parts, score=0.9)
    assert g is not None
    x = mask_descriptor(g, n_instances=3)
    assert x.shape == (46,) and x.dtype == np.float32
    assert np.isfinite(x).all()
    n = mask.sum()
    rows, cols = np.nonzero(mask)
    assert x[M["area"]] == pytest.approx(n / (W * H), rel=1e-6)
    assert x[M["bbox_width"]] == pytest.approx((cols.max() - cols.min() + 1) / W)
    assert x[M["bbox_height"]] == pytest.approx((rows.max() - rows.min() + 1) / H)
    assert x[M["fill_ratio"]] == pytest.approx(
        n / ((cols.max() - cols.min() + 1) * (rows.max() - rows.min() + 1)), rel=1e-6
    )
    assert x[M["border_fraction"]] == pytest.approx(mask[:, -1].sum() / (2 * W + 2 * H - 4))
    assert x[M["entry_right"]] == 1 and x[M["entry_left"]] == x[M["entry_top"]] == 0
    assert x[M["entry_on_border"]] == 1
    assert x[M["entry_x"]] == pytest.approx(0.5)  # on the right edge, image-centred
    assert x[M["axis_dx"]] < -0.99  # pointing left
    for p, name in ((1, "shaft_area"), (2, "wrist_area"), (3, "left_gripper_area")):
        assert x[M[name]] == pytest.approx((parts == p).sum() / n, rel=1e-5)
    r4, c4 = np.nonzero(parts == 4)
    assert x[M["right_gripper_x"]] == pytest.approx((c4.mean() + 0.5) / W - 0.5, abs=1e-5)
    assert x[M["right_gripper_y"]] == pytest.approx((r4.mean() + 0.5) / H - 0.5, abs=1e-5)
    # jaw angle at the wrist centroid between the gripper centroids (symmetric jaws)
    lg = np.array([x[M["left_gripper_x"]] * W, x[M["left_gripper_y"]] * H])
    rg = np.array([x[M["right_gripper_x"]] * W, x[M["right_gripper_y"]] * H])
    wr = np.array([x[M["wrist_x"]] * W, x[M["wrist_y"]] * H])
    a, b = lg - wr, rg - wr
    expect = math.acos(float(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    assert x[M["jaw_angle"]] == pytest.approx(expect, rel=1e-4)
    assert x[M["jaw_opening"]] == pytest.approx(np.linalg.norm(lg - rg) / math.hypot(W, H), 1e-4)
    assert x[M["score"]] == pytest.approx(0.9) and x[M["n_instances"]] == 3
    assert x[M["present"]] == 1 and x[M["part_fraction"]] == 1
    assert x[M["elongation"]] == pytest.approx(1 - x[M["minor_std"]] / x[M["major_std"]], 1e-5)
    assert all(x[M[f"available_{k}"]] == 1 for k in LANDMARK_NAMES)


def test_mask_descriptor_without_instrument_and_without_parts() -> None:
    x = mask_descriptor(None, n_instances=1)
    finite = {MASK_DESC_NAMES[i] for i in np.flatnonzero(np.isfinite(x))}
    assert finite == {
        "score",
        "n_instances",
        "present",
        "available_shaft",
        *(f"available_{k}" for k in LANDMARK_NAMES),
    }
    assert x[M["present"]] == 0 and x[M["score"]] == 0 and x[M["n_instances"]] == 1
    mask, _ = tool()
    y = mask_descriptor(instance_geometry(mask), 1)
    # parts missing: their areas are 0 (measured), their centroids NaN, never zero-filled
    assert y[M["wrist_area"]] == 0 and np.isnan(y[M["wrist_x"]]) and np.isnan(y[M["jaw_angle"]])
    assert y[M["available_wrist"]] == 0 and y[M["available_centroid"]] == 1
    assert y[M["part_fraction"]] == 0


def test_depth_descriptor_on_a_known_depth_map() -> None:
    mask, parts = tool()
    g = instance_geometry(mask, parts)
    assert g is not None
    # depth grows linearly to the left: z = 0.05 + 0.001 * (W - x) metres; tissue at 0.2
    xs = np.arange(W) + 0.5
    depth = np.broadcast_to(0.05 + 0.001 * (W - xs), (H, W)).astype(np.float32).copy()
    depth[~mask] = 0.2
    fd = frame_depth(depth, mask)
    assert fd is not None
    med = float(np.median(depth))
    assert fd.image_median == pytest.approx(med)
    assert fd.background_median == pytest.approx(0.2)
    x = depth_descriptor(g, fd, radius_frac=0.02)
    assert x.shape == (41,) and x.dtype == np.float32
    r = 0.02 * math.hypot(W, H)
    pts, _ = g.landmarks_px()
    cols = np.nonzero(mask)[1] + 0.5
    rows = np.nonzero(mask)[0] + 0.5
    for k, name in enumerate(LANDMARK_NAMES):
        near = (cols - pts[k, 0]) ** 2 + (rows - pts[k, 1]) ** 2 <= r * r
        if not near.any():  # the distal point between wide-open jaws: no mask pixel near
            assert name == "distal" and x[D["depth_available_distal"]] == 0
            assert np.isnan(x[D["depth_distal"]]) and np.isnan(x[D["ratio_x_distal"]])
            continue
        expect = float(np.median(0.05 + 0.001 * (W - cols[near])))
        assert x[D[f"depth_{name}"]] == pytest.approx(expect, rel=1e-5), name
        assert x[D[f"ratio_{name}"]] == pytest.approx(expect / med, rel=1e-5)
        c = pts[k] / (W, H) - 0.5
        assert x[D[f"ratio_x_{name}"]] == pytest.approx(expect / med * c[0], rel=1e-4, abs=1e-7)
        assert x[D[f"ratio_y_{name}"]] == pytest.approx(expect / med * c[1], rel=1e-4, abs=1e-7)
        assert x[D[f"depth_available_{name}"]] == 1
    assert x[D["diff_wrist_centroid"]] == pytest.approx(
        x[D["ratio_wrist"]] - x[D["ratio_centroid"]], rel=1e-5
    )
    assert x[D["diff_centroid_entry"]] > 0  # farther along the tool is farther away
    assert np.isnan(x[D["diff_distal_entry"]])
    inst = 0.05 + 0.001 * (W - cols)
    assert x[D["instrument_median"]] == pytest.approx(np.median(inst) / med, rel=1e-5)
    assert x[D["instrument_p10"]] == pytest.approx(np.percentile(inst, 10) / med, rel=1e-5)
    assert x[D["image_median"]] == pytest.approx(med)
    # scale invariance of everything but the raw depths
    y = depth_descriptor(g, FrameDepth(depth * 7.0, mask))
    raw = [D[f"depth_{n}"] for n in LANDMARK_NAMES] + [D["image_median"]]
    rel = np.setdiff1d(np.arange(41), raw)
    np.testing.assert_allclose(y[rel], x[rel], rtol=1e-5, atol=1e-7)


def test_depth_descriptor_unavailable_cases() -> None:
    x = depth_descriptor(None, None)
    assert np.isnan(x[: D["depth_available_centroid"]]).all()
    assert (x[D["depth_available_centroid"] :] == 0).all()
    mask, _parts = tool()
    g = instance_geometry(mask)  # no parts: wrist and grippers unavailable
    depth = np.full((H, W), 0.1, np.float32)
    x = depth_descriptor(g, FrameDepth(depth, mask))
    assert x[D["depth_available_wrist"]] == 0 and np.isnan(x[D["depth_wrist"]])
    assert np.isnan(x[D["diff_wrist_centroid"]])
    assert x[D["depth_available_entry"]] == 1 and x[D["ratio_entry"]] == pytest.approx(1.0)
    # no instrument pixels near a landmark: unavailable
    holes = depth.copy()
    holes[mask] = np.nan
    y = depth_descriptor(g, FrameDepth(holes, mask))
    assert y[D["depth_available_centroid"]] == 0 and np.isnan(y[D["instrument_median"]])


def test_depth_descriptor_window_path_equals_pixel_path() -> None:
    mask, parts = tool()
    g = instance_geometry(mask, parts)
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.05, 0.2, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.05] = np.nan
    fd = FrameDepth(depth, mask)
    a = depth_descriptor(g, fd)
    b = depth_descriptor(g, fd, mask=mask)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(a[np.isfinite(a)], b[np.isfinite(b)], rtol=1e-6)
