"""Landmark stores from the synthetic ground truth, with detection noise and misses.

For measuring sync against exact answers: :func:`write_ground_truth_store` writes a landmark
store (``openh_kin.stores.landmarks``) for a synthetic cohort from its ground-truth sidecars
(docs/synthetic.md): each visible landmark's exact projection, normalised as the perception
stage does (``u = ((x + 0.5) / W, (y + 0.5) / H)`` for pixel coordinates ``x, y``), plus
Gaussian noise of ``noise_px`` pixels and a share ``missing`` of missed detections (one arm in one
frame: all six landmarks of that instrument gone, as when a segmenter misses it). Descriptors are
not made (NaN).
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError
from openh_kin.files import hash_file

__all__ = ["ground_truth_landmarks", "write_ground_truth_store"]


def ground_truth_landmarks(
    landmarks_px: NDArray[Any],
    visible: NDArray[np.bool_],
    image_size: tuple[int, int],
    *,
    noise_px: float = 0.0,
    missing: float = 0.0,
    rng: np.random.Generator | None = None,
    noise_resolution: tuple[int, int] | None = None,
) -> dict[str, NDArray[Any]]:
    """The six landmark-store arrays of one episode from ground-truth pixel landmarks.

    Args:
        landmarks_px: ``(T, 2, 6, 2)`` pixel ``(x, y)`` (NaN when not in view).
        visible: ``(T, 2, 6)`` visibility (in view and not occluded).
        image_size: ``(W, H)`` of the video the pixels refer to.
        noise_px: Standard deviation of the Gaussian noise added to each coordinate, pixels.
        missing: Probability that an arm is not detected in a frame (all its landmarks gone).
        rng: Random generator (required when noise or misses are asked for).
        noise_resolution: ``(W, H)`` the noise is measured in (default ``image_size``), so
            low-resolution leaves can carry the noise of a full-resolution detector.

    Returns:
        ``{"landmarks", "available", "mask_desc", "depth_desc", "score", "n_instances"}``.
    """
    from openh_kin.io.landmark_layout import DEPTH_DESC_NAMES, MASK_DESC_NAMES

    if noise_px < 0 or not 0.0 <= missing < 1.0:
        raise ArgumentError(f"noise_px={noise_px} must be >= 0 and missing={missing} in [0, 1)")
    if (noise_px > 0 or missing > 0) and rng is None:
        raise ArgumentError("noise_px or missing needs an rng")
    px = np.asarray(landmarks_px, dtype=np.float64)
    t = px.shape[0]
    w, h = image_size
    size = np.array([w, h], dtype=np.float64)
    u = (px + 0.5) / size
    if noise_px > 0 and rng is not None:
        ref = np.asarray(noise_resolution or image_size, dtype=np.float64)
        u = u + rng.normal(0.0, noise_px, u.shape) / ref
    av = np.asarray(visible, dtype=bool) & np.all(np.isfinite(u), axis=-1)
    if missing > 0 and rng is not None:
        detected = rng.random((t, 2)) >= missing
        av &= detected[:, :, None]
    u = np.clip(u, 0.0, 1.0)
    lm = np.where(av[..., None], u, np.nan).astype(np.float32)
    arm_seen = av.any(axis=2)
    return {
        "landmarks": lm,
        "available": av,
        "mask_desc": np.full((t, 2, len(MASK_DESC_NAMES)), np.nan, dtype=np.float32),
        "depth_desc": np.full((t, 2, len(DEPTH_DESC_NAMES)), np.nan, dtype=np.float32),
        "score": arm_seen.astype(np.float32),
        "n_instances": arm_seen.sum(axis=1).astype(np.uint8),
    }


def write_ground_truth_store(
    root: str | os.PathLike[str],
    cohort: str,
    out: str | os.PathLike[str],
    *,
    noise_px: float = 0.0,
    missing: float = 0.0,
    seed: int = 0,
    noise_resolution: tuple[int, int] | None = None,
    force: bool = False,
    progress: bool = False,
) -> Path:
    """Write a landmark store of a synthetic cohort from its ground truth.

    Args:
        root: The synthetic Open-H root (``openh-kin synth --out``).
        cohort: The cohort generated there (its manifest is ``root/synth/<cohort>.manifest.json``).
        out: The store to write (``.h5``).
        noise_px: Gaussian noise per coordinate, pixels (see :func:`ground_truth_landmarks`).
        missing: Share of missed detections (one arm in one frame).
        noise_resolution: ``(W, H)`` the noise is measured in (default: the video's).
        seed: Seed of the noise and misses (per episode: ``crc32(key)`` is mixed in, so an
            episode's noise does not depend on which others are written).
        force: Replace an existing store.
        progress: Show a progress bar.

    Returns:
        The store path.
    """
    from tqdm import tqdm

    from openh_kin.io.stores import LandmarkStoreWriter
    from openh_kin.synth import GroundTruth, load_manifest, manifest_path

    base = Path(root)
    mpath = manifest_path(base, cohort)
    man = load_manifest(mpath)
    params = {
        "source": "synthetic ground truth",
        "noise_px": float(noise_px),
        "missing": float(missing),
        "seed": int(seed),
        "noise_resolution": list(noise_resolution) if noise_resolution else None,
        "cohort": cohort,
    }
    segmenter = "gt" if noise_px == 0 and missing == 0 else "gt_noisy"
    total = sum(len(lf["episodes"]) for lf in man.leaves)
    with (
        LandmarkStoreWriter(
            out,
            parameters=params,
            inputs={"manifest": hash_file(mpath)},
            segmenter=segmenter,
            force=force,
        ) as writer,
        tqdm(total=total, disable=not progress, desc="ground-truth landmarks") as bar,
    ):
        for lf in man.leaves:
            cam = lf["camera"]
            size = (int(cam["width"]), int(cam["height"]))
            with GroundTruth(base / lf["ground_truth"]) as gt:
                for ep in lf["episodes"]:
                    g = gt.episode(int(ep["episode_index"]))
                    key = str(ep["key"])
                    rng = np.random.default_rng(
                        np.random.SeedSequence(seed, spawn_key=(zlib.crc32(key.encode()),))
                    )
                    arrays = ground_truth_landmarks(
                        g.landmarks_px,
                        g.visible,
                        size,
                        noise_px=noise_px,
                        missing=missing,
                        rng=rng,
                        noise_resolution=noise_resolution,
                    )
                    writer.add_episode(key, arrays)
                    bar.update(1)
    return Path(out)
