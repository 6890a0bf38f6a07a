"""OpenHKinematics(cache="disk"): the same samples as the uncached path, rebuilt when stale."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import pickle
from pathlib import Path

import pytest
from test_cache import _ds, _same
from test_pairing import _retained, _write_offsets, _write_store
from torch.utils.data import DataLoader

from openh_kin.cohorts import parse_episode_key
from openh_kin.dataset import CACHE_SCHEMA, ENV_CACHE, default_disk_cache_dir
from openh_kin.dataset._disk import DiskCache
from openh_kin.errors import ArgumentError
from openh_kin.splits import make_splits
from openh_kin.synth import make_cohort


@pytest.fixture(scope="module")
def extras(synth_main: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("disk_extras")
    return {
        "offsets": _write_offsets(synth_main, d / "offsets.json"),
        "store": _write_store(synth_main, d / "landmarks.h5"),
    }


def _all_same(a, b) -> None:  # type: ignore[no-untyped-def]
    assert len(a) == len(b)
    for i in range(len(a)):
        _same(a[i], b[i])


@pytest.mark.parametrize("window_s", [None, 0.4])
def test_disk_cache_gives_the_uncached_samples(synth_main: Path, extras, tmp_path, window_s):
    kw = {
        "offsets": extras["offsets"],
        "retained": _retained(synth_main),
        "stores": [extras["store"]],
        "window_s": window_s,
    }
    off = _ds(synth_main, cache=False, **kw)
    built = _ds(synth_main, cache="disk", cache_dir=tmp_path, stats=off.stats, **kw)
    assert built.disk_cache_built and built.disk_cache_bytes > 0 and built.cache_bytes == 0
    folder = built.disk_cache_path
    assert folder is not None and folder.parent == tmp_path
    index = CACHE_SCHEMA.read_json(folder / "index.json")
    assert index["inputs"]["stores"] and index["inputs"]["offsets"] and index["inputs"]["stats"]
    assert index["parameters"]["episodes"] == len(off.keys)
    _all_same(built, off)
    again = _ds(synth_main, cache="disk", cache_dir=tmp_path, stats=off.stats, **kw)
    assert not again.disk_cache_built and again.disk_cache_path == folder
    _all_same(again, off)
    # the statistics fitted in a new dataset (not given) give the same cache
    fit = _ds(synth_main, cache="disk", cache_dir=tmp_path, **kw)
    assert fit.disk_cache_path == folder and not fit.disk_cache_built


def test_disk_cache_v30_leaves_and_default_folder(tmp_path: Path, monkeypatch):
    root = tmp_path / "root"
    make_cohort(
        root,
        "main",
        episodes=9,
        resolution=(32, 18),
        codec="libx264",
        episode_frames=(30, 50),
        gap_share=0.5,
        seed=7,
        version="v3.0",
        progress=False,
    )
    make_splits(root, "main").save(root / "splits" / "main.json")
    monkeypatch.setenv(ENV_CACHE, str(tmp_path / "env-cache"))
    assert default_disk_cache_dir() == tmp_path / "env-cache"
    off = _ds(root, cache=False)
    ds = _ds(root, cache="disk", stats=off.stats)
    assert ds.disk_cache_path is not None and ds.disk_cache_path.parent == tmp_path / "env-cache"
    _all_same(ds, off)
    monkeypatch.delenv(ENV_CACHE)
    assert default_disk_cache_dir().parts[-2:] == ("openh-kin", "dataset")


def test_a_changed_input_rebuilds(synth_copy: Path, tmp_path: Path):
    cache = tmp_path / "c"
    first = _ds(synth_copy, cache="disk", cache_dir=cache)
    base = _ds(synth_copy, cache=False, normalize=False)
    other = _ds(synth_copy, cache="disk", cache_dir=cache, normalize=False)  # other statistics
    assert other.disk_cache_built and other.disk_cache_path != first.disk_cache_path
    _all_same(other, base)
    # a data file rewritten (same bytes, new mtime) is another input
    key = first.keys[0]
    leaf, idx = parse_episode_key(key)
    data = first._reader(leaf).meta(idx).data_file
    st = data.stat()
    os.utime(data, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    again = _ds(synth_copy, cache="disk", cache_dir=cache, normalize=False)
    assert again.disk_cache_built and again.disk_cache_path != other.disk_cache_path


def test_a_damaged_cache_is_rebuilt_with_a_warning(synth_main: Path, tmp_path: Path):
    off = _ds(synth_main, cache=False)
    ds = _ds(synth_main, cache="disk", cache_dir=tmp_path, stats=off.stats)
    folder = ds.disk_cache_path
    assert folder is not None
    victim = folder / "arm.position_m"
    raw = bytearray(victim.read_bytes())
    raw[5] ^= 0xFF
    victim.write_bytes(bytes(raw))
    with pytest.warns(UserWarning, match="arm.position_m"):
        re = _ds(synth_main, cache="disk", cache_dir=tmp_path, stats=off.stats)
    assert re.disk_cache_built and re.disk_cache_path == folder
    _all_same(re, off)
    (folder / "frame.timestamp_s").write_bytes(b"short")  # truncated
    with pytest.warns(UserWarning, match="frame.timestamp_s"):
        re2 = _ds(synth_main, cache="disk", cache_dir=tmp_path, stats=off.stats)
    _all_same(re2, off)
    idx = folder / "index.json"
    idx.write_text(json.dumps({"schema": "openh_kin.dataset.cache"}))
    with pytest.warns(UserWarning, match="index.json"):
        re3 = _ds(synth_main, cache="disk", cache_dir=tmp_path, stats=off.stats)
    assert re3.disk_cache_built
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left


def test_unwritable_folder_falls_back_to_memory(synth_main: Path, tmp_path: Path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    off = _ds(synth_main, cache=False)
    with pytest.warns(UserWarning, match="cannot write the dataset disk cache"):
        ds = _ds(synth_main, cache="disk", cache_dir=blocker / "sub", stats=off.stats)
    assert ds.cache_mode == "lazy" and ds.disk_cache_path is None and ds.cached
    _all_same(ds, off)
    with pytest.raises(ArgumentError, match="cache_dir"):
        _ds(synth_main, cache=True, cache_dir=tmp_path)


def test_concurrent_builders_share_the_winners_copy(synth_main: Path, tmp_path: Path):
    off = _ds(synth_main, cache=False)
    ds = _ds(synth_main, cache="disk", cache_dir=tmp_path, stats=off.stats)
    folder = ds.disk_cache_path
    assert folder is not None
    index = CACHE_SCHEMA.read_json(folder / "index.json")
    mtime = (folder / "index.json").stat().st_mtime_ns
    # a second builder that finishes after the first renames into an existing folder
    late = DiskCache.build(
        folder,
        (ds._prepare(ds._load(k)) for k in ds.keys),
        inputs=index["inputs"],
        parameters=index["parameters"],
        n_episodes=len(ds.keys),
    )
    assert (folder / "index.json").stat().st_mtime_ns == mtime  # the winner's copy kept
    assert late.folder == folder and late.n_episodes == len(ds.keys)
    assert [p.name for p in tmp_path.iterdir()] == [folder.name]


@pytest.mark.parametrize("ctx", ["fork", pytest.param("spawn", marks=pytest.mark.slow)])
def test_disk_cache_in_workers(synth_main: Path, extras, tmp_path: Path, ctx: str, monkeypatch):
    """Workers map the parent's cache files: they read no leaf and give the uncached samples."""
    off = _ds(synth_main, cache=False, stores=[extras["store"]])
    ds = _ds(
        synth_main, cache="disk", cache_dir=tmp_path, stats=off.stats, stores=[extras["store"]]
    )
    _same(pickle.loads(pickle.dumps(ds))[3], off[3])
    ds._readers.clear()  # a worker that read a leaf would now have to reopen it ...
    monkeypatch.setattr(ds, "root", synth_main / "absent")  # ... and fail: nothing reads
    loader = DataLoader(
        ds, batch_size=None, num_workers=2, multiprocessing_context=mp.get_context(ctx)
    )
    got = {s["key"]: s for s in loader}
    assert sorted(got) == sorted(off.keys)
    for i in range(len(off)):
        r = off[i]
        _same({**r, "index": 0}, {**got[r["key"]], "index": 0})
