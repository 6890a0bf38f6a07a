"""LeafReader / LeafWriter: round trips in both versions, every known defect, strict mode."""

from __future__ import annotations

import itertools
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from factories import edit_json, edit_jsonl, rewrite_parquet, synthetic_episode, synthetic_frames

from openh_kin.errors import DatasetNotFoundError, FormatError, OutputExistsError, RepairError
from openh_kin.io._leaf_meta import parse_splits
from openh_kin.io._leaf_writer import (
    QUANTILE_KEYS,
    ImageStats,
    image_downsample_step,
    image_sample_indices,
    jhu_state_names,
)
from openh_kin.io.lerobot import ArmMap, LeafReader, LeafWriter, find_leaves, flatten_names
from openh_kin.quaternion import geodesic_angle

VERSIONS = ["v2.1", "v3.0"]
STATE = "observation.state"


def f32(a: np.ndarray) -> np.ndarray:
    """What a float32 column gives back as float64."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def data_file(leaf: Path, episode: int = 0) -> Path:
    return leaf / f"data/chunk-000/episode_{episode:06d}.parquet"


# --------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("version", VERSIONS)
def test_round_trip_values_dtypes_names(make_leaf, version):
    built = make_leaf(n_episodes=3, version=version, gaps={1: (10,)})
    r = LeafReader(built.path)
    assert r.info.codebase_version == version
    assert [m.episode_index for m in r.episodes] == [0, 1, 2]
    assert r.info.features[STATE].flat_names == tuple(jhu_state_names())
    assert r.info.features[STATE].names == [jhu_state_names()]
    assert r.arm_map.source == "names"
    assert r.arm_map.quat_order == {"psm1": "xyzw", "psm2": "xyzw"}
    eps = list(r)
    assert len(eps) == 3
    assert r.repairs == ()
    for ep, src in zip(eps, built.episodes, strict=True):
        assert ep.key == f"leaf/episode_{src.episode_index:06d}"
        assert ep.repairs == ()
        assert ep.task == src.task
        assert ep.tools == src.tools
        np.testing.assert_array_equal(ep.frame_index, src.frame_index)
        np.testing.assert_array_equal(ep.timestamp_s, f32(src.timestamp_s))
        for arm in ("psm1", "psm2"):
            a, b = ep.arms[arm], src.arms[arm]
            np.testing.assert_array_equal(a.position_m, f32(b.position_m))
            np.testing.assert_array_equal(a.quat_xyzw, f32(b.quat_xyzw))
            np.testing.assert_array_equal(a.jaw_rad, f32(b.jaw_rad))
            assert a.valid.all()
        assert ep.intervals == src.intervals
        assert ep.provenance["format_version"] == version
        assert ep.provenance["quat_order"] == {"psm1": "xyzw", "psm2": "xyzw"}
        assert ep.provenance["arm_map"]["psm1"]["quaternion"]["index"] == [3, 4, 5, 6]
        assert Path(ep.provenance["data_file"]).is_file()
    assert eps[1].intervals.n_gaps == 1
    assert eps[1].intervals.gap_after.tolist() == [10]

    cols = r.read_columns(2, [STATE, "timestamp", "frame_index", "index", "instruction.text"])
    assert list(cols) == [STATE, "timestamp", "frame_index", "index", "instruction.text"]
    assert cols[STATE].dtype == np.float32 and cols[STATE].shape == (36, 16)
    assert cols["timestamp"].dtype == np.float32 and cols["timestamp"].shape == (36,)
    assert cols["frame_index"].dtype == np.int64
    # index = global row position: episodes 0 and 1 hold 24 + 30 rows
    np.testing.assert_array_equal(cols["index"], np.arange(54, 90))
    assert set(cols["instruction.text"]) == {"clipping"}
    src = built.episodes[2]
    np.testing.assert_array_equal(cols[STATE][:, 7], src.arms["psm1"].jaw_rad.astype(np.float32))
    with pytest.raises(DatasetNotFoundError, match="no_such_column"):
        r.read_columns(0, ["no_such_column"])
    with pytest.raises(DatasetNotFoundError, match="no episode 7"):
        r.read_episode(7)


@pytest.mark.parametrize("version", VERSIONS)
def test_info_json_keys_and_stats_per_version(make_leaf, version):
    built = make_leaf(n_episodes=2, version=version)
    info = json.loads((built.path / "meta/info.json").read_text())
    common = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks"}
    common |= {"chunks_size", "fps", "splits", "data_path", "video_path", "features"}
    assert common <= set(info)
    assert info["splits"] == {"train": "0:2"}
    assert info["fps"] == 30 and isinstance(info["fps"], int)
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][k]["shape"] == [1]
    assert info["features"]["timestamp"]["dtype"] == "float32"
    meta = built.path / "meta"
    if version == "v2.1":
        assert {"total_videos", "total_chunks"} <= set(info)
        rows = [
            json.loads(line) for line in (meta / "episodes_stats.jsonl").read_text().splitlines()
        ]
        st = rows[1]["stats"][STATE]
        state = pq.read_table(data_file(built.path, 1)).column(STATE).combine_chunks()
        values = state.flatten().to_numpy().reshape(-1, 16)
        np.testing.assert_allclose(st["min"], values.min(axis=0))
        np.testing.assert_allclose(st["max"], values.max(axis=0))
        assert st["count"] == [30]
        assert [json.loads(x) for x in (meta / "episodes.jsonl").read_text().splitlines()] == [
            {"episode_index": 0, "tasks": ["clipping"], "length": 24},
            {"episode_index": 1, "tasks": ["dissection"], "length": 30},
        ]
    else:
        assert {"data_files_size_in_mb", "video_files_size_in_mb"} <= set(info)
        stats = json.loads((meta / "stats.json").read_text())
        assert set(QUANTILE_KEYS) <= set(stats[STATE])
        assert stats[STATE]["count"] == [54]
        ep_tbl = pq.read_table(meta / "episodes/chunk-000/file-000.parquet")
        for c in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index"):
            assert c in ep_tbl.column_names
        assert ep_tbl.column("dataset_from_index").to_pylist() == [0, 24]
        assert ep_tbl.column("dataset_to_index").to_pylist() == [24, 54]
        assert f"stats/{STATE}/q99" in ep_tbl.column_names
        tasks = pq.read_table(meta / "tasks.parquet")
        pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
        assert pandas_meta["index_columns"] == ["task"]
        assert tasks.column("task").to_pylist() == ["clipping", "dissection"]
        assert tasks.column("task_index").to_pylist() == [0, 1]
        data = pq.ParquetFile(built.path / "data/chunk-000/file-000.parquet")
        assert [data.metadata.row_group(i).num_rows for i in range(2)] == [24, 30]


def test_hamlyn_layout_left_is_psm2(make_leaf):
    built = make_leaf(n_episodes=2, layout="hamlyn", robot_type="dvrk_hamlyn")
    r = LeafReader(built.path)
    assert r.arm_map.psm1.position.columns == ("observation.state.right_arm_cartesian",)
    assert r.arm_map.psm2.position.columns == ("observation.state.left_arm_cartesian",)
    ep = r.read_episode(1)
    src = built.episodes[1]
    np.testing.assert_array_equal(ep.arms["psm2"].position_m, f32(src.arms["psm2"].position_m))
    np.testing.assert_array_equal(ep.arms["psm1"].quat_xyzw, f32(src.arms["psm1"].quat_xyzw))
    left = r.read_columns(1, ["observation.state.left_arm_cartesian"])
    np.testing.assert_array_equal(
        left["observation.state.left_arm_cartesian"][:, 7],
        src.arms["psm2"].jaw_rad.astype(np.float32),
    )


# --------------------------------------------------------------------------------------------
# quaternion order
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["jhu", "hamlyn"])
def test_wxyz_leaf_is_converted_to_xyzw(make_leaf, layout):
    built = make_leaf(n_episodes=1, layout=layout, quat_order="wxyz")
    r = LeafReader(built.path)
    assert r.arm_map.quat_order == {"psm1": "wxyz", "psm2": "wxyz"}
    ep = r.read_episode(0)
    src = built.episodes[0]
    np.testing.assert_array_equal(ep.arms["psm1"].quat_xyzw, f32(src.arms["psm1"].quat_xyzw))
    assert ep.provenance["quat_order"]["psm2"] == "wxyz"
    # the stored column really is scalar-first
    col = STATE if layout == "jhu" else "observation.state.right_arm_cartesian"
    stored = r.read_columns(0, [col])[col]
    np.testing.assert_array_equal(stored[:, 3], src.arms["psm1"].quat_xyzw[:, 3].astype(np.float32))


@pytest.mark.parametrize(
    ("names", "order"),
    [
        (["x", "y", "z", "w", "x", "y", "z", "gripper"], "wxyz"),
        (["x", "y", "z", "x", "y", "z", "w", "gripper"], "xyzw"),
        (["pos_x", "pos_y", "pos_z", "qw", "qx", "qy", "qz", "jaw"], "wxyz"),
        (
            [
                [
                    "position.x",
                    "position.y",
                    "position.z",
                    "quat_x",
                    "quat_y",
                    "quat_z",
                    "quat_w",
                    "jaw",
                ]
            ],
            "xyzw",
        ),
        ({"motors": ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"]}, "xyzw"),
    ],
)
def test_quaternion_order_from_names(make_leaf, names, order):
    built = make_leaf(n_episodes=1, layout="hamlyn", quat_order=order)

    def set_names(info):
        for k in ("observation.state.left_arm_cartesian", "observation.state.right_arm_cartesian"):
            info["features"][k]["names"] = names

    edit_json(built.path / "meta/info.json", set_names)
    r = LeafReader(built.path)
    assert r.arm_map.quat_order["psm1"] == order
    ep = r.read_episode(0)
    np.testing.assert_array_equal(
        ep.arms["psm2"].quat_xyzw, f32(built.episodes[0].arms["psm2"].quat_xyzw)
    )


def test_refuses_to_guess_quaternion_order_then_accepts_overrides(make_leaf, tmp_path):
    built = make_leaf(n_episodes=2, layout="hamlyn", with_modality=False, name="suturing_1")

    def drop_names(info):
        for k in ("observation.state.left_arm_cartesian", "observation.state.right_arm_cartesian"):
            info["features"][k]["names"] = None

    edit_json(built.path / "meta/info.json", drop_names)
    r = LeafReader(built.path)  # metadata still readable
    with pytest.raises(FormatError) as exc:
        r.read_episode(0)
    msg = str(exc.value)
    assert "suturing_1" in msg
    assert "observation.state.left_arm_cartesian" in msg
    assert "None" in msg  # the names found
    assert "refusing to guess" in msg
    assert "quat_order=" in msg and "ArmMap.from_json" in msg
    with pytest.raises(FormatError, match="refusing to guess"):
        list(r)
    assert "error" in r.summary()["arms"]

    ok = LeafReader(built.path, quat_order="xyzw")
    assert ok.arm_map.source == "layout"
    np.testing.assert_array_equal(
        ok.read_episode(1).arms["psm1"].quat_xyzw, f32(built.episodes[1].arms["psm1"].quat_xyzw)
    )
    # an explicit ArmMap file, with a unit scale for positions stored in millimetres
    amap = ok.arm_map.to_dict()
    for arm in ("psm1", "psm2"):
        amap[arm]["position"]["scale"] = 1e-3
    path = tmp_path / "arm_map.json"
    path.write_text(json.dumps(amap))
    mm = LeafReader(built.path, arm_map=path)
    assert mm.arm_map.source == "override"
    np.testing.assert_allclose(
        mm.read_episode(0).arms["psm2"].position_m,
        1e-3 * f32(built.episodes[0].arms["psm2"].position_m),
        rtol=1e-15,
    )
    assert ArmMap.from_dict(mm.arm_map.to_dict()).arms == ArmMap.from_dict(amap).arms


def test_clock_repairs_do_not_depend_on_finding_the_arms(make_leaf):
    # summary() scans only the clock when the arms cannot be located; it must record the same
    # repairs as reading the episodes does
    built = make_leaf(n_episodes=3, layout="hamlyn", with_modality=False)
    epoch = pa.array(1.7e9 + np.arange(24) / 30, type=pa.float32())
    rewrite_parquet(
        data_file(built.path, 0),
        lambda t: t.set_column(t.column_names.index("timestamp"), "timestamp", epoch),
    )
    rewrite_parquet(data_file(built.path, 1), lambda t: t.drop_columns(["timestamp"]))
    rewrite_parquet(
        data_file(built.path, 2), lambda t: t.drop_columns(["frame_index"]).slice(0, 35)
    )

    def drop_names(info):
        for k in ("observation.state.left_arm_cartesian", "observation.state.right_arm_cartesian"):
            info["features"][k]["names"] = None

    edit_json(built.path / "meta/info.json", drop_names)
    blind = LeafReader(built.path).summary()
    assert "error" in blind["arms"]
    located = LeafReader(built.path, quat_order="xyzw").summary()
    assert "error" not in located["arms"]
    expected = {
        "timestamps_broken": 24,
        "timestamps_missing": 1,
        "frame_index_missing": 1,
        "length_mismatch": 1,
    }
    assert located["repairs"] == expected
    assert blind["repairs"] == expected
    assert blind["repaired_episodes"] == located["repaired_episodes"] == dict.fromkeys(expected, 1)
    assert (blind["frames"], blind["gaps"]) == (located["frames"], located["gaps"])
    assert blind["frames"] == 24 + 30 + 35 and blind["rejected"] == {}
    with pytest.raises(
        RepairError, match=r"episode_000000\.parquet \(episode 0\): first timestamp"
    ):
        LeafReader(built.path, strict=True).summary()


def test_explicit_quat_order_conflicting_with_names_raises(make_leaf):
    built = make_leaf(n_episodes=1)  # names say xyzw
    assert LeafReader(built.path, quat_order="xyzw").arm_map.quat_order["psm1"] == "xyzw"
    with pytest.raises(FormatError, match=r"order is xyzw, but quat_order .* says wxyz"):
        _ = LeafReader(built.path, quat_order="wxyz").arm_map


def test_arm_map_override_validation(make_leaf):
    built = make_leaf(n_episodes=1)
    good = LeafReader(built.path).arm_map.to_dict()
    bad = json.loads(json.dumps(good))
    bad["psm1"]["quaternion"]["column"] = "observation.nope"
    with pytest.raises(FormatError, match="observation.nope"):
        LeafReader(built.path, arm_map=bad)
    bad = json.loads(json.dumps(good))
    bad["psm2"]["quaternion"]["order"] = "xyz"
    with pytest.raises(FormatError, match="permutation"):
        LeafReader(built.path, arm_map=bad)
    bad = json.loads(json.dumps(good))
    bad["psm2"]["jaw"]["index"] = [16]
    with pytest.raises(FormatError, match="element 16"):
        LeafReader(built.path, arm_map=bad)
    with pytest.raises(DatasetNotFoundError):
        ArmMap.from_json(built.path / "missing.json")


def test_euler_orientation_is_refused(make_leaf):
    built = make_leaf(n_episodes=1, with_modality=False)
    names = [
        f"psm{a}_{c}" for a in (1, 2) for c in ("x", "y", "z", "roll", "pitch", "yaw", "w", "jaw")
    ]
    edit_json(built.path / "meta/info.json", lambda i: i["features"][STATE].update(names=[names]))
    with pytest.raises(FormatError, match="Euler"):
        LeafReader(built.path).read_episode(0)


def test_modality_json_fallback(make_leaf):
    built = make_leaf(n_episodes=1)
    generic = [f"motor_{i}" for i in range(16)]
    edit_json(built.path / "meta/info.json", lambda i: i["features"][STATE].update(names=generic))
    r = LeafReader(built.path)
    with pytest.raises(FormatError, match=r"modality\.json.*refusing to guess"):
        r.read_episode(0)
    r = LeafReader(built.path, quat_order="xyzw")
    assert r.arm_map.source == "modality.json"
    assert r.arm_map.psm2.quaternion.describe() == "observation.state[11:15]"
    ep = r.read_episode(0)
    np.testing.assert_array_equal(
        ep.arms["psm2"].jaw_rad, f32(built.episodes[0].arms["psm2"].jaw_rad)
    )

    # a rotation_type that states the order needs no hint
    def state_order(m):
        for a in (1, 2):
            m["state"][f"psm{a}_pose"]["rotation_type"] = "quaternion_xyzw"

    edit_json(built.path / "meta/modality.json", state_order)
    assert LeafReader(built.path).arm_map.source == "modality.json"


# --------------------------------------------------------------------------------------------
# layout: templates, episode tables, indices
# --------------------------------------------------------------------------------------------
def test_case_template_and_chunks(make_leaf):
    built = make_leaf(
        n_episodes=5,
        n_frames=12,
        chunks_size=2,
        data_path="data/case-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
    )
    assert (built.path / "data/case-002/episode_000004.parquet").is_file()
    assert (built.path / "data/case-001/episode_000002.parquet").is_file()
    r = LeafReader(built.path)
    assert r.episodes[4].data_file == built.path / "data/case-002/episode_000004.parquet"
    assert len(list(r)) == 5
    # without episodes.jsonl and stats, episodes are found from the template
    (built.path / "meta/episodes.jsonl").unlink()
    (built.path / "meta/episodes_stats.jsonl").unlink()
    r = LeafReader(built.path)
    assert r.episode_table_source == "data files"
    assert [m.episode_index for m in r.episodes] == [0, 1, 2, 3, 4]
    assert [m.length for m in r.episodes] == [12] * 5
    assert [x.kind for x in r.repairs] == ["episodes_table_missing"]
    assert r.read_episode(3).task == "dissection"  # from task_index and tasks.jsonl
    with pytest.raises(RepairError, match="episodes_table_missing"):
        LeafReader(built.path, strict=True)


def test_missing_episodes_jsonl_uses_episodes_stats(make_leaf):
    built = make_leaf(n_episodes=3)
    (built.path / "meta/episodes.jsonl").unlink()
    r = LeafReader(built.path)
    assert r.episode_table_source == "meta/episodes_stats.jsonl"
    assert [m.length for m in r.episodes] == [24, 30, 36]
    assert r.repairs[0].kind == "episodes_table_missing"
    assert "episodes.jsonl" in r.repairs[0].detail
    assert [e.n_frames for e in r] == [24, 30, 36]


def test_non_contiguous_episode_indices(make_leaf):
    built = make_leaf(n_episodes=4)
    data_file(built.path, 1).unlink()
    edit_jsonl(
        built.path / "meta/episodes.jsonl",
        lambda rows: [x for x in rows if x["episode_index"] != 1],
    )
    r = LeafReader(built.path)
    assert [m.episode_index for m in r.episodes] == [0, 2, 3]
    assert any("not contiguous" in n for n in r.notes)
    assert any("declares 4 episodes" in n for n in r.notes)
    eps = list(r)
    assert [e.key for e in eps] == [
        "leaf/episode_000000",
        "leaf/episode_000002",
        "leaf/episode_000003",
    ]
    assert r.rejected == {}


def test_v3_missing_episode_table_uses_data_row_groups(make_leaf):
    built = make_leaf(n_episodes=3, version="v3.0")
    shutil.rmtree(built.path / "meta/episodes")
    r = LeafReader(built.path)
    assert r.episode_table_source == "data files"
    assert [m.row_range for m in r.episodes] == [(0, 24), (24, 54), (54, 90)]
    np.testing.assert_array_equal(r.read_episode(2).frame_index, built.episodes[2].frame_index)


def v3_data_file(leaf: Path) -> Path:
    return leaf / "data/chunk-000/file-000.parquet"


EPISODE_COLUMNS = {
    STATE,
    "timestamp",
    "frame_index",
    "episode_index",
    "task_index",
    "observation.meta.tool.psm1",
    "observation.meta.tool.psm2",
}


def _record_parquet_reads(monkeypatch) -> list[tuple[str, object, object]]:
    """Patch ParquetFile's readers to log (method, groups, columns) of every call."""
    calls: list[tuple[str, object, object]] = []
    orig_rg = pq.ParquetFile.read_row_group
    orig_rgs = pq.ParquetFile.read_row_groups
    orig_read = pq.ParquetFile.read

    def rg(self, i, columns=None, *args, **kwargs):
        calls.append(("read_row_group", i, None if columns is None else tuple(columns)))
        return orig_rg(self, i, columns, *args, **kwargs)

    def rgs(self, groups, columns=None, *args, **kwargs):
        calls.append(
            ("read_row_groups", tuple(groups), None if columns is None else tuple(columns))
        )
        return orig_rgs(self, groups, columns, *args, **kwargs)

    def read(self, columns=None, *args, **kwargs):
        calls.append(("read", None, None if columns is None else tuple(columns)))
        return orig_read(self, columns, *args, **kwargs)

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", rg)
    monkeypatch.setattr(pq.ParquetFile, "read_row_groups", rgs)
    monkeypatch.setattr(pq.ParquetFile, "read", read)
    return calls


def test_v3_reads_only_the_episode_row_group_and_columns(make_leaf, monkeypatch):
    built = make_leaf(n_episodes=4, version="v3.0")
    r = LeafReader(built.path)
    file_cols = set(pq.ParquetFile(v3_data_file(built.path)).schema_arrow.names)
    assert {"action", "index"} <= file_cols  # columns that must not be read
    calls = _record_parquet_reads(monkeypatch)
    ep = r.read_episode(2)
    assert [(m, g) for m, g, _ in calls] == [("read_row_group", 2)]
    cols = calls[0][2]
    assert cols is not None and len(cols) == len(set(cols))
    assert set(cols) == EPISODE_COLUMNS & file_cols
    np.testing.assert_array_equal(ep.frame_index, built.episodes[2].frame_index)
    calls.clear()
    r.read_columns(1, [STATE])
    assert calls == [("read_row_group", 1, (STATE,))]
    calls.clear()
    r.read_columns(3, ["index", "timestamp"])
    assert calls == [("read_row_group", 3, ("index", "timestamp"))]


def test_v3_empty_first_row_group_and_episode_across_row_groups(make_leaf, monkeypatch):
    # rewrite the one data file as: an empty row group, then episode 0 split over two row
    # groups, then episode 1 sharing a row group with the start of episode 2
    built = make_leaf(n_episodes=3, version="v3.0")
    path = v3_data_file(built.path)
    tbl = pq.read_table(path)
    assert tbl.num_rows == 24 + 30 + 36
    with pq.ParquetWriter(path, tbl.schema) as w:
        w.write_table(tbl.slice(0, 0))
        w.write_table(tbl.slice(0, 10))
        w.write_table(tbl.slice(10, 14))
        w.write_table(tbl.slice(24, 40))
        w.write_table(tbl.slice(64, 26))
    md = pq.ParquetFile(path).metadata
    assert [md.row_group(i).num_rows for i in range(md.num_row_groups)] == [0, 10, 14, 40, 26]
    r = LeafReader(built.path)
    assert [m.row_range for m in r.episodes] == [(0, 24), (24, 54), (54, 90)]
    calls = _record_parquet_reads(monkeypatch)
    eps = [r.read_episode(i) for i in range(3)]
    assert [(m, g) for m, g, _ in calls] == [
        ("read_row_groups", (1, 2)),  # the empty group 0 is skipped
        ("read_row_group", 3),  # episode 1 is the first 30 rows of group 3
        ("read_row_groups", (3, 4)),  # episode 2: the last 10 rows of 3, all of 4
    ]
    for ep, src in zip(eps, built.episodes, strict=True):
        np.testing.assert_array_equal(ep.frame_index, src.frame_index)
        np.testing.assert_array_equal(ep.arms["psm1"].jaw_rad, f32(src.arms["psm1"].jaw_rad))
        assert ep.repairs == ()
    calls.clear()
    idx = r.read_columns(2, ["index"])["index"]
    np.testing.assert_array_equal(idx, np.arange(54, 90))
    assert calls == [("read_row_groups", (3, 4), ("index",))]


def test_find_leaves_and_leaf_names(make_leaf, tmp_path):
    a = make_leaf(n_episodes=1, name="cautery")
    root = a.path.parent.parent
    nested = root / "Surgical/jhu/lcsr/arcade"
    nested.mkdir(parents=True)
    shutil.move(a.path, nested / "cautery")
    b = make_leaf(n_episodes=1, name="knot_tying")
    shutil.move(b.path, root / "Surgical/knot_tying")
    leaves = find_leaves(root)
    assert leaves == [root / "Surgical/jhu/lcsr/arcade/cautery", root / "Surgical/knot_tying"]
    r = LeafReader(leaves[0], root=root / "Surgical")
    assert r.leaf == "jhu/lcsr/arcade/cautery"
    assert r.read_episode(0).key == "jhu/lcsr/arcade/cautery/episode_000000"
    assert LeafReader(leaves[1]).leaf == "knot_tying"
    assert find_leaves(root / "Surgical/knot_tying") == [root / "Surgical/knot_tying"]
    with pytest.raises(DatasetNotFoundError):
        find_leaves(tmp_path / "absent")


def test_flatten_names():
    assert flatten_names([["a", "b"], ["c"]]) == ("a", "b", "c")
    assert flatten_names({"motors": ["x", "y"]}) == ("x", "y")
    assert flatten_names(None) is None
    assert flatten_names(["height", "width", "channels"]) == ("height", "width", "channels")


# --------------------------------------------------------------------------------------------
# known defects (OPENH_FORMAT.md "Known problems"), one test each
# --------------------------------------------------------------------------------------------
def test_broken_epoch_float32_timestamps(make_leaf):
    built = make_leaf(n_episodes=2, gaps={1: (5,)})
    path = data_file(built.path, 1)
    epoch = np.full(30, 1.7e9, dtype=np.float32)  # float32 epoch: every frame the same value

    rewrite_parquet(
        path,
        lambda t: t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(epoch)),
    )
    ep = LeafReader(built.path).read_episode(1)
    assert [x.kind for x in ep.repairs] == ["timestamps_broken"]
    assert str(path) in ep.repairs[0].detail and "episode 1" in ep.repairs[0].detail
    assert "1.7e+09" in ep.repairs[0].detail
    np.testing.assert_allclose(ep.timestamp_s, ep.frame_index / 30.0)
    # the real gap (frame index jump) survives the clock repair
    assert ep.intervals.gap_after.tolist() == [5]
    assert ep.repair_counts() == {"timestamps_broken": 30}
    with pytest.raises(RepairError, match=r"timestamps_broken.*episode 1.*1\.7e\+09"):
        LeafReader(built.path, strict=True).read_episode(1)
    LeafReader(built.path, strict=True).read_episode(0)  # clean episodes pass strict


@pytest.mark.parametrize("kind", ["constant", "non_monotonic"])
def test_constant_or_non_monotonic_timestamps(make_leaf, kind):
    built = make_leaf(n_episodes=1)
    ts = (
        np.zeros(24, np.float32)
        if kind == "constant"
        else np.arange(24, dtype=np.float32)[::-1] / 30
    )
    rewrite_parquet(
        data_file(built.path),
        lambda t: t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(ts)),
    )
    ep = LeafReader(built.path).read_episode(0)
    assert ep.repairs[0].kind == "timestamps_broken"
    np.testing.assert_allclose(ep.timestamp_s, np.arange(24) / 30)
    assert ep.intervals.n_gaps == 0


@pytest.mark.parametrize("version", VERSIONS)
def test_singleton_list_columns(make_leaf, version):
    built = make_leaf(n_episodes=2, version=version)
    path = (
        data_file(built.path, 0)
        if version == "v2.1"
        else built.path / "data/chunk-000/file-000.parquet"
    )

    def wrap(t: pa.Table) -> pa.Table:
        for name in ("timestamp", "frame_index"):
            i = t.schema.get_field_index(name)
            col = t.column(i).combine_chunks()
            offsets = pa.array(np.arange(len(col) + 1, dtype=np.int32))
            t = t.set_column(i, name, pa.ListArray.from_arrays(offsets, col))
        return t

    rewrite_parquet(path, wrap)
    r = LeafReader(built.path)
    ep = r.read_episode(0)
    kinds = [x.kind for x in ep.repairs]
    assert kinds == ["singleton_list_column", "singleton_list_column"]
    assert "'timestamp'" in ep.repairs[0].detail or "'timestamp'" in ep.repairs[1].detail
    np.testing.assert_array_equal(ep.timestamp_s, f32(built.episodes[0].timestamp_s))
    np.testing.assert_array_equal(ep.frame_index, built.episodes[0].frame_index)
    assert r.read_columns(0, ["frame_index"])["frame_index"].shape == (24,)
    with pytest.raises(RepairError, match=r"singleton_list_column.*episode 0"):
        LeafReader(built.path, strict=True).read_episode(0)


def test_float_fps(make_leaf):
    built = make_leaf(n_episodes=1)
    edit_json(built.path / "meta/info.json", lambda i: i.update(fps=30.0))
    r = LeafReader(built.path, strict=True)
    assert r.info.fps == 30 and r.repairs == ()
    assert any("float 30.0" in n for n in r.notes)
    edit_json(built.path / "meta/info.json", lambda i: i.update(fps=30.3785))
    r = LeafReader(built.path)
    assert [x.kind for x in r.repairs] == ["fps_non_integer"]
    assert r.info.fps == pytest.approx(30.3785)
    ep = r.read_episode(0)
    assert ep.fps == pytest.approx(30.3785)
    with pytest.raises(RepairError, match=r"fps_non_integer.*info.json.*30\.3785"):
        LeafReader(built.path, strict=True)
    edit_json(built.path / "meta/info.json", lambda i: i.update(fps=0))
    with pytest.raises(FormatError, match="fps"):
        LeafReader(built.path)


def test_missing_videos_are_flagged(make_leaf):
    built = make_leaf(n_episodes=3, with_video=True)
    cam = built.camera
    (built.path / f"videos/chunk-000/{cam}/episode_000001.mp4").unlink()
    r = LeafReader(built.path)
    assert r.episodes[1].flags == (f"missing_video:{cam}",)
    assert cam not in r.episodes[1].videos and cam in r.episodes[0].videos
    eps = list(r)
    assert len(eps) == 3 and eps[1].flags == (f"missing_video:{cam}",)
    with pytest.raises(DatasetNotFoundError, match="missing_video"):
        r.open_video(1)
    s = r.summary()
    assert s["flagged"] == {1: [f"missing_video:{cam}"]}
    assert s["cameras"][cam]["files_present"] == 2


@pytest.mark.parametrize(
    ("splits", "repair_kinds", "note"),
    [
        ({"train": "0:2"}, [], "1 episodes are in no split (2)"),
        ({"train": "0:2", "Recovery": "2:5"}, ["splits_out_of_range"], None),
        ({"train": "0-3"}, ["splits_unparsed"], None),
    ],
)
def test_stale_splits(make_leaf, splits, repair_kinds, note):
    built = make_leaf(n_episodes=3)
    edit_json(built.path / "meta/info.json", lambda i: i.update(splits=splits))
    r = LeafReader(built.path)
    assert [x.kind for x in r.repairs] == repair_kinds
    if "Recovery" in splits:
        assert r.split_ranges == {"train": (0, 2), "Recovery": (2, 3)}  # end-exclusive, clipped
    if note:
        assert any(note in n for n in r.notes)
        LeafReader(built.path, strict=True)  # a note is not a repair
    else:
        with pytest.raises(RepairError, match=repair_kinds[0]):
            LeafReader(built.path, strict=True)


def test_splits_cover_non_contiguous_indices(make_leaf):
    # 3 episodes, #1 removed: indices [0, 2], total_episodes=2. "0:3" covers both as written.
    built = make_leaf(n_episodes=3)
    data_file(built.path, 1).unlink()
    edit_jsonl(
        built.path / "meta/episodes.jsonl",
        lambda rows: [x for x in rows if x["episode_index"] != 1],
    )
    edit_json(
        built.path / "meta/info.json",
        lambda i: i.update(total_episodes=2, splits={"train": "0:3", "test": "2:4"}),
    )
    r = LeafReader(built.path)
    assert [m.episode_index for m in r.episodes] == [0, 2]
    assert r.split_ranges == {"train": (0, 3), "test": (2, 3)}  # clipped to largest index + 1
    assert [x.kind for x in r.repairs] == ["splits_out_of_range"]  # only "2:4" reaches past
    assert "largest index 2" in r.repairs[0].detail
    assert not any("no split" in n for n in r.notes)
    edit_json(built.path / "meta/info.json", lambda i: i.update(splits={"train": "0:3"}))
    r = LeafReader(built.path, strict=True)  # a correct leaf passes strict
    assert r.repairs == () and r.split_ranges == {"train": (0, 3)}
    assert not any("no split" in n for n in r.notes)


def test_end_inclusive_splits_are_reported_both_ways(make_leaf):
    built = make_leaf(n_episodes=3)
    r = LeafReader(built.path)
    info = replace(r.info, total_episodes=1752, splits={"train": "0:1751"})
    ranges, inclusive, repairs, notes = parse_splits(info, range(1752))
    assert ranges == {"train": (0, 1751)} and inclusive == {"train": (0, 1752)}
    assert repairs == []
    (note,) = notes
    assert "1 episodes are in no split (1751)" in note
    assert "end-inclusive they cover every episode" in note
    assert "'train' = '0:1751' covers 0-1750 end-exclusive (LeRobot), 0-1751 end-inclusive" in note
    # Two ranges that tile the episodes when read end-inclusive.
    info = replace(r.info, total_episodes=10, splits={"train": "0:6", "val": "7:9"})
    ranges, inclusive, repairs, notes = parse_splits(info, range(10))
    assert ranges == {"train": (0, 6), "val": (7, 9)}
    assert inclusive == {"train": (0, 7), "val": (7, 10)}
    assert repairs == [] and "(6, 9)" in notes[0] and "look end-inclusive" in notes[0]
    # Uncovered episodes that an inclusive reading does not cover either: stale, no hint.
    info = replace(r.info, total_episodes=10, splits={"train": "0:5"})
    _, _, _, notes = parse_splits(info, range(10))
    assert notes == ["5 episodes are in no split (5-9); splits may be stale"]
    # The reader exposes both readings.
    edit_json(built.path / "meta/info.json", lambda i: i.update(splits={"train": "0:2"}))
    r = LeafReader(built.path, strict=True)
    assert r.split_ranges == {"train": (0, 2)} and r.split_ranges_inclusive == {"train": (0, 3)}
    s = r.summary(read_data=False)
    assert s["splits"] == {"train": [0, 2]} and s["splits_inclusive"] == {"train": [0, 3]}


def test_non_unit_and_zero_quaternions(make_leaf):
    built = make_leaf(n_episodes=1)

    def damage(t: pa.Table) -> pa.Table:
        i = t.schema.get_field_index(STATE)
        v = t.column(i).combine_chunks().flatten().to_numpy().reshape(-1, 16).copy()
        v[2:5, 3:7] *= 1.5  # psm1: 3 quaternions with norm 1.5
        v[7, 11:15] = 0.0  # psm2: a zero quaternion
        v[8, 11] = np.nan  # psm2: a non-finite one
        arr = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1).astype(np.float32)), 16)
        return t.set_column(i, STATE, arr)

    rewrite_parquet(data_file(built.path), damage)
    ep = LeafReader(built.path).read_episode(0)
    counts = ep.repair_counts()
    assert counts == {"quaternion_renormalized": 3, "quaternion_invalid": 2}
    q1 = ep.arms["psm1"].quat_xyzw
    np.testing.assert_allclose(np.linalg.norm(q1, axis=1), 1.0, atol=1e-6)
    src = built.episodes[0].arms["psm1"].quat_xyzw
    assert np.max(geodesic_angle(q1, src)) < 1e-6
    assert ep.arms["psm1"].valid.all()
    assert np.flatnonzero(~ep.arms["psm2"].valid).tolist() == [7, 8]
    msg = next(x.detail for x in ep.repairs if x.kind == "quaternion_invalid")
    assert "row 7" in msg and "[0.0, 0.0, 0.0, 0.0]" in msg
    with pytest.raises(RepairError, match="quaternion_renormalized.*norm"):
        LeafReader(built.path, strict=True).read_episode(0)


def test_rejected_episodes_have_reasons(make_leaf):
    built = make_leaf(n_episodes=4)
    data_file(built.path, 1).unlink()
    rewrite_parquet(data_file(built.path, 2), lambda t: t.drop_columns([STATE]))
    r = LeafReader(built.path)
    assert "data file missing" in r.rejected[1]
    eps = list(r)
    assert [e.episode_index for e in eps] == [0, 3]
    assert set(r.rejected) == {1, 2}
    assert "required columns ['observation.state'] are absent" in r.rejected[2]
    with pytest.raises(FormatError, match="data file missing"):
        r.read_episode(1)
    with pytest.raises(FormatError, match="absent"):
        LeafReader(built.path).read_episode(2)
    assert set(r.summary()["rejected"]) == {1, 2}


def test_length_mismatch_repaired_or_rejected(make_leaf):
    built = make_leaf(n_episodes=2)
    edit_jsonl(
        built.path / "meta/episodes.jsonl",
        lambda rows: [
            dict(x, length=x["length"] + 5) if x["episode_index"] == 0 else x for x in rows
        ],
    )
    # episode 1's file holds another episode's rows: beyond repair
    rewrite_parquet(
        data_file(built.path, 1),
        lambda t: t.set_column(
            t.schema.get_field_index("episode_index"),
            "episode_index",
            pc.add(t.column("episode_index"), 3),
        ),
    )
    r = LeafReader(built.path)
    ep = r.read_episode(0)
    assert [x.kind for x in ep.repairs] == ["length_mismatch"]
    assert "declared length 29 but the file has 24 rows" in ep.repairs[0].detail
    with pytest.raises(FormatError, match=r"episode_index values \[4\]"):
        r.read_episode(1)
    assert 1 in r.rejected


def test_v3_row_range_beyond_file_is_rejected(make_leaf):
    built = make_leaf(n_episodes=2, version="v3.0")
    ep_path = built.path / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(ep_path)
    i = t.schema.get_field_index("dataset_to_index")
    t = t.set_column(i, "dataset_to_index", pa.array([24, 80]))
    pq.write_table(t, ep_path)
    r = LeafReader(built.path)
    with pytest.raises(FormatError, match="outside the file's 54 rows"):
        r.read_episode(1)
    assert list(r.rejected) == [1]


def test_invalid_info_json(tmp_path, make_leaf):
    built = make_leaf(n_episodes=1)
    edit_json(built.path / "meta/info.json", lambda i: i.update(codebase_version="v1.6"))
    with pytest.raises(FormatError, match="v1.6"):
        LeafReader(built.path)
    with pytest.raises(DatasetNotFoundError, match="meta/info.json"):
        LeafReader(tmp_path)


# --------------------------------------------------------------------------------------------
# writer rules
# --------------------------------------------------------------------------------------------
def test_writer_refuses_overwrite_and_is_atomic(make_leaf, tmp_path):
    built = make_leaf(n_episodes=1)
    with pytest.raises(OutputExistsError, match="force"):
        LeafWriter(built.path)
    ep = synthetic_episode(10, seed=5)
    with LeafWriter(built.path, force=True, version="v3.0") as w:
        w.add_episode(ep)
    assert LeafReader(built.path).info.codebase_version == "v3.0"
    assert len(LeafReader(built.path)) == 1
    target = tmp_path / "aborted"
    with pytest.raises(RuntimeError), LeafWriter(target) as w:
        w.add_episode(ep)
        raise RuntimeError("boom")
    assert not target.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    with pytest.raises(FormatError, match="no episodes"):
        LeafWriter(tmp_path / "empty").close()
    with pytest.raises(FormatError, match=r"action must be \(10, 16\)"):
        LeafWriter(tmp_path / "bad").add_episode(ep, action=np.zeros((10, 3)))


def test_extra_columns_round_trip(tmp_path):
    ep = synthetic_episode(12, seed=1)
    extra = {
        "observation.force": np.arange(36, dtype=np.float32).reshape(12, 3),
        "phase": np.arange(12),
    }
    with LeafWriter(tmp_path / "x", version="v3.0") as w:
        w.add_episode(ep, extra_columns=extra)
        with pytest.raises(FormatError, match="extra columns"):
            w.add_episode(ep)
    cols = LeafReader(tmp_path / "x").read_columns(0, ["observation.force", "phase"])
    np.testing.assert_array_equal(cols["observation.force"], extra["observation.force"])
    np.testing.assert_array_equal(cols["phase"], extra["phase"])


@pytest.mark.parametrize("version", VERSIONS)
def test_video_round_trip(make_leaf, version):
    built = make_leaf(n_episodes=3, version=version, with_video=True)
    r = LeafReader(built.path)
    cam = built.camera
    info = r.info.features[cam].info
    assert info is not None and info["video.codec"] == "mpeg4" and info["video.height"] == 32
    if version == "v3.0":
        refs = [m.videos[cam] for m in r.episodes]
        assert refs[0].from_timestamp_s == 0.0
        for a, b in itertools.pairwise(refs):
            assert b.from_timestamp_s == pytest.approx(a.to_timestamp_s)
        assert {x.path for x in refs} == {built.path / f"videos/{cam}/chunk-000/file-000.mp4"}
    for m in r.episodes:
        with r.open_video(m.episode_index) as vr:
            assert len(vr) == m.length
            frames = vr.read([0, m.length - 1])
        want = built.frames[m.episode_index][[0, m.length - 1]].astype(float)
        assert np.mean(np.abs(frames.astype(float) - want)) < 12  # lossy codec, same frames
    assert r.check_videos() == {}


def test_check_videos_reports_mismatch(make_leaf):
    from openh_kin.io.video import encode_video

    built = make_leaf(n_episodes=2, with_video=True)
    cam = built.camera
    path = built.path / f"videos/chunk-000/{cam}/episode_000000.mp4"
    encode_video(path, built.frames[0][:-2], fps=30, codec="mpeg4", force=True)
    r = LeafReader(built.path)
    bad = r.check_videos()
    assert list(bad) == [0]
    assert bad[0][cam]["video_frames"] == 22 and bad[0][cam]["rows"] == 24
    assert r.summary(check_videos=True)["video_mismatches"][0][cam]["video_frames"] == 22


def test_v3_many_data_files_and_chunks(make_leaf):
    # a size limit of 0 MB starts a new data file for every episode; 2 files per chunk
    built = make_leaf(n_episodes=5, version="v3.0", data_files_size_in_mb=0, chunks_size=2)
    files = sorted(
        p.relative_to(built.path).as_posix() for p in built.path.glob("data/**/*.parquet")
    )
    assert files == [
        "data/chunk-000/file-000.parquet",
        "data/chunk-000/file-001.parquet",
        "data/chunk-001/file-000.parquet",
        "data/chunk-001/file-001.parquet",
        "data/chunk-002/file-000.parquet",
    ]
    r = LeafReader(built.path)
    assert [m.row_range for m in r.episodes] == [(0, n) for n in (24, 30, 36, 42, 48)]
    for ep, src in zip(r, built.episodes, strict=True):
        np.testing.assert_array_equal(ep.arms["psm2"].jaw_rad, f32(src.arms["psm2"].jaw_rad))
    idx = np.concatenate([r.read_columns(i, ["index"])["index"] for i in range(5)])
    np.testing.assert_array_equal(idx, np.arange(idx.size))


def test_ragged_list_column_rejects_the_episode(make_leaf):
    built = make_leaf(n_episodes=2)

    def ragged(t: pa.Table) -> pa.Table:
        i = t.schema.get_field_index(STATE)
        v = t.column(i).combine_chunks().flatten().to_numpy()
        lengths = np.full(t.num_rows, 16)
        lengths[3], lengths[4] = 15, 17
        offsets = pa.array(np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32))
        return t.set_column(i, STATE, pa.ListArray.from_arrays(offsets, pa.array(v)))

    rewrite_parquet(data_file(built.path, 1), ragged)
    r = LeafReader(built.path)
    assert [e.episode_index for e in r] == [0]
    assert "list rows of different lengths (15 to 17)" in r.rejected[1]


def test_reader_pickles_without_open_files(make_leaf):
    import pickle

    built = make_leaf(n_episodes=2, version="v3.0")
    r = LeafReader(built.path)
    first = r.read_episode(0)
    clone = pickle.loads(pickle.dumps(r))
    again = clone.read_episode(0)
    np.testing.assert_array_equal(again.arms["psm1"].quat_xyzw, first.arms["psm1"].quat_xyzw)
    assert again.key == first.key


# --------------------------------------------------------------------------------------------
# episode_from_table: the reader's logic on rows loaded elsewhere
# --------------------------------------------------------------------------------------------
def assert_same_episode(a, b) -> None:
    assert (a.key, a.episode_index, a.leaf, a.fps) == (b.key, b.episode_index, b.leaf, b.fps)
    np.testing.assert_array_equal(a.timestamp_s, b.timestamp_s)
    np.testing.assert_array_equal(a.frame_index, b.frame_index)
    np.testing.assert_array_equal(a.state8(), b.state8())
    np.testing.assert_array_equal(a.valid, b.valid)
    assert a.intervals == b.intervals
    assert (a.task, dict(a.tools), a.flags) == (b.task, dict(b.tools), b.flags)
    assert a.repair_counts() == b.repair_counts()


def _damage_quaternions(t: pa.Table) -> pa.Table:
    i = t.schema.get_field_index(STATE)
    v = t.column(i).combine_chunks().flatten().to_numpy().reshape(-1, 16).copy()
    v[2:5, 3:7] *= 1.5
    v[7, 11:15] = 0.0
    arr = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1).astype(np.float32)), 16)
    return t.set_column(i, STATE, arr)


@pytest.mark.parametrize("version", VERSIONS)
def test_episode_from_table_equals_read_episode(make_leaf, version):
    built = make_leaf(n_episodes=3, version=version, gaps={1: (6,)}, quat_order="wxyz")
    path = (
        data_file(built.path, 1)
        if version == "v2.1"
        else built.path / "data/chunk-000/file-000.parquet"
    )
    rewrite_parquet(path, _damage_quaternions)
    r = LeafReader(built.path)
    for e in range(3):
        ours = r.read_episode(e)
        rows = r.meta(e).row_range if version == "v3.0" else (0, r.meta(e).length)
        table = pq.read_table(data_file(built.path, e) if version == "v2.1" else path)
        table = table.slice(rows[0], rows[1] - rows[0])  # every column, as loaded elsewhere
        theirs = r.episode_from_table(table, e, provenance={"hf_rows": rows})
        assert_same_episode(theirs, ours)
        assert theirs.provenance["source"] == "table"
        assert theirs.provenance["hf_rows"] == rows
        assert theirs.provenance["quat_order"] == {"psm1": "wxyz", "psm2": "wxyz"}
        assert "data_file" in ours.provenance and "data_file" not in theirs.provenance
    start = r.meta(1).row_range[0] if version == "v3.0" else 0
    damaged = r.episode_from_table(pq.read_table(path).slice(start, 30), 1)
    assert damaged.repair_counts() == {"quaternion_renormalized": 3, "quaternion_invalid": 1}
    assert damaged.intervals.gap_after.tolist() == [6]
    assert any("(table)" in x.detail for x in damaged.repairs)


def test_episode_from_table_repairs_strict_and_errors(make_leaf):
    built = make_leaf(n_episodes=2)
    table = pq.read_table(data_file(built.path, 0))
    # one-element lists (the Open-H quirk) are unwrapped and recorded, as by read_episode
    i = table.schema.get_field_index("frame_index")
    col = table.column(i).combine_chunks()
    offsets = pa.array(np.arange(len(col) + 1, dtype=np.int32))
    wrapped = table.set_column(i, "frame_index", pa.ListArray.from_arrays(offsets, col))
    r = LeafReader(built.path)
    ep = r.episode_from_table(wrapped, 0, where="my rows")
    assert [x.kind for x in ep.repairs] == ["singleton_list_column"]
    assert "my rows" in ep.repairs[0].detail
    np.testing.assert_array_equal(ep.frame_index, built.episodes[0].frame_index)
    with pytest.raises(RepairError, match="singleton_list_column.*my rows"):
        LeafReader(built.path, strict=True).episode_from_table(wrapped, 0, where="my rows")
    # fewer rows than the episode table declares: used, and recorded
    short = r.episode_from_table(table.slice(0, 10), 0)
    assert short.n_frames == 10
    assert short.repair_counts() == {"length_mismatch": 1}
    assert "the table has 10 rows" in short.repairs[0].detail
    with pytest.raises(FormatError, match=r"required columns \['observation.state'\] are absent"):
        r.episode_from_table(table.drop_columns([STATE]), 0)
    with pytest.raises(FormatError, match=r"episode_index values \[0\], not 1"):
        r.episode_from_table(table, 1)
    with pytest.raises(FormatError, match="no rows"):
        r.episode_from_table(table.slice(0, 0), 0)
    assert not r.rejected  # rows from elsewhere never mark the leaf's episodes rejected
    # an episode the table does not list: named by the index given, no declared length
    unlisted = r.episode_from_table(table.drop_columns(["episode_index"]), 7)
    assert unlisted.key.endswith("episode_000007") and unlisted.repairs == ()


# --------------------------------------------------------------------------------------------
# image statistics: lerobot's sampling, exact numbers
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("n", "k"),
    [(1, 1), (7, 7), (99, 99), (100, 100), (134, 100), (464, 100), (466, 100), (1000, 177),
     (5000, 594), (10000, 1000), (20000, 1681), (10**7, 10000)],
)  # fmt: skip
def test_image_sample_indices_follow_lerobot(n, k):
    # k: lerobot's documented estimate_num_samples table (k = n below 100, int(n**0.75) above)
    idx = image_sample_indices(n)
    assert idx.size == k and idx[0] == 0 and idx[-1] == n - 1
    assert np.all(np.diff(idx) >= 1)
    np.testing.assert_array_equal(idx, np.round(np.linspace(0, n - 1, k)).astype(int))
    with pytest.raises(FormatError, match="at least one frame"):
        image_sample_indices(0)


@pytest.mark.parametrize(
    ("hw", "step"),
    [((32, 48), 1), ((299, 200), 1), ((180, 320), 2), ((540, 960), 6), ((300, 100), 2),
     ((1080, 1920), 12), ((480, 640), 4)],
)  # fmt: skip
def test_image_downsample_step_follows_lerobot(hw, step):
    assert image_downsample_step(*hw) == step


@pytest.mark.parametrize(("n", "hw"), [(134, (180, 320)), (40, (32, 48)), (1, (64, 96))])
def test_image_stats_are_exact_on_the_sampled_pixels(n, hw):
    rng = np.random.default_rng(n)
    frames = rng.integers(0, 256, size=(n, *hw, 3), dtype=np.uint8)
    frames[..., 2] //= 3  # channels with different ranges
    img = ImageStats(n)
    for f in frames:
        img.add(f)
    st = img.stats(quantiles=True)
    s = image_downsample_step(*hw)
    px = frames[image_sample_indices(n)][:, ::s, ::s].reshape(-1, 3).astype(np.float64) / 255.0
    oracle = {
        "min": px.min(axis=0),
        "max": px.max(axis=0),
        "mean": px.mean(axis=0),
        "std": px.std(axis=0),
        **dict(
            zip(QUANTILE_KEYS, np.quantile(px, [0.01, 0.1, 0.5, 0.9, 0.99], axis=0), strict=True)
        ),
    }
    for key, want in oracle.items():
        got = np.asarray(st[key])
        assert got.shape == (3, 1, 1), key
        np.testing.assert_allclose(got[:, 0, 0], want, rtol=1e-12, atol=1e-15, err_msg=key)
    assert st["count"] == [min(n, 100)]
    assert set(img.stats(quantiles=False)) == {"min", "max", "mean", "std", "count"}


def test_image_stats_need_every_frame():
    img = ImageStats(50)
    for _ in range(49):
        img.add(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(FormatError, match="49 frames were given for an episode of 50"):
        img.stats(quantiles=False)


@pytest.mark.parametrize("version", VERSIONS)
def test_written_image_stats_are_the_sampled_ones(make_leaf, version):
    built = make_leaf(n_episodes=2, n_frames=[24, 130], version=version, with_video=True)
    cam = built.camera
    meta = built.path / "meta"
    if version == "v2.1":
        rows = [json.loads(x) for x in (meta / "episodes_stats.jsonl").read_text().splitlines()]
        st = rows[1]["stats"][cam]
    else:
        ep_tbl = pq.read_table(meta / "episodes/chunk-000/file-000.parquet").to_pylist()
        st = {k.split("/")[-1]: v for k, v in ep_tbl[1].items() if k.startswith(f"stats/{cam}/")}
    px = built.frames[1][image_sample_indices(130)].reshape(-1, 3) / 255.0  # 32x48: no stride
    assert st["count"] == [100]
    np.testing.assert_allclose(np.asarray(st["mean"])[:, 0, 0], px.mean(axis=0), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(st["std"])[:, 0, 0], px.std(axis=0), rtol=1e-10)
    assert ("q50" in st) == (version == "v3.0")


# --------------------------------------------------------------------------------------------
# pre-encoded episode videos (workers encode, the writer checks and places)
# --------------------------------------------------------------------------------------------
CAM = "observation.images.endoscope.left"


@pytest.mark.parametrize("version", VERSIONS)
def test_pre_encoded_videos_equal_frames_given(tmp_path, version):
    lengths = [9, 14, 11]
    eps = [synthetic_episode(n, seed=i, index=i) for i, n in enumerate(lengths)]
    frames = [synthetic_frames(n, (32, 48), seed=i) for i, n in enumerate(lengths)]
    kw = {"version": version, "cameras": {CAM: (32, 48)}, "codec": "mpeg4"}
    with LeafWriter(tmp_path / "a" / "leaf", **kw) as w:
        for ep, fr in zip(eps, frames, strict=True):
            w.add_episode(ep, frames={CAM: fr})
    with LeafWriter(tmp_path / "b" / "leaf", **kw) as w:
        spec = w.video_spec(CAM)
        # as a worker would: encode into the writer's staging area, out of order
        encoded = {
            i: spec.encode(w.incoming_path(CAM, i), iter(frames[i]), n_frames=lengths[i])
            for i in (2, 0, 1)
        }
        assert all(str(w._stage) in str(v.path) for v in encoded.values())
        for i, ep in enumerate(eps):
            w.add_episode(ep, videos={CAM: encoded[i]})
    a, b = tmp_path / "a" / "leaf", tmp_path / "b" / "leaf"
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files_a == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files_a:  # same encoder, same frames: every file is byte-identical
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert not any(p.name.startswith(".") for p in b.rglob("*"))


def test_pre_encoded_video_checks(tmp_path):
    from openh_kin.io._leaf_writer import EncodedVideo, VideoSpec
    from openh_kin.io.video import encode_video

    ep = synthetic_episode(10, seed=1)
    fr = synthetic_frames(10, (32, 48), seed=1)
    w = LeafWriter(tmp_path / "leaf", cameras={CAM: (32, 48)}, codec="mpeg4")
    spec = w.video_spec(CAM)
    good = spec.encode(tmp_path / "good.mp4", fr, n_frames=10)
    with pytest.raises(FormatError, match="given both frames and a pre-encoded video"):
        w.add_episode(ep, frames={CAM: fr}, videos={CAM: good})
    with pytest.raises(FormatError, match="videos for unknown cameras"):
        w.add_episode(ep, videos={"observation.images.other": good})
    other = VideoSpec(CAM, 30.0, 32, 48, "libsvtav1")
    with pytest.raises(FormatError, match="encode it with writer.video_spec"):
        w.add_episode(ep, videos={CAM: replace(good, spec=other)})
    with pytest.raises(FormatError, match="9 frames for an episode of 10 rows"):
        w.add_episode(ep, videos={CAM: replace(good, n_frames=9)})
    fast = tmp_path / "fast.mp4"  # 60 fps: two frames per 1/30 s period
    encode_video(fast, fr, fps=60, codec="mpeg4")
    with pytest.raises(FormatError, match="cannot be read.*both map to episode frame"):
        w.add_episode(ep, videos={CAM: replace(good, path=fast)})
    short = tmp_path / "short.mp4"
    encode_video(short, fr[:8], fps=30, codec="mpeg4")
    with pytest.raises(FormatError, match="holds 8 frames on the 1/fps grid"):
        w.add_episode(ep, videos={CAM: replace(good, path=short)})
    with pytest.raises(FormatError, match="expected an EncodedVideo"):
        w.add_episode(ep, videos={CAM: str(good.path)})  # type: ignore[dict-item]
    with pytest.raises(FormatError, match=r"frame 3 has shape \(32, 47, 3\)"):
        spec.encode(tmp_path / "bad.mp4", [*fr[:3], fr[3][:, :47]], n_frames=10)
    with pytest.raises(FormatError, match="8 frames given for 10 rows"):
        spec.encode(tmp_path / "bad.mp4", fr[:8], n_frames=10)
    assert not (tmp_path / "bad.mp4").exists()
    assert w.add_episode(ep, videos={CAM: good}) == 0  # nothing was written by the failures
    assert not good.path.exists()  # moved into the leaf
    assert isinstance(good, EncodedVideo)
    w.incoming_path(CAM, 5).write_bytes(b"a worker's leftover")
    info = w.close()
    assert info.total_episodes == 1
    assert not any(p.name.startswith(".") for p in (tmp_path / "leaf").rglob("*"))
    r = LeafReader(tmp_path / "leaf")
    assert r.check_videos() == {}
    with pytest.raises(FormatError, match="no camera 'nope'"):
        LeafWriter(tmp_path / "x", cameras={CAM: (32, 48)}).video_spec("nope")


def test_abort_removes_pre_encoded_videos(tmp_path):
    with (
        pytest.raises(RuntimeError, match="boom"),
        LeafWriter(tmp_path / "leaf", cameras={CAM: (32, 48)}, codec="mpeg4") as w,
    ):
        spec = w.video_spec(CAM)
        spec.encode(w.incoming_path(CAM, 0), synthetic_frames(5, (32, 48)), n_frames=5)
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
