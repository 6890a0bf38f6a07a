"""The ``classical`` segmenter: OpenCV colour and shape segmentation of synthetic renderings.

:class:`ClassicalSegmenter` (thresholds in :class:`ClassicalParams`) is a smoke-test segmenter
for the synthetic leaves, not a surgical one. Import it from
:mod:`openh_kin.perception.segmenters`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError

from ._instances import EpisodeRef, Instance

__all__ = ["ClassicalParams", "ClassicalSegmenter"]


@dataclass(frozen=True)
class ClassicalParams:
    """Thresholds of :class:`ClassicalSegmenter` (8-bit YCrCb units unless stated).

    Attributes:
        chroma_max: Largest ``(Cr - 128) - (Cb - 128)`` of an instrument pixel: instruments are
            grey to bluish, tissue and the training pad are red to yellow.
        dark_y_max: Luma at or below which an instrument pixel is dark (shaft).
        min_area_frac: Smallest component kept, fraction of the image.
        min_elongation: Components touching no border must be at least this elongated
            (``1 - minor / major`` standard deviation); rounder ones are tissue spots.
        split_gap_px: Border contacts further apart than this (along the border) are separate
            instruments of one merged component.
        seed_px: Smallest geodesic distance (pixels, along the mask) from a border contact
            within which pixels fit its instrument's line.
        seed_widths: That distance in lengths of the contact (so the fitted piece of shaft is
            elongated whatever its width).
        hinge_frac: Share of the metal region's length along the axis taken by the wrist (the
            synthetic wrist link is 9.1 mm of 19.3 mm of metal).
    """

    chroma_max: float = 12.0
    dark_y_max: float = 95.0
    min_area_frac: float = 2e-4
    min_elongation: float = 0.6
    split_gap_px: int = 12
    seed_px: float = 30.0
    seed_widths: float = 2.5
    hinge_frac: float = 0.47


class ClassicalSegmenter:
    """OpenCV colour and shape segmentation of synthetic renderings (no ground truth used).

    **A synthetic-data and smoke-test segmenter, not a surgical one.** It relies on what the
    synthetic renderer draws: a black shaft and metal (grey) wrist and jaws over red tissue or a
    pinkish pad. Per frame:

    1. **Colour.** In YCrCb, instrument pixels have ``Cr - Cb <= chroma_max`` (neutral or
       bluish); tissue and pad are red to yellow.
    2. **Shape.** Connected components (8-neighbour) of at least ``min_area_frac`` of the
       image; a component that touches no border must be elongated (``min_elongation``), so
       round tissue spots are dropped. A component whose border contacts are several runs
       more than ``split_gap_px`` apart holds crossing or touching instruments: it is split
       between the contacts by geodesic distance and by each contact's shaft band (see
       :meth:`_split`), so a far instrument keeps its part beyond a crossing.
    3. **Parts along the principal axis.** Slices across the axis (oriented from the entry)
       (1 px) are split once into shaft then metal, where the step fits best (fewest light
       pixels before the cut plus dark pixels, luma <= ``dark_y_max``, after it: a lit shaft
       highlight or a shaded metal edge does not move it); the metal beyond is wrist for the
       first ``hinge_frac`` of its length and jaws after it, split in two by the jaws' median
       line across the axis. The half that is bluer (larger mean ``Cb - Cr``) is the left
       gripper: the synthetic instrument's left jaw is blue-anodised (``docs/synthetic.md``),
       the one cue that tells its mirror-symmetric jaws apart in the image.

    Score: the share of the instance's pixels whose chroma is well inside the threshold.

    Args:
        params: Thresholds (:class:`ClassicalParams`).
    """

    name = "classical"
    needs_frames = True

    def __init__(self, params: ClassicalParams | None = None) -> None:
        self.params = params or ClassicalParams()

    def parameters(self) -> dict[str, Any]:
        """Settings for the provenance header."""
        from dataclasses import asdict

        return asdict(self.params)

    def begin_episode(self, ref: EpisodeRef) -> None:
        """Nothing to prepare."""

    def segment_batch(
        self, frames: Sequence[NDArray[np.uint8] | None], indices: Sequence[int]
    ) -> list[list[Instance]]:
        """Instances of each frame."""
        out = []
        for f in frames:
            if f is None:
                raise ArgumentError("the classical segmenter needs decoded frames")
            out.append(self.segment(f))
        return out

    def segment(self, frame: NDArray[np.uint8]) -> list[Instance]:
        """Instances of one ``(H, W, 3)`` uint8 RGB frame."""
        import cv2

        from openh_kin.perception.geometry import border_loop

        p = self.params
        h, w = frame.shape[:2]
        ycc = cv2.cvtColor(frame, cv2.COLOR_RGB2YCrCb)
        chroma = ycc[:, :, 1].astype(np.int16) - ycc[:, :, 2].astype(np.int16)
        inst = (chroma <= p.chroma_max).astype(np.uint8)
        n_c, lab, stats, _ = cv2.connectedComponentsWithStats(inst, connectivity=8)
        min_area = max(int(p.min_area_frac * h * w), 2)
        lrows, lcols = border_loop(w, h)
        loop_lab = lab[lrows, lcols]
        out: list[Instance] = []
        for j in range(1, n_c):
            if stats[j, cv2.CC_STAT_AREA] < min_area:
                continue
            x0, y0 = int(stats[j, cv2.CC_STAT_LEFT]), int(stats[j, cv2.CC_STAT_TOP])
            bw, bh = int(stats[j, cv2.CC_STAT_WIDTH]), int(stats[j, cv2.CC_STAT_HEIGHT])
            rr, cc = np.nonzero(lab[y0 : y0 + bh, x0 : x0 + bw] == j)
            rr = rr + y0
            cc = cc + x0
            contacts = _contact_runs(loop_lab == j, p.split_gap_px)
            if not contacts and _elongation(cc, rr) < p.min_elongation:
                continue
            if len(contacts) >= 2:
                pieces = self._split(rr, cc, contacts, lrows, lcols, (h, w))
            else:
                pieces = [(rr, cc, contacts[0] if contacts else None)]
            for pr, pc, contact in pieces:
                if pr.size < min_area:
                    continue
                mask = np.zeros((h, w), bool)
                mask[pr, pc] = True
                parts = np.zeros((h, w), np.uint8)
                entry = None
                if contact is not None:
                    entry = np.array(
                        [lcols[contact].mean() + 0.5, lrows[contact].mean() + 0.5], np.float64
                    )
                parts[pr, pc] = self._parts(pr, pc, ycc[pr, pc, 0], -chroma[pr, pc], entry)
                margin = (p.chroma_max - chroma[pr, pc]) / max(p.chroma_max, 1.0)
                score = float(np.clip(margin, 0.0, 1.0).mean())
                out.append(Instance(mask, parts, score))
        return out

    def _split(
        self,
        rr: NDArray[np.intp],
        cc: NDArray[np.intp],
        contacts: list[NDArray[np.intp]],
        lrows: NDArray[np.intp],
        lcols: NDArray[np.intp],
        shape: tuple[int, int],
    ) -> list[tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp] | None]]:
        """Split a merged component into one piece per border contact.

        1. Geodesic distance (8-neighbour, inside the component) of every pixel to each
           contact; the pixels within ``max(seed_px, seed_widths * contact length)`` of a
           contact along the mask and at most half as far from it as from any other seed its
           instrument's shaft band (:func:`_shaft_band`: the wedge between the two straight
           silhouette edges fitted to them, cut where the shaft ends).
        2. A pixel inside exactly one band (ahead of that contact) goes to that instrument:
           this separates crossings, where the far instrument continues beyond the near one.
           Where that takes pixels the geodesic split gave another contact, they must form a
           body at least 3 px thick (a 3 x 3 opening), so a band extrapolated along a
           neighbour's edge does not take a sliver of it.
        3. Pixels in several bands (where instruments meet or overlap) or in none (open jaws,
           a bent wrist) go to the instrument whose claimed pixels are geodesically nearest
           (the nearest contact would favour the instrument with the shorter shaft).
        """
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        p = self.params
        x = cc + 0.5
        y = rr + 0.5
        n = rr.size
        r0, c0 = int(rr.min()), int(cc.min())
        hh, ww = int(rr.max()) - r0 + 1, int(cc.max()) - c0 + 1
        index = np.full((hh + 2, ww + 2), -1, np.intp)
        index[rr - r0 + 1, cc - c0 + 1] = np.arange(n)
        src_l, dst_l, wt_l = [], [], []
        for dr, dc, wgt in (
            (0, 1, 1.0),
            (1, 0, 1.0),
            (1, 1, math.sqrt(2.0)),
            (1, -1, math.sqrt(2.0)),
        ):
            nb = index[rr - r0 + 1 + dr, cc - c0 + 1 + dc]
            ok = nb >= 0
            src_l.append(np.arange(n)[ok])
            dst_l.append(nb[ok])
            wt_l.append(np.full(int(ok.sum()), wgt))
        src, dst, wt = np.concatenate(src_l), np.concatenate(dst_l), np.concatenate(wt_l)
        # both directions once: dijkstra(directed=False) would symmetrise the graph each call
        graph = coo_matrix(
            (np.r_[wt, wt], (np.r_[src, dst], np.r_[dst, src])), shape=(n, n)
        ).tocsr()
        k_n = len(contacts)
        geo = np.empty((k_n, n))
        for k, contact in enumerate(contacts):
            starts = index[lrows[contact] - r0 + 1, lcols[contact] - c0 + 1]
            starts = starts[starts >= 0]
            geo[k] = dijkstra(graph, directed=True, indices=starts, min_only=True)
        geo_owner = np.argmin(geo, axis=0)
        in_band = np.zeros((k_n, n), bool)
        member = np.zeros(shape, bool)
        member[rr, cc] = True
        for k, contact in enumerate(contacts):
            ex, ey = float(lcols[contact].mean() + 0.5), float(lrows[contact].mean() + 0.5)
            reach = max(p.seed_px, p.seed_widths * float(contact.size))
            # clearly this contact's: at most half as far along the mask as from any other
            others = np.delete(geo, k, axis=0).min(axis=0)
            seed = (geo[k] <= reach) & (geo[k] <= 0.5 * others)
            if seed.sum() < 3:
                continue
            in_band[k] = _shaft_band(x, y, seed, geo_owner == k, ex, ey, rr, cc, member)
        single = in_band.sum(axis=0) == 1
        band_owner = np.argmax(in_band, axis=0)
        owner = np.where(single, band_owner, geo_owner)
        # a band claims pixels the geodesic split gave another contact only where they form a
        # body at least 3 px thick: slivers along the other instrument's edge stay with it
        stolen = single & (band_owner != geo_owner)
        if stolen.any():
            import cv2

            kernel = np.ones((3, 3), np.uint8)
            for k in range(k_n):
                mine = stolen & (band_owner == k)
                if not mine.any():
                    continue
                img = np.zeros((hh + 2, ww + 2), np.uint8)
                img[rr[mine] - r0 + 1, cc[mine] - c0 + 1] = 1
                kept = cv2.morphologyEx(img, cv2.MORPH_OPEN, kernel)
                lost = mine & (kept[rr - r0 + 1, cc - c0 + 1] == 0)
                owner[lost] = geo_owner[lost]
        # the rest (pixels in several bands or none: where instruments meet, open jaws, a bent
        # wrist) goes to the instrument whose claimed pixels are geodesically nearest, not the
        # nearest contact (which favours the instrument with the shorter shaft)
        claimed = single & (owner == band_owner)
        rest = ~claimed
        if rest.any() and claimed.any():
            # one search from every claimed pixel; each pixel's nearest source names its owner
            src = np.flatnonzero(claimed)
            dist, _, nearest = dijkstra(
                graph, directed=True, indices=src, min_only=True, return_predecessors=True
            )
            reach_rest = rest & np.isfinite(dist) & (nearest >= 0)
            owner[reach_rest] = owner[nearest[reach_rest]]
        return [(rr[owner == k], cc[owner == k], contacts[k]) for k in range(k_n)]

    def _parts(
        self,
        rr: NDArray[np.intp],
        cc: NDArray[np.intp],
        luma: NDArray[np.uint8],
        blue: NDArray[np.int16],
        entry: NDArray[np.float64] | None,
    ) -> NDArray[np.uint8]:
        """Part label of each pixel: shaft (1), wrist (2), left (3) or right (4) gripper.

        ``luma`` is Y and ``blue`` is ``Cb - Cr`` of each pixel (8-bit YCrCb units).
        """
        p = self.params
        x = cc + 0.5
        y = rr + 0.5
        cx, cy, ax, ay = _principal_axis(x, y)
        dx, dy = x - cx, y - cy
        dark = luma <= p.dark_y_max
        s = dx * ax + dy * ay
        if entry is not None:
            if (cx - entry[0]) * ax + (cy - entry[1]) * ay < 0:
                ax, ay, s = -ax, -ay, -s
        elif dark.any() and float(s[dark].mean()) > float(s.mean()):
            ax, ay, s = -ax, -ay, -s  # no border contact: the dark shaft end is the entry
        t = -dx * ay + dy * ax
        s0 = float(s.min())
        bins = np.floor(s - s0).astype(np.intp)
        tot = np.bincount(bins)
        drk = np.bincount(bins, weights=dark.astype(np.float64), minlength=tot.size)
        # the shaft ends where a dark-then-light step fits the slices best: the cut k (in
        # slices from the entry) minimising light pixels before it plus dark pixels after it
        light = tot - drk
        cost = np.concatenate([[0.0], np.cumsum(light)]) + (
            float(drk.sum()) - np.concatenate([[0.0], np.cumsum(drk)])
        )
        k_cut = int(np.argmin(cost))
        labels = np.ones(s.shape, np.uint8)
        s_w = s0 + float(k_cut) if k_cut < tot.size else float(s.max()) + 1.0
        metal = s >= s_w
        if metal.any():
            s1 = float(s.max())
            hinge = s_w + p.hinge_frac * (s1 - s_w)
            wrist = metal & (s < hinge)
            jaw = metal & ~wrist
            labels[wrist] = 2
            if jaw.any():
                mid = float(np.median(t[jaw]))
                one = jaw & (t < mid)
                other = jaw & (t >= mid)
                # the blue-anodised jaw is the tool's left one (docs/synthetic.md)
                if one.any() and other.any() and blue[other].mean() > blue[one].mean():
                    one, other = other, one
                labels[one] = 3
                labels[other] = 4
        return labels


def _principal_axis(
    x: NDArray[np.floating[Any]], y: NDArray[np.floating[Any]]
) -> tuple[float, float, float, float]:
    """Mean ``(cx, cy)`` and unit major axis ``(ux, uy)`` (sign arbitrary) of points."""
    cx, cy = float(x.mean()), float(y.mean())
    dx, dy = x - cx, y - cy
    th = 0.5 * math.atan2(2.0 * _dot(dx, dy), _dot(dx, dx) - _dot(dy, dy))
    return cx, cy, math.cos(th), math.sin(th)


def _dot(a: NDArray[np.floating], b: NDArray[np.floating]) -> float:
    """``a @ b`` without BLAS (see :func:`openh_kin.perception.geometry._dot`)."""
    return float(np.multiply(a, b).sum())


def _elongation(cols: NDArray[np.intp], rows: NDArray[np.intp]) -> float:
    """``1 - minor / major`` standard deviation of pixel positions."""
    x = cols.astype(np.float64)
    y = rows.astype(np.float64)
    sxx, syy = float(x.var()), float(y.var())
    sxy = float(((x - x.mean()) * (y - y.mean())).mean())
    half = 0.5 * (sxx + syy)
    disc = math.sqrt(max(0.25 * (sxx - syy) ** 2 + sxy * sxy, 0.0))
    major, minor = math.sqrt(half + disc), math.sqrt(max(half - disc, 0.0))
    return 1.0 - minor / major if major > 0 else 0.0


def _contact_runs(on: NDArray[np.bool_], gap: int) -> list[NDArray[np.intp]]:
    """Border-loop indices of each contact run, runs closer than ``gap`` merged (circular)."""
    n = on.size
    idx = np.flatnonzero(on)
    if idx.size == 0:
        return []
    if idx.size == n:
        return [idx]
    # circular gaps between consecutive contact pixels
    nxt = np.roll(idx, -1)
    steps = (nxt - idx) % n
    breaks = np.flatnonzero(steps > gap)
    if breaks.size == 0:
        return [idx]
    runs = []
    for b0, b1 in zip(breaks, np.roll(breaks, -1), strict=False):
        start, stop = (b0 + 1) % idx.size, b1
        if start <= stop:
            runs.append(idx[start : stop + 1])
        else:
            runs.append(np.concatenate([idx[start:], idx[: stop + 1]]))
    return [r for r in runs if r.size >= 2]


def _shaft_band(
    x: NDArray[np.floating[Any]],
    y: NDArray[np.floating[Any]],
    seed: NDArray[np.bool_],
    region: NDArray[np.bool_],
    ex: float,
    ey: float,
    rr: NDArray[np.intp],
    cc: NDArray[np.intp],
    member: NDArray[np.bool_],
) -> NDArray[np.bool_]:
    """Pixels of one component (centres ``x``, ``y``) inside the shaft grown from ``seed``.

    A shaft is a cone, so its silhouette is bounded by two straight lines. The principal axis
    of the contact's geodesic ``region`` (oriented away from the entry ``ex, ey``) gives 1-px
    slices of the seeds; on each side the extreme seed pixel of a slice is a silhouette point
    when the pixel 1.5 px beyond it across the axis is in the image and not of the component
    (slices cut by the image border, by the seeds' reach or by a touching neighbour are left
    out); each side's points are fitted by a line (Theil-Sen, then least squares on the points
    within 1.5 px of it). The band is the wedge between the lines (+ 1 px), ahead of the
    entry, short of where the lines meet and short of where the shaft ends (:func:`_shaft_end`).
    With fewer than 5 points on a side it falls back to a band of constant half-width (the
    90th percentile of the seeds' distances to the axis + 1 px). ``rr``, ``cc`` are the
    component's rows and columns, ``member`` its ``(H, W)`` mask.
    """
    h, w = shape = member.shape
    # the axis from the contact's whole geodesic region: a wide near shaft's seeds can be
    # longer across the shaft than along it
    cx, cy, ux, uy = _principal_axis(x[region], y[region])
    if (cx - ex) * ux + (cy - ey) * uy < 0:
        ux, uy = -ux, -uy
    mx, my = float(x[seed].mean()), float(y[seed].mean())
    s_all = (x - ex) * ux + (y - ey) * uy  # along the axis, from the entry
    t_all = (x - mx) * uy - (y - my) * ux  # across it, from the seeds' mean
    ahead = s_all >= 0.0
    ss, ts = s_all[seed], t_all[seed]
    sr, sc = rr[seed], cc[seed]
    first = float(np.floor(ss.min()))
    bins = (np.floor(ss) - first).astype(np.intp)
    order = np.lexsort((ts, bins))
    b_sorted = bins[order]
    starts = np.flatnonzero(np.r_[True, b_sorted[1:] != b_sorted[:-1]])
    ends = np.r_[starts[1:], b_sorted.size] - 1
    lines: list[tuple[float, float]] = []
    for side, pick in ((-1.0, order[starts]), (1.0, order[ends])):
        # a slice's extreme seed pixel is on the silhouette when the pixel 1.5 px beyond it,
        # across the axis, is inside the image and not of the component: slices cut by the
        # image border, by the seeds' reach or by a neighbouring instrument are left out
        ox = sc[pick] + 0.5 + side * 1.5 * uy
        oy = sr[pick] + 0.5 - side * 1.5 * ux
        col = np.floor(ox).astype(np.intp)
        row = np.floor(oy).astype(np.intp)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        on_edge = inside.copy()
        on_edge[inside] = ~member[row[inside], col[inside]]
        if int(on_edge.sum()) < 5:
            half = float(np.percentile(np.abs(ts), 90)) + 1.0
            return np.asarray(ahead & (np.abs(t_all) <= half))
        centre = b_sorted[starts][on_edge] + first + 0.5
        vals = ts[pick][on_edge]
        # Theil-Sen, then least squares on the slices within 1.5 px of it
        slope, icpt = _theil_sen(centre, vals)
        keep = np.abs(icpt + slope * centre - vals) <= 1.5
        if keep.sum() >= 3:
            slope, icpt = (float(c) for c in np.polyfit(centre[keep], vals[keep], 1))
        lines.append((slope, icpt))
    (b1, a1), (b2, a2) = lines
    t_lo = a1 + b1 * s_all
    t_hi = a2 + b2 * s_all
    band = ahead & (t_hi > t_lo) & (t_all >= t_lo - 1.0) & (t_all <= t_hi + 1.0)
    frame = _Axis(ex, ey, ux, uy, mx, my)
    end = _shaft_end(lines, s_all[band], float(ss.max()), frame, shape)
    return np.asarray(band & (s_all < end))


@dataclass(frozen=True)
class _Axis:
    """A shaft's image frame: entry ``(ex, ey)``, unit axis ``(ux, uy)``, seeds' mean ``(mx, my)``.

    ``s`` runs along the axis from the entry, ``t`` across it from the mean (normal
    ``(uy, -ux)``), both in pixels.
    """

    ex: float
    ey: float
    ux: float
    uy: float
    mx: float
    my: float

    def point(self, s: float, t: float) -> tuple[float, float]:
        """Image ``(x, y)`` (pixel-edge coordinates) of ``(s, t)``."""
        s_m = (self.mx - self.ex) * self.ux + (self.my - self.ey) * self.uy
        return (
            self.mx + (s - s_m) * self.ux + t * self.uy,
            self.my + (s - s_m) * self.uy - t * self.ux,
        )


def _shaft_end(
    lines: list[tuple[float, float]],
    s_mask: NDArray[np.float64],
    s_seed: float,
    axis: _Axis,
    shape: tuple[int, int],
    step: int = 3,
    min_fill: float = 0.75,
) -> float:
    """Where a shaft ends along its axis (px from the entry; ``inf``: it does not end).

    The first ``step``-px slice beyond the seeds (``s_seed``) whose in-image wedge area (the
    wedge between the silhouette ``lines``, ``t = icpt + slope * s``, rasterised) the mask
    fills less than ``min_fill`` (``s_mask``: the along-axis coordinates of the mask pixels
    inside the wedge). A shaft runs on through a crossing (the other instrument fills its
    wedge) and ends where its tip, or a side-by-side neighbour that fills part of the wedge,
    leaves it partly empty; an instrument leaving the image does not end there.
    """
    import cv2

    h, w = shape
    (b1, a1), (b2, a2) = lines
    far = 2.0 * math.hypot(w, h)
    if b2 < b1:  # the lines meet ahead
        far = min(far, (a1 - a2) / (b2 - b1))
    if far <= 0.0:
        return math.inf
    poly = [
        axis.point(0.0, a1),
        axis.point(far, a1 + b1 * far),
        axis.point(far, a2 + b2 * far),
        axis.point(0.0, a2),
    ]
    canvas = np.zeros((h, w), np.uint8)
    # pixel centres are at +0.5: shift, then draw with 4 fractional bits
    pts = np.round((np.array(poly) - 0.5) * 16.0).astype(np.int32)
    cv2.fillPoly(canvas, [pts], 1, cv2.LINE_8, 4)
    yy, xx = np.nonzero(canvas)
    s_exp = (xx + 0.5 - axis.ex) * axis.ux + (yy + 0.5 - axis.ey) * axis.uy
    start = max(s_seed, 0.0)
    s_exp = s_exp[s_exp >= start]
    s_got = s_mask[s_mask >= start]
    if s_exp.size == 0:
        return math.inf
    n_bins = int((float(s_exp.max()) - start) // step) + 1
    exp_c = np.bincount(((s_exp - start) // step).astype(np.intp), minlength=n_bins)
    got_c = np.bincount(((s_got - start) // step).astype(np.intp), minlength=n_bins)[:n_bins]
    short = np.flatnonzero((exp_c >= 3) & (got_c < min_fill * exp_c))
    return start + float(short[0]) * step if short.size else math.inf


def _theil_sen(x: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[float, float]:
    """Theil-Sen line ``(slope, icpt)`` of ``y = icpt + slope * x``.

    The median of the pairwise slopes (pairs with distinct ``x``), and the intercept
    ``median(y) - slope * median(x)``: ``scipy.stats.theilslopes(y, x)`` gives the same line,
    but importing ``scipy.stats`` costs about 2 s a process, more than a whole episode's
    segmentation. ``O(n^2)`` in the points (slices of one shaft: a few hundred).
    """
    i, j = np.triu_indices(x.size, 1)
    dx = x[j] - x[i]
    ok = dx != 0
    if not ok.any():
        return 0.0, float(np.median(y))
    slope = float(np.median((y[j] - y[i])[ok] / dx[ok]))
    return slope, float(np.median(y)) - slope * float(np.median(x))
