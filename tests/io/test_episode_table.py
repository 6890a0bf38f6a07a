"""The episode table: path templates and chunks, fallbacks when tables are missing, indices."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from factories import edit_jsonl
from leaf_helpers import data_file

from openh_kin.errors import (
    RepairError,
)
from openh_kin.io.lerobot import LeafReader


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
