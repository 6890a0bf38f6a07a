"""info.json splits: stale, non-contiguous and end-inclusive ranges."""

from __future__ import annotations

from dataclasses import replace

import pytest
from factories import edit_json, edit_jsonl
from leaf_helpers import data_file

from openh_kin.errors import (
    RepairError,
)
from openh_kin.io.inspect import summarize_leaf
from openh_kin.io.leaf_splits import parse_splits
from openh_kin.io.lerobot import LeafReader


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
    s = summarize_leaf(r, read_data=False)
    assert s["splits"] == {"train": [0, 2]} and s["splits_inclusive"] == {"train": [0, 3]}
