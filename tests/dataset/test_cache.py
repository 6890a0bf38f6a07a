"""OpenHKinematics' cache and file-level reads: same samples, fewer reads, bounded memory."""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from test_pairing import _write_offsets, _write_store
from torch.utils.data import DataLoader

import openh_kin.dataset._core as core
from openh_kin.cohorts import parse_episode_key
from openh_kin.dataset import OpenHKinematics
from openh_kin.episode import find_runs
from openh_kin.errors import ArgumentError
from openh_kin.io.lerobot import LeafReader
from openh_kin.quaternion import align_hemisphere
from openh_kin.splits import make_splits
from openh_kin.synth import make_cohort


def _ds(root: Path, split: str = "all", **kw: object) -> OpenHKinematics:
    kw.setdefault("stats_cache", False)
    kw.setdefault("progress", False)
    return OpenHKinematics(root, "main", 1, split, **kw)  # type: ignore[arg-type]


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k, v in a.items():
        if isinstance(v, torch.Tensor):
            assert v.dtype == b[k].dtype and v.shape == b[k].shape, k
            assert torch.equal(torch.nan_to_num(v), torch.nan_to_num(b[k])), k
        else:
            assert v == b[k], k


@pytest.fixture(scope="module")
def extras(synth_main: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("cache_extras")
    return {
        "offsets": _write_offsets(synth_main, d / "offsets.json"),
        "store": _write_store(synth_main, d / "landmarks.h5"),
    }


@pytest.mark.parametrize("window_s", [None, 0.4])
def test_cache_modes_give_the_same_samples(synth_main: Path, extras, window_s):
    kw = {"offsets": extras["offsets"], "stores": [extras["store"]], "window_s": window_s}
    off = _ds(synth_main, cache=False, **kw)
    assert not off.cached and off.cache_bytes == 0
    for mode in ("lazy", True, "preload", None):
        ds = _ds(synth_main, cache=mode, stats=off.stats, **kw)
        assert ds.cached
        for _ in range(2):  # the second pass reads the cache
            for i in range(len(ds)):
                _same(off[i], ds[i])
        assert len(ds._cache) == len(ds.keys) and ds.cache_bytes > 0
    assert len(off._cache) == 0


def test_windows_equal_the_float64_reference(synth_main: Path, extras):
    """Windows cut from the prepared episode: signs as if aligned window by window."""
    base = _ds(synth_main, offsets=extras["offsets"])
    assert base.stats is not None
    tr = base.trajectory(0)
    anchor = np.zeros((2, 4))
    for a in range(2):  # an anchor the first interval's quaternions cross: windows flip
        q = tr.quat_xyzw[a][(tr.interval_id == 0) & tr.valid[a]]
        anchor[a] = (q[-1] - q[0]) / np.linalg.norm(q[-1] - q[0])
    stats = dataclasses.replace(base.stats, q_anchor_xyzw=anchor)
    ds = _ds(synth_main, offsets=extras["offsets"], window_s=0.3, stride_s=0.2, stats=stats)
    flipped = 0
    for i in range(len(ds)):
        s, tr = ds[i], ds.trajectory(i)  # trajectory aligns each window on its own
        np.testing.assert_allclose(s["quat_xyzw"].numpy(), tr.quat_xyzw, atol=1e-6)
        np.testing.assert_allclose(s["position_m"].numpy(), tr.position_m, atol=1e-7)
        np.testing.assert_array_equal(s["interval_id"].numpy(), tr.interval_id)
        assert s["interval_id"][0] == 0
        assert torch.equal(s["pair_mask"], s["interval_id"][1:] == s["interval_id"][:-1])
        pos, start, _ = ds._index[i]
        p = ds._prepared(pos)
        v = p.arm["state_valid"][:, start]
        flipped += int(np.any(p.quat_neg[:, start] & v))
    assert flipped > 0  # some windows start on the far side of the anchor: the flip is tested


def test_cache_reads_each_episode_once(synth_main: Path, monkeypatch: pytest.MonkeyPatch):
    loads: list[str] = []
    real = OpenHKinematics._load

    def counting(self: OpenHKinematics, key: str):  # type: ignore[no-untyped-def]
        loads.append(key)
        return real(self, key)

    monkeypatch.setattr(OpenHKinematics, "_load", counting)
    ds = _ds(synth_main, "all", cache="lazy")
    n_fit = len(loads)  # the statistics' episodes, kept: not read again
    assert n_fit == ds.stats.n_episodes if ds.stats else False
    for _ in range(3):
        for i in range(len(ds)):
            ds[i]
    assert sorted(loads) == sorted(ds.keys)
    loads.clear()
    pre = _ds(synth_main, "test", cache="preload", stats=ds.stats)
    assert sorted(loads) == sorted(pre.keys)
    loads.clear()
    off = _ds(synth_main, "test", cache=False, stats=ds.stats)
    for _ in range(2):
        for i in range(len(off)):
            off[i]
    assert len(loads) == 2 * len(off.keys)


def test_auto_cache_follows_the_estimate(synth_main: Path, monkeypatch: pytest.MonkeyPatch):
    ds = _ds(synth_main, "test", normalize=False)
    assert ds.cache_mode == "auto" and ds.cached
    frames = sum(
        LeafReader(synth_main / parse_episode_key(k)[0], root=synth_main)
        .meta(parse_episode_key(k)[1])
        .length
        for k in ds.keys
    )
    assert ds.cache_estimate_bytes == frames * (31 + 24 * 4)
    for i in range(len(ds)):
        ds[i]
    # the estimate bounds what the cache holds (retained rows and offsets only drop frames)
    assert 0 < ds.cache_bytes <= ds.cache_estimate_bytes
    monkeypatch.setattr(core, "CACHE_AUTO_BYTES", ds.cache_estimate_bytes - 1)
    small = _ds(synth_main, "test", normalize=False)
    assert not small.cached
    ds.clear_cache()
    assert ds.cache_bytes == 0 and len(ds[0]["key"]) > 0


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"cache": "sometimes"}, "cache='sometimes'"),
        ({"cache": "lazy", "in_memory": True}, "in_memory=True is cache='preload'"),
    ],
)
def test_bad_cache_arguments(synth_main: Path, kw: dict, match: str):
    with pytest.raises(ArgumentError, match=match):
        _ds(synth_main, "test", **kw)


@pytest.mark.parametrize("ctx", ["fork", "spawn"])
def test_preloaded_cache_in_workers(synth_main: Path, ctx: str, monkeypatch):
    """Fork shares the parent's preloaded cache, spawn receives a copy: no worker reads."""
    ds = _ds(synth_main, "test", cache="preload")
    ref = [ds[i] for i in range(len(ds))]
    ds._readers.clear()  # a worker that read a leaf would now have to reopen it ...
    monkeypatch.setattr(ds, "root", synth_main / "absent")  # ... and fail: nothing reads
    loader = DataLoader(
        ds,
        batch_size=None,
        num_workers=2,
        multiprocessing_context=mp.get_context(ctx),
    )
    got = {s["key"]: s for s in loader}
    assert sorted(got) == sorted(ds.keys)
    for r in ref:
        _same(r, got[r["key"]])


@pytest.mark.parametrize(
    ("version", "quirk"),
    [("v2.1", "singleton_lists"), ("v3.0", "singleton_lists"), ("v3.0", "float32_epoch")],
)
def test_one_read_per_file_gives_the_readers_episodes(
    tmp_path: Path, version: str, quirk: str, monkeypatch: pytest.MonkeyPatch
):
    root = tmp_path / "root"
    make_cohort(
        root,
        "main",
        episodes=9,
        resolution=(32, 18),
        codec="libx264",
        episode_frames=(30, 50),
        gap_share=0.6,
        seed=5,
        version=version,
        quirks=(quirk,),
        progress=False,
    )
    make_splits(root, "main").save(root / "splits" / "main.json")
    ds = _ds(root, normalize=False, cache=False)
    refs, files = {}, set()
    for key in ds.keys:
        leaf, idx = parse_episode_key(key)
        reader = LeafReader(root / leaf, root=root, cohort="main")
        refs[key] = reader.read_episode(idx)
        files.add(str(reader.meta(idx).data_file))
    reads: list[object] = []
    real = pq.ParquetFile.read

    def counting(self: pq.ParquetFile, *a: object, **k: object):  # type: ignore[no-untyped-def]
        reads.append(k.get("columns"))
        return real(self, *a, **k)  # type: ignore[arg-type]

    def no_fallback(idx: int) -> None:
        raise AssertionError(f"episode {idx} fell back to read_episode")

    monkeypatch.setattr(pq.ParquetFile, "read", counting)
    n_repairs = n_gaps = 0
    for key, ref in refs.items():
        leaf, idx = parse_episode_key(key)
        monkeypatch.setattr(ds._reader(leaf), "read_episode", no_fallback)
        got = ds._read_episode(leaf, idx)
        assert got.key == ref.key and got.task == ref.task and got.tools == ref.tools
        np.testing.assert_array_equal(got.timestamp_s, ref.timestamp_s)
        np.testing.assert_array_equal(got.frame_index, ref.frame_index)
        np.testing.assert_array_equal(got.intervals.interval_id, ref.intervals.interval_id)
        for arm in ref.arms:
            for f in ("position_m", "quat_xyzw", "jaw_rad", "valid"):
                np.testing.assert_array_equal(getattr(got.arms[arm], f), getattr(ref.arms[arm], f))
        assert [(r.kind, r.detail) for r in got.repairs] == [
            (r.kind, r.detail) for r in ref.repairs
        ]
        assert got.flags == ref.flags
        n_repairs += len(ref.repairs)
        n_gaps += int(ref.intervals.interval_id[-1])
    assert n_repairs > 0  # the quirk's repairs went through the same code
    assert n_gaps > 0 or quirk == "float32_epoch"  # that clock hides the gaps
    assert len(reads) == len(files)  # one read per parquet file, not one per episode
    if version == "v3.0":
        assert len(files) < len(refs)
        # a file larger than the bound is read per episode (its row groups), as the reader does
        monkeypatch.setattr(core, "_FILE_ROWS_UNCACHED", 0)
        big = _ds(root, normalize=False, cache=False)
        calls: list[int] = []
        real_read = LeafReader.read_episode

        def spy(self: LeafReader, i: int):  # type: ignore[no-untyped-def]
            calls.append(i)
            return real_read(self, i)

        monkeypatch.setattr(LeafReader, "read_episode", spy)
        key = big.keys[0]
        leaf, idx = parse_episode_key(key)
        got = big._read_episode(leaf, idx)
        assert calls == [idx]
        np.testing.assert_array_equal(got.timestamp_s, refs[key].timestamp_s)


def _align_loop(quat, valid, ids, anchor):  # type: ignore[no-untyped-def]
    """The interval-by-interval reference: anchor the first valid frame, then continuity."""
    out = quat.copy()
    for a in range(2):
        ref = np.array([0.0, 0.0, 0.0, 1.0]) if anchor is None else anchor[a]
        for s, e in find_runs(ids).tolist():
            idx = s + np.flatnonzero(valid[a, s:e])
            if idx.size:
                sub = out[a, idx]
                sub = -sub if float(sub[0] @ ref) < 0 else sub
                out[a, idx] = align_hemisphere(sub)
    return out


@pytest.mark.parametrize("seed", range(5))
def test_vectorised_sign_alignment_equals_the_interval_loop(seed: int):
    rng = np.random.default_rng(seed)
    t = 200
    q = rng.normal(size=(2, t, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    valid = rng.random((2, t)) > 0.2
    valid[1, 50:90] = False  # an interval with no valid frame of arm 2
    ids = np.cumsum(rng.random(t) < 0.05).astype(np.int64)
    for anchor in (None, np.linalg.qr(rng.normal(size=(4, 4)))[0][:2]):
        got = core._align_quats(q, valid, ids, anchor)
        np.testing.assert_array_equal(got, _align_loop(q, valid, ids, anchor))
        np.testing.assert_array_equal(got[~valid], q[~valid])  # invalid frames untouched
