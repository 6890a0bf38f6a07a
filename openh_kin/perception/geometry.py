"""Geometry of one instrument instance: principal axis, entry point, extent and six landmarks.

Conventions (see :mod:`openh_kin.io.landmark_layout`): internally points are in *edge
coordinates* ``e = (col + 0.5, row + 0.5)`` for the pixel at ``(row, col)``, so the image
rectangle is ``[0, W] x [0, H]`` and normalised coordinates are ``u = e / (W, H)`` in ``[0, 1]``.
Distances are in pixels; descriptors divide them by the diagonal ``sqrt(W^2 + H^2)``.

Definitions (paper, Method, "Instrument segmentation and landmarks": *the instrument centroid,
distal and entry endpoints of its principal axis, and the centroids of the wrist and two
gripper regions*):

* **Principal axis**: the major eigenvector of the covariance of the mask's pixel coordinates
  (PCA), oriented from the entry towards the distal end.
* **Entry** (where the instrument meets the image border): the mask's pixels on the image's
  outermost rows and columns are walked as one loop around the border; the longest run of
  contact (for instances with a part map, the run with most shaft pixels) is the entry contact.
  The entry point is the middle of the contact, on the image edge itself (``u`` = 0 or 1 on
  that side); for a contact around a corner (an oblique near shaft cut by two borders, whose
  middle is off the axis) it is where the body's principal axis (shaft and wrist pixels with
  a part map, else the whole mask) crosses the border, when that lies within
  ``ENTRY_TOL_FRAC`` of the contact. An instance that does not touch the border (occluded near
  the border, or lying inside the image) takes the principal-axis endpoint nearer to the
  border and is flagged (``entry_on_border = False``).
* **Distal**: the far end of the principal axis: among pixels whose projection on the axis lies
  within ``distal_slice_px`` of the largest projection, the mean position (the middle of the
  distal-most slice; between open jaws it lies on the background, like the ground truth's).
* **Centroid**: the mean of the mask's pixel positions (area-weighted).
* **Wrist, left gripper, right gripper**: the mean positions of the pixels with those part
  labels; unavailable (NaN, flag false) when the part has fewer than ``min_part_px`` pixels or
  the instance has no part map. Nothing is ever zero-filled.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError
from openh_kin.io.landmark_layout import LANDMARK_NAMES

__all__ = [
    "SIDES",
    "InstanceGeometry",
    "border_loop",
    "instance_geometry",
]

SIDES: tuple[str, ...] = ("left", "right", "top", "bottom")
"""Image borders, in the order of ``entry_side`` indices and of the descriptor's one-hot."""

FloatArray = NDArray[np.float64]

DISTAL_SLICE_PX = 2.0
"""Depth along the axis of the distal slice, pixels (about the width of a thin jaw tip)."""

MIN_PART_PX = 1
"""Fewest pixels of a part for its centroid landmark to be available."""

ENTRY_TOL_FRAC = 0.02
"""Largest distance (fraction of the diagonal) between the axis's border crossing and the
entry contact for the crossing to be taken as the entry."""


@dataclass(frozen=True, eq=False)
class InstanceGeometry:
    """Geometry of one instance in one ``W x H`` frame (edge coordinates, pixels).

    Attributes:
        width: ``W``.
        height: ``H``.
        n_pixels: Mask pixels.
        rows: ``(N,)`` int row index of each mask pixel (for depth sampling).
        cols: ``(N,)`` int column index of each mask pixel.
        centroid: ``(2,)`` mean pixel position ``(x, y)`` (area centroid).
        axis_centroid: ``(2,)`` the centroid landmark: midpoint of the body's principal-axis
            segment (see the module docstring).
        axis: ``(2,)`` unit principal axis, entry towards distal.
        major_std: Square root of the larger covariance eigenvalue, pixels.
        minor_std: Square root of the smaller one.
        entry: ``(2,)`` entry point.
        distal: ``(2,)`` distal point.
        entry_on_border: True when the entry is a border contact, False for the fallback.
        entry_side: Index into :data:`SIDES` of the border the entry lies on (or is nearest to).
        bbox: ``(col_min, row_min, col_max, row_max)`` inclusive pixel indices.
        border_pixels: Mask pixels on the image's outermost rows and columns.
        part_pixels: ``(4,)`` pixels with part labels 1..4 (shaft, wrist, left, right).
        part_centroids: ``(4, 2)`` mean positions per part, NaN where absent.
        has_parts: Whether the instance came with a part map.
        score: The segmenter's score.
    """

    width: int
    height: int
    n_pixels: int
    rows: NDArray[np.intp]
    cols: NDArray[np.intp]
    centroid: FloatArray
    axis_centroid: FloatArray
    axis: FloatArray
    major_std: float
    minor_std: float
    entry: FloatArray
    distal: FloatArray
    entry_on_border: bool
    entry_side: int
    bbox: tuple[int, int, int, int]
    border_pixels: int
    part_pixels: NDArray[np.int64]
    part_centroids: FloatArray
    has_parts: bool
    score: float

    @property
    def diagonal(self) -> float:
        """Image diagonal in pixels."""
        return math.hypot(self.width, self.height)

    def landmarks_px(self) -> tuple[FloatArray, NDArray[np.bool_]]:
        """``(6, 2)`` landmarks in edge coordinates (NaN where unavailable) and ``(6,)`` flags.

        Computed once; the arrays returned are shared, do not modify them.
        """
        return self._landmarks_px

    @functools.cached_property
    def _landmarks_px(self) -> tuple[FloatArray, NDArray[np.bool_]]:
        pts = np.full((len(LANDMARK_NAMES), 2), np.nan)
        pts[0] = self.axis_centroid
        pts[1] = self.distal
        pts[2] = self.entry
        pts[3:6] = self.part_centroids[1:4]
        ok = np.isfinite(pts).all(axis=1)
        return pts, ok

    def landmarks(self) -> tuple[FloatArray, NDArray[np.bool_]]:
        """``(6, 2)`` normalised landmarks in ``[0, 1]`` (NaN where unavailable) and flags."""
        pts, ok = self.landmarks_px()
        u = pts / np.array([self.width, self.height], dtype=np.float64)
        u[ok] = np.clip(u[ok], 0.0, 1.0)
        return u, ok


def border_loop(width: int, height: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Rows and columns of the ``2W + 2H - 4`` border pixels, walked clockwise from (0, 0).

    Top row left to right, right column downwards, bottom row right to left, left column
    upwards (each corner once).
    """
    w, h = int(width), int(height)
    top_c = np.arange(w)
    right_r = np.arange(1, h)
    bottom_c = np.arange(w - 2, -1, -1)
    left_r = np.arange(h - 2, 0, -1)
    rows = np.concatenate([np.zeros(w, np.intp), right_r, np.full(w - 1, h - 1), left_r])
    cols = np.concatenate([top_c, np.full(h - 1, w - 1), bottom_c, np.zeros(h - 2, np.intp)])
    return rows.astype(np.intp), cols.astype(np.intp)


_LOOP_CACHE: dict[tuple[int, int], tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]] = {}


def _loop(width: int, height: int) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]:
    """Border loop plus the edge point of each loop pixel (on the image edge itself)."""
    key = (width, height)
    hit = _LOOP_CACHE.get(key)
    if hit is None:
        rows, cols = border_loop(width, height)
        pts = np.stack([cols + 0.5, rows + 0.5], axis=1).astype(np.float64)
        w, h = width, height
        top = np.arange(w)
        pts[top, 1] = 0.0
        right = np.arange(w, w + h - 1)
        pts[right, 0] = float(w)
        bottom = np.arange(w + h - 1, 2 * w + h - 2)
        pts[bottom, 1] = float(h)
        left = np.arange(2 * w + h - 2, 2 * w + 2 * h - 4)
        pts[left, 0] = 0.0
        pts[w - 1] = (float(w), 0.5)  # top-right corner pixel: on the right edge
        pts[w + h - 2] = (w - 0.5, float(h))  # bottom-right corner: on the bottom edge
        pts[2 * w + h - 3] = (0.0, h - 0.5)  # bottom-left corner: on the left edge
        hit = (rows, cols, pts)
        _LOOP_CACHE[key] = hit
    return hit


def _side_of(point: FloatArray, width: int, height: int) -> int:
    """Index into :data:`SIDES` of the border nearest to ``point`` (edge coordinates)."""
    x, y = float(point[0]), float(point[1])
    d = (x, width - x, y, height - y)
    return int(np.argmin(d))


def _runs(flags: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Circular runs of True in ``flags`` as ``(start, length)``; indices wrap around."""
    n = flags.size
    if not flags.any():
        return []
    if flags.all():
        return [(0, n)]
    # run starts and ends (circular), listed from the first False on as before
    first_false = int(np.argmin(flags))
    starts = np.flatnonzero(flags[1:] & ~flags[:-1]) + 1
    if flags[0] and not flags[-1]:
        starts = np.concatenate([[0], starts])
    ends = np.flatnonzero(flags[:-1] & ~flags[1:])
    if flags[-1] and not flags[0]:
        ends = np.concatenate([ends, [n - 1]])
    if ends[0] < starts[0]:  # the first run wraps around the end
        ends = np.roll(ends, -1)
    lengths = (ends - starts) % n + 1
    order = np.argsort((starts - first_false) % n, kind="stable")
    return [(int(starts[i]), int(lengths[i])) for i in order]


def instance_geometry(
    mask: NDArray[np.bool_],
    parts: NDArray[np.integer] | None = None,
    score: float = 1.0,
    *,
    distal_slice_px: float = DISTAL_SLICE_PX,
    min_part_px: int = MIN_PART_PX,
) -> InstanceGeometry | None:
    """The geometry of one instance; ``None`` for an empty mask.

    Args:
        mask: ``(H, W)`` bool instrument mask.
        parts: ``(H, W)`` part labels 0..4 (0: none, 1 shaft, 2 wrist, 3 left gripper,
            4 right gripper), read only inside ``mask``; ``None``: no part map.
        score: Segmentation score, stored as given.
        distal_slice_px: Depth of the distal slice along the axis, pixels.
        min_part_px: Fewest pixels for a part's centroid to be available.

    Raises:
        ArgumentError: ``mask`` is not 2-D, or ``parts`` has another shape.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ArgumentError(f"mask must be (H, W), got shape {m.shape}")
    h, w = m.shape
    mb = m if m.dtype == np.bool_ else m != 0
    flat = np.flatnonzero(mb)
    if flat.size == 0:
        return None
    rows, cols = np.divmod(flat, w)
    n = int(rows.size)
    r_lo, r_hi = int(rows[0]), int(rows[-1])  # row-major order
    c_lo, c_hi = int(cols.min()), int(cols.max())
    bx, by, bw, bh = c_lo, r_lo, c_hi - c_lo + 1, r_hi - r_lo + 1
    x = cols.astype(np.float64) + 0.5
    y = rows.astype(np.float64) + 0.5
    cx, cy = float(x.mean()), float(y.mean())
    dx, dy = x - cx, y - cy
    sxx, syy, sxy = _dot(dx, dx) / n, _dot(dy, dy) / n, _dot(dx, dy) / n
    # closed-form eigen decomposition of [[sxx, sxy], [sxy, syy]]
    half_tr = 0.5 * (sxx + syy)
    disc = math.sqrt(max(0.25 * (sxx - syy) ** 2 + sxy * sxy, 0.0))
    lam1, lam2 = half_tr + disc, max(half_tr - disc, 0.0)
    if disc > 1e-12:
        theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
        ax_v = np.array([math.cos(theta), math.sin(theta)])
    else:  # isotropic blob: any direction is principal; take x
        ax_v = np.array([1.0, 0.0])
    s = dx * ax_v[0] + dy * ax_v[1]  # projection on the (not yet oriented) axis
    centroid = np.array([cx, cy])

    pv: NDArray[np.intp] | None = None
    body_xy: tuple[FloatArray, FloatArray, NDArray[np.bool_]] | None = None
    body_line: tuple[FloatArray, FloatArray] | None = None  # PCA of the body, when computed
    if parts is not None:
        p = np.asarray(parts)
        if p.shape != m.shape:
            raise ArgumentError(f"parts has shape {p.shape}, mask {m.shape}; they must agree")
        pf = p.reshape(-1)[flat]
        pv = np.minimum(pf, 4) if pf.dtype == np.uint8 else np.clip(pf.astype(np.intp), 0, 4)

    # -- entry: the longest border contact (most shaft pixels when parts are known)
    lrows, lcols, lpts = _loop(w, h)
    touches = bx == 0 or by == 0 or bx + bw == w or by + bh == h
    on = mb[lrows, lcols] if touches else None
    runs = _runs(on) if on is not None else []
    border_pixels = int(on.sum()) if on is not None and runs else 0
    entry_on_border = bool(runs)
    if runs:
        nloop = lrows.size
        if parts is not None and len(runs) > 1:
            lp = np.asarray(parts)[lrows, lcols]
            shaft = lp == 1

            def weight(run: tuple[int, int]) -> tuple[int, int]:
                idx = (run[0] + np.arange(run[1])) % nloop
                return int(shaft[idx].sum()), run[1]

            best = max(runs, key=weight)
        else:
            best = max(runs, key=lambda r: r[1])
        start, length = best
        mid = start + (length - 1) / 2.0
        i0 = math.floor(mid) % nloop
        i1 = math.ceil(mid) % nloop
        entry = 0.5 * (lpts[i0] + lpts[i1])
        # orient the axis away from the entry
        if float((centroid - entry) @ ax_v) < 0:
            ax_v = -ax_v
            s = -s
        # a contact around a corner (an oblique near shaft cut by two borders) has its middle
        # off the axis: take where the body's axis line crosses the border, if on the contact
        run_pts = lpts[(start + np.arange(length)) % nloop]
        on_x_edge = bool((run_pts[:, 0] == 0.0).any() or (run_pts[:, 0] == float(w)).any())
        on_y_edge = bool((run_pts[:, 1] == 0.0).any() or (run_pts[:, 1] == float(h)).any())
        corner = on_x_edge and on_y_edge
        if corner and pv is not None and bool(((pv == 1) | (pv == 2)).any()):
            body_xy = _body_pixels(x, y, pv)
            body_line = _pca_line(body_xy[0], body_xy[1], ax_v)
            lc, la = body_line
        else:
            lc, la = centroid, ax_v
        cross = _exit_point(lc, -la, w, h) if corner else None
        if cross is not None:
            near = float(np.min(np.hypot(*(run_pts - cross).T)))
            if near <= ENTRY_TOL_FRAC * math.hypot(w, h):
                entry = cross
        entry_side = _side_of(entry, w, h)
    else:
        # not touching the border: the axis endpoint nearer to the border, flagged
        lo, hi = float(s.min()), float(s.max())
        end_lo = centroid + lo * ax_v
        end_hi = centroid + hi * ax_v

        def border_dist(pt: FloatArray) -> float:
            return float(min(pt[0], w - pt[0], pt[1], h - pt[1]))

        if border_dist(end_hi) < border_dist(end_lo):
            ax_v = -ax_v
            s = -s
        entry = centroid + float(s.min()) * ax_v
        entry_side = _side_of(entry, w, h)

    # -- parts
    counts = np.zeros(4, dtype=np.int64)
    pc = np.full((4, 2), np.nan)
    if pv is not None:
        cnt = np.bincount(pv, minlength=5)
        sx = np.bincount(pv, weights=x, minlength=5)
        sy = np.bincount(pv, weights=y, minlength=5)
        counts = cnt[1:5].astype(np.int64)
        ok = counts >= max(int(min_part_px), 1)
        pc[ok, 0] = sx[1:5][ok] / cnt[1:5][ok]
        pc[ok, 1] = sy[1:5][ok] / cnt[1:5][ok]

    # -- distal: midpoint of the gripper tips when the part map has grippers, else the middle
    # of the distal-most slice along the principal axis
    normal = np.array([-ax_v[1], ax_v[0]])
    tips = []
    if pv is not None:
        origin = pc[1] if np.isfinite(pc[1]).all() else centroid
        for part in (3, 4):
            sel = pv == part
            if counts[part - 1] >= max(int(min_part_px), 1):
                gx, gy = x[sel], y[sel]
                j = int(np.argmax((gx - origin[0]) ** 2 + (gy - origin[1]) ** 2))
                tips.append((float(gx[j]), float(gy[j])))
    if tips:
        distal = np.mean(np.asarray(tips, dtype=np.float64), axis=0)
    else:
        smax = float(s.max())
        sl = s >= smax - float(distal_slice_px)
        t_sl = -dx[sl] * ax_v[1] + dy[sl] * ax_v[0]  # perpendicular coordinate
        distal = centroid + smax * ax_v + float(t_sl.mean()) * normal

    # -- centroid landmark: the projection of the 3-D midpoint of the instrument body's axis
    # (shaft and wrist when the part map has them, else the whole mask), see _body_midpoint
    edge = None
    if bx == 0 or by == 0 or bx + bw == w or by + bh == h:
        edge = (rows == 0) | (rows == h - 1) | (cols == 0) | (cols == w - 1)
    if pv is not None and (counts[0] + counts[1]) > 0:
        if body_xy is None:
            body_xy = _body_pixels(x, y, pv)
        bedge = None if edge is None else edge[body_xy[2]]
        axis_centroid = _body_midpoint(body_xy[0], body_xy[1], ax_v, bedge, line=body_line)
    else:
        axis_centroid = _body_midpoint(x, y, ax_v, edge)

    return InstanceGeometry(
        width=int(w),
        height=int(h),
        n_pixels=n,
        rows=rows,
        cols=cols,
        centroid=centroid,
        axis_centroid=axis_centroid,
        axis=ax_v,
        major_std=math.sqrt(lam1),
        minor_std=math.sqrt(lam2),
        entry=np.asarray(entry, dtype=np.float64),
        distal=distal,
        entry_on_border=entry_on_border,
        entry_side=entry_side,
        bbox=(c_lo, r_lo, c_hi, r_hi),
        border_pixels=border_pixels,
        part_pixels=counts,
        part_centroids=pc,
        has_parts=parts is not None,
        score=float(score),
    )


SIGMA_RANGE = (0.15, 0.85)
"""Clamp of the perspective fraction along the body axis (guards a poor width fit)."""


def _body_pixels(
    x: FloatArray, y: FloatArray, pv: NDArray[np.integer]
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Positions of the shaft and wrist pixels (part labels 1, 2) and their selection."""
    sel = (pv == 1) | (pv == 2)
    return x[sel], y[sel], sel


def _body_midpoint(
    x: FloatArray,
    y: FloatArray,
    axis: FloatArray,
    edge: NDArray[np.bool_] | None = None,
    *,
    line: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Image point of the 3-D midpoint of a cylinder's visible axis, from its mask pixels.

    For a cylinder of constant radius the mask width ``w`` is proportional to ``1 / z`` and so
    is linear along the image axis; the 3-D midpoint of the axis segment projects to the point
    at fraction ``sigma = w0 / (w0 + w1)`` from the end of width ``w0`` to the end of width
    ``w1`` (``sigma = 1/2`` without perspective). Widths are pixel counts of 1-pixel slices
    across the oriented ``axis``, fitted by a line; slices holding a pixel of the image's
    outermost rows or columns (``edge``) are cut by the border and left out, and slices
    narrowed by occlusion are dropped as low outliers and the line refitted; ``sigma`` is
    clamped to :data:`SIGMA_RANGE`. The point lies on the body's own principal axis line
    through its area centroid (``line``: that line from :func:`_pca_line` when already known).
    """
    c, bax = line if line is not None else _pca_line(x, y, axis)
    cx, cy = float(c[0]), float(c[1])
    s = (x - cx) * bax[0] + (y - cy) * bax[1]
    s0, s1 = float(s.min()), float(s.max())
    sigma = 0.5
    if s1 - s0 >= 4.0:
        bins = (s - s0).astype(np.intp)  # floor: s - s0 >= 0
        w = np.bincount(bins).astype(np.float64)
        pos = np.arange(w.size, dtype=np.float64) + 0.5
        keep = w > 0
        if edge is not None and edge.any():
            cut = np.bincount(bins, weights=edge.astype(np.float64), minlength=w.size) > 0
            if (keep & ~cut).sum() >= 3:
                keep &= ~cut
        for _ in range(2):
            if keep.sum() < 3:
                break
            slope, icpt = _line_fit(pos[keep], w[keep])
            resid = w - (icpt + slope * pos)
            scale = _median(np.abs(resid[keep])) + 0.5
            keep = keep & (resid > -2.5 * scale)
        else:
            w0 = icpt
            w1 = icpt + slope * float(w.size)
            if w0 > 0 and w1 > 0:
                sigma = w0 / (w0 + w1)
    sigma = min(max(sigma, SIGMA_RANGE[0]), SIGMA_RANGE[1])
    return np.array([cx, cy]) + (s0 + sigma * (s1 - s0)) * bax


def _dot(a: FloatArray, b: FloatArray) -> float:
    """``a @ b`` of two pixel vectors without BLAS.

    OpenBLAS runs ``ddot`` of long vectors (about 10,000 entries and more) on several threads,
    which on a loaded machine is many times slower than numpy's own (pairwise) sum.
    """
    return float(np.multiply(a, b).sum())


def _median(v: FloatArray) -> float:
    """``np.median`` of a non-empty 1-D array with one partition (same value)."""
    n = int(v.size)
    k = n // 2
    if n % 2:
        return float(np.partition(v, k)[k])
    q = np.partition(v, (k - 1, k))
    return float((q[k - 1] + q[k]) / 2.0)


def _line_fit(x: FloatArray, y: FloatArray) -> tuple[float, float]:
    """Least-squares ``(slope, intercept)`` of ``y ~ x`` (closed form)."""
    mx, my = float(x.mean()), float(y.mean())
    dx = x - mx
    sxx = _dot(dx, dx)
    slope = _dot(dx, y - my) / sxx if sxx > 0 else 0.0
    return slope, my - slope * mx


def _pca_line(x: FloatArray, y: FloatArray, like: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Area centroid and unit principal axis of points, the axis signed like ``like``."""
    cx, cy = float(x.mean()), float(y.mean())
    dx, dy = x - cx, y - cy
    bxx, byy, bxy = _dot(dx, dx), _dot(dy, dy), _dot(dx, dy)
    if abs(bxx - byy) + abs(bxy) > 1e-12:
        th = 0.5 * math.atan2(2.0 * bxy, bxx - byy)
        ax = np.array([math.cos(th), math.sin(th)])
        if float(ax @ like) < 0:
            ax = -ax
    else:
        ax = np.asarray(like, dtype=np.float64)
    return np.array([cx, cy]), ax


def _exit_point(origin: FloatArray, direction: FloatArray, w: int, h: int) -> FloatArray | None:
    """Where the ray ``origin + l * direction`` (``l >= 0``) leaves ``[0, W] x [0, H]``."""
    ox, oy = float(origin[0]), float(origin[1])
    dx, dy = float(direction[0]), float(direction[1])
    best = math.inf
    if dx > 1e-12:
        best = min(best, (w - ox) / dx)
    elif dx < -1e-12:
        best = min(best, -ox / dx)
    if dy > 1e-12:
        best = min(best, (h - oy) / dy)
    elif dy < -1e-12:
        best = min(best, -oy / dy)
    if not math.isfinite(best) or best < 0:
        return None
    px = min(max(ox + best * dx, 0.0), float(w))
    py = min(max(oy + best * dy, 0.0), float(h))
    return np.array([px, py])
