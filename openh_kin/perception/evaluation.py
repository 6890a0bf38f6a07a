"""Measure a landmark store against the ground truth of synthetic leaves.

:func:`evaluate_store` compares every episode of a store written for synthetic leaves with the
leaves' sidecars (``GroundTruth``):

* **Arm assignment.** A ``(frame, arm)`` pair counts when the ground truth labels at least
  ``min_pixels_frac`` of the image (default 1e-4, the tracker's smallest instance: 6 pixels at
  320x180) as that arm's instrument in the frame; smaller slivers are counted apart
  (``below_min_pixels``). It is *right* when the store has an instrument for that arm and the
  store's landmarks lie closer to that arm's ground-truth landmarks than to the other arm's
  (mean distance over the landmarks available in the store and in view in the ground truth);
  with the other arm out of view, closer than ``max_error`` of the diagonal. When none of the
  arm's ground-truth landmarks is in view (only a jaw pokes into the image, its axis outside),
  the store's landmarks are compared with the arm's labelled pixels instead: mean distance to
  the nearest pixel of that arm against the other arm's (or below ``max_error``).
* **Landmark error**: for ground-truth *visible* landmarks that the store has, the distance
  between the store's point and the ground truth's, in % of the image diagonal, per landmark
  type; visible landmarks the store lacks are counted as ``missing``.
* ``swap_free``: the same errors with left and right gripper taken in whichever order is
  closer: the jaws' shapes are mirror-symmetric (only the synthetic left jaw's blue tint tells
  them apart, see ``docs/perception.md``), so this bounds what better jaw naming could gain.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from openh_kin.io.landmark_layout import LANDMARK_NAMES

__all__ = ["evaluate_store"]


def evaluate_store(
    store: str | os.PathLike[str],
    root: str | os.PathLike[str],
    *,
    max_error: float = 0.1,
    min_pixels_frac: float = 1e-4,
    touch_px: int = 2,
) -> dict[str, Any]:
    """Assignment accuracy and landmark errors of ``store`` against synthetic ground truth.

    Args:
        store: A landmark store of synthetic leaves.
        root: The synthetic Open-H root holding the leaves (and their ``synth/`` sidecars).
        max_error: Largest mean landmark distance (fraction of the diagonal) for a single
            visible instrument to count as rightly assigned.
        min_pixels_frac: Fewest labelled pixels (fraction of the image) for a ``(frame, arm)``
            pair to count in the assignment accuracy.
        touch_px: The two instruments *touch* in a frame when their ground-truth masks come
            within this many pixels (a square dilation); the landmark errors are also given
            separately for touching and apart frames.

    Returns:
        ``{"assignment": {"pairs", "right", "accuracy", "below_min_pixels",
        "judged_by_pixels"}, "landmarks": {name: {"n", "missing", "median_pct", "p90_pct"}},
        "swap_free": {...}, "touching": {"frames", "share", "landmarks": {...}},
        "apart": {"landmarks": {...}}, "episodes": n}``.
    """
    import cv2

    from openh_kin.io.stores import LandmarkStore
    from openh_kin.synth import GroundTruth

    base = Path(root)
    st = LandmarkStore(store)
    pairs = right = tiny = by_pixels = 0
    errs: dict[str, list[float]] = {n: [] for n in LANDMARK_NAMES}
    swap_errs: dict[str, list[float]] = {n: [] for n in LANDMARK_NAMES}
    missing = dict.fromkeys(LANDMARK_NAMES, 0)
    # the same split by whether the two instruments touch in the frame (ground-truth masks
    # within touch_px): where a segmenter must split one merged component
    by_touch: dict[bool, dict[str, list[float]]] = {
        b: {n: [] for n in LANDMARK_NAMES} for b in (True, False)
    }
    missing_touch = {b: dict.fromkeys(LANDMARK_NAMES, 0) for b in (True, False)}
    touching_frames = frames = 0
    kernel = np.ones((2 * touch_px + 1, 2 * touch_px + 1), np.uint8)
    by_leaf: dict[str, list[str]] = {}
    for key in st:
        leaf, _, ep = key.rpartition("/")
        by_leaf.setdefault(leaf, []).append(ep)
    for leaf, eps in sorted(by_leaf.items()):
        with GroundTruth(base / leaf / "synth" / "ground_truth.h5") as gt:
            for ep in eps:
                idx = int(ep.split("_")[1])
                g = gt.episode(idx)
                lab = gt.labels(idx)
                t_n, h, w = lab.shape
                size = np.array([w, h], dtype=np.float64)
                diag = math.hypot(w, h)
                arr = st.episode(f"{leaf}/{ep}")
                got = arr["landmarks"].astype(np.float64) * size  # edge coordinates
                gt_px = g.landmarks_px.astype(np.float64) + 0.5
                counts = np.stack(
                    [((lab > 4 * a) & (lab <= 4 * a + 4)).reshape(t_n, -1).sum(1) for a in (0, 1)],
                    axis=1,
                )
                min_px = max(1, math.ceil(min_pixels_frac * h * w))
                for t in range(t_n):
                    arm0 = ((lab[t] > 0) & (lab[t] <= 4)).astype(np.uint8)
                    arm1 = (lab[t] > 4) & (lab[t] <= 8)
                    touch = bool((cv2.dilate(arm0, kernel) > 0)[arm1].any())
                    frames += 1
                    touching_frames += int(touch)
                    for a in (0, 1):
                        if counts[t, a] == 0:
                            continue
                        if counts[t, a] < min_px:
                            tiny += 1
                            continue
                        pairs += 1
                        have = arr["available"][t, a]
                        if not have.any():
                            continue
                        if not (have & g.in_view[t, a]).any():
                            by_pixels += 1
                            right += int(
                                _pixel_verdict(got[t, a][have], lab[t], a, diag, max_error)
                            )
                            continue
                        da = _mean_dist(got[t, a], gt_px[t, a], have & g.in_view[t, a], diag)
                        db = _mean_dist(
                            got[t, a], gt_px[t, 1 - a], have & g.in_view[t, 1 - a], diag
                        )
                        if counts[t, 1 - a] > 0 and math.isfinite(db):
                            right += int(da < db)
                        else:
                            right += int(da < max_error)
                    for a in (0, 1):
                        vis = g.visible[t, a]
                        for k, name in enumerate(LANDMARK_NAMES):
                            if not vis[k]:
                                continue
                            if not arr["available"][t, a, k]:
                                missing[name] += 1
                                missing_touch[touch][name] += 1
                                continue
                            e = float(np.hypot(*(got[t, a, k] - gt_px[t, a, k]))) / diag * 100
                            errs[name].append(e)
                            by_touch[touch][name].append(e)
                            if k in (4, 5):
                                o = 9 - k  # the other gripper
                                alt = math.inf
                                if arr["available"][t, a, o]:
                                    alt = (
                                        float(np.hypot(*(got[t, a, o] - gt_px[t, a, k])))
                                        / diag
                                        * 100
                                    )
                                swap_errs[name].append(min(e, alt))
                            else:
                                swap_errs[name].append(e)

    def table(
        src: dict[str, list[float]], miss: dict[str, int] = missing
    ) -> dict[str, dict[str, float]]:
        out = {}
        for n in LANDMARK_NAMES:
            v = np.asarray(src[n])
            out[n] = {
                "n": int(v.size),
                "missing": int(miss[n]),
                "median_pct": float(np.median(v)) if v.size else math.nan,
                "p90_pct": float(np.percentile(v, 90)) if v.size else math.nan,
            }
        return out

    return {
        "episodes": len(st.keys()),
        "assignment": {
            "pairs": pairs,
            "right": right,
            "accuracy": right / pairs if pairs else math.nan,
            "below_min_pixels": tiny,
            "judged_by_pixels": by_pixels,
        },
        "landmarks": table(errs),
        "swap_free": table(swap_errs),
        "touching": {
            "frames": touching_frames,
            "share": touching_frames / frames if frames else math.nan,
            "landmarks": table(by_touch[True], missing_touch[True]),
        },
        "apart": {"landmarks": table(by_touch[False], missing_touch[False])},
    }


def _pixel_verdict(pts: Any, labels: Any, arm: int, diag: float, max_error: float) -> bool:
    """Whether points ``(k, 2)`` (edge coordinates) lie nearer ``arm``'s labelled pixels."""

    def mean_nearest(a: int) -> float:
        rr, cc = np.nonzero((labels > 4 * a) & (labels <= 4 * a + 4))
        if rr.size == 0:
            return math.inf
        px = np.stack([cc + 0.5, rr + 0.5], axis=1)
        d = np.hypot(*(pts[:, None, :] - px[None, :, :]).transpose(2, 0, 1))
        return float(d.min(axis=1).mean()) / diag

    own, other = mean_nearest(arm), mean_nearest(1 - arm)
    return own < other if math.isfinite(other) else own < max_error


def _mean_dist(got: Any, ref: Any, ok: Any, diag: float) -> float:
    """Mean distance of ``got`` (6, 2) to ``ref`` (6, 2) over ``ok``, in diagonals (inf: none)."""
    if not ok.any():
        return math.inf
    return float(np.hypot(*(got[ok] - ref[ok]).T).mean()) / diag
