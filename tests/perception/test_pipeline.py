"""run_landmarks and merge_stores on a tiny synthetic cohort: accuracy, resume, shards."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from openh_kin.errors import ArgumentError, FormatError, OutputExistsError, VideoError
from openh_kin.io.stores import EPISODE_ARRAYS, LandmarkStore
from openh_kin.perception import DEPTH_DESC_NAMES, run_landmarks
from openh_kin.perception import pipeline as pl
from openh_kin.perception.evaluation import evaluate_store
from openh_kin.perception.pipeline import cohort_episodes, merge_stores, shard_path
from openh_kin.synth import GroundTruth


def test_gt_store_contents_and_accuracy(synth_root: Path, gt_store: Path) -> None:
    eps, hashes = cohort_episodes(synth_root, "main")
    with LandmarkStore(gt_store) as st:
        assert st.keys() == [e.key for e in eps] and len(hashes) == 3
        assert st.segmenter == "gt" and st.attrs["parameters"]["depth"] == "gt"
        for e in eps:
            arr = st.episode(e.key)
            with GroundTruth(e.leaf_dir / "synth" / "ground_truth.h5") as gt:
                t = gt.episode(e.episode_index).n_frames
            assert arr["landmarks"].shape == (t, 2, 6, 2)
            assert set(arr) == set(EPISODE_ARRAYS)
            ok = arr["available"]
            assert np.isfinite(arr["landmarks"][ok]).all() and np.isnan(arr["landmarks"][~ok]).all()
            present = arr["score"] > 0
            assert (np.isfinite(arr["mask_desc"][present]).sum(-1) > 30).all()
            attrs = st.episode_attrs(e.key)
            assert isinstance(attrs["tracking_events"], list)
            assert attrs["frames"] == t
    r = evaluate_store(gt_store, synth_root)
    assert r["assignment"]["pairs"] > 100
    assert r["assignment"]["accuracy"] >= 0.995
    lm = r["landmarks"]
    for k in ("wrist", "left_gripper", "right_gripper"):
        assert lm[k]["median_pct"] < 1.0 and lm[k]["missing"] == 0
    for k in ("centroid", "distal", "entry"):
        assert lm[k]["median_pct"] < 2.0
    # touching and apart frames partition the landmark values; the touching frames agree with
    # an independent count (chessboard distances of the ground-truth masks). The fixture's
    # instruments never come within 2 px, so the split is checked at 30 px
    from scipy.ndimage import distance_transform_cdt

    assert r["touching"]["frames"] == 0
    r30 = evaluate_store(gt_store, synth_root, touch_px=30)
    for k in lm:
        split = r30["touching"]["landmarks"][k], r30["apart"]["landmarks"][k]
        assert split[0]["n"] + split[1]["n"] == lm[k]["n"]
        assert split[0]["missing"] + split[1]["missing"] == lm[k]["missing"]
    touching = frames = 0
    for key in LandmarkStore(gt_store):
        leaf, _, ep = key.rpartition("/")
        with GroundTruth(synth_root / leaf / "synth" / "ground_truth.h5") as gt:
            lab = gt.labels(int(ep.split("_")[1]))
        for f in lab:
            arm1 = (f >= 5) & (f <= 8)
            if ((f >= 1) & (f <= 4)).any() and arm1.any():
                d = distance_transform_cdt(~((f >= 1) & (f <= 4)), metric="chessboard")
                touching += int((d[arm1] <= 30).any())
            frames += 1
    assert 0 < r30["touching"]["frames"] == touching < frames
    assert r30["touching"]["share"] == pytest.approx(touching / frames)


def test_resume_skips_complete_episodes(
    synth_root: Path, gt_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "lm.h5"
    shutil.copy(gt_store, out)

    def boom(*a: object, **k: object) -> None:
        raise AssertionError("a complete episode was processed again")

    monkeypatch.setattr(pl, "process_episode", boom)
    assert run_landmarks(synth_root, "main", out, segmenter="gt", progress=False) == out
    with pytest.raises(OutputExistsError):
        run_landmarks(synth_root, "main", out, segmenter="gt", resume=False, progress=False)
    with pytest.raises(ArgumentError, match="other settings"):
        run_landmarks(synth_root, "main", out, segmenter="gt", depth="none", progress=False)


def test_interrupted_run_keeps_finished_episodes(synth_root: Path, tmp_path: Path) -> None:
    # precomputed masks for every episode; one PNG of the second episode is truncated
    eps, masks = _mask_folder(synth_root, tmp_path)
    bad = masks / eps[1].key / "000005.png"
    good = bad.read_bytes()
    bad.write_bytes(good[:30])
    out = tmp_path / "lm.h5"
    with pytest.raises(FormatError) as info:
        run_landmarks(synth_root, "main", out, segmenter="masks", masks=masks, progress=False)
    msg = str(info.value)
    assert str(bad) in msg and eps[1].key in msg and "\n" not in msg
    with LandmarkStore(out) as st:
        assert st.keys() == [eps[0].key]
        assert st.episode(eps[0].key)["landmarks"].shape[1:] == (2, 6, 2)
    bad.write_bytes(good)  # repaired: the resumed run finishes the cohort
    run_landmarks(synth_root, "main", out, segmenter="masks", masks=masks, progress=False)
    with LandmarkStore(out) as st:
        assert st.keys() == [e.key for e in eps]


def test_shards_and_merge(synth_root: Path, gt_store: Path, tmp_path: Path) -> None:
    out = tmp_path / "lm.h5"
    paths = [
        run_landmarks(synth_root, "main", out, segmenter="gt", shard=(i, 2), progress=False)
        for i in (0, 1)
    ]
    assert paths == [shard_path(out, 0, 2), shard_path(out, 1, 2)]
    assert paths[0].name == "lm.shard-000-of-002.h5"
    with LandmarkStore(paths[0]) as a, LandmarkStore(paths[1]) as b:
        assert len(a) == 2 and len(b) == 1 and not set(a.keys()) & set(b.keys())
    with pytest.raises(FormatError, match=r"shards \[1\] of 2 are missing"):
        merge_stores(paths[:1], tmp_path / "m.h5", progress=False)
    with pytest.raises(FormatError, match="are both shard 0/2"):
        merge_stores([paths[0], paths[0]], tmp_path / "m.h5", progress=False)
    merged = merge_stores(paths, tmp_path / "m.h5", root=synth_root, cohort="main", progress=False)
    with LandmarkStore(merged) as m, LandmarkStore(gt_store) as ref:
        assert m.keys() == ref.keys()
        assert m.attrs["parameters"]["shard"] is None
        for k in ref:
            for name, arr in ref.episode(k).items():
                np.testing.assert_array_equal(m.episode(k)[name], arr)
        assert m.episode_attrs(k)["tracking_events"] == ref.episode_attrs(k)["tracking_events"]
    with pytest.raises(OutputExistsError):
        merge_stores(paths, merged, progress=False)
    with pytest.raises(FormatError, match="not a shard store"):
        merge_stores([gt_store], tmp_path / "m2.h5", progress=False)
    with pytest.raises(ArgumentError, match="shard 2/2"):
        run_landmarks(synth_root, "main", out, segmenter="gt", shard=(2, 2), progress=False)


def test_torchrun_environment_picks_the_shard(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "3")
    p = run_landmarks(synth_root, "main", tmp_path / "lm.h5", segmenter="gt", progress=False)
    assert p == shard_path(tmp_path / "lm.h5", 1, 3)
    with LandmarkStore(p) as st:
        assert len(st) == 1 and st.attrs["parameters"]["shard"] == [1, 3]


def test_classical_run_without_depth(synth_root: Path, tmp_path: Path) -> None:
    out = run_landmarks(
        synth_root, "main", tmp_path / "c.h5", segmenter="classical", depth="none", progress=False
    )
    with LandmarkStore(out) as st:
        d = st.episode(st.keys()[0])["depth_desc"]
        flags = [i for i, n in enumerate(DEPTH_DESC_NAMES) if n.startswith("depth_available_")]
        assert (d[..., flags] == 0).all()
        assert np.isnan(np.delete(d, flags, axis=-1)).all()
    r = evaluate_store(out, synth_root)
    assert r["assignment"]["accuracy"] >= 0.98


def test_side_check_against_kinematics(tmp_path: Path) -> None:
    from openh_kin.synth import make_cohort

    root = tmp_path / "long"
    make_cohort(root, "main", episodes=3, seed=4, episode_frames=(60, 66), gap_share=0.0)
    kw = {"segmenter": "gt", "depth": "none", "progress": False, "check_sides": True}
    good = run_landmarks(root, "main", tmp_path / "a.h5", **kw)  # type: ignore[arg-type]
    flipped = run_landmarks(
        root, "main", tmp_path / "b.h5", sides={"psm1": "left", "psm2": "right"}, **kw
    )  # type: ignore[arg-type]
    with LandmarkStore(good) as a, LandmarkStore(flipped) as b:
        for k in a:
            va, vb = a.episode_attrs(k)["side_check"], b.episode_attrs(k)["side_check"]
            va, vb = (json.loads(v) if isinstance(v, str) else v for v in (va, vb))
            assert va["frames"] >= 30 and va["agree"] is True, va
            assert vb["agree"] is False, vb
            assert va["r2_assigned"] > va["r2_swapped"]
            events = b.episode_attrs(k)["tracking_events"]
            assert {"frame": -1, "event": "side_disagreement"} in events


def test_side_check_needs_enough_frames() -> None:
    from openh_kin.perception.tracking import side_check

    rng = np.random.default_rng(0)
    lm = rng.random((20, 2, 6, 2)).astype(np.float32)
    av = np.ones((20, 2, 6), bool)
    pos = [rng.random((20, 3)), rng.random((20, 3))]
    assert side_check(lm, av, pos)["agree"] is None
    # a linear camera: each arm's image point is an affine function of its own position
    pos = [rng.random((80, 3)), rng.random((80, 3))]
    lm = np.zeros((80, 2, 6, 2))
    for a in range(2):
        lm[:, a, :, :] = (pos[a] @ rng.random((3, 2)))[:, None, :] + 0.1
    v = side_check(lm, np.ones((80, 2, 6), bool), pos)
    assert v["agree"] is True and v["r2_assigned"] == pytest.approx(1.0)
    assert side_check(lm[:, ::-1], np.ones((80, 2, 6), bool), pos)["agree"] is False


def _mask_folder(root: Path, tmp_path: Path) -> tuple[list[Any], Path]:
    eps, _ = cohort_episodes(root, "main")
    masks = tmp_path / "masks"
    for e in eps:
        folder = masks / e.key
        folder.mkdir(parents=True)
        with GroundTruth(e.leaf_dir / "synth" / "ground_truth.h5") as gt:
            lab = gt.labels(e.episode_index)
        for t in range(lab.shape[0]):
            cv2.imwrite(str(folder / f"{t:06d}.png"), lab[t])
    return eps, masks


def test_keep_going_skips_a_corrupt_mask_file(
    synth_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    eps, masks = _mask_folder(synth_root, tmp_path)
    bad = masks / eps[1].key / "000005.png"
    good = bad.read_bytes()
    bad.write_bytes(good[:30])
    out = tmp_path / "lm.h5"
    kw: dict[str, Any] = {"segmenter": "masks", "masks": masks, "progress": False}
    run_landmarks(synth_root, "main", out, keep_going=True, **kw)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"skipped {eps[1].key}: ") and str(bad) in err[0]
    with LandmarkStore(out) as st:
        assert st.keys() == [eps[0].key, eps[2].key]  # the run went on after the bad episode
        (f,) = st.failures
        assert f["key"] == eps[1].key and f["kind"] == "FormatError" and str(bad) in f["error"]
    # without keep_going the same store stops at the bad episode, one line naming it
    with pytest.raises(FormatError) as info:
        run_landmarks(synth_root, "main", out, **kw)
    assert str(bad) in str(info.value) and eps[1].key in str(info.value)
    bad.write_bytes(good)  # repaired: a resumed run finishes it and clears the failures
    run_landmarks(synth_root, "main", out, keep_going=True, **kw)
    with LandmarkStore(out) as st:
        assert st.keys() == [e.key for e in eps] and st.failures == []


def test_keep_going_skips_a_corrupt_video(
    synth_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    eps, _ = cohort_episodes(root, "main")
    victim = eps[0]
    (video,) = (victim.leaf_dir / "videos").rglob(f"episode_{victim.episode_index:06d}.mp4")
    video.write_bytes(video.read_bytes()[:400])  # truncated
    out = tmp_path / "lm.h5"
    kw: dict[str, Any] = {"segmenter": "classical", "depth": "none", "progress": False}
    with pytest.raises((VideoError, FormatError)) as info:
        run_landmarks(root, "main", out, **kw)
    msg = str(info.value)
    assert "\n" not in msg and (str(video) in msg or victim.key in msg), msg
    with LandmarkStore(out) as st:
        assert st.keys() == [] and st.failures == []
    run_landmarks(root, "main", out, keep_going=True, **kw)
    assert capsys.readouterr().err.count(f"skipped {victim.key}: ") == 1
    with LandmarkStore(out) as st:
        assert st.keys() == [e.key for e in eps[1:]]
        assert [f["key"] for f in st.failures] == [victim.key]
