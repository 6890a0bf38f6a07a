"""OpenHKinematics with offsets, retained intervals (openh_kin.sync) and landmark stores."""

from __future__ import annotations

import multiprocessing as mp
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import openh_kin.sync as sync
from openh_kin.cohorts import parse_episode_key
from openh_kin.dataset import OpenHKinematics
from openh_kin.errors import FormatError
from openh_kin.io.lerobot import LeafReader
from openh_kin.io.stores import LandmarkStoreWriter
from openh_kin.splits import load_splits
from openh_kin.sync import OffsetRecord, write_offsets, write_retained
from openh_kin.synth import GroundTruth, load_manifest, manifest_path


def _ds(root: Path, split: str = "all", **kw: object) -> OpenHKinematics:
    kw.setdefault("stats_cache", False)
    kw.setdefault("progress", False)
    return OpenHKinematics(root, "main", 1, split, **kw)  # type: ignore[arg-type]


def _true_offsets(root: Path) -> dict[str, int]:
    return load_manifest(manifest_path(root, "main")).offsets()


def _record(k: float, status: str = "estimated") -> OffsetRecord:
    return OffsetRecord(
        offset_frames=round(k),
        offset_subframe=float(k),
        offset_s=float(k) / 30.0,
        status=status,
        reason="test",
        cv_error_at_offset=None,
        cv_error_at_zero=None,
        frames_used=0,
        curve_offsets=(),
        curve_cv_error=(),
    )


def _write_offsets(root: Path, path: Path, rejected: Iterable[str] = ()) -> Path:
    bad = set(rejected)
    recs = {
        k: _record(v, "rejected" if k in bad else "estimated")
        for k, v in _true_offsets(root).items()
    }
    return write_offsets(path, recs)


def _lengths(root: Path) -> dict[str, int]:
    out = {}
    for key in load_splits(root / "splits" / "main.json").episodes:
        leaf, idx = parse_episode_key(key)
        out[key] = LeafReader(root / leaf, root=root).meta(idx).length
    return out


def _store_arrays(key: str, t: int, shift: float = 0.0) -> dict[str, np.ndarray]:
    """Arrays whose values encode the video-frame row ``t`` (so pairing can be checked)."""
    rows = np.arange(t, dtype=np.float64)
    lm = np.empty((t, 2, 6, 2), np.float32)
    for a in range(2):
        for k in range(6):
            lm[:, a, k, 0] = 0.01 + rows / 1000.0 + 0.02 * k + 0.2 * a
            lm[:, a, k, 1] = 0.5 + 0.01 * k
    avail = np.ones((t, 2, 6), bool)
    avail[::7, 1, :] = False  # arm 2 loses its instrument every 7th frame
    lm[~avail] = np.nan
    mask = (rows[:, None, None] / 100.0 + np.arange(46) / 10.0 + np.array([0, 1])[:, None]).astype(
        np.float32
    ) + np.float32(shift)
    mask[::5] = np.nan
    depth = np.broadcast_to(np.sin(rows)[:, None, None] + np.arange(41), (t, 2, 41)).astype(
        np.float32
    )
    return {
        "landmarks": lm,
        "available": avail,
        "mask_desc": mask,
        "depth_desc": depth.copy(),
        "score": np.ones((t, 2), np.float32),
        "n_instances": np.full(t, 2, np.uint8),
    }


def _write_store(
    root: Path, path: Path, *, skip: Iterable[str] = (), shift: dict[str, float] | None = None
) -> Path:
    skipped = set(skip)
    with LandmarkStoreWriter(path, parameters={"t": 1}, inputs={}, segmenter="test") as w:
        for key, t in _lengths(root).items():
            if key not in skipped:
                w.add_episode(key, _store_arrays(key, t, (shift or {}).get(key, 0.0)))
    return path


@pytest.fixture(scope="module")
def paired(synth_main: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("paired")
    return {
        "offsets": _write_offsets(synth_main, d / "offsets.json"),
        "store": _write_store(synth_main, d / "landmarks.h5"),
    }


# ------------------------------------------------------------------ offsets
def test_true_offsets_pair_frames_with_the_states_they_show(synth_main: Path, paired):
    ds = _ds(synth_main, offsets=paired["offsets"], normalize=False)
    true = _true_offsets(synth_main)
    assert any(v != 0 for v in true.values())
    checked = 0
    for i in range(len(ds)):
        s = ds[i]
        leaf, idx = parse_episode_key(s["key"])
        gt = GroundTruth(synth_main / leaf / "synth" / "ground_truth.h5").episode(idx)
        vf = s["video_frame"].numpy()
        assert s["offset_frames"] == true[s["key"]] and s["offset_status"] == "estimated"
        # the generator's own record of the state each video frame shows
        want = gt.video_state[vf]  # (N, A, 8)
        np.testing.assert_allclose(
            s["position_m"].numpy(), np.moveaxis(want[..., :3], 0, 1), atol=2e-7
        )
        np.testing.assert_allclose(s["jaw_rad"].numpy(), want[..., 7].T, atol=2e-7)
        checked += vf.size
        # frames whose partner lies outside the episode are dropped
        ep = LeafReader(synth_main / leaf, root=synth_main).read_episode(idx)
        assert vf.size <= ep.n_frames - abs(true[s["key"]])
    assert checked > 400


def test_offsets_are_applied_exactly_once(synth_main: Path, paired, monkeypatch):
    calls: Counter[str] = Counter()
    real = sync.apply_offsets

    def counting(episode, offset_frames, *, retained=None):  # type: ignore[no-untyped-def]
        calls[episode.key] += 1
        return real(episode, offset_frames, retained=retained)

    monkeypatch.setattr(sync, "apply_offsets", counting)
    ds = _ds(synth_main, "test", offsets=paired["offsets"])
    fitted = set(ds.splits.keys(1, "train"))
    assert set(calls) == fitted and set(calls.values()) == {1}  # the statistics' one pass
    calls.clear()
    for i in range(len(ds)):
        s = ds[i]
        leaf, idx = parse_episode_key(s["key"])
        ep = LeafReader(synth_main / leaf, root=synth_main).read_episode(idx)
        once = real(ep, s["offset_frames"])
        twice = real(once.episode, s["offset_frames"])
        np.testing.assert_array_equal(s["video_frame"].numpy(), once.rows)
        np.testing.assert_allclose(s["position_m"].numpy(), once.episode.position_m, atol=1e-7)
        if s["offset_frames"] != 0 and twice.rows.size:
            assert twice.rows.size != once.rows.size or not np.allclose(
                twice.episode.position_m, once.episode.position_m
            )
    assert set(calls.values()) == {1} and len(calls) == len(ds)


def test_windows_with_offsets_never_cross_gaps(synth_main: Path, paired):
    ds = _ds(synth_main, offsets=paired["offsets"], window_s=0.3, stride_s=0.1, normalize=False)
    whole = {}
    full = _ds(synth_main, offsets=paired["offsets"], normalize=False)
    for i in range(len(full)):
        whole[full[i]["key"]] = full[i]
    for i in range(len(ds)):
        s = ds[i]
        assert torch.all(s["interval_id"] == 0) and torch.all(s["pair_mask"])
        ref = whole[s["key"]]
        w0 = s["window_start"]
        ids = ref["interval_id"][w0 : w0 + 9]
        assert torch.all(ids == ids[0])  # inside one interval of the paired episode
        torch.testing.assert_close(s["position_m"], ref["position_m"][:, w0 : w0 + 9])


def test_rejected_and_missing_offsets_keep_the_released_pairing(synth_main: Path, tmp_path):
    keys = sorted(_true_offsets(synth_main))
    off = _write_offsets(synth_main, tmp_path / "o.json", rejected=keys[:2])
    ds = _ds(synth_main, offsets=off, normalize=False)
    by_key = {ds[i]["key"]: ds[i] for i in range(len(ds))}
    for k in keys[:2]:
        assert by_key[k]["offset_status"] == "rejected" and by_key[k]["offset_frames"] == 0.0
    plain = {k: v for k, v in _true_offsets(synth_main).items() if k != keys[3]}
    ds2 = _ds(synth_main, offsets=plain, normalize=False)
    assert {ds2[i]["offset_status"] for i in range(len(ds2))} == {"given", "missing"}
    with pytest.raises(FormatError, match="no offset for"):
        _ds(synth_main, offsets=plain, strict=True)


def test_fractional_offsets_interpolate(synth_main: Path):
    keys = sorted(_true_offsets(synth_main))
    ds = _ds(synth_main, offsets={k: 0.5 for k in keys}, normalize=False)
    s = ds[0]
    leaf, idx = parse_episode_key(s["key"])
    ep = LeafReader(synth_main / leaf, root=synth_main).read_episode(idx)
    vf = s["video_frame"].numpy()
    ok = np.isin(vf + 1, np.flatnonzero(ep.intervals.interval_id == ep.intervals.interval_id[0]))
    t = vf[ok][:5]
    mid = 0.5 * (ep.position_m[:, t] + ep.position_m[:, t + 1])
    np.testing.assert_allclose(s["position_m"].numpy()[:, : t.size], mid, atol=1e-7)


# ------------------------------------------------------------------ retained intervals
def _retained(root: Path) -> dict[str, tuple[tuple[int, int], ...]]:
    out: dict[str, tuple[tuple[int, int], ...]] = {}
    for i, (key, t) in enumerate(sorted(_lengths(root).items())):
        if i == 0:
            out[key] = ()  # the review dropped the whole episode
        elif i % 2:
            out[key] = ((2, t // 2), (t // 2 + 3, t - 1))
        else:
            out[key] = ((0, t),)
    return out


def test_retained_rows_only_and_excluded_episodes(synth_main: Path, paired, tmp_path: Path):
    ret = _retained(synth_main)
    path = write_retained(
        tmp_path / "retained.json",
        ret,
        offsets={k: float(v) for k, v in _true_offsets(synth_main).items()},
    )
    ds = _ds(synth_main, offsets=paired["offsets"], retained=path, stats_cache=tmp_path / "c")
    dropped = sorted(ret)[0]
    assert dropped not in ds.keys and "retained" in ds.excluded[dropped]
    for i in range(len(ds)):
        s = ds[i]
        vf = s["video_frame"].numpy()
        inside = np.zeros(vf.shape, bool)
        for a, b in ret[s["key"]]:
            inside |= (vf >= a) & (vf < b)
        assert inside.all()
        # a dropped run of frames is a gap: no pair joins frames on either side of it
        jumps = np.flatnonzero(np.diff(vf) != 1)
        assert not s["pair_mask"].numpy()[jumps].any()
    w = _ds(synth_main, offsets=paired["offsets"], retained=path, window_s=0.2)
    for i in range(len(w)):
        assert np.all(np.diff(w[i]["video_frame"].numpy()) == 1)
    assert ds.stats is not None and ds.stats.inputs["retained"] is not None
    plain = _ds(synth_main, offsets=paired["offsets"])
    assert plain.stats is not None and not plain.stats.same_values(ds.stats)


def test_retained_reviewed_at_other_offsets_warns(synth_main: Path, tmp_path: Path):
    ret = _retained(synth_main)
    path = write_retained(
        tmp_path / "r.json",
        ret,
        offsets={k: float(v) for k, v in _true_offsets(synth_main).items()},
    )
    with pytest.warns(UserWarning, match="reviewed at other offsets than the ones applied"):
        _ds(synth_main, retained=path, normalize=False)
    with pytest.raises(FormatError, match=r"reviewed at .* \(strict=True\)"):
        _ds(synth_main, retained=path, normalize=False, strict=True)


# ------------------------------------------------------------------ stores
def test_store_fields_follow_the_paired_video_frames(synth_main: Path, paired):
    ds = _ds(synth_main, offsets=paired["offsets"], stores=[paired["store"]])
    names = ds.feature_names
    assert len(names) == 12 + 6 + 46 + 41
    assert names[0] == "landmark.centroid.x" and names[12] == "available.centroid"
    for i in range(len(ds)):
        s = ds[i]
        n = s["timestamp_s"].shape[0]
        vf = s["video_frame"].numpy()
        assert s["landmarks"].shape == (2, n, 6, 2)
        assert s["landmarks_available"].shape == (2, n, 6)
        assert s["mask_desc"].shape == (2, n, 46) and s["depth_desc"].shape == (2, n, 41)
        assert s["features"].shape == (2, n, 105) and s["features_available"].shape == (2, n, 105)
        # landmark x of arm 0, centroid encodes the video row: 0.01 + row / 1000
        np.testing.assert_allclose(s["landmarks"][0, :, 0, 0].numpy(), 0.01 + vf / 1000, atol=1e-6)
        av = s["landmarks_available"].numpy()
        np.testing.assert_array_equal(av[1], np.repeat((vf % 7 != 0)[:, None], 6, 1))
        assert torch.isnan(s["landmarks"][1][~s["landmarks_available"][1]]).all()
        f = s["features"].numpy()
        fa = s["features_available"].numpy()
        assert np.isfinite(f).all()
        assert np.all(f[~fa] == 0)  # imputed with the training mean
        np.testing.assert_array_equal(f[..., 12:18], av.astype(np.float32))  # bits unscaled


def test_feature_statistics_are_training_only(synth_main: Path, paired):
    ds = _ds(synth_main, "test", offsets=paired["offsets"], stores=[paired["store"]])
    st = ds.stats
    assert st is not None
    train = _ds(
        synth_main, "train", offsets=paired["offsets"], stores=[paired["store"]], normalize=False
    )
    raw = []
    for i in range(len(train)):
        s = train[i]
        lm = s["landmarks"].numpy().astype(np.float64) - 0.5
        n = lm.shape[1]
        raw.append(
            np.concatenate(
                [
                    lm.reshape(2, n, 12),
                    s["landmarks_available"].numpy().astype(np.float64),
                    s["mask_desc"].numpy().astype(np.float64),
                    s["depth_desc"].numpy().astype(np.float64),
                ],
                axis=-1,
            ).reshape(-1, 105)
        )
    x = np.concatenate(raw)
    mean = np.nanmean(x, axis=0)
    std = np.nanstd(x, axis=0)
    std = np.where(std < 1e-9, 1.0, std)
    sel = np.r_[0:12, 18:105]
    # features are float32 (landmarks - 0.5 rounded there): agreement to float32 precision
    np.testing.assert_allclose(st.feature_mean[sel], mean[sel], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(st.feature_std[sel], std[sel], rtol=1e-6)
    assert np.all(st.feature_std[12:18] == 1) and np.all(st.feature_mean[12:18] == 0)
    s = ds[0]
    ok = s["features_available"].numpy()
    f = s["features"].numpy().astype(np.float64)
    lm = s["landmarks"].numpy().astype(np.float64) - 0.5
    n = lm.shape[1]
    want = (lm.reshape(2, n, 12) - st.feature_mean[:12]) / st.feature_std[:12]
    np.testing.assert_allclose(f[..., :12][ok[..., :12]], want[ok[..., :12]], atol=1e-5)
    back = ds.denormalize(s)["features_raw"]
    np.testing.assert_allclose(
        back[..., :12].numpy()[ok[..., :12]], lm.reshape(2, n, 12)[ok[..., :12]], atol=1e-6
    )


def test_store_leakage_and_cache_key(synth_main: Path, tmp_path: Path, paired):
    s = load_splits(synth_main / "splits" / "main.json")
    shifted = _write_store(
        synth_main,
        tmp_path / "shifted.h5",
        shift={k: 3.0 for k in (*s.keys(1, "val"), *s.keys(1, "test"))},
    )
    a = _ds(synth_main, stores=[paired["store"]], split="train").stats
    b = _ds(synth_main, stores=[shifted], split="train").stats
    assert a is not None and b is not None and a.same_values(b)
    assert a.inputs["stores"] != b.inputs["stores"]  # another store, another cache entry
    train_shift = _write_store(
        synth_main, tmp_path / "train_shift.h5", shift={s.keys(1, "train")[0]: 3.0}
    )
    c = _ds(synth_main, stores=[train_shift], split="train").stats
    assert c is not None and not c.same_values(a)
    cache = tmp_path / "cache"
    _ds(synth_main, stores=[paired["store"]], stats_cache=cache)
    _ds(synth_main, stores=[shifted], stats_cache=cache)
    assert len(list(cache.glob("*.json"))) == 2


def test_episodes_missing_from_a_store(synth_main: Path, tmp_path: Path):
    keys = sorted(_lengths(synth_main))
    partial = _write_store(synth_main, tmp_path / "partial.h5", skip=keys[:1])
    with pytest.warns(UserWarning, match="missing from the stores"):
        ds = _ds(synth_main, stores=[partial])
    assert ds.store_missing == {"landmarks": 1}
    s = ds[ds.keys.index(keys[0])]
    assert not s["landmarks_available"].any() and torch.isnan(s["mask_desc"]).all()
    assert not s["features_available"][..., :12].any()
    with pytest.raises(FormatError, match="has no complete episode"):
        _ds(synth_main, stores=[partial], strict=True)


def test_store_of_another_leaf_copy_is_refused(synth_main: Path, tmp_path: Path):
    key = sorted(_lengths(synth_main))[0]
    bad = tmp_path / "bad.h5"
    with LandmarkStoreWriter(bad, parameters={}, inputs={}, segmenter="test") as w:
        for k, t in _lengths(synth_main).items():
            w.add_episode(k, _store_arrays(k, t + (1 if k == key else 0)))
    ds = _ds(synth_main, stores=[bad], normalize=False)
    with pytest.raises(FormatError, match=r"has \d+ frames, the leaf \d+"):
        ds[ds.keys.index(key)]


@pytest.mark.parametrize("ctx", ["fork", pytest.param("spawn", marks=pytest.mark.slow)])
def test_stores_with_fork_and_spawn_workers(synth_main: Path, paired, ctx: str):
    ds = _ds(synth_main, "test", offsets=paired["offsets"], stores=[paired["store"]])
    ref = ds.collate([ds[i] for i in range(len(ds))])  # the parent has read the store
    loader = DataLoader(
        ds,
        batch_size=2,
        sampler=ds.sampler(shuffle=False),
        collate_fn=ds.collate,
        num_workers=2,
        multiprocessing_context=mp.get_context(ctx),
    )
    seen = []
    for b in loader:  # batch k is read by worker k % 2
        for j, key in enumerate(b["key"]):
            seen.append(key)
            r = ref["key"].index(key)
            n = int(b["length"][j])
            for name in ("features", "landmarks_available", "position_m"):
                got, want = b[name][j][:, :n], ref[name][r][:, :n]
                assert torch.equal(torch.nan_to_num(got), torch.nan_to_num(want)), name
    assert sorted(seen) == sorted(ref["key"])
