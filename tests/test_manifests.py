"""Tests of openh_kin.manifests: the accepted forms, their errors, keys and the writer."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from openh_kin.errors import DatasetNotFoundError, FormatError
from openh_kin.manifests import load_manifest

# --------------------------------------------------------------------------- manifests


def test_manifest_forms(tmp_path: Path):
    keys = ["L/a/episode_000002", "L/a/episode_000000"]
    (tmp_path / "a.txt").write_text("# retained\n" + "\n".join(keys) + "\n\n")
    (tmp_path / "b.json").write_text(json.dumps(keys))
    (tmp_path / "c.json").write_text(json.dumps({"schema": "x", "episodes": keys}))
    for name in ("a.txt", "b.json", "c.json"):
        m = load_manifest(tmp_path / name)
        assert m.kind == "keys" and m.keys == tuple(sorted(keys)) and m.intervals is None
        assert m.hash.startswith("sha256:")
    (tmp_path / "d.json").write_text(
        json.dumps({"retained": {keys[0]: [[10, 20], [0, 5]], keys[1]: []}})
    )
    m = load_manifest(tmp_path / "d.json")
    assert m.kind == "intervals" and m.keys == (keys[0],)
    assert m.intervals == {keys[0]: ((0, 5), (10, 20))}
    assert m.retained_frames(keys[0]) == 15


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ({"episodes": {"L/episode_000000": [[5, 2]]}}, r"interval \[5, 2\]"),
        ({"episodes": {"L/episode_000000": [[0, 5], [3, 8]]}}, "overlap"),
        (["L/episode_000000", "L/episode_000000"], "listed twice"),
        (["L/ep0"], "is not an episode key"),
        ({"keys": []}, "needs an 'episodes'"),
        ([3], "is not an episode key string"),
    ],
)
def test_bad_manifests(tmp_path: Path, content, match):
    p = tmp_path / "m.json"
    p.write_text(json.dumps(content))
    with pytest.raises(FormatError, match=match):
        load_manifest(p)
    with pytest.raises(DatasetNotFoundError, match="does not exist"):
        load_manifest(tmp_path / "none.json")
