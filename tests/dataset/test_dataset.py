"""OpenHKinematics: construction, sample schema, windows, normalisation, leakage, caching."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch
from factories import rewrite_parquet
from scipy.spatial.transform import Rotation

from openh_kin.cohorts import parse_episode_key
from openh_kin.dataset import NormStats, OpenHKinematics, quat_loss
from openh_kin.errors import ArgumentError, DatasetNotFoundError, SplitError
from openh_kin.io.lerobot import LeafReader
from openh_kin.metrics import calibration_masks, jaw_threshold_from_training
from openh_kin.splits import load_splits


def _ds(root: Path, split: str = "train", fold: int = 1, **kw: object) -> OpenHKinematics:
    kw.setdefault("stats_cache", False)
    kw.setdefault("progress", False)
    return OpenHKinematics(root, "main", fold, split, **kw)  # type: ignore[arg-type]


def _episode(root: Path, key: str):  # type: ignore[no-untyped-def]
    leaf, idx = parse_episode_key(key)
    return LeafReader(root / leaf, root=root).read_episode(idx)


# ------------------------------------------------------------------ construction
def test_root_from_environment_and_its_error(synth_main: Path, monkeypatch: pytest.MonkeyPatch):
    with pytest.raises(DatasetNotFoundError, match="OPENH_ROOT"):
        OpenHKinematics(cohort="main", fold=1, split="train", stats_cache=False)
    monkeypatch.setenv("OPENH_ROOT", str(synth_main))
    ds = OpenHKinematics(cohort="main", fold=1, split="train", stats_cache=False, progress=False)
    assert ds.root == synth_main
    monkeypatch.setenv("OPENH_ROOT", str(synth_main / "nope"))
    with pytest.raises(DatasetNotFoundError, match=r"nope.*OPENH_ROOT"):
        OpenHKinematics(cohort="main", fold=1, split="train", stats_cache=False)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"split": "training"}, "split='training' is not one of"),
        ({"fold": 4}, "fold=4 is not a fold of 'main': folds are 1..3"),
        ({"fold": "1"}, "fold='1' must be an integer"),
        ({"window_s": -1.0}, "window_s=-1.0 must be a positive"),
        ({"stride_s": 0.5}, "stride_s=0.5 needs window_s"),
        ({"dtype": torch.int64}, "floating torch dtype"),
    ],
)
def test_bad_arguments_name_the_value(synth_main: Path, kw: dict, match: str):
    args = {"split": "train", "fold": 1, **kw}
    split, fold = args.pop("split"), args.pop("fold")
    with pytest.raises(ArgumentError, match=match):
        OpenHKinematics(synth_main, "main", fold, split, stats_cache=False, **args)


def test_splits_default_file_is_used_and_verified(synth_copy: Path):
    ds = _ds(synth_copy)
    s = load_splits(synth_copy / "splits" / "main.json")
    assert ds.keys == s.keys(1, "train")
    assert ds.splits_checksum == s.checksum
    p = synth_copy / "splits" / "main.json"
    obj = json.loads(p.read_text())
    first = sorted(obj["episodes"])[0]
    obj["episodes"][first]["fold"] = 3 if obj["episodes"][first]["fold"] != 3 else 2
    p.write_text(json.dumps(obj))
    with pytest.raises(SplitError, match="fails its checksum"):
        _ds(synth_copy)


def test_splits_made_on_the_fly_warn_with_the_command(synth_copy: Path):
    (synth_copy / "splits" / "main.json").unlink()
    with pytest.warns(UserWarning, match=r"openh-split make --root .* --cohort main --seed 0"):
        ds = _ds(synth_copy)
    assert ds.keys == load_splits_like(synth_copy)


def load_splits_like(root: Path) -> tuple[str, ...]:
    from openh_kin.splits import make_splits

    return make_splits(root, "main").keys(1, "train")


def test_splits_of_another_cohort_are_refused(synth_main: Path, tmp_path: Path):
    obj = json.loads((synth_main / "splits" / "main.json").read_text())
    s = load_splits(synth_main / "splits" / "main.json")
    from dataclasses import replace

    other = replace(s, cohort="cao", path=None, checksum="")
    with pytest.raises(SplitError, match="of cohort 'cao', not 'main'"):
        _ds(synth_main, splits=other)
    assert obj["cohort"] == "main"


def test_every_split_partitions_the_episodes(synth_main: Path):
    s = load_splits(synth_main / "splits" / "main.json")
    parts = {sp: set(_ds(synth_main, sp, normalize=False).keys) for sp in ("train", "val", "test")}
    assert not parts["train"] & parts["val"]
    assert not parts["train"] & parts["test"]
    assert not parts["val"] & parts["test"]
    assert parts["train"] | parts["val"] | parts["test"] == set(s.episodes)
    tv = set(_ds(synth_main, "trainval", normalize=False).keys)
    assert tv == parts["train"] | parts["val"]
    assert set(_ds(synth_main, "all", normalize=False).keys) == set(s.episodes)
    # groups never straddle partitions
    g = {sp: {s.group_of(k) for k in v} for sp, v in parts.items()}
    assert (
        not (g["train"] & g["test"]) and not (g["val"] & g["test"]) and not (g["train"] & g["val"])
    )


# ------------------------------------------------------------------ samples
def test_sample_schema_and_values_equal_the_leaf(synth_main: Path):
    ds = _ds(synth_main, "test")
    assert len(ds) == len(ds.keys) > 0
    for i in range(len(ds)):
        s = ds[i]
        ep = _episode(synth_main, s["key"])
        t = ep.n_frames
        assert s["timestamp_s"].dtype == torch.float64 and s["timestamp_s"].shape == (t,)
        np.testing.assert_array_equal(s["timestamp_s"].numpy(), ep.timestamp_s)
        assert s["position_m"].shape == (2, t, 3) and s["position_m"].dtype == torch.float32
        np.testing.assert_allclose(s["position_m"].numpy(), ep.position_m, rtol=0, atol=1e-7)
        np.testing.assert_allclose(s["jaw_rad"].numpy(), ep.jaw_rad, atol=1e-7)
        assert s["quat_xyzw"].shape == (2, t, 4)
        # same rotations (sign-invariant)
        dots = np.abs(np.sum(s["quat_xyzw"].numpy().astype(np.float64) * ep.quat_xyzw, axis=-1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-6)
        np.testing.assert_array_equal(s["state_valid"].numpy(), ep.valid)
        np.testing.assert_array_equal(s["interval_id"].numpy(), ep.intervals.interval_id)
        np.testing.assert_array_equal(s["pair_mask"].numpy(), ep.intervals.pair_mask)
        c, sc = calibration_masks(ep.timestamp_s)
        np.testing.assert_array_equal(s["calibration_mask"].numpy(), c)
        np.testing.assert_array_equal(s["scoring_mask"].numpy(), sc)
        assert s["calibration_mask"].numpy().sum() == np.sum(ep.timestamp_s < 1.0)
        np.testing.assert_array_equal(s["video_frame"].numpy(), np.arange(t))
        leaf, idx = parse_episode_key(s["key"])
        asg = ds.splits.episodes[s["key"]]
        assert (s["leaf"], s["episode_index"], s["stratum"], s["group"]) == (
            leaf,
            idx,
            asg.stratum,
            asg.group,
        )
        assert (s["cohort"], s["fold"], s["split"], s["fps"]) == ("main", 1, "test", 30.0)
        assert (s["offset_frames"], s["offset_status"]) == (0.0, "released")
        # normalised fields
        st = ds.stats
        assert st is not None
        center = ep.position_m.mean(axis=1)
        np.testing.assert_allclose(
            s["position_norm"].numpy(),
            (ep.position_m - center[:, None]) / st.position_std_m,
            atol=1e-4,
        )
        np.testing.assert_allclose(
            s["jaw_norm"].numpy(), (ep.jaw_rad - st.jaw_mean_rad) / st.jaw_std_rad, atol=1e-5
        )


def test_synthetic_cohort_has_gaps(synth_main: Path):
    ds = _ds(synth_main, "all", normalize=False)
    gaps = sum(int(ds[i]["interval_id"].max()) for i in range(len(ds)))
    assert gaps >= 3  # the window and alignment tests below see real recording gaps


def test_quaternions_aligned_to_anchor_and_continuous_within_intervals(synth_main: Path):
    ds = _ds(synth_main, "all")
    st = ds.stats
    assert st is not None
    checked = 0
    for i in range(len(ds)):
        s = ds[i]
        q = s["quat_xyzw"].numpy().astype(np.float64)
        ids = s["interval_id"].numpy()
        v = s["state_valid"].numpy()
        for a in range(2):
            for k in np.unique(ids):
                idx = np.flatnonzero((ids == k) & v[a])
                assert np.dot(q[a, idx[0]], st.q_anchor_xyzw[a]) >= 0
                d = np.sum(q[a, idx[1:]] * q[a, idx[:-1]], axis=-1)
                assert np.all(d >= 0)
                checked += 1
    assert checked > 2 * len(ds)


def test_windows_never_cross_gaps_or_episodes(synth_main: Path):
    w_s, st_s = 0.4, 0.2
    ds = _ds(synth_main, "all", window_s=w_s, stride_s=st_s, normalize=False)
    whole = _ds(synth_main, "all", normalize=False)
    w, step = round(w_s * 30), round(st_s * 30)
    expected = 0
    for i in range(len(whole)):
        ids = whole[i]["interval_id"].numpy()
        for k in np.unique(ids):
            n = int(np.sum(ids == k))
            expected += 0 if n < w else (n - w) // step + 1
    assert len(ds) == expected > len(whole)
    assert set(ds.lengths.tolist()) == {w}
    for i in range(len(ds)):
        s = ds[i]
        assert s["timestamp_s"].shape == (w,)
        assert torch.all(s["interval_id"] == 0)  # one interval: no gap inside
        assert torch.all(s["pair_mask"])
        vf = s["video_frame"].numpy()
        np.testing.assert_array_equal(np.diff(vf), 1)  # consecutive frames of one episode
        ep = _episode(synth_main, s["key"])
        np.testing.assert_allclose(
            s["position_m"].numpy(), ep.position_m[:, vf], atol=1e-7
        )  # of its own episode
        assert s["window_start"] == vf[0]
        np.testing.assert_array_equal(ep.intervals.interval_id[vf], ep.intervals.interval_id[vf[0]])
        c, _ = calibration_masks(ep.timestamp_s)
        np.testing.assert_array_equal(s["calibration_mask"].numpy(), c[vf])


def test_transform_sees_every_sample(synth_main: Path):
    seen = []

    def tf(s: dict) -> dict:
        seen.append(s["key"])
        s["extra"] = torch.ones(3)
        return s

    ds = _ds(synth_main, "test", normalize=False, transform=tf)
    out = [ds[i] for i in range(len(ds))]
    assert seen == list(ds.keys) and all("extra" in s for s in out)
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_in_memory_gives_the_same_samples(synth_main: Path):
    a = _ds(synth_main, "test")
    b = _ds(synth_main, "test", in_memory=True, stats=a.stats)
    assert b.cache_mode == "preload" and len(b._cache) == len(b.keys)
    for i in range(len(a)):
        for k, v in a[i].items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(v, b[i][k]), k
            else:
                assert v == b[i][k]


def test_with_frames_decodes_the_paired_video_frames(synth_main: Path):
    ds = _ds(synth_main, "test", normalize=False, with_frames=True, window_s=0.3, stride_s=0.5)
    s = ds[1]
    leaf, idx = parse_episode_key(s["key"])
    with LeafReader(synth_main / leaf, root=synth_main).open_video(idx) as v:
        ref = v.read(s["video_frame"].numpy())
    assert s["frames"].dtype == torch.uint8 and s["frames"].shape == (9, 36, 64, 3)
    np.testing.assert_array_equal(s["frames"].numpy(), ref)
    plain = _ds(synth_main, "test", normalize=False)
    assert "frames" not in plain[0]


def test_samples_do_not_alias_cached_episodes(synth_main: Path):
    ds = _ds(synth_main, "test")
    s = ds[0]
    s["position_m"] += 1.0
    s["timestamp_s"] += 1.0
    again = ds[0]
    assert not torch.equal(s["position_m"], again["position_m"])
    assert again["timestamp_s"][0] == 0.0


def test_trajectory_is_the_float64_reference_of_a_sample(synth_main: Path):
    ds = _ds(synth_main, "test", window_s=0.5)
    tr = ds.trajectory(2)
    s = ds[2]
    assert tr.key == s["key"] and tr.n_frames == s["timestamp_s"].shape[0]
    np.testing.assert_allclose(tr.position_m, s["position_m"].numpy(), atol=1e-7)
    np.testing.assert_allclose(tr.quat_xyzw, s["quat_xyzw"].numpy(), atol=1e-7)
    np.testing.assert_array_equal(tr.interval_id, s["interval_id"].numpy())


# ------------------------------------------------------------------ normalisation
def _oracle(root: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Training statistics computed directly from LeafReader episodes (no dataset code)."""
    cen, jaws, dp, dj, qs, dq = [], [], [], [], [[], []], [[], []]
    for key in keys:
        ep = _episode(root, key)
        p, q, j, pm = ep.position_m, ep.quat_xyzw, ep.jaw_rad, ep.intervals.pair_mask
        for a in range(2):
            cen.append(p[a] - p[a].mean(axis=0))
            jaws.append(j[a])
            dp.append(np.diff(p[a], axis=0)[pm])
            dj.append(np.diff(j[a])[pm])
            qs[a].append(q[a])
            d = np.sum(q[a][1:][pm] * q[a][:-1][pm], axis=-1)
            dq[a].append(4 * (1 - d**2))
    c = np.concatenate(cen)
    std = np.sqrt(np.mean(c**2, axis=0))
    jall = np.concatenate(jaws)
    dpa = np.concatenate(dp)
    anchors, sq2 = [], []
    for a in range(2):
        qa = np.concatenate(qs[a])
        m = Rotation.from_quat(qa).mean().as_quat()  # scipy: scalar-last, Markley's mean
        m = m if m[3] >= 0 else -m
        anchors.append(m)
        sq2.append(np.mean(4 * (1 - (qa @ m) ** 2)))
    return {
        "position_std_m": std,
        "jaw_mean_rad": np.mean(jall),
        "jaw_std_rad": np.std(jall),
        "increment_rms_position": np.sqrt(np.mean(dpa**2, axis=0)) / std,
        "increment_rms_jaw": np.sqrt(np.mean(np.concatenate(dj) ** 2)) / np.std(jall),
        "displacement_rms_m": np.sqrt(np.mean(np.sum(dpa**2, axis=1))),
        "q_anchor_xyzw": np.array(anchors),
        "s_q2": np.array(sq2),
        "s_dq2": np.array([np.mean(np.concatenate(dq[a])) for a in range(2)]),
        "jaw_range_rad": np.array([jall.min(), jall.max()]),
        "jaw_threshold_rad": jaw_threshold_from_training(jall),
    }


def test_stats_match_an_independent_oracle(synth_main: Path):
    ds = _ds(synth_main, "test")
    st = ds.stats
    assert st is not None and st.fit_split == "train" and st.fold == 1
    train = load_splits(synth_main / "splits" / "main.json").keys(1, "train")
    ref = _oracle(synth_main, train)
    for name, want in ref.items():
        # scipy renormalises the float32-stored quaternions (norms off 1 by ~1e-7)
        tol = 1e-6 if name in ("q_anchor_xyzw", "s_q2") else 1e-9
        np.testing.assert_allclose(getattr(st, name), want, rtol=tol, atol=1e-12, err_msg=name)
    assert st.n_episodes == len(train)
    # q_anchor minimises the mean quaternion loss: any perturbation increases it
    q = np.concatenate([_episode(synth_main, k).quat_xyzw[0] for k in train])
    base = quat_loss(q, st.q_anchor_xyzw[0]).mean()
    rng = np.random.default_rng(0)
    for _ in range(20):
        other = st.q_anchor_xyzw[0] + 0.05 * rng.normal(size=4)
        assert quat_loss(q, other / np.linalg.norm(other)).mean() >= base - 1e-12


def test_trainval_fits_on_train_and_val(synth_main: Path):
    tv = _ds(synth_main, "trainval")
    assert tv.stats is not None and tv.stats.fit_split == "trainval"
    keys = load_splits(synth_main / "splits" / "main.json").keys(1, "trainval")
    ref = _oracle(synth_main, keys)
    np.testing.assert_allclose(tv.stats.position_std_m, ref["position_std_m"], rtol=1e-9)
    test_on_trainval = _ds(synth_main, "test", fit_split="trainval")
    assert test_on_trainval.stats is not None
    assert test_on_trainval.stats.same_values(tv.stats)
    assert not _ds(synth_main, "test").stats.same_values(tv.stats)  # type: ignore[union-attr]


def _shift_states(root: Path, key: str, delta: float) -> None:
    """Rewrite one episode's parquet with every state value shifted by ``delta``."""
    leaf, idx = parse_episode_key(key)
    meta = LeafReader(root / leaf, root=root).meta(idx)

    def fn(tbl: pa.Table) -> pa.Table:
        col = tbl.column("observation.state")
        vals = np.asarray(col.to_pylist(), dtype=np.float32) + np.float32(delta)
        new = pa.array(vals.tolist(), type=col.type)
        return tbl.set_column(tbl.column_names.index("observation.state"), "observation.state", new)

    rewrite_parquet(meta.data_file, fn)


def test_leakage_perturbing_val_and_test_leaves_stats_unchanged(synth_copy: Path, synth_main: Path):
    s = load_splits(synth_copy / "splits" / "main.json")
    before = _ds(synth_copy).stats
    assert before is not None
    for key in (*s.keys(1, "val"), *s.keys(1, "test")):
        _shift_states(synth_copy, key, 0.25)
    # the perturbed episodes really are read differently ...
    shifted, orig = _ds(synth_copy, "test")[0], _ds(synth_main, "test")[0]
    torch.testing.assert_close(shifted["jaw_rad"], orig["jaw_rad"] + 0.25)
    # ... and the statistics do not see them
    after = _ds(synth_copy).stats
    assert after is not None and after.same_values(before)
    # the control: perturbing one training episode does change them
    _shift_states(synth_copy, s.keys(1, "train")[0], 0.25)
    changed = _ds(synth_copy).stats
    assert changed is not None and not changed.same_values(before)


def test_stats_cache_is_written_reused_and_keyed(synth_main: Path, tmp_path: Path, monkeypatch):
    cache = tmp_path / "cache"
    a = _ds(synth_main, stats_cache=cache)
    files = sorted(cache.glob("main-fold1-train-*.json"))
    assert len(files) == 1
    obj = json.loads(files[0].read_text())
    assert obj["schema"] == "openh_kin.dataset.stats"
    assert obj["inputs"]["splits_checksum"] == a.splits_checksum
    assert obj["inputs"]["fold"] == 1

    def boom(*args: object, **kw: object) -> NormStats:
        raise AssertionError("fitted again instead of reading the cache")

    monkeypatch.setattr(OpenHKinematics, "fit_stats", boom)
    b = _ds(synth_main, stats_cache=cache)
    assert b.stats is not None and a.stats is not None and b.stats.same_values(a.stats)
    monkeypatch.undo()
    _ds(synth_main, stats_cache=cache, fold=2)
    assert len(sorted(cache.glob("main-fold*-train-*.json"))) == 2
    # a damaged cache entry is refitted with a warning
    files[0].write_text("{not json")
    with pytest.warns(UserWarning, match="ignoring the unreadable statistics cache"):
        c = _ds(synth_main, stats_cache=cache)
    assert c.stats is not None and c.stats.same_values(a.stats)


def test_default_cache_lives_under_xdg_cache_home(synth_main: Path, tmp_path: Path):
    OpenHKinematics(synth_main, "main", 1, "train", progress=False)
    assert list((tmp_path / "xdg-cache" / "openh-kin" / "stats").glob("main-fold1-train-*.json"))


def test_denormalize_inverts_normalisation(synth_main: Path):
    ds = _ds(synth_main, "test", dtype=torch.float64)
    s = ds[0]
    phys = ds.denormalize(s, center_m=s["position_center_m"])
    torch.testing.assert_close(phys["position_m"], s["position_m"], rtol=0, atol=1e-12)
    torch.testing.assert_close(phys["jaw_rad"], s["jaw_rad"], rtol=0, atol=1e-12)
    no_center = ds.denormalize(s)["position_m"]
    torch.testing.assert_close(
        no_center + s["position_center_m"][:, None, :], s["position_m"], rtol=0, atol=1e-12
    )
    st = ds.stats
    assert st is not None
    big = ds.denormalize({"jaw_norm": torch.full((2, 3), 100.0)}, clip_jaw=True)["jaw_rad"]
    assert torch.all(big == st.jaw_range_rad[1])
    q = ds.denormalize({"quat_xyzw": torch.tensor([[0.0, 0.0, 0.0, 2.0]])})["quat_xyzw"]
    torch.testing.assert_close(q, torch.tensor([[0.0, 0.0, 0.0, 1.0]]))
    raw = _ds(synth_main, "test", normalize=False)
    with pytest.raises(ArgumentError, match="normalize=True"):
        raw.denormalize(s)
    assert raw.stats is None and "position_norm" not in raw[0]


def test_evaluate_only_cohort_needs_stats_from_its_fit(synth_main: Path):
    from dataclasses import replace

    from openh_kin.cohorts import FitOn

    s = load_splits(synth_main / "splits" / "main.json")
    ev = replace(
        s,
        policy="evaluate_only",
        n_folds=1,
        val_every=None,
        fit_on=FitOn("main", 1, "trainval"),
        episodes={k: replace(a, fold=1, val=()) for k, a in s.episodes.items()},
        path=None,
        checksum="",
    )
    with pytest.raises(SplitError, match=r"evaluate-only.*stats=OpenHKinematics\(cohort='main'"):
        _ds(synth_main, "all", splits=ev)
    train = _ds(synth_main, "trainval")
    ok = _ds(synth_main, "all", splits=ev, stats=train.stats)
    assert ok.stats is train.stats and len(ok) == len(s.episodes)


def test_no_warning_when_everything_is_found(synth_main: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = _ds(synth_main, "val")
        ds[0]
