"""The lerobot adapter without lerobot: version mapping, pre-flight file checks, import error.

The interoperability proofs with the real lerobot are in ``test_lerobot_interop.py`` (they run
in a lerobot venv, see ``docs/lerobot.md``); these run everywhere.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from factories import edit_jsonl

from openh_kin.errors import OpenHError
from openh_kin.io.lerobot import LeafReader
from openh_kin.io.lerobot_adapter import (
    LEROBOT_INSTALL_HINT,
    LeRobotUnavailableError,
    episode_from_lerobot,
    lerobot_clock_problems,
    lerobot_format,
    lerobot_missing_files,
    load_lerobot_dataset,
)

CAM = "observation.images.endoscope.left"
HAS_LEROBOT = importlib.util.find_spec("lerobot") is not None


@pytest.mark.parametrize(
    ("version", "fmt"),
    [("0.3.3", "v2.1"), ("0.3.2", "v2.1"), ("0.4.0", "v3.0"), ("0.6.1", "v3.0"), ("1.0", "v3.0")],
)
def test_lerobot_format(version: str, fmt: str) -> None:
    assert lerobot_format(version) == fmt


def test_lerobot_format_rejects_garbage() -> None:
    with pytest.raises(ValueError, match="cannot parse lerobot version 'dev'"):
        lerobot_format("dev")


@pytest.mark.skipif(HAS_LEROBOT, reason="lerobot is installed here")
def test_missing_lerobot_says_how_to_install(make_leaf: Callable[..., Any]) -> None:
    b = make_leaf(n_episodes=1, n_frames=5)
    with pytest.raises(LeRobotUnavailableError) as info:
        load_lerobot_dataset(b.path)
    assert isinstance(info.value, ImportError)
    assert isinstance(info.value, OpenHError)
    msg = str(info.value)
    assert "lerobot==0.3.3" in msg
    assert "Python >= 3.12" in msg
    assert "docs/lerobot.md" in msg
    assert LEROBOT_INSTALL_HINT in msg


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_complete_leaf_has_nothing_missing(make_leaf: Callable[..., Any], version: str) -> None:
    b = make_leaf(n_episodes=3, n_frames=6, version=version, with_video=True)
    assert lerobot_missing_files(LeafReader(b.path)) == {}


def test_missing_video_and_meta_files_are_listed(make_leaf: Callable[..., Any]) -> None:
    b = make_leaf(n_episodes=3, n_frames=6, version="v2.1", with_video=True)
    reader = LeafReader(b.path)
    Path(reader.meta(1).videos[CAM].path).unlink()
    (b.path / "meta" / "episodes_stats.jsonl").unlink()
    missing = lerobot_missing_files(LeafReader(b.path))
    assert missing == {-1: ["meta/episodes_stats.jsonl"], 1: [f"video {CAM}"]}
    # only the selected episodes are checked, as lerobot does
    assert lerobot_missing_files(LeafReader(b.path), episodes=[0, 2]) == {
        -1: ["meta/episodes_stats.jsonl"]
    }


def test_missing_data_file_and_unknown_episode(make_leaf: Callable[..., Any]) -> None:
    b = make_leaf(n_episodes=2, n_frames=6, version="v2.1")
    (b.path / "data" / "chunk-000" / "episode_000001.parquet").unlink()
    missing = lerobot_missing_files(LeafReader(b.path), episodes=[1, 5])
    assert missing == {
        1: ["data/chunk-000/episode_000001.parquet"],
        5: ["episode not in the episode table"],
    }


def test_non_contiguous_episodes_are_reported(make_leaf: Callable[..., Any]) -> None:
    b = make_leaf(n_episodes=3, n_frames=6, version="v2.1")
    edit_jsonl(b.path / "meta" / "episodes.jsonl", lambda rows: [rows[0], rows[2]])
    (b.path / "data" / "chunk-000" / "episode_000001.parquet").unlink()
    missing = lerobot_missing_files(LeafReader(b.path))
    assert list(missing) == [-1]
    (reason,) = missing[-1]
    assert "episode indices must be 0..2" in reason
    assert "absent [1]" in reason


class _ArrowView:
    """What ``hf_dataset.with_format("arrow")`` gives: columns by name, tables by slice."""

    def __init__(self, table: pa.Table) -> None:
        self.table = table

    def with_format(self, fmt: str) -> _ArrowView:
        assert fmt == "arrow"
        return self

    def __getitem__(self, key: str | slice) -> Any:
        if isinstance(key, str):
            return self.table.column(key)
        return self.table.slice(key.start, key.stop - key.start)


class _FakeDataset:
    """The two attributes of a ``LeRobotDataset`` that ``episode_from_lerobot`` uses."""

    def __init__(self, root: Path, table: pa.Table) -> None:
        self.root = root
        self.hf_dataset = _ArrowView(table)


def test_episode_from_lerobot_delegates_to_the_reader(make_leaf: Callable[..., Any]) -> None:
    """Without lerobot: a duck-typed dataset over the leaf's own rows (the real one is checked
    in test_lerobot_interop.py). Gaps, the clock and the quaternion handling are the reader's."""
    b = make_leaf(n_episodes=3, n_frames=[12, 30, 9], gaps={1: (7,)}, quat_order="wxyz")
    files = sorted((b.path / "data" / "chunk-000").glob("*.parquet"))
    table = pa.concat_tables([pq.read_table(f) for f in files])
    ds = _FakeDataset(b.path, table)
    reader = LeafReader(b.path)
    for e, start in ((0, 0), (1, 12), (2, 42)):
        theirs = episode_from_lerobot(ds, e, reader=reader)
        ours = reader.read_episode(e)
        np.testing.assert_array_equal(theirs.state8(), ours.state8())
        np.testing.assert_array_equal(theirs.timestamp_s, ours.timestamp_s)
        assert theirs.intervals == ours.intervals
        assert (theirs.task, dict(theirs.tools)) == (ours.task, dict(ours.tools))
        assert theirs.provenance["source"] == "lerobot"
        assert theirs.provenance["hf_rows"] == (start, start + ours.n_frames)
    assert episode_from_lerobot(ds, 1).intervals.gap_after.tolist() == [7]  # builds a reader


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_clock_problems_name_the_gap_episodes(make_leaf: Callable[..., Any], version: str) -> None:
    b = make_leaf(n_episodes=3, n_frames=12, version=version, gaps={1: (4,)}, with_video=True)
    reader = LeafReader(b.path)
    assert lerobot_clock_problems(reader) == {
        1: "1 recording gap (first: frame_index 4 -> 8 after row 4); from row 5 the "
        "timestamp is +0.1 s off row / fps"
    }
    assert lerobot_clock_problems(reader, episodes=[0, 2]) == {}
    # a v3.0 leaf without video: lerobot serves its rows whatever the clock
    nv = make_leaf(n_episodes=2, n_frames=12, version=version, gaps={1: (4,)})
    expected = set() if version == "v3.0" else {1}
    assert set(lerobot_clock_problems(LeafReader(nv.path))) == expected


def test_clock_problems_offset_clock_and_tolerance(make_leaf: Callable[..., Any]) -> None:
    """A clock that starts late (no frame_index jump) is as unusable as a gap."""
    b = make_leaf(n_episodes=1, n_frames=10, with_video=True)
    path = b.path / "data" / "chunk-000" / "episode_000000.parquet"
    t = pq.read_table(path)
    ts = (np.arange(10) / 30 + 2e-4).astype(np.float32)
    pq.write_table(t.set_column(t.schema.get_field_index("timestamp"), "timestamp", [ts]), path)
    reader = LeafReader(b.path)
    (why,) = lerobot_clock_problems(reader).values()
    assert why.startswith("from row 0 the timestamp is +0.0002 s off")
    assert lerobot_clock_problems(reader, tolerance_s=5e-4) == {}


def test_error_classes_follow_the_policy() -> None:
    # a bad version string is an argument error (still a ValueError); a missing lerobot is
    # the one missing-dependency error, naming the extra
    from openh_kin.errors import ArgumentError, MissingDependencyError

    with pytest.raises(ArgumentError, match="expected a release such as '0.3.3'"):
        lerobot_format("dev")
    with pytest.raises(ArgumentError):
        lerobot_format(3)  # type: ignore[arg-type]
    assert issubclass(LeRobotUnavailableError, MissingDependencyError)


@pytest.mark.skipif(HAS_LEROBOT, reason="lerobot is installed here")
def test_missing_lerobot_names_the_extra(make_leaf: Callable[..., Any]) -> None:
    b = make_leaf(n_episodes=1, n_frames=5)
    with pytest.raises(LeRobotUnavailableError, match=r"openh-kin\[lerobot\]"):
        load_lerobot_dataset(b.path)
