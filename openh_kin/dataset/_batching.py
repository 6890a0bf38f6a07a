"""Batching and scale-out for :class:`~openh_kin.dataset.OpenHKinematics`.

* :func:`collate` pads samples to the longest one along each field's time axis and adds
  ``pad_mask`` ``(B, T)``, **true for a real frame** (the polarity of ``frame_mask`` in
  :mod:`openh_kin.reconstruct`; LeRobot's ``*_is_pad`` is the opposite, true for padding).
* :func:`balanced_shards` deals samples to ``n`` shards whose sample counts differ by at most
  one and whose frame totals are balanced greedily (largest first to the lightest shard).
* :class:`EpisodeSampler` shards a dataset across ``torch.distributed`` ranks with those shards
  (the interface of ``DistributedSampler``: ``num_replicas``, ``rank``, ``shuffle``, ``seed``,
  ``drop_last``, ``set_epoch``); :class:`LengthBucketBatchSampler` does the same and then batches
  samples of similar length; :class:`ShardedIterable` also shards each rank's samples across
  DataLoader workers.

Ranks never share a sample; when their counts differ by one, the shorter ranks repeat one of
their own samples (``pad=True``, so every rank runs the same number of steps under DDP) or the
longer ones drop their last (``drop_last=True``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import IterableDataset, Sampler

from openh_kin.errors import ArgumentError

__all__ = [
    "ARM_TIME_FIELDS",
    "FRAME_TIME_FIELDS",
    "PAIR_TIME_FIELDS",
    "BatchingMixin",
    "EpisodeSampler",
    "LengthBucketBatchSampler",
    "ShardedIterable",
    "balanced_shards",
    "collate",
    "distributed_world",
]

FRAME_TIME_FIELDS: frozenset[str] = frozenset(
    {
        "timestamp_s",
        "interval_id",
        "calibration_mask",
        "scoring_mask",
        "video_frame",
        "frames",
    }
)
"""Sample fields whose first axis is time ``T``."""

ARM_TIME_FIELDS: frozenset[str] = frozenset(
    {
        "position_m",
        "quat_xyzw",
        "jaw_rad",
        "state_valid",
        "position_norm",
        "jaw_norm",
        "landmarks",
        "landmarks_available",
        "mask_desc",
        "depth_desc",
        "features",
        "features_available",
    }
)
"""Sample fields shaped ``(2, T, ...)``: time is axis 1."""

PAIR_TIME_FIELDS: frozenset[str] = frozenset({"pair_mask"})
"""Sample fields over consecutive pairs ``(T - 1,)``."""

_INT_PAD = {"interval_id": -1, "video_frame": -1}


def _time_axis(name: str) -> int | None:
    if name in FRAME_TIME_FIELDS or name in PAIR_TIME_FIELDS:
        return 0
    if name in ARM_TIME_FIELDS:
        return 1
    return None


def collate(batch: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Pad a list of samples into one batch.

    Tensors with a time axis (see :data:`FRAME_TIME_FIELDS`, :data:`ARM_TIME_FIELDS`,
    :data:`PAIR_TIME_FIELDS`) are padded to the longest sample's ``T`` (pair fields to
    ``T - 1``) and stacked: float fields with 0 (never NaN, so masked losses stay finite),
    boolean fields with ``False`` (padding is never valid, available or a pair), ``interval_id``
    and ``video_frame`` with -1, other integer fields with 0. Other tensors must have equal
    shapes and are stacked. Everything else (strings, numbers) becomes a list.

    Adds ``pad_mask`` ``(B, T)`` bool, **true for a real frame**, and ``length`` ``(B,)``
    int64. LeRobot's ``*_is_pad`` masks mean the opposite (true for padding):
    ``pad_mask == ~is_pad``.

    Raises:
        ArgumentError: an empty batch, samples with different fields, or an unknown tensor
            field whose shapes differ.
    """
    if not batch:
        raise ArgumentError("collate got an empty batch")
    names = list(batch[0])
    for i, s in enumerate(batch[1:], 1):
        if set(s) != set(names):
            raise ArgumentError(
                f"collate: sample {i} has fields {sorted(s)}, sample 0 {sorted(names)}"
            )
    lengths = [_length(s) for s in batch]
    t_max = max(lengths)
    b = len(batch)
    out: dict[str, Any] = {}
    # plan every tensor field: (name, values, output shape, time axis or None, fill)
    plan: list[tuple[str, list[torch.Tensor], tuple[int, ...], int | None, float | int | bool]] = []
    for name in names:
        vals = [s[name] for s in batch]
        if not isinstance(vals[0], torch.Tensor):
            out[name] = vals
            continue
        axis = _time_axis(name)
        if axis is None:
            shapes = {tuple(v.shape) for v in vals}
            if len(shapes) > 1:
                raise ArgumentError(
                    f"collate: field {name!r} has shapes {sorted(shapes)}; name a time field "
                    "or return equal shapes from the transform"
                )
            plan.append((name, vals, (b, *vals[0].shape), None, 0))
            continue
        target = max(t_max - 1 if name in PAIR_TIME_FIELDS else t_max, 0)
        fill: float | int | bool
        if vals[0].dtype == torch.bool:
            fill = False
        elif vals[0].is_floating_point():
            fill = 0.0
        else:
            fill = _INT_PAD.get(name, 0)
        shape = list(vals[0].shape)
        shape[axis] = target
        plan.append((name, vals, (b, *shape), axis, fill))
    ln = torch.as_tensor(lengths, dtype=torch.int64)
    plan.append(("length", [], (b,), None, 0))
    plan.append(("pad_mask", [], (b, t_max), None, False))
    views = _allocate([(p[2], p[1][0].dtype if p[1] else _EXTRA[p[0]]) for p in plan])
    for (name, vals, _shape, axis, fill), dst in zip(plan, views, strict=True):
        if name == "length":
            dst.copy_(ln)
        elif name == "pad_mask":
            torch.lt(torch.arange(t_max)[None, :], ln[:, None], out=dst)
        elif axis is None:
            torch.stack(vals, out=dst)
        else:
            dst.fill_(fill)
            for k, v in enumerate(vals):
                dst[k].narrow(axis, 0, v.shape[axis]).copy_(v)
        out[name] = dst
    return out


_EXTRA = {"length": torch.int64, "pad_mask": torch.bool}


def _allocate(specs: Sequence[tuple[tuple[int, ...], torch.dtype]]) -> list[torch.Tensor]:
    """Output tensors of the given shapes and dtypes, as views into one buffer per dtype.

    In a DataLoader worker the buffers are allocated in shared memory, so a batch crosses to
    the main process as one shared segment per dtype instead of one per field (what
    ``default_collate`` does for a single tensor).
    """
    in_worker = torch.utils.data.get_worker_info() is not None
    totals: dict[torch.dtype, int] = {}
    for shape, dtype in specs:
        totals[dtype] = totals.get(dtype, 0) + int(np.prod(shape, dtype=np.int64))
    flat: dict[torch.dtype, torch.Tensor] = {}
    for dtype, numel in totals.items():
        buf = torch.empty(max(numel, 1), dtype=dtype)
        flat[dtype] = buf.share_memory_() if in_worker else buf  # type: ignore[no-untyped-call]
    offset = dict.fromkeys(totals, 0)
    views = []
    for shape, dtype in specs:
        n = int(np.prod(shape, dtype=np.int64))
        views.append(flat[dtype][offset[dtype] : offset[dtype] + n].view(shape))
        offset[dtype] += n
    return views


def _length(sample: Mapping[str, Any]) -> int:
    ts = sample.get("timestamp_s")
    if isinstance(ts, torch.Tensor):
        return int(ts.shape[0])
    for name, v in sample.items():
        axis = _time_axis(name)
        if isinstance(v, torch.Tensor) and axis is not None and name not in PAIR_TIME_FIELDS:
            return int(v.shape[axis])
    raise ArgumentError("collate: a sample has no time field (timestamp_s)")


def distributed_world(num_replicas: int | None, rank: int | None) -> tuple[int, int]:
    """``(num_replicas, rank)``: the given values, else ``torch.distributed``'s, else ``(1, 0)``.

    Raises:
        ArgumentError: ``rank`` outside ``[0, num_replicas)``.
    """
    import torch.distributed as dist

    live = dist.is_available() and dist.is_initialized()
    n = num_replicas if num_replicas is not None else (dist.get_world_size() if live else 1)
    r = rank if rank is not None else (dist.get_rank() if live else 0)
    if n < 1 or not 0 <= r < n:
        raise ArgumentError(f"rank={r} must lie in [0, num_replicas={n})")
    return int(n), int(r)


def balanced_shards(
    lengths: Sequence[int] | NDArray[Any], n: int, order: NDArray[np.int64] | None = None
) -> list[NDArray[np.int64]]:
    """Deal the indices ``0..len(lengths)-1`` to ``n`` shards, balanced by count and frames.

    Indices are taken longest first (ties in ``order``, default index order), ``n`` at a time;
    each round gives the longest to the shard with the fewest frames so far, and so on. Shard
    sizes therefore differ by at most one, and the frame totals differ by at most the longest
    sample (usually far less).

    Args:
        lengths: Frames per sample.
        n: Number of shards (>= 1).
        order: Optional permutation of the indices that breaks ties between equal lengths.

    Returns:
        ``n`` int64 arrays, each sorted ascending.
    """
    ln = np.asarray(lengths, dtype=np.int64)
    if n < 1:
        raise ArgumentError(f"n={n} shards: need at least one")
    base = np.arange(ln.size, dtype=np.int64) if order is None else np.asarray(order, np.int64)
    ranked = base[np.argsort(-ln[base], kind="stable")]
    load = np.zeros(n, dtype=np.int64)
    shards: list[list[int]] = [[] for _ in range(n)]
    for start in range(0, ranked.size, n):
        chunk = ranked[start : start + n]
        targets = np.lexsort((np.arange(n), load))[: chunk.size]  # lightest first, ties by id
        for i, s in zip(chunk.tolist(), targets.tolist(), strict=True):
            shards[s].append(i)
            load[s] += ln[i]
    return [np.sort(np.asarray(s, dtype=np.int64)) for s in shards]


def _rng(seed: int, epoch: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch)])


class EpisodeSampler(Sampler[int]):
    """Sample indices of this rank's shard (``DistributedSampler``-compatible).

    Args:
        lengths: Frames per sample of the dataset (``ds.lengths``).
        num_replicas: Ranks; default ``torch.distributed``'s world size (1 when not running).
        rank: This rank; default ``torch.distributed``'s rank (0).
        shuffle: Reshuffle the order (and the tie-breaking of the shards) every epoch.
        seed: Seed shared by every rank (the shards must agree).
        drop_last: Cut every rank to the smallest shard instead of padding.
        pad: Without ``drop_last``, repeat a rank's own samples so every rank has as many as
            the largest shard (ranks still never share one). ``pad=False`` keeps shard sizes.
    """

    def __init__(
        self,
        lengths: Sequence[int] | NDArray[Any],
        *,
        num_replicas: int | None = None,
        rank: int | None = None,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
        pad: bool = True,
    ) -> None:
        self.lengths = np.asarray(lengths, dtype=np.int64)
        self.num_replicas, self.rank = distributed_world(num_replicas, rank)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.drop_last = drop_last
        self.pad = pad
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch (call before each epoch, on every rank, as with DistributedSampler)."""
        self.epoch = int(epoch)

    def shards(self) -> list[NDArray[np.int64]]:
        """Every rank's shard for the current epoch (the same on every rank)."""
        order = None
        if self.shuffle:
            order = _rng(self.seed, self.epoch).permutation(self.lengths.size).astype(np.int64)
        return balanced_shards(self.lengths, self.num_replicas, order)

    def _target(self, shards: Sequence[NDArray[np.int64]]) -> int:
        sizes = [s.size for s in shards]
        if self.drop_last:
            return min(sizes)
        return max(sizes) if self.pad else sizes[self.rank]

    def indices(self) -> NDArray[np.int64]:
        """Indices of this rank for the current epoch, in iteration order."""
        shards = self.shards()
        own = shards[self.rank]
        if self.shuffle:
            own = own[_rng(self.seed + 1, self.epoch * 4099 + self.rank).permutation(own.size)]
        target = self._target(shards)
        if own.size > target:
            own = own[:target]
        elif own.size < target and own.size:
            own = np.concatenate([own, np.resize(own, target - own.size)])
        return own

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices().tolist())

    def __len__(self) -> int:
        return self._target(balanced_shards(self.lengths, self.num_replicas))


class LengthBucketBatchSampler(Sampler[list[int]]):
    """Batches of samples of similar length from this rank's shard (less padding).

    The rank's indices (:class:`EpisodeSampler`, shuffled) are cut into buckets of
    ``bucket_size``; each bucket is sorted by length and cut into batches; with ``shuffle`` the
    batches are then shuffled. Every rank gets the same number of batches when its shard is
    padded (the default).

    Args:
        lengths: Frames per sample (``ds.lengths``).
        batch_size: Samples per batch (>= 1).
        bucket_size: Samples per bucket (default ``16 * batch_size``); 1 batch per bucket is a
            plain shuffled batching, ``len(dataset)`` a global sort by length.
        shuffle, seed, drop_last, num_replicas, rank, pad: As :class:`EpisodeSampler`;
            ``drop_last`` also drops each bucket's short last batch.
    """

    def __init__(
        self,
        lengths: Sequence[int] | NDArray[Any],
        batch_size: int,
        *,
        bucket_size: int | None = None,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
        num_replicas: int | None = None,
        rank: int | None = None,
        pad: bool = True,
    ) -> None:
        if batch_size < 1:
            raise ArgumentError(f"batch_size={batch_size} must be >= 1")
        self.batch_size = int(batch_size)
        self.bucket_size = int(bucket_size if bucket_size is not None else 16 * batch_size)
        if self.bucket_size < self.batch_size:
            raise ArgumentError(
                f"bucket_size={self.bucket_size} must be at least batch_size={batch_size}"
            )
        self.sampler = EpisodeSampler(
            lengths,
            num_replicas=num_replicas,
            rank=rank,
            shuffle=shuffle,
            seed=seed,
            drop_last=drop_last,
            pad=pad,
        )
        self.drop_last = drop_last

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch (reshuffles buckets and batches)."""
        self.sampler.set_epoch(epoch)

    def batches(self) -> list[list[int]]:
        """Batches of this rank for the current epoch."""
        idx = self.sampler.indices()
        ln = self.sampler.lengths
        out: list[list[int]] = []
        for start in range(0, idx.size, self.bucket_size):
            bucket = idx[start : start + self.bucket_size]
            bucket = bucket[np.argsort(-ln[bucket], kind="stable")]
            for b in range(0, bucket.size, self.batch_size):
                chunk = bucket[b : b + self.batch_size]
                if self.drop_last and chunk.size < self.batch_size:
                    continue
                out.append(chunk.tolist())
        if self.sampler.shuffle and out:
            perm = _rng(self.sampler.seed + 2, self.sampler.epoch).permutation(len(out))
            out = [out[i] for i in perm]
        return out

    def __iter__(self) -> Iterator[list[int]]:
        return iter(self.batches())

    def __len__(self) -> int:
        n = len(self.sampler)
        full, rest = 0, 0
        for start in range(0, n, self.bucket_size):
            m = min(self.bucket_size, n - start)
            full += m // self.batch_size
            rest += int(m % self.batch_size > 0)
        return full if self.drop_last else full + rest


class ShardedIterable(IterableDataset[dict[str, Any]]):
    """Iterate a map-style dataset's samples, sharded by rank and then by DataLoader worker.

    Each rank takes its :class:`EpisodeSampler` shard; inside a DataLoader each worker takes a
    :func:`balanced_shards` share of it, so no two workers (and no two ranks) read a sample
    twice. Use it with ``DataLoader(it, batch_size=..., collate_fn=collate, num_workers=...)``.

    Args:
        dataset: Map-style dataset with ``lengths`` and ``__getitem__``.
        shuffle, seed, num_replicas, rank, drop_last, pad: As :class:`EpisodeSampler`.
    """

    def __init__(
        self,
        dataset: Any,
        *,
        shuffle: bool = False,
        seed: int = 0,
        num_replicas: int | None = None,
        rank: int | None = None,
        drop_last: bool = False,
        pad: bool = True,
    ) -> None:
        self.dataset = dataset
        self.sampler = EpisodeSampler(
            dataset.lengths,
            num_replicas=num_replicas,
            rank=rank,
            shuffle=shuffle,
            seed=seed,
            drop_last=drop_last,
            pad=pad,
        )

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch of the rank sampler."""
        self.sampler.set_epoch(epoch)

    def worker_indices(self, worker_id: int, num_workers: int) -> NDArray[np.int64]:
        """The indices worker ``worker_id`` of ``num_workers`` reads on this rank."""
        own = self.sampler.indices()
        parts = balanced_shards(self.sampler.lengths[own], num_workers)
        return own[parts[worker_id]]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = torch.utils.data.get_worker_info()
        wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
        get: Callable[[int], dict[str, Any]] = self.dataset.__getitem__
        for i in self.worker_indices(wid, nw).tolist():
            yield get(int(i))

    def __len__(self) -> int:
        return len(self.sampler)


class BatchingMixin:
    """The samplers of a dataset of ``lengths`` (frames per sample), as dataset methods.

    :class:`~openh_kin.dataset.OpenHKinematics` inherits them; they read only ``lengths``
    (and hand the dataset itself to :class:`ShardedIterable`).
    """

    lengths: NDArray[np.int64]

    collate = staticmethod(collate)

    def sampler(
        self,
        *,
        shuffle: bool = True,
        seed: int = 0,
        num_replicas: int | None = None,
        rank: int | None = None,
        drop_last: bool = False,
        pad: bool = True,
    ) -> EpisodeSampler:
        """A ``DistributedSampler``-compatible sampler sharding samples by frames.

        Ranks (default ``torch.distributed``'s) get disjoint shards whose sizes differ by at
        most one before padding and whose frames are balanced; see
        :class:`~openh_kin.dataset.EpisodeSampler`.
        """
        return EpisodeSampler(
            self.lengths,
            num_replicas=num_replicas,
            rank=rank,
            shuffle=shuffle,
            seed=seed,
            drop_last=drop_last,
            pad=pad,
        )

    def batch_sampler(
        self,
        batch_size: int,
        *,
        bucket_size: int | None = None,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
        num_replicas: int | None = None,
        rank: int | None = None,
        pad: bool = True,
    ) -> LengthBucketBatchSampler:
        """Length-bucketed batches of this rank's shard (``DataLoader(batch_sampler=...)``)."""
        return LengthBucketBatchSampler(
            self.lengths,
            batch_size,
            bucket_size=bucket_size,
            shuffle=shuffle,
            seed=seed,
            drop_last=drop_last,
            num_replicas=num_replicas,
            rank=rank,
            pad=pad,
        )

    def iterable(
        self,
        *,
        shuffle: bool = False,
        seed: int = 0,
        num_replicas: int | None = None,
        rank: int | None = None,
        drop_last: bool = False,
        pad: bool = True,
    ) -> ShardedIterable:
        """An ``IterableDataset`` over this dataset, sharded by rank and DataLoader worker."""
        return ShardedIterable(
            self,
            shuffle=shuffle,
            seed=seed,
            num_replicas=num_replicas,
            rank=rank,
            drop_last=drop_last,
            pad=pad,
        )
