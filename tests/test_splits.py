"""Tests of openh_kin.splits: cohort splits from episode tables, the splits file, errors."""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from openh_kin.cohorts import Cohort, get_cohort
from openh_kin.errors import FormatError, OutputExistsError, SplitError
from openh_kin.inventory import LeafInventory, build_cohort_table
from openh_kin.manifests import load_manifest
from openh_kin.splits import (
    EpisodeAssignment,
    Splits,
    load_splits,
    make_splits_from_table,
)

# --------------------------------------------------------------------------- properties


@settings(max_examples=40, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 300), min_size=6, max_size=90),
    seed=st.integers(0, 1000),
)
@pytest.mark.filterwarnings("ignore::openh_kin.splits.EmptyValidationWarning")
def test_regeneration_is_byte_identical(lengths, seed):
    cohort = get_cohort("main")
    invs = [
        LeafInventory(spec.path, spec.stratum, {i: n for i, n in enumerate(lengths) if i % 3 == j})
        for j, spec in enumerate(cohort.leaves)
    ]
    table = build_cohort_table(cohort, invs)
    one = make_splits_from_table(table, seed=seed, allow_empty_val=True).to_json()
    two = make_splits_from_table(
        build_cohort_table(cohort, invs[::-1]), seed=seed, allow_empty_val=True
    ).to_json()
    assert one == two
    assert (
        one.encode()
        == make_splits_from_table(table, seed=seed, allow_empty_val=True).to_json().encode()
    )


@settings(max_examples=60, deadline=None)
@given(
    indices=st.sets(st.integers(0, 400), min_size=3, max_size=200),
    excluded_every=st.integers(2, 11),
    seed=st.integers(0, 100),
)
@pytest.mark.filterwarnings("ignore::openh_kin.splits.EmptyValidationWarning")
def test_cao_groups_are_blocks_of_20_consecutive_source_episodes(indices, excluded_every, seed):
    cao = get_cohort("cao")
    leaf = cao.leaves[0].path
    ordered = sorted(indices)
    excluded = {i: "missing_video:x" for j, i in enumerate(ordered) if j % excluded_every == 1}
    inv = LeafInventory(
        leaf, "cao_resection", {i: 5 for i in ordered if i not in excluded}, excluded
    )
    table = build_cohort_table(cao, [inv])
    members = defaultdict(list)
    for row in table.rows:
        members[row.group].append(row)
    position = {idx: pos for pos, idx in enumerate(ordered)}
    for group, rows in members.items():
        blocks = {position[r.episode_index] // 20 for r in rows}
        assert len(blocks) == 1
        (b,) = blocks
        assert group == f"{leaf}/block_{b:05d}"
        # exactly the usable episodes at source positions [20 b, 20 b + 20)
        expect = [i for i in ordered[20 * b : 20 * b + 20] if i not in excluded]
        assert sorted(r.episode_index for r in rows) == expect
    if len(members) >= 3:
        splits = make_splits_from_table(table, seed=seed, allow_empty_val=True)
        splits.validate()
        for fold in splits.folds:
            for split in ("train", "val", "test"):
                groups = {splits.group_of(k) for k in splits.keys(fold, split)}
                for g in groups:  # whole blocks only
                    assert all(splits.split_of(r.key, fold) == split for r in members[g])


# --------------------------------------------------------------------------- paper scale


@pytest.mark.parametrize("mix", [(744, 163, 23), (310, 310, 310), (520, 400, 10), (900, 29, 1)])
def test_main_cohort_at_paper_scale_gives_620_training_episodes(mix):
    cohort = get_cohort("main")
    rng = np.random.default_rng(sum(mix))
    invs = [
        LeafInventory(spec.path, spec.stratum, {i: int(rng.integers(40, 300)) for i in range(m)})
        for spec, m in zip(cohort.leaves, mix, strict=True)
    ]
    splits = make_splits_from_table(build_cohort_table(cohort, invs), seed=0)
    assert len(splits) == 930
    for fold in splits.folds:
        trainval = splits.keys(fold, "trainval")
        assert len(trainval) == 620
        assert len(splits.keys(fold, "val")) == 124
        assert len(splits.keys(fold, "train")) == 496
        assert len(splits.keys(fold, "test")) == 310
        assert set(trainval) == set(splits.keys(fold, "train")) | set(splits.keys(fold, "val"))


# --------------------------------------------------------------------------- splits files


def small_main_table(n_per_leaf=(12, 9, 6)):
    cohort = get_cohort("main")
    invs = [
        LeafInventory(spec.path, spec.stratum, {i: 10 + i for i in range(m)})
        for spec, m in zip(cohort.leaves, n_per_leaf, strict=True)
    ]
    return build_cohort_table(cohort, invs)


def test_splits_file_round_trip_and_fields(tmp_path: Path):
    splits = make_splits_from_table(small_main_table(), seed=3)
    path = splits.save(tmp_path / "main.json")
    obj = json.loads(path.read_text())
    # the one id style (issue 9): openh_kin.<name>; version 2 (version 1 files, id
    # "openh-kin.splits", still load: test_version_1_files_still_load)
    assert obj["schema"] == "openh_kin.splits"
    assert obj["schema_version"] == 2
    assert obj["cohort"] == "main"
    assert obj["policy"] == "kfold"
    assert obj["seed"] == 3
    assert obj["inputs"]["episode_table"].startswith("sha256:")
    assert obj["inputs"]["leaves"]["Surgical/jhu/lcsr/arcade/cautery"]["indices"] == [[0, 5]]
    key = "Surgical/jhu/lcsr/arcade/cautery/episode_000002"
    rec = obj["episodes"][key]
    assert set(rec) == {"group", "stratum", "n_frames", "fold", "val"}
    assert rec["group"] == key and rec["stratum"] == "cautery" and rec["n_frames"] == 12
    loaded = load_splits(path)
    assert dict(loaded.episodes) == dict(splits.episodes)
    assert loaded.checksum == obj["checksum"]
    assert loaded.fold_of(key) == rec["fold"]
    assert loaded.to_json() == path.read_text()
    with pytest.raises(OutputExistsError, match="--force"):
        splits.save(path)
    splits.save(path, force=True)
    # one line per episode; the checksum is over the content, not the layout
    assert f'    "{key}": {{"fold": ' in path.read_text()
    relaid = tmp_path / "relaid.json"
    relaid.write_text(json.dumps(obj, indent=None))
    assert dict(load_splits(relaid).episodes) == dict(splits.episodes)


def test_tampered_file_fails_checksum_with_both_values(tmp_path: Path):
    splits = make_splits_from_table(small_main_table(), seed=0)
    path = splits.save(tmp_path / "s.json")
    obj = json.loads(path.read_text())
    key = next(iter(obj["episodes"]))
    obj["episodes"][key]["fold"] = obj["episodes"][key]["fold"] % 3 + 1
    path.write_text(json.dumps(obj))
    with pytest.raises(SplitError, match=r"fails its checksum: the file says 'sha256:.*hashes to"):
        load_splits(path)
    # without verification the edited value loads as written
    loaded = load_splits(path, verify=False)
    assert loaded.episodes[key].fold == obj["episodes"][key]["fold"]


def test_wrong_schema_and_version(tmp_path: Path):
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"schema": "other"}))
    with pytest.raises(FormatError, match="schema is 'other'"):
        load_splits(p)
    p.write_text(json.dumps({"schema": "openh-kin.splits", "schema_version": 99}))
    with pytest.raises(FormatError, match="schema_version 99"):
        load_splits(p)


def test_validate_detects_leakage():
    a = EpisodeAssignment("g", "s", 10, 1, ())
    b = EpisodeAssignment("g", "s", 10, 2, ())
    bad = Splits("main", 3, 0, episodes={"x/episode_000000": a, "x/episode_000001": b})
    with pytest.raises(SplitError, match="group 'g' lies in test folds 1 and 2"):
        bad.validate()
    c = EpisodeAssignment("g", "s", 10, 1, (2,))
    bad2 = Splits("main", 3, 0, episodes={"x/episode_000000": a, "x/episode_000001": c})
    with pytest.raises(SplitError, match="split between train and val"):
        bad2.validate()
    own = EpisodeAssignment("h", "s", 10, 2, (2,))
    with pytest.raises(SplitError, match="invalid validation folds"):
        Splits("main", 3, 0, episodes={"x/episode_000002": own}).validate()


def test_keys_errors_quote_fold_and_split():
    splits = make_splits_from_table(small_main_table(), seed=0)
    with pytest.raises(SplitError, match=r"fold 4 is not a fold of 'main': folds are 1..3"):
        splits.keys(4, "train")
    with pytest.raises(SplitError, match="split 'dev' is not one of"):
        splits.keys(1, "dev")
    with pytest.raises(SplitError, match="episode 'nope' is not in the splits"):
        splits.fold_of("nope")


def test_summary_counts_add_up():
    splits = make_splits_from_table(small_main_table(), seed=0)
    rows = splits.summary()
    assert len(rows) == 3 * 4
    for fold in splits.folds:
        by = {r["split"]: r for r in rows if r["fold"] == fold}
        assert by["train"]["episodes"] + by["val"]["episodes"] == by["trainval"]["episodes"]
        assert by["trainval"]["episodes"] + by["test"]["episodes"] == 27
        assert sum(by["test"]["strata"].values()) == by["test"]["episodes"]


def test_val_every_override_and_folds_override():
    table = small_main_table((30, 30, 30))
    s = make_splits_from_table(table, n_folds=5, val_every=4, seed=0)
    assert s.n_folds == 5 and s.val_every == 4
    assert len(s.keys(1, "val")) == 72 // 4


def test_evaluate_only_cohort_is_all_test_with_fit_reference(tmp_path: Path):
    cohort = get_cohort("jhu_extra")
    keys = [f"Surgical/jhu/extra_leaf/episode_{i:06d}" for i in range(5)]
    (tmp_path / "m.txt").write_text("\n".join(keys) + "\n")
    man = load_manifest(tmp_path / "m.txt")
    inv = LeafInventory("Surgical/jhu/extra_leaf", "jhu_extra", {i: 7 for i in range(8)})
    splits = make_splits_from_table(build_cohort_table(cohort, [inv], manifest=man))
    assert splits.policy == "evaluate_only" and splits.n_folds == 1
    assert splits.keys(1, "test") == tuple(keys)
    assert splits.keys(1, "train") == () and splits.keys(1, "trainval") == ()
    assert splits.fit_on is not None
    assert (splits.fit_on.cohort, splits.fit_on.fold, splits.fit_on.split) == (
        "main",
        1,
        "trainval",
    )
    path = splits.save(tmp_path / "extra.json")
    assert load_splits(path).fit_on == splits.fit_on
    with pytest.raises(SplitError, match="does not apply"):
        make_splits_from_table(build_cohort_table(cohort, [inv], manifest=man), n_folds=3)


def test_fixed_cohort_partition_and_mismatch():
    san = get_cohort("sanoscience")
    inv = LeafInventory(
        "Surgical/sanoscience/sanoscience_v1_2_merged/a", "sanoscience", {i: 3 for i in range(26)}
    )
    splits = make_splits_from_table(build_cohort_table(san, [inv]), seed=0)
    assert splits.policy == "fixed"
    assert [len(splits.keys(1, s)) for s in ("train", "val", "test")] == [18, 4, 4]
    splits.validate()
    train_key = splits.keys(1, "train")[0]
    with pytest.raises(SplitError, match="fixed training/validation partition"):
        splits.fold_of(train_key)
    small = LeafInventory(inv.leaf, "sanoscience", {i: 3 for i in range(6)})
    with pytest.raises(SplitError, match="needs 26 groups"):
        make_splits_from_table(build_cohort_table(san, [small]))


def test_user_cohort_block_grouping_balanced_on_strata():
    cohort = Cohort.from_dict(
        {
            "name": "blocks",
            "grouping": "block:4",
            "balance": "task",
            "leaves": [{"path": "X/a", "stratum": "a"}, {"path": "X/b", "stratum": "b"}],
        }
    )
    invs = [
        LeafInventory("X/a", "a", {i: 5 for i in range(24)}),
        LeafInventory("X/b", "b", {i: 5 for i in range(13)}),
    ]
    splits = make_splits_from_table(build_cohort_table(cohort, invs), seed=5)
    splits.validate()
    per = Counter((a.fold, a.stratum, a.group) for a in splits.episodes.values())
    groups_per_fold = Counter((f, s) for f, s, _ in per)
    assert {groups_per_fold[(f, "a")] for f in (1, 2, 3)} == {2}
    assert sorted(groups_per_fold[(f, "b")] for f in (1, 2, 3)) == [1, 1, 2]
