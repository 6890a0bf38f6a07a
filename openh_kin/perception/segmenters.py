"""Segmenters: per video frame, a list of instrument instances without arm identity.

Every segmenter follows :class:`Segmenter`: :meth:`~Segmenter.begin_episode` once per episode,
then :meth:`~Segmenter.segment_batch` over consecutive frames. An :class:`Instance` is a boolean
mask, an optional part map (0 none, 1 shaft, 2 wrist, 3 left gripper, 4 right gripper) and a
score. Arms are assigned later (:mod:`openh_kin.perception.tracking`), so no segmenter says which
arm an instance belongs to.

Sources (``make_segmenter(name, ...)``):

* ``gt``: the synthetic ground-truth sidecar's part labels, one instance per visible instrument,
  emitted **in a shuffled order** (seeded per episode and frame) so the label-to-arm mapping
  cannot leak into assignment.
* ``classical``: OpenCV colour and shape segmentation of the synthetic renderings
  (:class:`ClassicalSegmenter`); a smoke-test segmenter for synthetic data, not a surgical one.
* ``masks``: precomputed label maps from disk (:class:`MaskSegmenter`): a folder of PNGs per
  episode or an HDF5 file; the path for a user's own fine-tuned SAM.
* ``sam3``: SAM 3 / SAM 3.1 through ``transformers`` (:class:`Sam3Segmenter`, optional extra
  ``vision``).
"""

from __future__ import annotations

import json
import math
import os
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError

__all__ = [
    "MASK_ENCODINGS",
    "SEGMENTERS",
    "ClassicalSegmenter",
    "EpisodeRef",
    "GroundTruthSegmenter",
    "Instance",
    "MaskSegmenter",
    "Sam3Segmenter",
    "Segmenter",
    "instances_from_labels",
    "make_segmenter",
]

SEGMENTERS: tuple[str, ...] = ("gt", "classical", "masks", "sam3")
"""Names accepted by :func:`make_segmenter` (and ``openh-kin landmarks --segmenter``)."""

MASK_ENCODINGS: tuple[str, ...] = ("parts4", "instances")
"""Label-map encodings of the ``masks`` segmenter: ``parts4``: value ``4 i + p`` is part ``p``
(1..4) of instance ``i`` (0-based), as the synthetic labels; ``instances``: value ``i + 1`` is
instance ``i``, no parts."""


@dataclass(frozen=True, eq=False)
class Instance:
    """One instrument instance in one frame.

    Attributes:
        mask: ``(H, W)`` bool.
        parts: ``(H, W)`` uint8 part labels 0..4 (0: none; 1 shaft, 2 wrist, 3 left gripper,
            4 right gripper), or ``None`` when the segmenter gives no parts.
        score: Segmentation score in [0, 1].
    """

    mask: NDArray[np.bool_]
    parts: NDArray[np.uint8] | None = None
    score: float = 1.0


@dataclass(frozen=True)
class EpisodeRef:
    """Where an episode lives, for segmenters and depth sources that read per-episode files.

    Attributes:
        key: ``<leaf>/episode_NNNNNN``.
        leaf: Leaf path relative to the Open-H root.
        leaf_dir: The leaf folder.
        episode_index: Index in the leaf.
        n_frames: Video frames ``T``.
        size: ``(W, H)`` of the video frames.
    """

    key: str
    leaf: str
    leaf_dir: Path
    episode_index: int
    n_frames: int
    size: tuple[int, int]


@runtime_checkable
class Segmenter(Protocol):
    """What the pipeline needs of a segmenter."""

    name: str
    needs_frames: bool
    """Whether :meth:`segment_batch` reads the decoded frames (False: ``None`` is passed)."""

    def parameters(self) -> dict[str, Any]:
        """JSON-serialisable settings for the store's provenance header."""
        ...

    def begin_episode(self, ref: EpisodeRef) -> None:
        """Prepare for one episode (open its files)."""
        ...

    def segment_batch(
        self, frames: Sequence[NDArray[np.uint8] | None], indices: Sequence[int]
    ) -> list[list[Instance]]:
        """Instances of each frame (``(H, W, 3)`` uint8 RGB or ``None``) of the episode."""
        ...


def instances_from_labels(
    labels: NDArray[np.integer], encoding: str = "parts4", scores: Sequence[float] | None = None
) -> list[Instance]:
    """Split one ``(H, W)`` label map into instances (in instance-id order, empty ones skipped).

    Args:
        labels: Label map in ``encoding`` (see :data:`MASK_ENCODINGS`).
        encoding: ``parts4`` or ``instances``.
        scores: Optional score per instance id (default 1.0).
    """
    lab = np.asarray(labels)
    vmax = int(lab.max()) if lab.size else 0
    out: list[Instance] = []
    if vmax == 0:
        return out
    if encoding == "parts4":
        inst = (lab.astype(np.int32) - 1) // 4  # -1 for background
        n = (vmax - 1) // 4 + 1
        for i in range(n):
            m = inst == i
            if not m.any():
                continue
            parts = np.where(m, lab.astype(np.int32) - 4 * i, 0).astype(np.uint8)
            sc = 1.0 if scores is None or i >= len(scores) else float(scores[i])
            out.append(Instance(m, parts, sc))
    elif encoding == "instances":
        for i in range(vmax):
            m = lab == i + 1
            if not m.any():
                continue
            sc = 1.0 if scores is None or i >= len(scores) else float(scores[i])
            out.append(Instance(m, None, sc))
    else:
        raise ArgumentError(f"encoding {encoding!r} must be one of {', '.join(MASK_ENCODINGS)}")
    return out


# ------------------------------------------------------------------------------- gt


def open_sidecar(
    ref: EpisodeRef,
    gt: Any,
    path: Path | None,
    close: Any,
    *,
    dataset: str,
    noun: str,
    what: str,
    instead: str,
) -> tuple[Any, Path]:
    """The synthetic ground-truth sidecar of ``ref``'s leaf, (re)opened when the leaf changes.

    Shared by the ``gt`` segmenter and the ``gt`` depth source. ``gt`` and ``path`` are the
    caller's open sidecar and its path (``None`` at first); ``close`` closes the caller's
    sidecar before another leaf's is opened. Checks that the sidecar's ``dataset`` has one frame
    per video frame of the episode (``noun`` names those frames in the message).

    Returns:
        The open :class:`~openh_kin.synth.GroundTruth` and its path.

    Raises:
        DatasetNotFoundError: the leaf has no sidecar (not a synthetic leaf).
        FormatError: the sidecar's frame count differs from the video's.
    """
    from openh_kin.synth import GroundTruth

    want = ref.leaf_dir / "synth" / "ground_truth.h5"
    if path != want:
        close()
        if not want.is_file():
            raise DatasetNotFoundError(
                f"{ref.key}: {what} needs the synthetic ground truth {want}, which does not "
                f"exist ({instead})"
            )
        gt, path = GroundTruth(want), want
    n = int(gt._group(ref.episode_index)[dataset].shape[0])
    if n != ref.n_frames:
        raise FormatError(
            f"{want}: episode {ref.key} has {n} {noun} frames but its video has "
            f"{ref.n_frames}; regenerate the leaf"
        )
    return gt, want


class GroundTruthSegmenter:
    """Instances from a synthetic leaf's ground-truth sidecar, shuffled and without arms.

    Reads ``<leaf>/synth/ground_truth.h5`` (:class:`openh_kin.synth.GroundTruth`) labels; each
    visible instrument becomes one instance with its part map (labels 1-4 of PSM1 and 5-8 of
    PSM2 become parts 1-4) and score 1. The order of a frame's instances is a permutation drawn
    from ``default_rng((seed, crc32(key), frame))``, so no stage can infer the arm from it.

    Args:
        seed: Seed of the shuffle.
        chunk_frames: Frames of labels read at a time.
    """

    name = "gt"
    needs_frames = False

    def __init__(self, seed: int = 0, chunk_frames: int = 64) -> None:
        self.seed = int(seed)
        self.chunk_frames = int(chunk_frames)
        self._gt: Any = None
        self._path: Path | None = None
        self._ref: EpisodeRef | None = None
        self._cache: tuple[int, NDArray[np.uint8]] | None = None

    def parameters(self) -> dict[str, Any]:
        """Settings for the provenance header."""
        return {"seed": self.seed}

    def begin_episode(self, ref: EpisodeRef) -> None:
        """Open the leaf's sidecar and check the episode's frame count."""
        self._gt, self._path = open_sidecar(
            ref,
            self._gt,
            self._path,
            self.close,
            dataset="labels",
            noun="label",
            what="segmenter 'gt'",
            instead="only synthetic leaves have it; use --segmenter classical, masks or sam3",
        )
        self._ref = ref
        self._cache = None

    def _labels(self, t: int) -> NDArray[np.uint8]:
        assert self._ref is not None
        c = self._cache
        if c is None or not (c[0] <= t < c[0] + c[1].shape[0]):
            start = (t // self.chunk_frames) * self.chunk_frames
            stop = min(start + self.chunk_frames, self._ref.n_frames)
            lab = self._gt.labels(self._ref.episode_index, list(range(start, stop)))
            c = (start, np.asarray(lab))
            self._cache = c
        return np.asarray(c[1][t - c[0]], dtype=np.uint8)

    def segment_batch(
        self, frames: Sequence[NDArray[np.uint8] | None], indices: Sequence[int]
    ) -> list[list[Instance]]:
        """Shuffled, arm-free instances of the given frames."""
        if self._ref is None:
            raise ArgumentError("GroundTruthSegmenter.segment_batch before begin_episode")
        out = []
        key_crc = zlib.crc32(self._ref.key.encode("utf-8"))
        for t in indices:
            inst = instances_from_labels(self._labels(int(t)), "parts4")
            rng = np.random.default_rng((self.seed, key_crc, int(t)))
            out.append([inst[i] for i in rng.permutation(len(inst))])
        return out

    def close(self) -> None:
        """Close the sidecar."""
        if self._gt is not None:
            self._gt.close()
        self._gt = None
        self._path = None


# ------------------------------------------------------------------------------- masks


class MaskSegmenter:
    """Precomputed label maps from disk, one per video frame.

    Two layouts, both keyed by the episode key ``<leaf>/episode_NNNNNN``:

    * a **folder**: ``<root>/<leaf>/episode_NNNNNN/NNNNNN.png`` per frame (frame index, 6
      digits), single-channel 8- or 16-bit PNG label maps;
    * an **HDF5 file** (``.h5``/``.hdf5``): dataset ``<leaf>/episode_NNNNNN/labels``
      ``(T, H, W)`` uint8 or uint16, optional ``scores`` ``(T, I)`` float per instance id.

    The encoding (:data:`MASK_ENCODINGS`) is ``parts4`` unless the folder holds a
    ``masks.json`` with ``{"encoding": "instances"}`` or the HDF5 file's root attribute
    ``encoding`` says so. A missing, undecodable (truncated, corrupt) or mis-sized label map
    raises a one-line :class:`~openh_kin.errors.FormatError` naming the file, the episode and
    the frame.

    Args:
        path: The folder or HDF5 file.
        encoding: Override of the encoding.
    """

    name = "masks"
    needs_frames = False

    def __init__(self, path: str | os.PathLike[str], encoding: str | None = None) -> None:
        self.path = Path(path).expanduser()
        if not self.path.exists():
            raise DatasetNotFoundError(f"masks {self.path} do not exist")
        self.is_h5 = self.path.is_file()
        found: str | None = None
        if self.is_h5:
            import h5py

            try:
                with h5py.File(self.path, "r") as f:
                    enc = f.attrs.get("encoding")
            except OSError as exc:
                raise FormatError(f"{self.path}: not a readable HDF5 masks file ({exc})") from None
            found = None if enc is None else str(enc.decode() if isinstance(enc, bytes) else enc)
        else:
            meta = self.path / "masks.json"
            if meta.is_file():
                try:
                    found = json.loads(meta.read_text(encoding="utf-8")).get("encoding")
                except (json.JSONDecodeError, AttributeError) as exc:
                    raise FormatError(f"{meta}: not a JSON object ({exc})") from None
        self.encoding = encoding or found or "parts4"
        if self.encoding not in MASK_ENCODINGS:
            raise ArgumentError(
                f"masks encoding {self.encoding!r} must be one of {', '.join(MASK_ENCODINGS)}"
            )
        self._ref: EpisodeRef | None = None
        self._h5: Any = None
        self._labels: Any = None
        self._scores: Any = None

    def parameters(self) -> dict[str, Any]:
        """Settings for the provenance header."""
        return {"masks": self.path.name, "encoding": self.encoding, "layout": self._layout()}

    def _layout(self) -> str:
        return "hdf5" if self.is_h5 else "png"

    def input_hash(self) -> str:
        """Hash of the mask files' names.

        Contents are not read, so repairing a damaged file and resuming a run is allowed.
        """
        import hashlib

        h = hashlib.sha256()
        if self.is_h5:
            h.update(self.path.name.encode())
        else:
            for p in sorted(self.path.rglob("*.png")):
                h.update(f"{p.relative_to(self.path).as_posix()}\0".encode())
        return "sha256:" + h.hexdigest()

    def begin_episode(self, ref: EpisodeRef) -> None:
        """Locate the episode's label maps."""
        self._ref = ref
        if self.is_h5:
            import h5py

            if self._h5 is None:
                self._h5 = h5py.File(self.path, "r")
            name = f"{ref.key}/labels"
            if name not in self._h5:
                raise DatasetNotFoundError(f"{self.path}: no label maps for episode {ref.key}")
            d = self._h5[name]
            want = (ref.n_frames, ref.size[1], ref.size[0])
            if tuple(d.shape) != want:
                raise FormatError(
                    f"{self.path}: episode {ref.key}: labels have shape {tuple(d.shape)}, "
                    f"expected {want} (frames, height, width of the video)"
                )
            self._labels = d
            sname = f"{ref.key}/scores"
            self._scores = self._h5.get(sname, None)
        else:
            folder = self.path / ref.key
            if not folder.is_dir():
                raise DatasetNotFoundError(f"{folder}: no label maps for episode {ref.key}")

    def _read_png(self, t: int) -> NDArray[Any]:
        import cv2

        assert self._ref is not None
        p = self.path / self._ref.key / f"{t:06d}.png"
        if not p.is_file():
            raise FormatError(
                f"{p}: label map of episode {self._ref.key} frame {t} is missing "
                f"({self._ref.n_frames} frames expected)"
            )
        data = np.fromfile(p, dtype=np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if img is None:
            raise FormatError(
                f"{p}: label map of episode {self._ref.key} frame {t} cannot be decoded "
                "(truncated or not a PNG); rewrite it"
            )
        w, h = self._ref.size
        if img.ndim != 2 or img.shape != (h, w):
            raise FormatError(
                f"{p}: label map of episode {self._ref.key} frame {t} has shape {img.shape}, "
                f"expected single-channel ({h}, {w})"
            )
        return np.asarray(img)

    def segment_batch(
        self, frames: Sequence[NDArray[np.uint8] | None], indices: Sequence[int]
    ) -> list[list[Instance]]:
        """Instances of the given frames from their label maps."""
        if self._ref is None:
            raise ArgumentError("MaskSegmenter.segment_batch before begin_episode")
        out = []
        for t in indices:
            scores = None
            if self.is_h5:
                try:
                    lab = np.asarray(self._labels[int(t)])
                    if self._scores is not None:
                        scores = [float(v) for v in np.asarray(self._scores[int(t)])]
                except OSError as exc:
                    first = str(exc).splitlines()[0]
                    raise FormatError(
                        f"{self.path}: episode {self._ref.key} frame {t}: label map cannot be "
                        f"read ({first}); the file is damaged"
                    ) from None
            else:
                lab = self._read_png(int(t))
            out.append(instances_from_labels(lab, self.encoding, scores))
        return out

    def close(self) -> None:
        """Close the HDF5 file."""
        if self._h5 is not None:
            self._h5.close()
        self._h5 = None


# ------------------------------------------------------------------------------- classical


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


# ------------------------------------------------------------------------------- sam3


@dataclass
class Sam3Segmenter:
    """SAM 3 / SAM 3.1 through ``transformers`` (``Sam3Model``), text-prompted.

    Loads ``Sam3Model`` and its tokenizer from a local folder or hub id (``from_pretrained``;
    no network is needed for a local folder), runs the ``prompt`` on batches of frames and
    keeps predictions whose score (query probability times presence probability, as
    ``Sam3Processor.post_process_instance_segmentation``) exceeds ``threshold``; masks are the
    sigmoid of the mask logits resized (bilinear) to the frame and thresholded at
    ``mask_threshold``. Images are resized to the model's square input and normalised with the
    ``preprocessor_config.json`` of the weights (defaults: 1008 px, mean and std 0.5), in numpy,
    so ``torchvision`` (which ``Sam3ImageProcessor`` imports) is not needed.

    With ``part_prompts`` (for a SAM fine-tuned on part labels, as the paper's SAM 3.1 with
    wrist and gripper regions), each part prompt is run too and every instance pixel covered by
    a part prediction gets that part (the highest-scoring part wins); other instance pixels are
    shaft.

    Args:
        weights: Local folder or hub id of the model.
        prompt: Text prompt of the instruments.
        part_prompts: Optional ``{"wrist": ..., "left_gripper": ..., "right_gripper": ...}``.
        threshold: Smallest instance score kept.
        mask_threshold: Mask probability threshold.
        device: Torch device (``"cpu"``, ``"cuda"``).
        batch_size: Frames per forward pass (the pipeline batches frames).
        model: An already built ``Sam3Model`` (tests); ``tokenizer`` likewise.

    Raises:
        MissingDependencyError: ``transformers`` (with ``Sam3Model``) is not installed.
    """

    weights: str | None = None
    prompt: str = "surgical instrument"
    part_prompts: Mapping[str, str] | None = None
    threshold: float = 0.3
    mask_threshold: float = 0.5
    device: str = "cpu"
    batch_size: int = 4
    model: Any = None
    tokenizer: Any = None
    image_size: int | None = None
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    name: str = field(default="sam3", init=False)
    needs_frames: bool = field(default=True, init=False)

    def __post_init__(self) -> None:
        from openh_kin.perception._hf import load_sam3

        loaded = load_sam3(self.weights, self.model, self.tokenizer, self.device)
        self.model, self.tokenizer, pre = loaded
        if self.image_size is None:
            self.image_size = int(pre.get("size", 1008))
        if "image_mean" in pre:
            self.image_mean = tuple(float(v) for v in pre["image_mean"])  # type: ignore[assignment]
        if "image_std" in pre:
            self.image_std = tuple(float(v) for v in pre["image_std"])  # type: ignore[assignment]
        self._rescale = float(pre.get("rescale_factor", 1.0 / 255.0))
        bad = sorted(set(self.part_prompts or {}) - {"wrist", "left_gripper", "right_gripper"})
        if bad:
            raise ArgumentError(
                f"part_prompts keys {bad} unknown; use wrist, left_gripper, right_gripper"
            )
        self._text_cache: dict[str, Any] = {}

    def parameters(self) -> dict[str, Any]:
        """Settings for the provenance header."""
        return {
            "weights": self.weights,
            "prompt": self.prompt,
            "part_prompts": dict(self.part_prompts or {}),
            "threshold": self.threshold,
            "mask_threshold": self.mask_threshold,
            "image_size": self.image_size,
        }

    def begin_episode(self, ref: EpisodeRef) -> None:
        """Nothing to prepare."""

    def _text(self, prompt: str, n: int) -> dict[str, Any]:
        import torch

        if prompt not in self._text_cache:
            enc = self.tokenizer(
                [prompt], padding="max_length", truncation=True, max_length=32, return_tensors="pt"
            )
            self._text_cache[prompt] = {k: v.to(self.device) for k, v in enc.items()}
        t = self._text_cache[prompt]
        return {k: torch.repeat_interleave(v, n, dim=0) for k, v in t.items()}

    def _pixels(self, frames: Sequence[NDArray[np.uint8]]) -> Any:
        import cv2
        import torch

        size = int(self.image_size or 1008)
        mean = np.asarray(self.image_mean, np.float32)
        std = np.asarray(self.image_std, np.float32)
        batch = np.stack(
            [
                (cv2.resize(f, (size, size), interpolation=cv2.INTER_LINEAR) * self._rescale - mean)
                / std
                for f in frames
            ]
        ).astype(np.float32)
        return torch.from_numpy(batch).permute(0, 3, 1, 2).contiguous().to(self.device)

    def _predict(
        self, pixels: Any, prompt: str, size_hw: tuple[int, int]
    ) -> list[tuple[NDArray[np.bool_], NDArray[np.float32]]]:
        import torch

        n = int(pixels.shape[0])
        with torch.no_grad():
            out = self.model(pixel_values=pixels, **self._text(prompt, n))
        scores = out.pred_logits.sigmoid()
        if getattr(out, "presence_logits", None) is not None:
            scores = scores * out.presence_logits.sigmoid()
        probs = out.pred_masks.sigmoid()
        res = []
        for b in range(n):
            keep = scores[b] > self.threshold
            m = probs[b][keep]
            if m.shape[0]:
                m = torch.nn.functional.interpolate(
                    m[None], size=size_hw, mode="bilinear", align_corners=False
                )[0]
            masks = (m > self.mask_threshold).cpu().numpy().astype(bool)
            res.append((masks, scores[b][keep].float().cpu().numpy()))
        return res

    def segment_batch(
        self, frames: Sequence[NDArray[np.uint8] | None], indices: Sequence[int]
    ) -> list[list[Instance]]:
        """Instances of each frame from the text prompt (and part prompts)."""
        if any(f is None for f in frames):
            raise ArgumentError("the sam3 segmenter needs decoded frames")
        real = [f for f in frames if f is not None]
        if not real:
            return []
        h, w = real[0].shape[:2]
        out: list[list[Instance]] = []
        for start in range(0, len(real), max(int(self.batch_size), 1)):
            chunk = real[start : start + max(int(self.batch_size), 1)]
            pix = self._pixels(chunk)
            inst = self._predict(pix, self.prompt, (h, w))
            part_preds = {
                name: self._predict(pix, p, (h, w)) for name, p in (self.part_prompts or {}).items()
            }
            for b, (masks, scores) in enumerate(inst):
                frame_out = []
                for k in range(masks.shape[0]):
                    m = masks[k]
                    if not m.any():
                        continue
                    parts = None
                    if part_preds:
                        parts = np.where(m, 1, 0).astype(np.uint8)
                        best = np.zeros((h, w), np.float32)
                        for name, preds in part_preds.items():
                            pid = {"wrist": 2, "left_gripper": 3, "right_gripper": 4}[name]
                            pm, ps = preds[b]
                            for j in range(pm.shape[0]):
                                sel = pm[j] & m & (ps[j] > best)
                                parts[sel] = pid
                                best[sel] = ps[j]
                    frame_out.append(Instance(m, parts, float(scores[k])))
                out.append(frame_out)
        return out


# ------------------------------------------------------------------------------- factory


def make_segmenter(
    name: str,
    *,
    masks: str | os.PathLike[str] | None = None,
    weights: str | None = None,
    device: str = "cpu",
    **options: Any,
) -> Segmenter:
    """Build a segmenter by name (:data:`SEGMENTERS`).

    Args:
        name: ``gt``, ``classical``, ``masks`` or ``sam3``.
        masks: Folder or HDF5 file of label maps (``masks``).
        weights: Local folder or hub id (``sam3``).
        device: Torch device (``sam3``).
        **options: More keyword arguments of the segmenter's class.

    Raises:
        ArgumentError: unknown name, or ``masks`` without a path.
        MissingDependencyError: ``sam3`` without ``transformers``.
    """
    if name == "gt":
        return GroundTruthSegmenter(**options)
    if name == "classical":
        return ClassicalSegmenter(**options)
    if name == "masks":
        if masks is None:
            raise ArgumentError("segmenter 'masks' needs the mask folder or file (--masks PATH)")
        return MaskSegmenter(masks, **options)
    if name == "sam3":
        if weights is None and options.get("model") is None:
            raise ArgumentError(
                "segmenter 'sam3' needs weights: a local folder or hub id (--sam3-weights)"
            )
        return Sam3Segmenter(weights=weights, device=device, **options)
    raise ArgumentError(f"segmenter {name!r} must be one of {', '.join(SEGMENTERS)}")
