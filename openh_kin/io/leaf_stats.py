"""LeRobot's dataset statistics, emulated: per-feature stats and camera stats of one episode.

lerobot stores per-episode statistics (``meta/episodes_stats.jsonl`` in v2.1, ``stats/*``
columns of ``meta/episodes`` in v3.0) and their aggregate (``meta/stats.json``, v3.0). These
functions compute them the way lerobot 0.3.3 and 0.6.1 do, so a leaf written by
:class:`~openh_kin.io.leaf_writer.LeafWriter` carries the statistics lerobot would have written:
state columns over every row; cameras over lerobot's sample of frames
(:func:`image_sample_indices`), downsampled (:func:`image_downsample_step`), exact for the
sampled pixels (:class:`ImageStats`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.io._errors import LeafArgumentError

__all__ = [
    "IMAGE_STATS_DOWNSAMPLE_FROM",
    "IMAGE_STATS_MAX_SAMPLES",
    "IMAGE_STATS_MIN_SAMPLES",
    "IMAGE_STATS_POWER",
    "IMAGE_STATS_TARGET_SIZE",
    "QUANTILES",
    "QUANTILE_KEYS",
    "ImageStats",
    "aggregate_stats",
    "feature_stats",
    "image_downsample_step",
    "image_sample_indices",
]

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
"""The quantiles lerobot >= 0.4 stores (v3.0 leaves), keyed by :data:`QUANTILE_KEYS`."""
QUANTILE_KEYS = ("q01", "q10", "q50", "q90", "q99")


def feature_stats(values: NDArray[Any], *, quantiles: bool) -> dict[str, list[Any]]:
    """LeRobot's per-feature statistics of one episode, over axis 0 of ``(T,)`` or ``(T, D)``.

    ``min``, ``max``, ``mean``, ``std`` (population) as ``(D,)`` lists, ``count`` as ``[T]``,
    and with ``quantiles`` (v3.0) ``q01 .. q99`` (``numpy.quantile``, linear).
    """
    v = np.asarray(values, dtype=np.float64)
    v = v.reshape(v.shape[0], -1)
    out: dict[str, list[Any]] = {
        "min": v.min(axis=0).tolist(),
        "max": v.max(axis=0).tolist(),
        "mean": v.mean(axis=0).tolist(),
        "std": v.std(axis=0).tolist(),
        "count": [int(v.shape[0])],
    }
    if quantiles:
        qs = np.quantile(v, QUANTILES, axis=0)
        for key, row in zip(QUANTILE_KEYS, qs, strict=True):
            out[key] = row.tolist()
    return out


IMAGE_STATS_MIN_SAMPLES = 100
"""Episodes shorter than this sample every frame for image statistics (lerobot's minimum)."""
IMAGE_STATS_MAX_SAMPLES = 10_000
IMAGE_STATS_POWER = 0.75
IMAGE_STATS_TARGET_SIZE = 150
IMAGE_STATS_DOWNSAMPLE_FROM = 300


def image_sample_indices(n_frames: int) -> NDArray[np.int64]:
    """Frames of an episode whose pixels enter its image statistics (lerobot's choice).

    ``k = n_frames`` below 100 frames, else ``max(100, min(int(n_frames ** 0.75), 10000))``
    frames, at ``round(linspace(0, n_frames - 1, k))`` (numpy rounding: half to even), as
    ``lerobot.datasets.compute_stats.sample_indices`` (0.3.3 and 0.6.1). E.g. 134 frames ->
    100 samples, 1000 -> 177, 10000 -> 1000.

    Raises:
        ArgumentError: ``n_frames < 1`` (also a ``FormatError``, as before).
    """
    n = int(n_frames)
    if n < 1:
        raise LeafArgumentError(f"n_frames={n_frames}: an episode needs at least one frame")
    lo = min(IMAGE_STATS_MIN_SAMPLES, n)
    k = max(lo, min(int(n**IMAGE_STATS_POWER), IMAGE_STATS_MAX_SAMPLES))
    return np.round(np.linspace(0, n - 1, k)).astype(np.int64)


def image_downsample_step(height: int, width: int) -> int:
    """Pixel stride of the sampled frames (lerobot's ``auto_downsample_height_width``).

    1 when both sides are below 300 pixels, else ``int(long side / 150)`` (``int(width / 150)``
    when ``width > height``, else ``int(height / 150)``): every ``step``-th row and column is
    used, so 320x180 -> 160x90 and 960x540 -> 160x90.
    """
    if max(width, height) < IMAGE_STATS_DOWNSAMPLE_FROM:
        return 1
    side = width if width > height else height
    return max(1, int(side / IMAGE_STATS_TARGET_SIZE))


class ImageStats:
    """Per-channel statistics of one episode's frames of one camera, as LeRobot stores them.

    Frames are fed in order with :meth:`add`; the frames at :func:`image_sample_indices`
    are downsampled by :func:`image_downsample_step` and their pixels counted in a
    ``(3, 256)`` histogram per channel (RGB), which is all that is kept: the statistics
    are then exact for those pixels (min, max, mean, population std, and ``numpy.quantile``'s
    linear-interpolation quantiles), divided by 255, shape ``(3, 1, 1)``; ``count`` is the
    number of sampled frames. This is lerobot's sampling; lerobot >= 0.5 estimates the
    quantiles from a 5000-bin histogram of the float values, so its quantiles can differ from
    these exact ones by about 1/5000 of the value range. The object is small and picklable
    (worker processes compute it next to the encoder, see :meth:`VideoSpec.encode`).

    Args:
        n_frames: The episode's frame count (decides the sampled frames).
    """

    def __init__(self, n_frames: int) -> None:
        self.n_frames = int(n_frames)
        wanted, reps = np.unique(image_sample_indices(self.n_frames), return_counts=True)
        self._wanted = wanted
        self._reps = reps
        self._next = 0
        self._seen = 0
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.n_sampled = 0

    def add(self, frame: NDArray[np.uint8]) -> None:
        """Feed the next frame, ``(H, W, 3)`` uint8 RGB."""
        k = self._next
        if k < self._wanted.size and self._seen == self._wanted[k]:
            h, w = frame.shape[:2]
            s = image_downsample_step(h, w)
            px = np.ascontiguousarray(frame[::s, ::s]).reshape(-1, 3).astype(np.intp)
            px += np.array([0, 256, 512], dtype=np.intp)
            counts = np.bincount(px.ravel(), minlength=768).reshape(3, 256)
            reps = int(self._reps[k])
            self.hist += counts * reps
            self.n_sampled += reps
            self._next += 1
        self._seen += 1

    def stats(self, *, quantiles: bool) -> dict[str, list[Any]]:
        """The LeRobot stats dict of the sampled pixels.

        ``min max mean std`` (and ``q01 .. q99``) as ``(3, 1, 1)`` lists in ``[0, 1]``,
        ``count`` as ``[n_sampled]``.

        Raises:
            ArgumentError: fewer frames were fed than the sampled indices need (also a
                ``FormatError``, as before).
        """
        if self.n_sampled == 0 or self._next < self._wanted.size:
            raise LeafArgumentError(
                f"image statistics: {self._seen} frames were given for an episode of "
                f"{self.n_frames}; every frame must be fed"
            )
        values = np.arange(256, dtype=np.float64)
        total = self.hist.sum(axis=1).astype(np.float64)
        nonzero = self.hist > 0
        lo = np.argmax(nonzero, axis=1).astype(np.float64)
        hi = 255.0 - np.argmax(nonzero[:, ::-1], axis=1)
        mean = (self.hist * values).sum(axis=1) / total
        var = (self.hist * (values[None, :] - mean[:, None]) ** 2).sum(axis=1) / total
        raw: dict[str, NDArray[np.float64]] = {
            "min": lo,
            "max": hi,
            "mean": mean,
            "std": np.sqrt(var),
        }
        if quantiles:
            cum = np.cumsum(self.hist, axis=1)
            for key, q in zip(QUANTILE_KEYS, QUANTILES, strict=True):
                raw[key] = np.array([_hist_quantile(cum[c], q) for c in range(3)], dtype=np.float64)
        out: dict[str, list[Any]] = {
            k: (v / 255.0).reshape(3, 1, 1).tolist() for k, v in raw.items()
        }
        out["count"] = [int(self.n_sampled)]
        return out


def _hist_quantile(cum: NDArray[np.int64], q: float) -> float:
    """``numpy.quantile(x, q)`` (linear method) from cumulative counts.

    ``cum[v]`` is the number of values ``<= v`` (values are the integers 0..255).
    """
    n = int(cum[-1])
    pos = q * (n - 1)
    k = math.floor(pos)
    frac = pos - k
    a = int(np.searchsorted(cum, k, side="right"))
    if frac == 0.0:
        return float(a)
    b = int(np.searchsorted(cum, k + 1, side="right"))
    return float(a + frac * (b - a))


def aggregate_stats(stats: list[dict[str, list[Any]]]) -> dict[str, list[Any]]:
    """Combine per-episode stats into the leaf's (v3.0 ``meta/stats.json``), as LeRobot does.

    Exact ``min``/``max``/``mean``/``std`` (pooled over the counts); quantiles are the
    count-weighted mean of the episodes' quantiles (LeRobot's approximation).
    """
    counts = np.array([s["count"][0] for s in stats], dtype=np.float64)
    total = counts.sum()
    w = counts / total
    shape = np.asarray(stats[0]["mean"]).shape
    means = np.stack([np.asarray(s["mean"], dtype=np.float64) for s in stats])
    stds = np.stack([np.asarray(s["std"], dtype=np.float64) for s in stats])
    wb = w.reshape((-1,) + (1,) * len(shape))
    mean = (wb * means).sum(axis=0)
    var = (wb * (stds**2 + (means - mean) ** 2)).sum(axis=0)
    out: dict[str, list[Any]] = {
        "min": np.min(np.stack([np.asarray(s["min"]) for s in stats]), axis=0).tolist(),
        "max": np.max(np.stack([np.asarray(s["max"]) for s in stats]), axis=0).tolist(),
        "mean": mean.tolist(),
        "std": np.sqrt(var).tolist(),
        "count": [int(total)],
    }
    for key in QUANTILE_KEYS:
        if key in stats[0]:
            qs = np.stack([np.asarray(s[key], dtype=np.float64) for s in stats])
            out[key] = (wb * qs).sum(axis=0).tolist()
    return out
