"""Tests of openh_kin.cohorts: the registry, user cohorts, manifests and episode tables."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from factories import write_zero_leaf

from openh_kin.cohorts import (
    Cohort,
    LeafInventory,
    build_cohort_table,
    episode_key,
    episode_table,
    get_cohort,
    known_cohorts,
    load_manifest,
    parse_episode_key,
    register_cohort,
    resolve_cohort,
    resolve_leaves,
    scan_cohort,
    unregister_cohort,
)
from openh_kin.errors import DatasetNotFoundError, FormatError, SplitError

CAM = "observation.images.endoscope.left"


def write_leaf(root: Path, rel: str, lengths: list[int], camera: str | None = CAM) -> Path:
    """A real v2.1 leaf written by LeafWriter: tiny H.264 videos, zero states."""
    return write_zero_leaf(root, rel, lengths, camera=camera)


@pytest.fixture
def clean_registry():
    yield
    for name in set(known_cohorts()) - {"main", "cao", "hamlyn", "jhu_extra", "sanoscience"}:
        unregister_cohort(name)
    for name in ("main",):
        unregister_cohort(name)


# --------------------------------------------------------------------------- registry


def test_builtin_cohorts_match_the_paper():
    assert known_cohorts()[:5] == ("main", "cao", "hamlyn", "jhu_extra", "sanoscience")
    main = get_cohort("main")
    assert [s.path for s in main.leaves] == [
        "Surgical/jhu/lcsr/arcade/cholecystectomy",
        "Surgical/jhu/imerse/srth_porcine_chole",
        "Surgical/jhu/lcsr/arcade/cautery",
    ]
    assert (main.policy, main.n_folds, main.val_every, main.balance) == ("kfold", 3, 5, "setting")
    assert main.grouping == "episode" and main.paper["episodes"] == 930
    assert all(s.camera_key == CAM for s in main.leaves)
    cao = get_cohort("cao")
    assert cao.grouping == "block:20" and cao.block_size == 20
    assert [s.path for s in cao.leaves] == ["Surgical/jhu/imerse/cao_cautery_combined"]
    ham = get_cohort("hamlyn")
    assert ham.balance == "task" and len(ham.leaves) == 7
    assert {s.stratum for s in ham.leaves} == {
        "knot_tying",
        "needle_grasp_and_handover",
        "peg_transfer",
        "suturing_1",
        "suturing_2",
        "tissue_lifting",
        "tissue_retraction",
    }
    assert all(s.path == f"Surgical/hamlyn/{s.stratum}" for s in ham.leaves)
    assert all(s.camera_key == "observation.images.color" for s in ham.leaves)
    extra = get_cohort("jhu_extra")
    assert extra.policy == "evaluate_only" and extra.leaves == ()
    assert extra.fit_on is not None and extra.fit_on.to_dict() == {
        "cohort": "main",
        "fold": 1,
        "split": "trainval",
    }
    san = get_cohort("sanoscience")
    assert san.policy == "fixed" and dict(san.partition or ()) == {"train": 18, "val": 4, "test": 4}
    assert san.leaves[0].is_pattern


def test_unknown_cohort_lists_known_ones():
    with pytest.raises(
        SplitError, match=r"unknown cohort 'mian'; known cohorts: main, cao, hamlyn"
    ):
        get_cohort("mian")


def test_register_user_cohort_from_file(tmp_path: Path, clean_registry):
    (tmp_path / "keep.txt").write_text("X/a/episode_000001\n")
    f = tmp_path / "mine.json"
    f.write_text(
        json.dumps(
            {
                "name": "mine",
                "grouping": "block:3",
                "balance": "task",
                "leaves": [{"path": "X/a", "stratum": "a"}, "X/b"],
                "episode_manifest": "keep.txt",
            }
        )
    )
    c = register_cohort(f)
    assert get_cohort("mine") is c and "mine" in known_cohorts()
    assert c.leaves[1].stratum == "b"  # default stratum: the leaf's folder name
    assert c.episode_manifest == str(tmp_path.resolve() / "keep.txt")
    with pytest.raises(SplitError, match="already registered"):
        register_cohort(f)
    register_cohort(f, replace=True)
    assert resolve_cohort(str(f)).name == "mine"
    with pytest.raises(SplitError, match="already registered"):
        register_cohort({"name": "main", "leaves": ["X/a"]})
    register_cohort({"name": "main", "leaves": ["X/a"]}, replace=True)
    assert get_cohort("main").leaves[0].path == "X/a"
    unregister_cohort("main")
    assert get_cohort("main").leaves[0].path.startswith("Surgical/")


@pytest.mark.parametrize(
    ("patch", "match"),
    [
        ({"grouping": "blocks"}, "grouping 'blocks' is not"),
        ({"grouping": "block:0"}, "grouping 'block:0'"),
        ({"policy": "loo"}, "policy 'loo' is not one of"),
        ({"balance": "site"}, "balance 'site'"),
        ({"leaves": ["/abs/leaf"]}, "must be a relative POSIX path"),
        ({"leaves": ["a/../b"]}, "must be a relative POSIX path"),
        ({"leaves": ["a", "a"]}, "listed twice"),
        ({"policy": "fixed"}, "needs partition"),
        ({"policy": "evaluate_only"}, "needs fit_on"),
        ({"n_folds": 1}, "n_folds is 1"),
        ({"leaves": []}, "lists no leaves"),
    ],
)
def test_invalid_definitions_quote_the_value(patch, match):
    obj = {"name": "bad", "leaves": ["X/a"], **patch}
    with pytest.raises(FormatError, match=match):
        Cohort.from_dict(obj)


def test_definition_round_trips_and_hash_ignores_manifest():
    for name in ("main", "cao", "hamlyn", "jhu_extra", "sanoscience"):
        c = get_cohort(name)
        again = Cohort.from_dict(c.to_dict())
        assert again.to_dict() == c.to_dict()
        assert again.definition_hash() == c.definition_hash()
    main = get_cohort("main")
    assert main.with_manifest("m.json").definition_hash() == main.definition_hash()
    assert get_cohort("cao").definition_hash() != main.definition_hash()


def test_episode_keys():
    assert episode_key("Surgical/a/b", 12) == "Surgical/a/b/episode_000012"
    assert parse_episode_key("Surgical/a/b/episode_000012") == ("Surgical/a/b", 12)
    with pytest.raises(FormatError, match="is not an episode key"):
        parse_episode_key("Surgical/a/b/ep12")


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


# --------------------------------------------------------------------------- tables


def main_invs(n=(6, 5, 4)):
    main = get_cohort("main")
    return main, [
        LeafInventory(s.path, s.stratum, {i: 100 + i for i in range(k)})
        for s, k in zip(main.leaves, n, strict=True)
    ]


def test_table_without_manifest_uses_every_usable_episode():
    main, invs = main_invs()
    invs[2] = LeafInventory(
        invs[2].leaf, "cautery", {0: 3, 2: 4}, {1: f"missing_video:{CAM}", 3: "data file missing"}
    )
    t = build_cohort_table(main, invs)
    assert len(t) == 6 + 5 + 2
    assert t.excluded == {"data file missing": 1, f"missing_video:{CAM}": 1}
    assert [r.key for r in t.rows] == sorted(r.key for r in t.rows)
    caut = [r for r in t.rows if r.stratum == "cautery"]
    assert [(r.episode_index, r.source_order) for r in caut] == [(0, 0), (2, 2)]
    assert all(r.group == r.key for r in t.rows)


def test_manifest_narrows_and_intervals_set_frames(tmp_path: Path):
    main, invs = main_invs()
    leaf0 = main.leaves[0].path
    retained = {
        f"{leaf0}/episode_000001": [[0, 30], [50, 60]],
        f"{main.leaves[1].path}/episode_000003": [[0, 10]],
        f"{main.leaves[2].path}/episode_000000": [[5, 100]],
    }
    (tmp_path / "r.json").write_text(json.dumps({"episodes": retained}))
    t = build_cohort_table(main, invs, manifest=load_manifest(tmp_path / "r.json"))
    assert [(r.key, r.n_frames) for r in t.rows] == sorted(
        [(k, sum(b - a for a, b in v)) for k, v in retained.items()]
    )
    assert t.excluded == {"not_in_manifest": 15 - 3}
    assert t.cohort.episode_manifest == str(tmp_path / "r.json")
    # an interval past the end of its episode
    (tmp_path / "bad.json").write_text(
        json.dumps({"episodes": {f"{leaf0}/episode_000000": [[0, 101]]}})
    )
    with pytest.raises(SplitError, match="ends at frame 101 but the episode has 100 frames"):
        build_cohort_table(main, invs, manifest=load_manifest(tmp_path / "bad.json"))


def test_manifest_keys_missing_on_disk_are_quoted(tmp_path: Path):
    main, invs = main_invs()
    invs[0] = LeafInventory(invs[0].leaf, invs[0].stratum, {0: 5}, {1: "missing_video:x"})
    keys = [
        f"{invs[0].leaf}/episode_000000",
        f"{invs[0].leaf}/episode_000001",
        f"{invs[0].leaf}/episode_000099",
        "Surgical/other/episode_000000",
    ]
    (tmp_path / "m.txt").write_text("\n".join(keys))
    with pytest.raises(SplitError) as err:
        build_cohort_table(main, invs, manifest=load_manifest(tmp_path / "m.txt"))
    msg = str(err.value)
    assert "lists 3 episodes that cohort 'main' cannot use" in msg
    assert "episode_000001 (missing_video:x)" in msg
    assert "episode_000099 (no such episode on disk)" in msg
    assert "Surgical/other/episode_000000 (leaf not in cohort 'main')" in msg


def test_empty_stratum_is_an_error(tmp_path: Path):
    main, invs = main_invs()
    keys = [f"{invs[0].leaf}/episode_000000", f"{invs[1].leaf}/episode_000000"]
    (tmp_path / "m.txt").write_text("\n".join(keys))
    with pytest.raises(SplitError, match="stratum 'cautery' has no episodes"):
        build_cohort_table(main, invs, manifest=load_manifest(tmp_path / "m.txt"))


def test_inventory_digest_tracks_frames_and_exclusions():
    a = LeafInventory("L", "s", {0: 5, 1: 6})
    assert a.digest() == LeafInventory("L", "t", {1: 6, 0: 5}).digest()
    assert a.digest() != LeafInventory("L", "s", {0: 5, 1: 7}).digest()
    assert a.digest() != LeafInventory("L", "s", {0: 5, 1: 6}, {2: "x"}).digest()
    assert a.to_dict()["indices"] == [[0, 1]]
    assert LeafInventory("L", "s", {0: 1, 1: 1, 2: 1, 5: 1, 7: 1, 8: 1}).to_dict()["indices"] == [
        [0, 2],
        [5, 5],
        [7, 8],
    ]


# --------------------------------------------------------------------------- on disk


def test_scan_real_leaves_and_missing_video(tmp_path: Path):
    main = get_cohort("main")
    for spec, lengths in zip(main.leaves, ([4, 5, 6], [7, 8], [3, 3, 3]), strict=True):
        write_leaf(tmp_path, spec.path, lengths)
    caut = tmp_path / main.leaves[2].path
    (next(caut.rglob("episode_000001.mp4"))).unlink()
    table = scan_cohort(tmp_path, "main")
    assert len(table) == 3 + 2 + 2
    assert table.excluded == {f"missing_video:{CAM}": 1}
    row = next(r for r in table.rows if r.key.endswith("srth_porcine_chole/episode_000001"))
    assert (row.n_frames, row.stratum) == (8, "porcine_cholecystectomy")
    assert [r.key for r in episode_table(tmp_path, "main")] == [r.key for r in table.rows]


def test_resolve_leaves_errors_and_wildcards(tmp_path: Path):
    main = get_cohort("main")
    with pytest.raises(DatasetNotFoundError, match="Open-H root .* does not exist"):
        resolve_leaves(tmp_path / "nope", main)
    surgical = tmp_path / "Surgical"
    for spec in main.leaves:
        (surgical / spec.path.removeprefix("Surgical/") / "meta").mkdir(parents=True)
        (surgical / spec.path.removeprefix("Surgical/") / "meta" / "info.json").write_text("{}")
    with pytest.raises(DatasetNotFoundError, match="looks like the Surgical/ folder itself"):
        resolve_leaves(surgical, main)
    assert [s.path for s, _ in resolve_leaves(tmp_path, main)] == sorted(
        s.path for s in main.leaves
    )
    san = get_cohort("sanoscience")
    with pytest.raises(DatasetNotFoundError, match="no leaf under .* matches"):
        resolve_leaves(tmp_path, san)
    for name in ("b", "a"):
        meta = surgical / "sanoscience" / "sanoscience_v1_2_merged" / name / "meta"
        meta.mkdir(parents=True)
        (meta / "info.json").write_text("{}")
    got = [s.path for s, _ in resolve_leaves(tmp_path, san)]
    assert got == [
        "Surgical/sanoscience/sanoscience_v1_2_merged/a",
        "Surgical/sanoscience/sanoscience_v1_2_merged/b",
    ]
    with pytest.raises(SplitError, match="lists no leaves: its 70 episodes"):
        resolve_leaves(tmp_path, get_cohort("jhu_extra"))
