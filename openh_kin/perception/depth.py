"""Depth sources for the depth descriptor: ground truth, Depth Anything, or none.

A depth source gives, per video frame, an ``(H, W)`` float32 depth map (larger is farther).
The descriptor (:func:`openh_kin.perception.descriptors.depth_descriptor`) uses ratios to the
frame's median depth, so only the map's shape up to a scale matters.

* ``gt``: the synthetic sidecar's composed depth (instrument surface over tissue), metres.
* ``depth-anything``: ``DepthAnythingForDepthEstimation`` through ``transformers`` (the paper
  uses EndoSynth Depth Anything V1 ViT-B/14), local weights or hub id. A *relative* model
  (``config.depth_estimation_type == "relative"``, Depth Anything's default) predicts
  relative inverse depth (disparity); it is turned into depth as ``1 / max(d, eps * max(d))``
  (``eps`` = 1e-3 of the frame's largest disparity), which is exact up to scale when the
  disparity has no shift. A *metric* model's output is used as is. Frames are resized
  keeping the aspect ratio so that both sides are at least the model's size (518) and are
  multiples of 14, normalised with the weights' ``preprocessor_config.json`` (ImageNet mean
  and std by default), and predictions are resized back (bilinear).
* ``none``: no depth; the descriptor is NaN with its availability indicators 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError
from openh_kin.perception.segmenters import EpisodeRef, open_sidecar

__all__ = [
    "DEPTH_SOURCES",
    "DepthAnythingSource",
    "DepthSource",
    "GroundTruthDepth",
    "NoDepth",
    "make_depth_source",
]

DEPTH_SOURCES: tuple[str, ...] = ("gt", "depth-anything", "none")
"""Names accepted by :func:`make_depth_source` (and ``--depth``)."""


@runtime_checkable
class DepthSource(Protocol):
    """What the pipeline needs of a depth source."""

    name: str
    needs_frames: bool

    def parameters(self) -> dict[str, Any]:
        """JSON-serialisable settings for the provenance header."""
        ...

    def begin_episode(self, ref: EpisodeRef) -> None:
        """Prepare for one episode."""
        ...

    def depth_batch(
        self, frames: Sequence[NDArray[np.uint8] | None], indices: Sequence[int]
    ) -> NDArray[np.float32] | None:
        """``(N, H, W)`` depth maps of the frames, or ``None`` for no depth."""
        ...


class NoDepth:
    """No depth: the depth descriptor is all NaN (indicators 0)."""

    name = "none"
    needs_frames = False

    def parameters(self) -> dict[str, Any]:
        """No settings."""
        return {}

    def begin_episode(self, ref: EpisodeRef) -> None:
        """Nothing to prepare."""

    def depth_batch(
        self, frames: Sequence[NDArray[np.uint8] | None], indices: Sequence[int]
    ) -> NDArray[np.float32] | None:
        """Always ``None``."""
        return None


class GroundTruthDepth:
    """The synthetic sidecar's depth (``GroundTruth.depth_m``), metres."""

    name = "gt"
    needs_frames = False

    def __init__(self) -> None:
        self._gt: Any = None
        self._path: Path | None = None
        self._ref: EpisodeRef | None = None

    def parameters(self) -> dict[str, Any]:
        """No settings."""
        return {}

    def begin_episode(self, ref: EpisodeRef) -> None:
        """Open the leaf's sidecar."""
        self._gt, self._path = open_sidecar(
            ref,
            self._gt,
            self._path,
            self.close,
            dataset="instrument_depth_m",
            noun="depth",
            what="depth 'gt'",
            instead="use --depth depth-anything or --depth none",
        )
        self._ref = ref

    def depth_batch(
        self, frames: Sequence[NDArray[np.uint8] | None], indices: Sequence[int]
    ) -> NDArray[np.float32] | None:
        """Composed depth maps of the frames."""
        if self._ref is None:
            raise ArgumentError("GroundTruthDepth.depth_batch before begin_episode")
        return np.asarray(
            self._gt.depth_m(self._ref.episode_index, [int(i) for i in indices]), np.float32
        )

    def close(self) -> None:
        """Close the sidecar."""
        if self._gt is not None:
            self._gt.close()
        self._gt = None
        self._path = None


@dataclass
class DepthAnythingSource:
    """Depth Anything (``DepthAnythingForDepthEstimation``) through ``transformers``.

    Args:
        weights: Local folder or hub id.
        device: Torch device.
        batch_size: Frames per forward pass.
        model: An already built model (tests).
        size: Smallest side of the network input (default: the weights' size, else 518).
        eps: Floor of the disparity as a share of the frame's largest (relative models).

    Raises:
        MissingDependencyError: ``transformers`` is not installed.
    """

    weights: str | None = None
    device: str = "cpu"
    batch_size: int = 4
    model: Any = None
    size: int | None = None
    eps: float = 1e-3
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    name: str = field(default="depth-anything", init=False)
    needs_frames: bool = field(default=True, init=False)

    def __post_init__(self) -> None:
        from openh_kin.perception._hf import load_depth_anything

        self.model, pre = load_depth_anything(self.weights, self.model, self.device)
        if self.size is None:
            self.size = int(pre.get("size", 518))
        if "image_mean" in pre:
            self.image_mean = tuple(float(v) for v in pre["image_mean"])  # type: ignore[assignment]
        if "image_std" in pre:
            self.image_std = tuple(float(v) for v in pre["image_std"])  # type: ignore[assignment]
        self._multiple = int(pre.get("ensure_multiple_of", 14))
        self._rescale = float(pre.get("rescale_factor", 1.0 / 255.0))
        kind = getattr(self.model.config, "depth_estimation_type", "relative")
        self.relative = kind != "metric"

    def parameters(self) -> dict[str, Any]:
        """Settings for the provenance header."""
        return {
            "weights": self.weights,
            "size": self.size,
            "relative": self.relative,
            "eps": self.eps,
        }

    def begin_episode(self, ref: EpisodeRef) -> None:
        """Nothing to prepare."""

    def input_size(self, width: int, height: int) -> tuple[int, int]:
        """Network input ``(W, H)``: both sides >= ``size``, multiples of 14, aspect kept."""
        size = int(self.size or 518)
        scale = max(size / height, size / width)
        m = self._multiple

        def up(v: float) -> int:
            return max(math.ceil(v / m - 1e-9) * m, m)

        return up(width * scale), up(height * scale)

    def depth_batch(
        self, frames: Sequence[NDArray[np.uint8] | None], indices: Sequence[int]
    ) -> NDArray[np.float32] | None:
        """Depth maps (larger is farther) at the frames' resolution."""
        import cv2
        import torch

        real = [f for f in frames if f is not None]
        if len(real) != len(frames):
            raise ArgumentError("the depth-anything source needs decoded frames")
        if not real:
            return None
        h, w = real[0].shape[:2]
        iw, ih = self.input_size(w, h)
        mean = np.asarray(self.image_mean, np.float32)
        std = np.asarray(self.image_std, np.float32)
        out = np.empty((len(real), h, w), np.float32)
        bs = max(int(self.batch_size), 1)
        for start in range(0, len(real), bs):
            chunk = real[start : start + bs]
            x = np.stack(
                [
                    (cv2.resize(f, (iw, ih), interpolation=cv2.INTER_CUBIC) * self._rescale - mean)
                    / std
                    for f in chunk
                ]
            ).astype(np.float32)
            pix = torch.from_numpy(x).permute(0, 3, 1, 2).contiguous().to(self.device)
            with torch.no_grad():
                pred = self.model(pixel_values=pix).predicted_depth
            pred = torch.nn.functional.interpolate(
                pred[:, None].float(), size=(h, w), mode="bilinear", align_corners=False
            )[:, 0]
            d = pred.cpu().numpy()
            if self.relative:
                top = np.maximum(d.reshape(d.shape[0], -1).max(axis=1), 1e-12)
                d = 1.0 / np.maximum(d, self.eps * top[:, None, None])
            out[start : start + len(chunk)] = d
        return out


def make_depth_source(
    name: str, *, weights: str | None = None, device: str = "cpu", **options: Any
) -> DepthSource:
    """Build a depth source by name (:data:`DEPTH_SOURCES`).

    Raises:
        ArgumentError: unknown name, or ``depth-anything`` without weights.
        MissingDependencyError: ``depth-anything`` without ``transformers``.
    """
    if name == "none":
        return NoDepth()
    if name == "gt":
        return GroundTruthDepth()
    if name == "depth-anything":
        if weights is None and options.get("model") is None:
            raise ArgumentError(
                "depth 'depth-anything' needs weights: a local folder or hub id (--depth-weights)"
            )
        return DepthAnythingSource(weights=weights, device=device, **options)
    raise ArgumentError(f"depth {name!r} must be one of {', '.join(DEPTH_SOURCES)}")
