"""LeafReader: round trips in both versions, every known defect, strict mode."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from factories import edit_jsonl, rewrite_parquet
from leaf_helpers import STATE, VERSIONS, data_file, f32, v3_data_file

from openh_kin.errors import (
    DatasetNotFoundError,
    FormatError,
    RepairError,
)
from openh_kin.io.inspect import summarize_leaf
from openh_kin.io.leaf_layout import jhu_state_names
from openh_kin.io.lerobot import LeafReader
from openh_kin.quaternion import geodesic_angle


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
    s = summarize_leaf(r)
    assert s["flagged"] == {1: [f"missing_video:{cam}"]}
    assert s["cameras"][cam]["files_present"] == 2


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
    assert set(summarize_leaf(r)["rejected"]) == {1, 2}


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
    assert summarize_leaf(r, check_videos=True)["video_mismatches"][0][cam]["video_frames"] == 22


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
# the clock alone, rejected episodes, bad arguments, the shared zero-quaternion tolerance
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("version", VERSIONS)
def test_read_clock_equals_the_clock_of_read_episode(make_leaf, version):
    from openh_kin.io.lerobot import EpisodeRejectedError

    built = make_leaf(n_episodes=3, version=version, gaps={1: (10,), 2: (3, 20)})
    epoch = pa.array(1.7e9 + np.arange(24) / 30, type=pa.float32())  # a broken clock
    target = data_file(built.path, 0) if version == "v2.1" else None
    if target is not None:
        rewrite_parquet(
            target, lambda t: t.set_column(t.column_names.index("timestamp"), "timestamp", epoch)
        )
    r = LeafReader(built.path)
    for i in range(3):
        clock, ep = r.read_clock(i), r.read_episode(i)
        assert clock.n_frames == ep.n_frames
        np.testing.assert_array_equal(clock.timestamp_s, ep.timestamp_s)
        np.testing.assert_array_equal(clock.frame_index, ep.frame_index)
        assert clock.intervals == ep.intervals
        assert clock.repairs == ep.repairs
    assert [r.read_clock(i).intervals.n_gaps for i in range(3)] == [0, 1, 2]
    if target is not None:
        assert [x.kind for x in r.read_clock(0).repairs] == ["timestamps_broken"]
    if version == "v2.1":  # rows of another episode: rejected by read_clock, and recorded
        rewrite_parquet(
            data_file(built.path, 2),
            lambda t: t.set_column(
                t.schema.get_field_index("episode_index"),
                "episode_index",
                pc.add(t.column("episode_index"), 3),
            ),
        )
        r = LeafReader(built.path)
        with pytest.raises(EpisodeRejectedError, match=r"episode_index values \[5\]") as info:
            r.read_clock(2)
        assert isinstance(info.value, FormatError)
        assert "episode_index values [5]" in r.rejected[2]
        with pytest.raises(EpisodeRejectedError, match=r"is rejected: .*episode_index values"):
            r.read_episode(2)
        data_file(built.path, 1).unlink()
        with pytest.raises(EpisodeRejectedError, match="is rejected: data file missing"):
            LeafReader(built.path).read_clock(1)


def test_reader_argument_errors(make_leaf):
    from openh_kin.errors import ArgumentError

    built = make_leaf(n_episodes=1)
    for bad in (1.0, 0.5, float("nan"), float("inf"), True, "2"):
        with pytest.raises(ArgumentError, match="gap_factor=.* must be a finite number > 1"):
            LeafReader(built.path, gap_factor=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="gap_factor=1.0"):  # still a ValueError, as before
        LeafReader(built.path, gap_factor=1.0)
    for bad in (-1e-3, float("nan")):
        with pytest.raises(ArgumentError, match="quat_norm_tol=.* must be a finite number >= 0"):
            LeafReader(built.path, quat_norm_tol=bad)
    assert LeafReader(built.path, gap_factor=1.01).gap_factor == 1.01


def test_zero_quaternion_tolerance_is_the_shared_one(make_leaf):
    from openh_kin.quaternion import ZERO_NORM_TOL

    built = make_leaf(n_episodes=1)
    below, above = 0.5 * ZERO_NORM_TOL, 4.0 * ZERO_NORM_TOL

    def damage(t: pa.Table) -> pa.Table:
        i = t.schema.get_field_index(STATE)
        v = t.column(i).combine_chunks().flatten().to_numpy().reshape(-1, 16).copy()
        v[3, 3:7] = [0.0, 0.0, 0.0, below]  # psm1: a zero quaternion
        v[4, 3:7] = [0.0, 0.0, 0.0, above]  # psm1: tiny but usable: renormalised
        arr = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1).astype(np.float32)), 16)
        return t.set_column(i, STATE, arr)

    rewrite_parquet(data_file(built.path), damage)
    ep = LeafReader(built.path).read_episode(0)
    psm1 = ep.arms["psm1"]
    assert np.flatnonzero(~psm1.valid).tolist() == [3]
    np.testing.assert_allclose(psm1.quat_xyzw[4], [0.0, 0.0, 0.0, 1.0], atol=1e-7)
    assert ep.repair_counts() == {"quaternion_renormalized": 1, "quaternion_invalid": 1}


def test_episode_keys_come_from_the_one_function(make_leaf):
    from openh_kin.episode import episode_key

    built = make_leaf(n_episodes=2, name="cautery")
    r = LeafReader(built.path, root=built.path.parent)
    assert r.episode_key(1) == episode_key("cautery", 1) == "cautery/episode_000001"
    assert [ep.key for ep in r] == [episode_key("cautery", i) for i in range(2)]
