"""collate, frame-balanced shards, samplers and DataLoader workers (fork and spawn)."""

from __future__ import annotations

import multiprocessing as mp
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.utils.data import DataLoader

from openh_kin.dataset import (
    EpisodeSampler,
    LengthBucketBatchSampler,
    OpenHKinematics,
    balanced_shards,
    collate,
)
from openh_kin.errors import ArgumentError


def _ds(root: Path, split: str = "all", **kw: object) -> OpenHKinematics:
    kw.setdefault("stats_cache", False)
    kw.setdefault("progress", False)
    return OpenHKinematics(root, "main", 1, split, **kw)  # type: ignore[arg-type]


# ------------------------------------------------------------------ collate
def test_collate_pads_with_real_frame_mask(synth_main: Path):
    ds = _ds(synth_main, "test")
    samples = [ds[i] for i in range(len(ds))]
    b = ds.collate(samples)
    lens = [s["timestamp_s"].shape[0] for s in samples]
    t = max(lens)
    assert len(set(lens)) > 1  # the test needs padding
    assert b["pad_mask"].dtype == torch.bool and b["pad_mask"].shape == (len(samples), t)
    assert b["length"].tolist() == lens
    assert b["position_m"].shape == (len(samples), 2, t, 3)
    assert b["pair_mask"].shape == (len(samples), t - 1)
    assert b["position_center_m"].shape == (len(samples), 2, 3)
    for i, s in enumerate(samples):
        n = lens[i]
        assert b["pad_mask"][i, :n].all() and not b["pad_mask"][i, n:].any()
        torch.testing.assert_close(b["position_m"][i, :, :n], s["position_m"])
        assert torch.all(b["position_m"][i, :, n:] == 0)
        assert not b["state_valid"][i, :, n:].any()
        assert not b["pair_mask"][i, n - 1 :].any()
        assert torch.all(b["interval_id"][i, n:] == -1)
        assert torch.all(b["video_frame"][i, n:] == -1)
        assert torch.isfinite(b["position_norm"][i]).all()
    assert b["key"] == [s["key"] for s in samples]
    assert b["offset_status"] == ["released"] * len(samples)
    # the polarity is the opposite of LeRobot's *_is_pad
    is_pad = ~b["pad_mask"]
    assert int(is_pad.sum()) == sum(t - n for n in lens)


def test_collate_refuses_mixed_or_unknown_shapes():
    a = {"timestamp_s": torch.zeros(3), "x": torch.zeros(2)}
    with pytest.raises(ArgumentError, match="field 'x' has shapes"):
        collate([a, {"timestamp_s": torch.zeros(4), "x": torch.zeros(3)}])
    with pytest.raises(ArgumentError, match="sample 1 has fields"):
        collate([a, {"timestamp_s": torch.zeros(4)}])
    with pytest.raises(ArgumentError, match="empty batch"):
        collate([])
    out = collate([a, {"timestamp_s": torch.zeros(5), "x": torch.ones(2)}])
    assert out["x"].shape == (2, 2) and out["pad_mask"].sum(1).tolist() == [3, 5]


# ------------------------------------------------------------------ shards
@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.integers(1, 500), min_size=0, max_size=60),
    st.integers(1, 7),
    st.integers(0, 10_000),
)
def test_balanced_shards_properties(lengths: list[int], n: int, seed: int):
    order = np.random.default_rng(seed).permutation(len(lengths)).astype(np.int64)
    shards = balanced_shards(lengths, n, order)
    assert len(shards) == n
    allidx = np.concatenate(shards) if shards else np.zeros(0)
    assert sorted(allidx.tolist()) == list(range(len(lengths)))  # disjoint, union = all
    sizes = [s.size for s in shards]
    assert max(sizes) - min(sizes) <= 1
    loads = [int(np.sum(np.asarray(lengths, dtype=np.int64)[s])) for s in shards]
    if lengths:
        assert max(loads) - min(loads) <= max(lengths)


def test_balanced_shards_beat_round_robin_on_skewed_lengths():
    rng = np.random.default_rng(1)
    lengths = np.concatenate([rng.integers(20, 40, 90), rng.integers(900, 1100, 10)])
    rng.shuffle(lengths)
    ours = [int(lengths[s].sum()) for s in balanced_shards(lengths, 4)]
    rr = [int(lengths[k::4].sum()) for k in range(4)]
    assert max(ours) - min(ours) < max(rr) - min(rr)
    # with equal counts, 10 long episodes over 4 ranks cannot balance better than 3 vs 2 longs
    assert max(ours) - min(ours) <= 1100 - 20
    spread = rng.integers(20, 400, 100)
    loads = [int(spread[s].sum()) for s in balanced_shards(spread, 4)]
    assert (max(loads) - min(loads)) / np.mean(loads) < 0.02


@pytest.mark.parametrize("n", [10, 11])
def test_episode_sampler_ranks_are_disjoint_and_cover(n: int):
    lengths = np.arange(1, n + 1) * 7
    seen: list[int] = []
    lens = set()
    for rank in range(3):
        s = EpisodeSampler(lengths, num_replicas=3, rank=rank, shuffle=True, seed=5, pad=False)
        own = list(s)
        assert len(own) == len(s)
        seen += own
        padded = list(EpisodeSampler(lengths, num_replicas=3, rank=rank, seed=5))
        lens.add(len(padded))
        assert set(padded) == set(own)  # padding repeats the rank's own samples only
    assert sorted(seen) == list(range(n))
    assert len(lens) == 1  # every rank runs the same number of steps
    dl = [len(EpisodeSampler(lengths, num_replicas=3, rank=r, drop_last=True)) for r in range(3)]
    assert dl == [n // 3] * 3


def test_episode_sampler_epochs_and_defaults():
    lengths = np.full(40, 10)
    s = EpisodeSampler(lengths, seed=3)
    assert (s.num_replicas, s.rank) == (1, 0)  # no torch.distributed here
    e0 = list(s)
    s.set_epoch(1)
    e1 = list(s)
    assert sorted(e0) == sorted(e1) == list(range(40)) and e0 != e1
    s.set_epoch(0)
    assert list(s) == e0
    assert list(EpisodeSampler(lengths, shuffle=False)) == list(range(40))
    with pytest.raises(ArgumentError, match="rank=3 must lie in"):
        EpisodeSampler(lengths, num_replicas=2, rank=3)


def test_length_bucket_batches_reduce_padding():
    rng = np.random.default_rng(0)
    lengths = rng.integers(20, 400, 256)
    bs = 8
    sampler = LengthBucketBatchSampler(lengths, bs, bucket_size=64, seed=1)
    batches = list(sampler)
    assert len(batches) == len(sampler) == 32
    assert sorted(i for b in batches for i in b) == list(range(256))

    def waste(bb: list[list[int]]) -> int:
        return sum(int(max(lengths[b]) * len(b) - lengths[b].sum()) for b in bb)

    plain = [list(range(k, k + bs)) for k in range(0, 256, bs)]
    assert waste(batches) < 0.35 * waste(plain)
    sampler.set_epoch(1)
    assert list(sampler) != batches
    with pytest.raises(ArgumentError, match="bucket_size=4 must be at least batch_size=8"):
        LengthBucketBatchSampler(lengths, 8, bucket_size=4)


def test_length_bucket_batches_match_across_ranks():
    lengths = np.random.default_rng(2).integers(5, 50, 37)
    per_rank = [
        LengthBucketBatchSampler(lengths, 4, num_replicas=2, rank=r, seed=0, pad=False)
        for r in range(2)
    ]
    items = [i for s in per_rank for b in s for i in b]
    assert sorted(items) == list(range(37))
    padded = [list(LengthBucketBatchSampler(lengths, 4, num_replicas=2, rank=r)) for r in range(2)]
    assert len(padded[0]) == len(padded[1])
    last = LengthBucketBatchSampler(lengths, 4, drop_last=True)
    assert all(len(b) == 4 for b in last) and len(list(last)) == len(last)


def test_sharded_iterable_splits_ranks_and_workers(synth_main: Path):
    ds = _ds(synth_main, normalize=False)
    seen = []
    for rank in range(2):
        it = ds.iterable(num_replicas=2, rank=rank, pad=False)
        for w in range(3):
            seen += it.worker_indices(w, 3).tolist()
    assert sorted(seen) == list(range(len(ds)))
    keys = [s["key"] for s in ds.iterable()]
    assert sorted(keys) == sorted(ds.keys)


# ------------------------------------------------------------------ DataLoader workers
def _loader_keys(ds: OpenHKinematics, context: str, **kw: object) -> Counter[str]:
    loader = DataLoader(
        ds,
        batch_size=3,
        sampler=ds.sampler(shuffle=False),
        collate_fn=ds.collate,
        num_workers=2,
        multiprocessing_context=mp.get_context(context),
        **kw,  # type: ignore[arg-type]
    )
    out: Counter[str] = Counter()
    for batch in loader:
        assert batch["pad_mask"].shape[0] == len(batch["key"])
        out.update(batch["key"])
    return out


def test_dataloader_fork_workers(synth_main: Path):
    ds = _ds(synth_main)
    ds[0]  # handles opened in the parent must not leak into the forked workers
    keys = _loader_keys(ds, "fork")
    assert keys == Counter(ds.keys)
    loader = DataLoader(ds, batch_size=4, collate_fn=ds.collate, num_workers=2)
    first = next(iter(loader))
    ref = ds.collate([ds[i] for i in range(4)])
    for k in ("position_m", "quat_xyzw", "position_norm", "pad_mask"):
        assert torch.equal(first[k], ref[k]), k
    windows = _ds(synth_main, window_s=0.5, stride_s=0.5)
    loader = DataLoader(
        windows, batch_sampler=windows.batch_sampler(4), collate_fn=collate, num_workers=2
    )
    assert sum(len(b["key"]) for b in loader) == len(windows)


def test_dataloader_spawn_workers(synth_main: Path):
    ds = _ds(synth_main, "test")
    keys = _loader_keys(ds, "spawn", persistent_workers=False)
    assert keys == Counter(ds.keys)


def test_iterable_in_dataloader_workers_reads_each_sample_once(synth_main: Path):
    ds = _ds(synth_main, normalize=False)
    loader = DataLoader(ds.iterable(), batch_size=2, collate_fn=collate, num_workers=2)
    keys = Counter(k for b in loader for k in b["key"])
    assert keys == Counter(ds.keys)
