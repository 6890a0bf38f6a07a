"""The paper's mask descriptor ``x^mask`` (46) and depth descriptor ``x^depth`` (41).

Paper (Method): "The vector ``x^mask`` encodes instrument extent, axis, region geometry,
segmentation scores and mask availability" and "At each landmark, we take the median depth of
nearby pixels within the instrument mask, when available. The descriptor ``x^depth`` combines
landmark depths, ratios to median image depth, interlandmark differences, instrument and scene
statistics, products of depth and image-centered coordinates, and availability indicators."
Entry by entry layouts: :data:`~openh_kin.io.landmark_layout.MASK_DESC_LAYOUT`,
:data:`~openh_kin.io.landmark_layout.DEPTH_DESC_LAYOUT` (tables in ``docs/perception.md``).

Choices where the paper is silent: the sampling radius of landmark depths is
``depth_radius_frac`` (2%) of the image diagonal; scene statistics are taken over the frame's
depth map (``image_median``) and over pixels outside every instance of the frame
(``background_median``), both on every second row and column (:data:`SCENE_STRIDE`); when no
pixel of the instrument lies within the radius of a landmark (or the landmark is unavailable)
its depth is unavailable.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from openh_kin.io.landmark_layout import (
    DEPTH_DESC_NAMES,
    DEPTH_DIFF_PAIRS,
    LANDMARK_NAMES,
    MASK_DESC_NAMES,
)
from openh_kin.perception.geometry import InstanceGeometry

__all__ = [
    "DEPTH_RADIUS_FRAC",
    "SCENE_STRIDE",
    "FrameDepth",
    "depth_descriptor",
    "frame_depth",
    "mask_descriptor",
]

DEPTH_RADIUS_FRAC = 0.02
"""Radius of the landmark depth neighbourhood, fraction of the image diagonal."""

SCENE_STRIDE = 2
"""Row and column stride of the scene medians (``image_median``, ``background_median``)."""

_M = {n: i for i, n in enumerate(MASK_DESC_NAMES)}
_D = {n: i for i, n in enumerate(DEPTH_DESC_NAMES)}
_LM = {n: i for i, n in enumerate(LANDMARK_NAMES)}
_ALWAYS = ("score", "n_instances", "present", *(f"available_{n}" for n in LANDMARK_NAMES))
_ALWAYS_IDX = np.array([_M[n] for n in (*_ALWAYS, "available_shaft")])


def mask_descriptor(geom: InstanceGeometry | None, n_instances: int) -> NDArray[np.float32]:
    """``x^mask`` (46,) of one arm in one frame.

    Args:
        geom: The assigned instance's geometry, or ``None`` when no instrument is assigned.
        n_instances: Instances the segmenter returned in the frame.

    Returns:
        float32 ``(46,)``; with no instrument every entry is NaN except ``score`` (0),
        ``n_instances``, ``present`` (0) and the availability indicators (0).
    """
    out = np.full(len(MASK_DESC_NAMES), np.nan, dtype=np.float64)
    out[_ALWAYS_IDX] = 0.0
    out[_M["n_instances"]] = float(n_instances)
    if geom is None:
        return out.astype(np.float32)
    w, h = geom.width, geom.height
    diag = math.hypot(w, h)
    n = float(geom.n_pixels)
    c0, r0, c1, r1 = geom.bbox
    bw, bh = c1 - c0 + 1, r1 - r0 + 1
    out[_M["area"]] = n / (w * h)
    out[_M["bbox_width"]] = bw / w
    out[_M["bbox_height"]] = bh / h
    out[_M["border_fraction"]] = geom.border_pixels / float(2 * w + 2 * h - 4)
    out[_M["fill_ratio"]] = n / float(bw * bh)
    size = np.array([w, h], dtype=np.float64)
    pts, ok = geom.landmarks_px()
    cen = pts / size - 0.5  # image-centred
    out[_M["centroid_x"] : _M["centroid_y"] + 1] = cen[_LM["centroid"]]
    out[_M["entry_x"] : _M["entry_y"] + 1] = cen[_LM["entry"]]
    out[_M["distal_x"] : _M["distal_y"] + 1] = cen[_LM["distal"]]
    vec = geom.distal - geom.entry
    length = float(np.hypot(*vec))
    if length > 0:
        out[_M["axis_dx"]], out[_M["axis_dy"]] = vec / length
    else:
        out[_M["axis_dx"]], out[_M["axis_dy"]] = geom.axis
    out[_M["axis_length"]] = length / diag
    out[_M["major_std"]] = geom.major_std / diag
    out[_M["minor_std"]] = geom.minor_std / diag
    out[_M["elongation"]] = 1.0 - geom.minor_std / geom.major_std if geom.major_std > 0 else 0.0
    out[_M["entry_on_border"]] = float(geom.entry_on_border)
    onehot = np.zeros(4)
    onehot[geom.entry_side] = 1.0
    out[_M["entry_left"] : _M["entry_bottom"] + 1] = onehot
    frac = geom.part_pixels / n
    out[_M["shaft_area"]] = frac[0]
    for k, name in ((1, "wrist"), (2, "left_gripper"), (3, "right_gripper")):
        out[_M[f"{name}_area"]] = frac[k]
        out[_M[f"{name}_x"] : _M[f"{name}_y"] + 1] = cen[_LM[name]]
    lg, rg, wr = pts[_LM["left_gripper"]], pts[_LM["right_gripper"]], pts[_LM["wrist"]]
    if ok[_LM["left_gripper"]] and ok[_LM["right_gripper"]]:
        out[_M["jaw_opening"]] = float(np.hypot(*(lg - rg))) / diag
        if ok[_LM["wrist"]]:
            a, b = lg - wr, rg - wr
            na, nb = float(np.hypot(*a)), float(np.hypot(*b))
            if na > 0 and nb > 0:
                cosang = float(np.clip((a @ b) / (na * nb), -1.0, 1.0))
                out[_M["jaw_angle"]] = math.acos(cosang)
    if ok[_LM["wrist"]]:
        out[_M["wrist_to_distal"]] = float(np.hypot(*(geom.distal - wr))) / diag
    out[_M["score"]] = geom.score
    out[_M["part_fraction"]] = float(geom.part_pixels.sum()) / n if geom.has_parts else 0.0
    out[_M["present"]] = 1.0
    for k, name in enumerate(LANDMARK_NAMES):
        out[_M[f"available_{name}"]] = float(ok[k])
    out[_M["available_shaft"]] = float(geom.part_pixels[0] > 0)
    return out.astype(np.float32)


class FrameDepth:
    """One frame's depth map and its scene statistics (computed once for both arms).

    The scene medians are taken over every ``stride``-th row and column (default 2: a quarter
    of the pixels), which changes them by far less than the depth varies across a frame and
    keeps the descriptor cheap.

    Args:
        depth: ``(H, W)`` depth (larger is farther), any unit.
        instruments: ``(H, W)`` bool union of the frame's instance masks (``None``: none).
        stride: Subsampling of the scene statistics.

    Attributes:
        depth: The map (float32).
        image_median: Median over the (subsampled) map.
        background_median: Median over (subsampled) pixels outside every instance (NaN if
            none).
    """

    def __init__(
        self,
        depth: NDArray[np.floating],
        instruments: NDArray[np.bool_] | None,
        stride: int = SCENE_STRIDE,
    ) -> None:
        self.depth = np.asarray(depth, dtype=np.float32)
        st = max(int(stride), 1)
        sub = self.depth[::st, ::st].reshape(-1)
        finite = np.isfinite(sub)
        self.image_median = _median(sub[finite]) if not finite.all() else _median(sub)
        if instruments is None:
            self.background_median = self.image_median
        else:
            inst = np.asarray(instruments, dtype=bool)[::st, ::st].reshape(-1)
            self.background_median = _median(sub[finite & ~inst])


def _median(v: NDArray[np.floating]) -> float:
    """Median of a 1-D array (NaN when empty); ``np.median`` without its overhead."""
    n = int(v.size)
    if n == 0:
        return math.nan
    k = n // 2
    if n % 2:
        return float(np.partition(v, k)[k])
    p = np.partition(v, (k - 1, k))
    return 0.5 * (float(p[k - 1]) + float(p[k]))


def _quantiles(v: NDArray[np.floating], qs: tuple[float, ...]) -> list[float]:
    """``np.percentile(v, qs)`` (linear interpolation) with one partition."""
    n = int(v.size)
    pos = [q / 100.0 * (n - 1) for q in qs]
    kth = sorted({math.floor(p) for p in pos} | {math.ceil(p) for p in pos})
    part = np.partition(v, kth)
    out = []
    for p in pos:
        lo, hi = math.floor(p), math.ceil(p)
        a, b = float(part[lo]), float(part[hi])
        out.append(a + (b - a) * (p - lo))
    return out


def frame_depth(
    depth: NDArray[np.floating] | None, instruments: NDArray[np.bool_] | None
) -> FrameDepth | None:
    """:class:`FrameDepth`, or ``None`` without a depth map."""
    return None if depth is None else FrameDepth(depth, instruments)


def depth_descriptor(
    geom: InstanceGeometry | None,
    frame: FrameDepth | None,
    *,
    radius_frac: float = DEPTH_RADIUS_FRAC,
    mask: NDArray[np.bool_] | None = None,
) -> NDArray[np.float32]:
    """``x^depth`` (41,) of one arm in one frame.

    Args:
        geom: The assigned instance's geometry, or ``None``.
        frame: The frame's depth (:func:`frame_depth`), or ``None`` for no depth.
        radius_frac: Landmark neighbourhood radius, fraction of the image diagonal.
        mask: The instance's ``(H, W)`` mask, when at hand: landmark depths are then read
            from small windows of the map instead of from every mask pixel (same values).

    Returns:
        float32 ``(41,)``: NaN where unavailable, availability indicators 0/1.
    """
    out = np.full(len(DEPTH_DESC_NAMES), np.nan, dtype=np.float64)
    avail0 = _D["depth_available_centroid"]
    out[avail0 : avail0 + len(LANDMARK_NAMES)] = 0.0
    if frame is None:
        return out.astype(np.float32)
    med = frame.image_median
    out[_D["image_median"]] = med
    valid_med = math.isfinite(med) and med > 0
    if valid_med:
        out[_D["background_median"]] = frame.background_median / med
    if geom is None:
        return out.astype(np.float32)
    d_all = frame.depth[geom.rows, geom.cols]
    fin = np.isfinite(d_all)
    # float32 as stored: medians and quantiles pick elements (exact in float64) and
    # interpolate in Python floats, so no float64 copy is needed
    d_inst = d_all if fin.all() else d_all[fin]
    r = radius_frac * math.hypot(geom.width, geom.height)
    pts, ok = geom.landmarks_px()
    depths = np.full(len(LANDMARK_NAMES), np.nan)
    if mask is not None:
        # windows of the depth map around each landmark (no pass over every mask pixel)
        h, w = frame.depth.shape
        for k in np.flatnonzero(ok):
            # pixel (row, col) has centre (col + 0.5, row + 0.5) in edge coordinates
            c0 = max(math.ceil(pts[k, 0] - 0.5 - r), 0)
            c1 = min(math.floor(pts[k, 0] - 0.5 + r), w - 1)
            r0 = max(math.ceil(pts[k, 1] - 0.5 - r), 0)
            r1 = min(math.floor(pts[k, 1] - 0.5 + r), h - 1)
            if c1 < c0 or r1 < r0:
                continue
            yy = np.arange(r0, r1 + 1, dtype=np.float64)[:, None] + 0.5 - pts[k, 1]
            xx = np.arange(c0, c1 + 1, dtype=np.float64)[None, :] + 0.5 - pts[k, 0]
            win = mask[r0 : r1 + 1, c0 : c1 + 1] & (xx * xx + yy * yy <= r * r)
            vals = frame.depth[r0 : r1 + 1, c0 : c1 + 1][win]
            vals = vals[np.isfinite(vals)]
            if vals.size:
                depths[k] = _median(vals)
    else:
        px = (geom.cols if fin.all() else geom.cols[fin]) + 0.5
        py = (geom.rows if fin.all() else geom.rows[fin]) + 0.5
        for k in np.flatnonzero(ok):
            lx, ly = float(pts[k, 0]), float(pts[k, 1])
            box = (np.abs(px - lx) <= r) & (np.abs(py - ly) <= r)
            if not box.any():
                continue
            bx, by, bd = px[box] - lx, py[box] - ly, d_inst[box]
            sel = bx * bx + by * by <= r * r
            if sel.any():
                depths[k] = _median(bd[sel])
    has = np.isfinite(depths)
    out[_D["depth_centroid"] : _D["depth_centroid"] + 6] = depths
    out[avail0 : avail0 + 6] = has.astype(np.float64)
    if not valid_med:
        return out.astype(np.float32)
    ratio = depths / med
    out[_D["ratio_centroid"] : _D["ratio_centroid"] + 6] = ratio
    for a, b in DEPTH_DIFF_PAIRS:
        out[_D[f"diff_{a}_{b}"]] = ratio[_LM[a]] - ratio[_LM[b]]
    if d_inst.size:
        q = _quantiles(d_inst, (10.0, 50.0, 90.0))
        out[_D["instrument_p10"]] = q[0] / med
        out[_D["instrument_median"]] = q[1] / med
        out[_D["instrument_p90"]] = q[2] / med
    cen = pts / np.array([geom.width, geom.height], dtype=np.float64) - 0.5
    out[_D["ratio_x_centroid"] : _D["ratio_x_centroid"] + 6] = ratio * cen[:, 0]
    out[_D["ratio_y_centroid"] : _D["ratio_y_centroid"] + 6] = ratio * cen[:, 1]
    return out.astype(np.float32)
