"""info.json and leaves: find_leaves, feature names, fps, invalid files."""

from __future__ import annotations

import shutil

import pytest
from factories import edit_json

from openh_kin.errors import (
    DatasetNotFoundError,
    FormatError,
    RepairError,
)
from openh_kin.io.lerobot import LeafReader, find_leaves, flatten_names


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
    # opened below the Open-H root, a leaf keys as from the root (the parent of Surgical/)
    assert LeafReader(leaves[1]).leaf == "Surgical/knot_tying"
    assert LeafReader(leaves[0]).leaf == LeafReader(leaves[0], root=root).leaf
    assert LeafReader(leaves[0]).episode_key(0) == "Surgical/jhu/lcsr/arcade/cautery/episode_000000"
    outside = make_leaf(n_episodes=1, name="loose")
    assert LeafReader(outside.path).leaf == "loose"  # not under Surgical/: the folder name
    assert find_leaves(root / "Surgical/knot_tying") == [root / "Surgical/knot_tying"]
    with pytest.raises(DatasetNotFoundError):
        find_leaves(tmp_path / "absent")


def test_flatten_names():
    assert flatten_names([["a", "b"], ["c"]]) == ("a", "b", "c")
    assert flatten_names({"motors": ["x", "y"]}) == ("x", "y")
    assert flatten_names(None) is None
    assert flatten_names(["height", "width", "channels"]) == ("height", "width", "channels")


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


def test_invalid_info_json(tmp_path, make_leaf):
    built = make_leaf(n_episodes=1)
    edit_json(built.path / "meta/info.json", lambda i: i.update(codebase_version="v1.6"))
    with pytest.raises(FormatError, match="v1.6"):
        LeafReader(built.path)
    with pytest.raises(DatasetNotFoundError, match="meta/info.json"):
        LeafReader(tmp_path)
