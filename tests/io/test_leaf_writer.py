"""LeafWriter: info.json and stats per version, atomic writes, extra columns, v3.0 files."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from factories import synthetic_episode
from leaf_helpers import CAM, STATE, VERSIONS, data_file, f32

from openh_kin.errors import (
    FormatError,
    OutputExistsError,
)
from openh_kin.io.leaf_stats import (
    QUANTILE_KEYS,
)
from openh_kin.io.lerobot import LeafReader, LeafWriter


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


def test_writer_argument_errors(tmp_path):
    from openh_kin.errors import ArgumentError

    cases = [
        ({"version": "v9.9"}, r"version='v9\.9': LeafWriter writes 'v2\.1' or 'v3\.0'"),
        ({"version": 3}, r"version=3"),
        ({"layout": "dvrk"}, r"layout='dvrk': expected 'jhu' or 'hamlyn'"),
        ({"quat_order": "xyz"}, r"quat_order='xyz'"),
        ({"fps": float("nan")}, r"fps=nan must be finite and > 0"),
        ({"fps": True}, r"fps=True"),
        ({"fps": -30}, r"fps=-30"),
        ({"chunks_size": 0}, r"chunks_size=0 must be an integer >= 1"),
        ({"data_files_size_in_mb": -1}, r"data_files_size_in_mb=-1 must be an integer >= 0"),
        ({"video_files_size_in_mb": -5}, r"video_files_size_in_mb=-5 must be an integer >= 0"),
        ({"cameras": {CAM: (-32, 48)}}, r"\(H, W\) > 0, got \(-32, 48\)"),
        ({"cameras": {"a/b": (32, 48)}}, r"camera 'a/b'"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ArgumentError, match=message) as info:
            LeafWriter(tmp_path / "leaf", **kwargs)
        assert isinstance(info.value, FormatError)  # the class it had before
    assert list(tmp_path.iterdir()) == []  # nothing was staged
