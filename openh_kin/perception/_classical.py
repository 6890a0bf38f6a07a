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
                pieces = self._split(rr, cc, contacts, lrows, lcols)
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
    ) -> list[tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp] | None]]:
        """Split a merged component into one piece per border contact.

        1. Geodesic distance (8-neighbour, inside the component) of every pixel to each
           contact; the pixels geodesically nearest a contact and within
           ``max(seed_px, seed_widths * contact length)`` of it (along the mask) give its
           instrument's line (principal axis through their mean) and a band half-width
           (90th percentile of their distances to the line, + 1 px).
        2. A pixel inside exactly one band (ahead of that contact) goes to that instrument:
           this separates crossings, where the far instrument continues beyond the near one.
           Pixels in several bands (where instruments meet or run side by side) or in none
           (open jaws, a bent wrist) go to the geodesically nearest contact.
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
        graph = coo_matrix((wt, (src, dst)), shape=(n, n)).tocsr()
        k_n = len(contacts)
        geo = np.empty((k_n, n))
        for k, contact in enumerate(contacts):
            starts = index[lrows[contact] - r0 + 1, lcols[contact] - c0 + 1]
            starts = starts[starts >= 0]
            geo[k] = dijkstra(graph, directed=False, indices=starts, min_only=True)
        geo_owner = np.argmin(geo, axis=0)
        in_band = np.zeros((k_n, n), bool)
        for k, contact in enumerate(contacts):
            ex, ey = float(lcols[contact].mean() + 0.5), float(lrows[contact].mean() + 0.5)
            reach = max(p.seed_px, p.seed_widths * float(contact.size))
            seed = (geo_owner == k) & (geo[k] <= reach)
            if seed.sum() < 3:
                continue
            sx, sy = x[seed], y[seed]
            mx, my = float(sx.mean()), float(sy.mean())
            dx0, dy0 = sx - mx, sy - my
            th = 0.5 * math.atan2(2.0 * _dot(dx0, dy0), _dot(dx0, dx0) - _dot(dy0, dy0))
            ux, uy = math.cos(th), math.sin(th)
            if (mx - ex) * ux + (my - ey) * uy < 0:
                ux, uy = -ux, -uy
            half = float(np.percentile(np.abs(dx0 * uy - dy0 * ux), 90)) + 1.0
            perp = np.abs((x - mx) * uy - (y - my) * ux)
            ahead = (x - ex) * ux + (y - ey) * uy >= 0.0
            in_band[k] = ahead & (perp <= half)
        single = in_band.sum(axis=0) == 1
        owner = np.where(single, np.argmax(in_band, axis=0), geo_owner)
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
        cx, cy = float(x.mean()), float(y.mean())
        dx, dy = x - cx, y - cy
        th = 0.5 * math.atan2(2.0 * _dot(dx, dy), _dot(dx, dx) - _dot(dy, dy))
        ax, ay = math.cos(th), math.sin(th)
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
