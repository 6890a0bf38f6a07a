"""Tests of openh_kin.manifests: the accepted forms, their errors, keys and the writer."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from openh_kin.episode import episode_key
from openh_kin.errors import DatasetNotFoundError, FormatError, OutputExistsError
from openh_kin.manifests import load_manifest, parse_episode_key, write_manifest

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


# --------------------------------------------------------------------------- header, writer, files


def test_write_manifest_round_trips_with_header(tmp_path: Path):
    keys = ["L/a/episode_000003", "L/a/episode_000001"]
    p = write_manifest(tmp_path / "keep.json", keys, parameters={"why": "review"})
    obj = json.loads(p.read_text())
    assert (obj["schema"], obj["schema_version"]) == ("openh_kin.episode_manifest", 2)
    assert obj["episodes"] == sorted(keys) and obj["parameters"] == {"why": "review"}
    m = load_manifest(p)
    assert m.kind == "keys" and m.keys == tuple(sorted(keys))
    with pytest.raises(OutputExistsError):
        write_manifest(p, keys)
    p2 = write_manifest(tmp_path / "r.json", {keys[0]: [[10, 20], [0, 5]], keys[1]: []})
    m2 = load_manifest(p2)
    assert m2.intervals == {keys[0]: ((0, 5), (10, 20))} and m2.keys == (keys[0],)
    with pytest.raises(FormatError, match=r"interval \[3, 1\]"):
        write_manifest(tmp_path / "bad.json", {keys[0]: [[3, 1]]})
    assert not (tmp_path / "bad.json").exists()


def test_header_versions(tmp_path: Path):
    p = tmp_path / "m.json"
    keys = ["L/a/episode_000000"]
    p.write_text(
        json.dumps({"schema": "openh-kin.episode-manifest", "schema_version": 1, "episodes": keys})
    )
    assert load_manifest(p).keys == tuple(keys)  # the version-1 id is read
    p.write_text(
        json.dumps({"schema": "openh_kin.episode_manifest", "schema_version": 9, "episodes": keys})
    )
    with pytest.raises(
        FormatError,
        match=r"schema_version 9 is not supported: .*newer openh-kin.*upgrade openh-kin",
    ):
        load_manifest(p)
    p.write_text(json.dumps({"schema": "sync.review", "schema_version": 9, "episodes": keys}))
    assert load_manifest(p).keys == tuple(keys)  # other tools' manifests: accepted by shape


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (
            {"episodes": {"L/episode_000000": 5}},
            r"episodes\.L/episode_000000: value 5: 5 is not a list",
        ),
        ({"episodes": {"L/episode_000000": [[0, 2.5]]}}, r"interval \[0, 2\.5\]"),
        ({"episodes": {"L/ep": [[0, 1]]}}, "'L/ep' is not an episode key"),
        ({"episodes": "L/episode_000000"}, "expected a list or mapping of episode keys, found str"),
        ({"retained": [True]}, "True is not an episode key string"),
    ],
)
def test_bad_manifests_name_the_field_and_value(tmp_path: Path, content, match):
    p = tmp_path / "m.json"
    p.write_text(json.dumps(content))
    with pytest.raises(FormatError, match=match) as err:
        load_manifest(p)
    assert str(p) in str(err.value)


def test_unreadable_manifest_files_are_one_error(tmp_path: Path):
    p = tmp_path / "m.txt"
    p.write_bytes(b"L/a/episode_000000\n\xff\xfe\n")
    with pytest.raises(FormatError, match="is not UTF-8 text"):
        load_manifest(p)
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(FormatError, match="is a folder, not a file"):
        load_manifest(tmp_path / "dir.json")
    loop = tmp_path / "loop.json"
    loop.symlink_to(loop)
    with pytest.raises(DatasetNotFoundError, match="dangling or looping symbolic link"):
        load_manifest(loop)
    (tmp_path / "bad.json").write_text("[1, ")
    with pytest.raises(FormatError, match="is not valid JSON"):
        load_manifest(tmp_path / "bad.json")


def test_episode_keys_parse_and_round_trip():
    assert parse_episode_key(episode_key("Surgical/a/b", 7)) == ("Surgical/a/b", 7)
    assert parse_episode_key("x/episode_1234567") == ("x", 1234567)
    with pytest.raises(FormatError, match="is not an episode key"):
        parse_episode_key("x/episode_12")
