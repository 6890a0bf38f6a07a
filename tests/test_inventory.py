"""Tests of openh_kin.inventory: episode tables from inventories, and leaves read on disk."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from factories import write_zero_leaf

from openh_kin.cohorts import get_cohort
from openh_kin.errors import DatasetNotFoundError, SplitError
from openh_kin.inventory import (
    LeafInventory,
    build_cohort_table,
    episode_table,
    resolve_leaves,
    scan_cohort,
)
from openh_kin.manifests import load_manifest

CAM = "observation.images.endoscope.left"


def write_leaf(root: Path, rel: str, lengths: list[int], camera: str | None = CAM) -> Path:
    """A real v2.1 leaf written by LeafWriter: tiny H.264 videos, zero states."""
    return write_zero_leaf(root, rel, lengths, camera=camera)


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
