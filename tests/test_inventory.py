"""Tests of openh_kin.inventory: episode tables from inventories, and leaves read on disk."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from factories import edit_json, edit_jsonl, rewrite_parquet, write_zero_leaf
from factories import write_leaf as write_leaf_factory

from openh_kin.cohorts import Cohort, get_cohort
from openh_kin.errors import DatasetNotFoundError, FormatError, SplitError
from openh_kin.inventory import (
    LeafInventory,
    _frame_runs,
    _index_runs,
    build_cohort_table,
    episode_table,
    open_leaf,
    resolve_leaves,
    retained_rows,
    scan_cohort,
)
from openh_kin.io.lerobot import LeafReader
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


# --------------------------------------------------------------------------- what the reader accepts


def _data_file(leaf: Path, version: str, ep: int) -> Path:
    if version == "v2.1":
        return leaf / f"data/chunk-000/episode_{ep:06d}.parquet"
    return leaf / "data/chunk-000/file-000.parquet"


def _edit_meta_rows(leaf: Path, fn) -> None:
    """Edit the rows of a v3.0 leaf's meta/episodes parquet in place."""
    p = next((leaf / "meta/episodes").rglob("*.parquet"))
    t = pq.read_table(p)
    rows = t.to_pylist()
    fn(rows)
    pq.write_table(pa.Table.from_pylist(rows, schema=t.schema), p)


def _truncate(leaf: Path, version: str) -> None:
    p = _data_file(leaf, version, 1)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _zero_rows(leaf: Path, version: str) -> None:
    if version == "v2.1":
        p = _data_file(leaf, version, 1)
        pq.write_table(pq.read_table(p).slice(0, 0), p)
    else:
        _edit_meta_rows(
            leaf, lambda rows: rows[1].update(dataset_to_index=rows[1]["dataset_from_index"])
        )


def _wrong_episode_index(leaf: Path, version: str) -> None:
    seen = {"group": 0}

    def fn(t: pa.Table) -> pa.Table:
        g = seen["group"]
        seen["group"] += 1
        if version == "v3.0" and g != 1:
            return t
        j = t.schema.get_field_index("episode_index")
        return t.set_column(
            j, t.schema.field(j), pa.array([7] * t.num_rows, t.schema.field(j).type)
        )

    rewrite_parquet(_data_file(leaf, version, 1), fn)


def _rows_outside(leaf: Path, version: str) -> None:
    _edit_meta_rows(
        leaf, lambda rows: rows[1].update(dataset_to_index=rows[1]["dataset_to_index"] + 200)
    )


def _declared_length(leaf: Path, version: str) -> None:
    if version == "v2.1":
        edit_jsonl(
            leaf / "meta/episodes.jsonl",
            lambda rows: [{**r, "length": 999} if r["episode_index"] == 1 else r for r in rows],
        )
    else:
        _edit_meta_rows(leaf, lambda rows: rows[1].update(length=999))


# (defect, versions, expected outcome of episode 1: "unreadable: <kind>" or its row count)
READER_CASES = [
    ("truncated data file", _truncate, ("v2.1",), "unreadable: parquet cannot be opened"),
    ("zero rows", _zero_rows, ("v2.1", "v3.0"), "unreadable: no rows"),
    (
        "wrong episode_index",
        _wrong_episode_index,
        ("v2.1", "v3.0"),
        "unreadable: rows of another episode_index",
    ),
    ("v3.0 rows outside the file", _rows_outside, ("v3.0",), "unreadable: rows outside the file"),
    ("declared length 999, 30 rows", _declared_length, ("v2.1", "v3.0"), 30),
]


@pytest.mark.parametrize(
    ("name", "defect", "version", "expected"),
    [(n, d, v, e) for n, d, vs, e in READER_CASES for v in vs],
    ids=[f"{n}-{v}" for n, _, vs, _ in READER_CASES for v in vs],
)
def test_inventory_holds_what_the_reader_accepts(tmp_path: Path, name, defect, version, expected):
    built = write_leaf_factory(tmp_path / "leaf", n_episodes=3, version=version)  # 24, 30, 36 rows
    defect(built.path, version)
    with LeafReader(built.path) as reader:
        inv = LeafInventory.from_reader(reader, stratum="s", camera_key=None)
    assert inv.checked == "episodes"
    assert inv.lengths[0] == 24 and inv.lengths[2] == 36  # the intact episodes
    if isinstance(expected, int):
        assert inv.lengths[1] == expected and 1 not in inv.excluded
    else:
        assert 1 not in inv.lengths
        assert inv.excluded[1] == expected
        assert inv.explain(1).startswith(expected + " (") and "episode 1" in inv.details[1]
        # the reader itself refuses the same episode
        with LeafReader(built.path) as again, pytest.raises(FormatError):
            again.read_episode(1)


def test_truncated_v30_data_file_never_reaches_the_splits(tmp_path: Path):
    """The one v3.0 data file of a leaf cut in half: no episode of it is usable, one line."""
    main = get_cohort("main")
    for spec in main.leaves:
        write_leaf_factory(tmp_path / spec.path, n_episodes=3, version="v3.0", with_video=True)
    _truncate(tmp_path / main.leaves[2].path, "v3.0")
    with pytest.raises((FormatError, SplitError), match="cautery"):
        scan_cohort(tmp_path, "main")


def test_scan_excludes_rejected_episodes_and_counts_them(tmp_path: Path):
    main = get_cohort("main")
    for spec in main.leaves:
        write_leaf(tmp_path, spec.path, [4, 5, 6])
    leaf = tmp_path / main.leaves[0].path
    data = next(leaf.rglob("episode_000001.parquet"))
    pq.write_table(pq.read_table(data).slice(0, 0), data)
    table = scan_cohort(tmp_path, "main")
    assert len(table) == 8
    assert table.excluded == {"unreadable: no rows": 1}
    assert f"{main.leaves[0].path}/episode_000001" not in {r.key for r in table.rows}
    inv = next(i for i in table.inventories if i.leaf == main.leaves[0].path)
    assert inv.to_dict()["checked"] == "episodes" and inv.to_dict()["excluded"] == 1
    # a manifest naming it says why it cannot be used
    (tmp_path / "m.txt").write_text(f"{main.leaves[0].path}/episode_000001\n")
    with pytest.raises(SplitError, match=r"episode_000001 \(unreadable: no rows \(.*no rows\)\)"):
        scan_cohort(tmp_path, "main", manifest=tmp_path / "m.txt")


def test_leaf_without_located_arms_is_checked_by_rows(tmp_path: Path):
    """No robot states that the names locate (as Sanoscience's depth leaves): rows only."""
    built = write_leaf_factory(
        tmp_path / "leaf", n_episodes=3, with_modality=False, gaps={1: (10,)}
    )

    def rename(o):
        for k in ("observation.state", "action"):
            if k in o["features"]:
                o["features"][k]["names"] = [f"s{i}" for i in range(o["features"][k]["shape"][0])]

    edit_json(built.path / "meta/info.json", rename)
    _wrong_episode_index(built.path, "v2.1")
    with LeafReader(built.path) as reader:
        with pytest.raises(FormatError):
            reader.arm_map  # noqa: B018
        inv = LeafInventory.from_reader(reader, stratum="s", camera_key=None)
    assert inv.checked == "rows"
    assert dict(inv.lengths) == {0: 24, 2: 36}
    assert inv.excluded == {1: "unreadable: rows of another episode_index"}


@pytest.mark.parametrize("encoding", ["frame_index jumps", "converter: frame_index 0..T-1"])
def test_retained_intervals_count_rows_by_frame_index(tmp_path: Path, encoding: str):
    """A gap after row 10 drops 3 frame indices (11, 12, 13). Intervals are frame indices."""
    built = write_leaf_factory(tmp_path / "leaf", n_episodes=2, n_frames=30, gaps={1: (10,)})
    if encoding.startswith("converter"):
        data = _data_file(built.path, "v2.1", 1)
        rewrite_parquet(
            data,
            lambda t: t.set_column(
                t.schema.get_field_index("frame_index"),
                t.schema.field("frame_index"),
                pa.array(np.arange(t.num_rows), t.schema.field("frame_index").type),
            ),
        )
    with LeafReader(built.path) as reader:
        inv = LeafInventory.from_reader(reader, stratum="s", camera_key=None, leaf="X/leaf")
    assert inv.lengths == {0: 30, 1: 30}
    jumps = not encoding.startswith("converter")
    assert inv.runs_of(1) == (((0, 11), (14, 33)) if jumps else ((0, 30),))
    cohort = Cohort.from_dict({"name": "gaps", "leaves": [{"path": "X/leaf", "stratum": "s"}]})
    key = "X/leaf/episode_000001"
    (tmp_path / "r.json").write_text(json.dumps({"episodes": {key: [[5, 20]]}}))
    table = build_cohort_table(cohort, [inv], manifest=load_manifest(tmp_path / "r.json"))
    (row,) = table.rows
    # frame indices 5..19: rows at 5..10 and 14..19 when the index jumps (12), else 15
    assert row.n_frames == (12 if jumps else 15)
    assert retained_rows([(5, 20)], inv.runs_of(1)) == row.n_frames
    end = 33 if jumps else 30
    (tmp_path / "past.json").write_text(json.dumps({"episodes": {key: [[0, end + 1]]}}))
    with pytest.raises(SplitError, match=f"ends at frame {end + 1} but the episode has 30 frames"):
        build_cohort_table(cohort, [inv], manifest=load_manifest(tmp_path / "past.json"))
    if jumps:
        (tmp_path / "gap.json").write_text(json.dumps({"episodes": {key: [[11, 14]]}}))
        with pytest.raises(SplitError, match="hold no recorded frame"):
            build_cohort_table(cohort, [inv], manifest=load_manifest(tmp_path / "gap.json"))


def test_retained_rows_matches_a_direct_count():
    rng = np.random.default_rng(0)
    for _ in range(50):
        steps = rng.choice([1, 1, 1, 3, 7], size=int(rng.integers(1, 60)))
        fi = np.concatenate([[int(rng.integers(0, 5))], steps]).cumsum()
        runs = _frame_runs(fi)
        a = int(rng.integers(0, fi[-1] + 1))
        b = int(rng.integers(a + 1, fi[-1] + 3))
        assert retained_rows([(a, b)], runs) == int(((fi >= a) & (fi < b)).sum())


def test_index_runs_and_reason_digest():
    assert _index_runs([0, 1, 2, 5, 7, 8]) == [[0, 2], [5, 5], [7, 8]]
    assert _index_runs([]) == []
    a = LeafInventory("L", "s", {0: 5}, {1: "unreadable: no rows"})
    b = LeafInventory("L", "s", {0: 5}, {1: "unreadable: parquet cannot be read"})
    assert a.digest() == b.digest()  # the digest does not depend on the reader's wording
    assert a.digest() != LeafInventory("L", "s", {0: 5}, {1: "missing_video:cam"}).digest()


@pytest.mark.parametrize(
    "exc",
    [pa.ArrowInvalid("Parquet magic bytes not found"), PermissionError(13, "Permission denied")],
)
def test_open_leaf_turns_file_errors_into_one_error(tmp_path: Path, monkeypatch, exc):
    import openh_kin.io.lerobot as lerobot

    def broken(*args, **kwargs):
        raise exc

    monkeypatch.setattr(lerobot, "LeafReader", broken)
    with pytest.raises(FormatError, match=r"leaf .*leafX cannot be opened: .*leave it out"):
        open_leaf(tmp_path / "leafX", root=tmp_path, cohort="c")
    # the reader's own errors pass unchanged
    monkeypatch.setattr(
        lerobot,
        "LeafReader",
        lambda *a, **k: (_ for _ in ()).throw(DatasetNotFoundError("no meta/info.json")),
    )
    with pytest.raises(DatasetNotFoundError, match="no meta/info.json"):
        open_leaf(tmp_path / "leafX", root=tmp_path, cohort="c")


def test_deprecated_names_still_import_from_cohorts():
    import openh_kin.cohorts as cohorts
    import openh_kin.inventory as inventory
    import openh_kin.manifests as manifests

    for name, home in (
        ("scan_cohort", inventory),
        ("LeafInventory", inventory),
        ("build_cohort_table", inventory),
        ("resolve_leaves", inventory),
        ("open_leaf", inventory),
        ("load_manifest", manifests),
        ("EpisodeManifest", manifests),
    ):
        with pytest.warns(DeprecationWarning, match=f"cohorts.{name} moved to {home.__name__}"):
            assert getattr(cohorts, name) is getattr(home, name)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        cohorts.nope  # noqa: B018
