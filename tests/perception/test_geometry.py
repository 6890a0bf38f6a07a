"""Instance geometry: principal axis, entry, distal, centroid and part landmarks."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from openh_kin.errors import ArgumentError
from openh_kin.perception.geometry import SIDES, border_loop, instance_geometry

W, H = 320, 180


def bar(p0: tuple[float, float], p1: tuple[float, float], width: int) -> np.ndarray:
    m = np.zeros((H, W), np.uint8)
    cv2.line(m, (round(p0[0]), round(p0[1])), (round(p1[0]), round(p1[1])), 1, width)
    return m.astype(bool)


def test_border_loop_walks_every_border_pixel_once() -> None:
    rows, cols = border_loop(7, 5)
    assert rows.size == 2 * 7 + 2 * 5 - 4
    pairs = set(zip(rows.tolist(), cols.tolist(), strict=True))
    assert len(pairs) == rows.size
    expected = {(r, c) for r in range(5) for c in range(7) if r in (0, 4) or c in (0, 6)}
    assert pairs == expected
    steps = np.abs(np.diff(rows)) + np.abs(np.diff(cols))
    assert (steps == 1).all()  # consecutive pixels are neighbours


def test_bar_from_the_right_border() -> None:
    m = bar((W + 20, 60), (150, 100), 9)  # enters through the right edge
    g = instance_geometry(m)
    assert g is not None and g.entry_on_border
    assert SIDES[g.entry_side] == "right"
    u, ok = g.landmarks()
    assert ok[:3].all() and not ok[3:].any()  # no part map: no wrist or grippers
    assert np.isnan(u[3:]).all()
    assert u[2, 0] == 1.0  # entry on the image edge itself
    # the line y = 60 + (x - 340) * (40 / -190) crosses x = 320 at y = 64.2 (pixel centre + 0.5)
    assert u[2, 1] * H == pytest.approx(64.2 + 0.5, abs=1.0)
    # axis points from the entry towards the tip, along the drawn direction
    d = np.array([150 - 340, 100 - 60], float)
    assert float(g.axis @ (d / np.linalg.norm(d))) > 0.999
    # distal at the drawn end (within the line's half width)
    assert np.hypot(*(g.distal - (150.5, 100.5))) < 5.0
    # no perspective (constant width): centroid at the middle of the visible segment
    mid = np.array([(W + 150) / 2 + 0.5, (64.2 + 100) / 2 + 0.5])
    assert np.hypot(*(g.axis_centroid - mid)) < 3.0


def test_tapered_bar_centroid_follows_perspective() -> None:
    # a trapezoid from the left edge, 24 px wide at the edge and 8 px at its far end: the
    # projection of the 3-D midpoint of a constant-radius cylinder lies at w0 / (w0 + w1)
    # = 0.75 of the way (width is proportional to 1/z and linear in image position)
    poly = np.array([[0, 90 - 12], [200, 90 - 4], [200, 90 + 4], [0, 90 + 12]], np.int32)
    m = np.zeros((H, W), np.uint8)
    cv2.fillPoly(m, [poly], 1)
    g = instance_geometry(m.astype(bool))
    assert g is not None and SIDES[g.entry_side] == "left"
    assert g.axis_centroid[0] == pytest.approx(0.75 * 201, abs=4.0)
    assert g.axis_centroid[1] == pytest.approx(90.5, abs=1.0)
    # while the area centroid sits nearer the wide end
    assert g.centroid[0] < 0.45 * 201


def test_instance_not_touching_the_border_is_flagged() -> None:
    m = bar((40, 150), (200, 60), 7)  # lower-left end is nearer to the border
    g = instance_geometry(m)
    assert g is not None and not g.entry_on_border and g.border_pixels == 0
    assert np.hypot(*(g.entry - (40.5, 150.5))) < 5.0
    assert np.hypot(*(g.distal - (200.5, 60.5))) < 5.0
    assert SIDES[g.entry_side] == "bottom"  # 29.5 px from the bottom, 40 from the left


def test_corner_and_two_contacts() -> None:
    # a bar leaving through the top-right corner: one contact run over two borders
    g = instance_geometry(bar((W + 10, -10), (200, 100), 9))
    assert g is not None and g.entry_on_border
    assert g.entry[0] > W - 20 and g.entry[1] < 20
    # a bar crossing the image: entry at the larger contact (the thicker end)
    m = bar((-10, 40), (W + 10, 40), 5) | bar((-10, 40), (60, 40), 15)
    g2 = instance_geometry(m)
    assert g2 is not None and SIDES[g2.entry_side] == "left"


def test_parts_landmarks_and_missing_parts() -> None:
    shaft = bar((W + 20, 90), (200, 90), 11)
    wrist = bar((200, 90), (180, 90), 9) & ~shaft
    left = bar((180, 86), (160, 80), 3) & ~(shaft | wrist)
    mask = shaft | wrist | left
    parts = np.zeros((H, W), np.uint8)
    parts[shaft] = 1
    parts[wrist] = 2
    parts[left] = 3
    g = instance_geometry(mask, parts, score=0.7)
    assert g is not None and g.score == 0.7
    u, ok = g.landmarks()
    assert ok.tolist() == [True, True, True, True, True, False]  # no right gripper
    r, c = np.nonzero(wrist)
    assert u[3, 0] * W == pytest.approx(c.mean() + 0.5)
    assert u[3, 1] * H == pytest.approx(r.mean() + 0.5)
    r, c = np.nonzero(left)
    assert u[4] * (W, H) == pytest.approx((c.mean() + 0.5, r.mean() + 0.5))
    # distal: the gripper tip farthest from the wrist centroid
    assert np.hypot(*(g.distal - (160.5, 80.5))) < 3.0
    assert g.part_pixels.tolist() == [shaft.sum(), wrist.sum(), left.sum(), 0]


def test_empty_and_bad_input() -> None:
    assert instance_geometry(np.zeros((H, W), bool)) is None
    with pytest.raises(ArgumentError, match=r"mask must be \(H, W\)"):
        instance_geometry(np.zeros((2, H, W), bool))
    with pytest.raises(ArgumentError, match="parts has shape"):
        instance_geometry(np.ones((H, W), bool), np.zeros((H, W + 1), np.uint8))


def test_landmarks_from_ground_truth_masks_match_the_ground_truth(synth_root: Path) -> None:
    # every visible landmark computed from the rendered labels lies close to the ground truth
    from openh_kin.synth import GroundTruth

    errs: dict[int, list[float]] = {k: [] for k in range(6)}
    for gt_file in sorted(synth_root.rglob("synth/ground_truth.h5")):
        with GroundTruth(gt_file) as gt:
            for i in gt.episode_indices:
                ep, lab = gt.episode(i), gt.labels(i)
                diag = math.hypot(lab.shape[2], lab.shape[1])
                for t in range(lab.shape[0]):
                    for a in (0, 1):
                        m = (lab[t] > 4 * a) & (lab[t] <= 4 * a + 4)
                        g = instance_geometry(m, np.where(m, lab[t] - 4 * a, 0))
                        if g is None:
                            continue
                        pts, ok = g.landmarks_px()
                        for k in range(6):
                            if ep.visible[t, a, k] and ok[k]:
                                d = np.hypot(*(pts[k] - ep.landmarks_px[t, a, k] - 0.5))
                                errs[k].append(100 * d / diag)
    med = [float(np.median(errs[k])) for k in range(6)]
    assert all(len(errs[k]) > 50 for k in range(6))
    assert max(med[3:]) < 1.0, med  # wrist and grippers: < 1% of the diagonal
    assert max(med[:3]) < 2.0, med  # centroid, distal, entry: < 2%
