"""The evaluation's pixel-based verdict for instruments whose ground-truth landmarks are out of view."""

from __future__ import annotations

import numpy as np

from openh_kin.perception.evaluation import _pixel_verdict


def test_pixel_verdict_for_a_jaw_poking_into_the_view() -> None:
    labels = np.zeros((180, 320), np.uint8)
    labels[98:104, 316:320] = 3  # PSM1's left jaw at the right border, its axis outside
    labels[90:110, 0:200] = 5  # PSM2's shaft from the left
    diag = float(np.hypot(320, 180))
    on_jaw = np.array([[318.0, 101.0], [319.5, 100.0]])
    on_shaft = np.array([[150.0, 100.0]])
    assert _pixel_verdict(on_jaw, labels, 0, diag, 0.1)
    assert not _pixel_verdict(on_shaft, labels, 0, diag, 0.1)  # PSM2's pixels, called PSM1
    assert _pixel_verdict(on_shaft, labels, 1, diag, 0.1)
    alone = np.where(labels == 3, 3, 0).astype(np.uint8)  # no other arm: distance below 10%
    assert _pixel_verdict(on_jaw, alone, 0, diag, 0.1)
    assert not _pixel_verdict(np.array([[100.0, 20.0]]), alone, 0, diag, 0.1)
