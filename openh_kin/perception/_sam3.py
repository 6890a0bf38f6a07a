"""The ``sam3`` segmenter: SAM 3 / SAM 3.1 through ``transformers``, text-prompted.

:class:`Sam3Segmenter` needs the optional extra ``vision``; torch, OpenCV and transformers are
imported when it is built or run. Import it from :mod:`openh_kin.perception.segmenters`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError

from ._instances import EpisodeRef, Instance

__all__ = ["Sam3Segmenter"]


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
