"""The lerobot adapter without lerobot: version mapping, pre-flight file checks, import error.

The interoperability proofs with the real lerobot are in ``test_lerobot_interop.py`` (they run
in a lerobot venv, see ``docs/lerobot.md``); these run everywhere.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import edit_jsonl

from openh_kin.errors import OpenHError
from openh_kin.io.lerobot import LeafReader
from openh_kin.io.lerobot_adapter import (
    LEROBOT_INSTALL_HINT,
    LeRobotUnavailableError,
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
