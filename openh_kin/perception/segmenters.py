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

This module is the one to import from: the shared types live in ``_instances``, the
``classical`` and ``sam3`` back-ends in ``_classical`` and ``_sam3``, and are re-exported here.
"""

from __future__ import annotations

import json
import os
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError

from ._classical import ClassicalParams, ClassicalSegmenter
from ._instances import (
    MASK_ENCODINGS,
    EpisodeRef,
    Instance,
    Segmenter,
    instances_from_labels,
    open_sidecar,
)
from ._sam3 import Sam3Segmenter

__all__ = [
    "MASK_ENCODINGS",
    "SEGMENTERS",
    "ClassicalParams",
    "ClassicalSegmenter",
    "EpisodeRef",
    "GroundTruthSegmenter",
    "Instance",
    "MaskSegmenter",
    "Sam3Segmenter",
    "Segmenter",
    "instances_from_labels",
    "make_segmenter",
    "open_sidecar",
]

SEGMENTERS: tuple[str, ...] = ("gt", "classical", "masks", "sam3")
"""Names accepted by :func:`make_segmenter` (and ``openh-kin landmarks --segmenter``)."""


# ------------------------------------------------------------------------------- gt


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
