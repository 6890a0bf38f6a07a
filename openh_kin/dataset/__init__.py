"""The PyTorch dataset that training loops use: :class:`OpenHKinematics` and its batching.

``OpenHKinematics(root, cohort, fold, split, ...)`` gives gap-aware samples of one cohort's fold
and split, paired by the sync module's offsets and retained intervals, with feature-store fields
and training-only normalisation; :func:`collate` pads them with ``pad_mask`` (true = real frame);
the samplers shard them across ``torch.distributed`` ranks and DataLoader workers, balanced by
frames. The sample schema is documented once, in ``docs/dataset.md``.
"""

from __future__ import annotations

from openh_kin.dataset._batching import (
    EpisodeSampler,
    LengthBucketBatchSampler,
    ShardedIterable,
    balanced_shards,
    collate,
)
from openh_kin.dataset._core import ENV_ROOT, SPLITS, OpenHKinematics, default_cache_dir
from openh_kin.dataset._disk import CACHE_SCHEMA, ENV_CACHE, default_disk_cache_dir
from openh_kin.dataset._sources import LandmarkSource, StoreSource
from openh_kin.dataset._stats import STATS_SCHEMA, STD_FLOOR, NormStats, quat_loss

__all__ = [
    "CACHE_SCHEMA",
    "ENV_CACHE",
    "ENV_ROOT",
    "SPLITS",
    "STATS_SCHEMA",
    "STD_FLOOR",
    "EpisodeSampler",
    "LandmarkSource",
    "LengthBucketBatchSampler",
    "NormStats",
    "OpenHKinematics",
    "ShardedIterable",
    "StoreSource",
    "balanced_shards",
    "collate",
    "default_cache_dir",
    "default_disk_cache_dir",
    "quat_loss",
]
