"""The types every segmenter shares: :class:`Instance`, :class:`EpisodeRef`, :class:`Segmenter`.

Also the label-map split (:func:`instances_from_labels`) of the ``gt`` and ``masks``
segmenters and the ground-truth sidecar opener that the ``gt`` segmenter and depth source
share. Import them from :mod:`openh_kin.perception.segmenters`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError

__all__ = [
    "MASK_ENCODINGS",
    "EpisodeRef",
    "Instance",
    "Segmenter",
    "instances_from_labels",
    "open_sidecar",
]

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
