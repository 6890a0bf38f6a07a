from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from openh_kin.errors import FormatError, OutputExistsError
from openh_kin.io.inspect import summarize_leaf
from openh_kin.io.lerobot import LeafReader
from openh_kin.io.video import VideoReader
from openh_kin.synth import GroundTruth, Manifest, load_manifest, make_cohort, manifest_path
from openh_kin.synth.generate import SynthConfig, plan_leaf
from openh_kin.synth.presets import cohort_preset

FAST = {"resolution": (96, 54), "episode_frames": (24, 32), "codec": "mpeg4"}


@pytest.fixture(scope="module")
def main_cohort(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Manifest]:
    """Main cohort: 4 episodes (2/1/1 over the leaves), gaps in about half of them.

    Written with the old gap encoding (``frame_index`` jumps); ``test_gap_encodings.py`` checks
    every consumer under both encodings.
    """
    out = tmp_path_factory.mktemp("synth_main")
    m = make_cohort(
        out, "main", episodes=4, seed=11, gap_share=0.5, resolution=(96, 54),
        episode_frames=(30, 44), codec="mpeg4", gap_encoding="frame_index",
    )  # fmt: skip
    return out, m


def _files(root: Path, suffix: str) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob(f"*{suffix}"))
        if p.is_file()
    }


def test_same_seed_gives_identical_bytes_and_frames(tmp_path: Path) -> None:
    kw = {**FAST, "codec": "libsvtav1", "resolution": (64, 64)}
    runs = []
    for name in ("a", "b"):
        make_cohort(tmp_path / name, "main", episodes=3, seed=5, gap_share=0.5, **kw)
        runs.append(tmp_path / name)
    a, b = runs
    for suffix in (".parquet", ".h5", ".json", ".jsonl"):
        fa, fb = _files(a, suffix), _files(b, suffix)
        assert fa and fa.keys() == fb.keys()
        for key in fa:
            assert fa[key] == fb[key], key
    # videos: the decoded frames match (bytes may differ across encoder builds)
    for rel in _files(a, ".mp4"):
        with VideoReader(a / rel, fps=30) as va, VideoReader(b / rel, fps=30) as vb:
            np.testing.assert_array_equal(np.stack(list(va)), np.stack(list(vb)))
    # another seed changes the data
    make_cohort(tmp_path / "c", "main", episodes=3, seed=6, gap_share=0.5, **kw)
    assert _files(a, ".parquet") != _files(tmp_path / "c", ".parquet")


def test_more_episodes_keep_the_earlier_ones(tmp_path: Path) -> None:
    small = make_cohort(tmp_path / "s", "cao", episodes=2, seed=1, **FAST)
    big = make_cohort(tmp_path / "b", "cao", episodes=5, seed=1, workers=2, **FAST)
    leaf = small.leaves[0]["path"]
    for e in range(2):
        rel = f"{leaf}/data/chunk-000/episode_{e:06d}.parquet"
        assert (tmp_path / "s" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()
    assert small.leaves[0]["episodes"] == big.leaves[0]["episodes"][:2]


def test_offsets_follow_the_convention(main_cohort: tuple[Path, Manifest]) -> None:
    """Video frame t shows the state at frame index frame_index[t] + k: row t + k away from gaps."""
    out, m = main_cohort
    checked = 0
    for lf in m.leaves:
        reader = LeafReader(out / lf["path"], root=out)
        with GroundTruth(out / lf["ground_truth"]) as gt:
            for rec in lf["episodes"]:
                e, k = rec["episode_index"], rec["offset_frames"]
                ep = reader.read_episode(e)
                g = gt.episode(e)
                assert g.offset_frames == k
                assert g.n_frames == ep.n_frames == rec["n_frames"]
                np.testing.assert_array_equal(g.video_frame_index, ep.frame_index + k)
                state = ep.state8()  # (A, T, 8) as stored (float32 -> float64)
                fi = ep.frame_index
                for t in range(ep.n_frames):
                    target = fi[t] + k
                    rows = np.flatnonzero(fi == target)
                    if rows.size:  # the shown state is a stored row: it is row t + k
                        if np.all(np.diff(fi[min(t, rows[0]) : max(t, rows[0]) + 1]) == 1):
                            assert rows[0] == t + k
                        np.testing.assert_allclose(g.video_state[t], state[:, rows[0]], atol=1e-6)
                        checked += 1
                # the motion class of the rows is stored per row
                assert g.motion_class.shape == (ep.n_frames, 2)
    assert checked > 50


def test_gaps_drop_rows_and_frames(main_cohort: tuple[Path, Manifest]) -> None:
    out, m = main_cohort
    episodes = [(lf, rec) for lf in m.leaves for rec in lf["episodes"]]
    with_gaps = [rec for _, rec in episodes if rec["gaps"]]
    assert 1 <= len(with_gaps) <= 3  # gap_share 0.5 per leaf, leaves of 2, 1 and 1 episodes
    for lf, rec in episodes:
        reader = LeafReader(out / lf["path"], root=out)
        ep = reader.read_episode(rec["episode_index"])
        assert ep.intervals.n_gaps == len(rec["gaps"])
        np.testing.assert_array_equal(ep.intervals.gap_after, [g["after_row"] for g in rec["gaps"]])
        for g in rec["gaps"]:
            i = g["after_row"]
            assert ep.frame_index[i + 1] - ep.frame_index[i] == g["dropped_frames"] + 1
            assert ep.timestamp_s[i + 1] - ep.timestamp_s[i] == pytest.approx(
                g["timestamp_jump_s"], abs=1e-5
            )
        with reader.open_video(rec["episode_index"]) as vr:
            assert len(vr) == ep.n_frames  # one video frame per kept row


@pytest.mark.parametrize("share", [0.0, 0.2, 0.5, 1.0])
def test_gap_share_holds_for_any_episode_count(share: float) -> None:
    preset = cohort_preset("main").leaves[0][2]
    cfg = SynthConfig(cohort="main", episodes=100, gap_share=share)
    plans = plan_leaf(cfg, "Surgical/jhu/lcsr/arcade/cholecystectomy", preset, 100, 30.0)
    n = sum(bool(p.gaps) for p in plans)
    assert abs(n - share * 100) <= 1
    more = plan_leaf(cfg, "Surgical/jhu/lcsr/arcade/cholecystectomy", preset, 130, 30.0)
    assert more[:100] == plans
    for p in plans:
        assert -10 <= p.offset_frames <= 10 and 90 <= p.n_frames <= 178
        for after, dropped in p.gaps:
            assert 8 <= after < p.n_frames - 9 and 2 <= dropped <= 15


def test_manifest_schema_and_contents(main_cohort: tuple[Path, Manifest]) -> None:
    out, m = main_cohort
    again = load_manifest(manifest_path(out, "main"))
    assert again.data == m.data
    d = m.data
    assert d["schema"] == "openh_kin.synth.manifest" and d["schema_version"] == 1
    assert d["parameters"]["seed"] == 11 and d["generator_version"]
    assert [lf["path"] for lf in m.leaves] == [
        "Surgical/jhu/lcsr/arcade/cholecystectomy",
        "Surgical/jhu/imerse/srth_porcine_chole",
        "Surgical/jhu/lcsr/arcade/cautery",
    ]
    assert [lf["n_episodes"] for lf in m.leaves] == [2, 1, 1]
    assert set(m.offsets()) == {rec["key"] for lf in m.leaves for rec in lf["episodes"]}
    assert all(-10 <= k <= 10 for k in m.offsets().values())
    cam = m.leaves[0]["camera"]
    assert (cam["width"], cam["height"]) == (96, 54)
    classes = np.sum([rec["motion_class_frames"] for lf in m.leaves for rec in lf["episodes"]], 0)
    assert np.all(classes > 0)  # all five classes occur
    # every leaf passes inspect with the episodes the manifest lists
    for lf in m.leaves:
        summary = summarize_leaf(LeafReader(out / lf["path"], root=out))
        assert summary["episodes"] == lf["n_episodes"]
        assert summary["frames"] == lf["n_frames"]
        assert not summary["rejected"]
        assert summary["gaps"]["total"] == sum(len(r["gaps"]) for r in lf["episodes"])


def test_hamlyn_leaves_use_the_external_camera_layout(tmp_path: Path) -> None:
    m = make_cohort(tmp_path, "hamlyn", episodes=7, seed=2, **FAST)
    assert len(m.leaves) == 7
    fps = {lf["path"].rsplit("/", 1)[1]: lf["fps"] for lf in m.leaves}
    assert fps["tissue_lifting"] == 15.0 and fps["peg_transfer"] == 30.0
    lf = m.leaves[0]
    info = json.loads((tmp_path / lf["path"] / "meta/info.json").read_text())
    assert "observation.images.color" in info["features"]
    assert "observation.state.left_arm_cartesian" in info["features"]
    ep = LeafReader(tmp_path / lf["path"]).read_episode(0)
    with GroundTruth(tmp_path / lf["ground_truth"]) as gt:
        g = gt.episode(0)
    # states are in per-arm base frames: base = T_cam->base applied to the camera-frame tip
    assert not np.allclose(g.camera_to_base[0], np.eye(4))
    k = g.offset_frames
    t = 12
    rows = np.flatnonzero(ep.frame_index == ep.frame_index[t] + k)
    if rows.size:
        np.testing.assert_allclose(
            g.video_state[t, 0, :3], ep.arms["psm1"].position_m[rows[0]], atol=1e-6
        )


def test_cao_episodes_share_their_source_block(tmp_path: Path) -> None:
    m = make_cohort(tmp_path, "cao", episodes=23, seed=0, **{**FAST, "episode_frames": (12, 14)})
    recs = m.leaves[0]["episodes"]
    assert [r["source_block"] for r in recs] == [0] * 20 + [1] * 3
    with GroundTruth(tmp_path / m.leaves[0]["ground_truth"]) as gt:
        d0, d1, d20 = (gt.episode(i).scene_depth_m for i in (0, 1, 20))
        r0, r20 = gt.episode(0).rcm_cam_m, gt.episode(20).rcm_cam_m
        np.testing.assert_array_equal(gt.episode(19).rcm_cam_m, r0)
    np.testing.assert_array_equal(d0, d1)
    assert not np.array_equal(d0, d20) and not np.array_equal(r0, r20)
    assert len({(r["task"], json.dumps(r["tools"])) for r in recs[:20]}) == 1


def test_quirks_are_applied_recorded_and_reported(tmp_path: Path) -> None:
    quirks = ["float32_epoch", "singleton_lists", "missing_video", "stale_splits",
              "missing_episodes_jsonl"]  # fmt: skip
    m = make_cohort(tmp_path, "cao", episodes=3, seed=4, quirks=quirks, gap_share=0.0, **FAST)
    rec = {q["quirk"]: q for q in m.data["quirks"]}
    assert set(rec) == set(quirks)
    leaf = tmp_path / m.leaves[0]["path"]
    assert not (leaf / "meta/episodes.jsonl").exists()
    tbl = pq.read_table(leaf / "data/chunk-000/episode_000000.parquet")
    ts = tbl.column("timestamp").to_pylist()
    assert isinstance(ts[0], list) and ts[0][0] > 1e9
    reader = LeafReader(leaf)
    s = summarize_leaf(reader)
    assert s["repairs"]["timestamps_broken"] == m.leaves[0]["n_frames"]
    assert s["repairs"]["singleton_list_column"] > 0
    assert s["repairs"]["episodes_table_missing"] == 1
    (missing,) = rec["missing_video"]["episodes"]
    assert dict(s["flagged"]) == {missing: ["missing_video:observation.images.endoscope.left"]}
    assert any("split" in n for n in s["notes"])
    assert rec["stale_splits"]["uncovered_episodes"] == [2]
    # the data survive the quirks: same states, gaps found from frame indices
    ep = reader.read_episode(0)
    assert ep.n_frames == m.leaves[0]["episodes"][0]["n_frames"]


def test_v30_leaves_read_back(tmp_path: Path) -> None:
    m = make_cohort(tmp_path, "main", episodes=3, seed=0, version="v3.0", **FAST)
    for lf in m.leaves:
        r = LeafReader(tmp_path / lf["path"])
        assert r.info.codebase_version == "v3.0"
        for rec in lf["episodes"]:
            ep = r.read_episode(rec["episode_index"])
            assert ep.n_frames == rec["n_frames"]
            with r.open_video(rec["episode_index"]) as vr:
                assert len(vr) == ep.n_frames


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_workers_do_not_change_a_byte(tmp_path: Path, version: str) -> None:
    """Workers encode each episode's video and the writer moves (v2.1) or stream-joins (v3.0)
    them; the leaf is byte-identical to the one-process run, videos included (SVT-AV1 output
    does not depend on its thread count), and no staging file is left behind."""
    kw = {**FAST, "codec": "libsvtav1", "resolution": (64, 64), "version": version}
    for w in (1, 2):
        make_cohort(tmp_path / f"w{w}", "main", episodes=4, seed=3, gap_share=0.5, workers=w, **kw)
    for suffix in (".parquet", ".h5", ".mp4", ".jsonl" if version == "v2.1" else "stats.json"):
        one, two = _files(tmp_path / "w1", suffix), _files(tmp_path / "w2", suffix)
        assert one and one.keys() == two.keys()
        assert all(one[k] == two[k] for k in one), suffix
    leftovers = [p for p in (tmp_path / "w2").rglob("*") if p.name.startswith(".")]
    assert leftovers == []
    m = load_manifest(manifest_path(tmp_path / "w2", "main"))
    for lf in m.leaves:  # every episode's frames are where the episode table says
        r = LeafReader(tmp_path / "w2" / lf["path"])
        assert r.check_videos() == {}
        assert sum(1 for _ in (tmp_path / "w2" / lf["path"]).rglob("*.mp4")) == (
            lf["n_episodes"] if version == "v2.1" else 1
        )


def test_bad_arguments_and_existing_outputs(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="exactly one"):
        make_cohort(tmp_path, "main", **FAST)
    with pytest.raises(FormatError, match="fewer than the cohort's 3 leaves"):
        make_cohort(tmp_path, "main", episodes=2, **FAST)
    with pytest.raises(FormatError, match="resolution"):
        make_cohort(tmp_path, "main", episodes=3, resolution=(33, 20))
    with pytest.raises(FormatError, match="unknown quirks"):
        make_cohort(tmp_path, "main", episodes=3, quirks=["bad"], **FAST)
    with pytest.raises(FormatError, match="v2.1"):
        make_cohort(tmp_path, "main", episodes=3, version="v3.0",
                    quirks=["missing_episodes_jsonl"], **FAST)  # fmt: skip
    with pytest.raises(FormatError, match="synthetic preset"):
        make_cohort(tmp_path, "sanoscience", episodes=3, **FAST)
    make_cohort(tmp_path, "cao", episodes=1, **FAST)
    with pytest.raises(OutputExistsError, match="--force"):
        make_cohort(tmp_path, "cao", episodes=1, **FAST)
    m = make_cohort(tmp_path, "cao", episodes=2, force=True, **FAST)
    assert m.leaves[0]["n_episodes"] == 2
    with GroundTruth(tmp_path / m.leaves[0]["ground_truth"]) as gt:
        assert len(gt) == 2


def test_manifest_files_are_validated(main_cohort: tuple[Path, Manifest], tmp_path: Path) -> None:
    out, _ = main_cohort
    data = json.loads(manifest_path(out, "main").read_text())
    bad = tmp_path / "bad.json"
    data["leaves"][0]["episodes"][0]["offset_frames"] = "3"
    bad.write_text(json.dumps(data))
    with pytest.raises(
        FormatError, match=r"leaves\.0\.episodes\.0\.offset_frames: value '3'"
    ) as err:
        load_manifest(bad)
    assert str(bad) in str(err.value)
    data["leaves"][0]["episodes"][0]["offset_frames"] = 2.5  # fractional offsets are numbers
    bad.write_text(json.dumps(data))
    assert load_manifest(bad).offsets()[data["leaves"][0]["episodes"][0]["key"]] == 2.5
    data["schema_version"] = 2
    bad.write_text(json.dumps(data))
    with pytest.raises(FormatError, match="was written by a newer openh-kin.*upgrade openh-kin"):
        load_manifest(bad)
