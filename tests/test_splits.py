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
from openh_kin.errors import ArgumentError, FormatError, OutputExistsError, SplitError
from openh_kin.inventory import LeafInventory, build_cohort_table
from openh_kin.manifests import load_manifest
from openh_kin.splits import (
    EmptyValidationWarning,
    EpisodeAssignment,
    SplitArgumentError,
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


# --------------------------------------------------------------------------- file versions and errors


def canonical_checksum(obj: dict) -> str:
    """Independent oracle of the checksum: sha256 of the sorted, compact JSON without it."""
    import hashlib

    body = {k: v for k, v in obj.items() if k != "checksum"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def rewrite(path: Path, obj: dict) -> None:
    obj["checksum"] = canonical_checksum(obj)
    path.write_text(json.dumps(obj))


def test_checksum_matches_an_independent_oracle(tmp_path: Path):
    path = make_splits_from_table(small_main_table(), seed=1).save(tmp_path / "s.json")
    obj = json.loads(path.read_text())
    assert obj["checksum"] == canonical_checksum(obj)


def test_version_1_files_still_load(tmp_path: Path):
    """A version-1 file: id openh-kin.splits, no allow_empty_val, no per-leaf 'checked'."""
    made = make_splits_from_table(small_main_table(), seed=2)
    obj = json.loads(made.save(tmp_path / "v2.json").read_text())
    obj["schema"], obj["schema_version"] = "openh-kin.splits", 1
    del obj["parameters"]["allow_empty_val"]
    for leaf in obj["inputs"]["leaves"].values():
        del leaf["checked"]
    rewrite(tmp_path / "v1.json", obj)
    old = load_splits(tmp_path / "v1.json")
    assert dict(old.episodes) == dict(made.episodes) and old.allow_empty_val is False
    assert old.keys(1, "test") == made.keys(1, "test")


def test_newer_versions_are_refused_with_the_upgrade_hint(tmp_path: Path):
    obj = json.loads(make_splits_from_table(small_main_table()).to_json())
    obj["schema_version"] = 3
    rewrite(tmp_path / "s.json", obj)
    with pytest.raises(
        FormatError,
        match=r"schema_version 3 is not supported: openh_kin.splits version 3 was written by a "
        r"newer openh-kin \(this one reads versions 1..2\); upgrade openh-kin",
    ):
        load_splits(tmp_path / "s.json")


KEY = "Surgical/jhu/lcsr/arcade/cautery/episode_000002"


def _set(path: tuple, value):
    def edit(obj: dict) -> None:
        d = obj
        for p in path[:-1]:
            d = d[p]
        if value is KeyError:
            del d[path[-1]]
        else:
            d[path[-1]] = value

    return edit


def _rename_key(obj: dict) -> None:
    obj["episodes"]["cautery/ep2"] = obj["episodes"].pop(KEY)


BAD_FIELDS = [
    (
        _set(("episodes", KEY), [1, 2]),
        rf"episodes\.{KEY}: value \[1, 2\]: Input should be a valid dictionary",
    ),
    (
        _set(("episodes", KEY, "n_frames"), "12"),
        rf"episodes\.{KEY}\.n_frames: value '12': Input should be a valid integer",
    ),
    (
        _set(("episodes", KEY, "fold"), 0),
        rf"episodes\.{KEY}\.fold: value 0: Input should be greater than or equal to 1",
    ),
    (
        _set(("episodes", KEY, "colour"), "red"),
        rf"episodes\.{KEY}\.colour: value 'red': Extra inputs",
    ),
    (_rename_key, r"'cautery/ep2' is not an episode key"),
    (_set(("fit_on",), "main"), r"fit_on: value 'main': Input should be a valid dictionary"),
    (_set(("inputs",), []), r"inputs: value \[\]: Input should be a valid dictionary"),
    (
        _set(("inputs", "leaves", "Surgical/jhu/lcsr/arcade/cautery", "indices"), [[0]]),
        r"indices\.0: value \[0\]",
    ),
    (_set(("seed",), KeyError), r"seed: value .*: Field required"),
    (
        _set(("cohort_definition",), 5),
        r"cohort_definition: value 5: Input should be a valid dictionary",
    ),
    (
        _set(("policy",), "loo"),
        r"policy: value 'loo': Input should be 'kfold', 'evaluate_only' or 'fixed'",
    ),
]


@pytest.mark.parametrize(("edit", "match"), BAD_FIELDS)
@pytest.mark.parametrize("verify", [True, False])
def test_bad_fields_name_file_field_value_and_fix(tmp_path: Path, edit, match, verify):
    """Any malformed field is one FormatError naming it (never a raw AttributeError)."""
    obj = json.loads(make_splits_from_table(small_main_table(), seed=0).to_json())
    edit(obj)
    path = tmp_path / "s.json"
    rewrite(path, obj)
    with pytest.raises(FormatError, match=match) as err:
        load_splits(path, verify=verify)
    msg = str(err.value)
    assert msg.startswith(f"splits file {path}: ") and msg.endswith(
        "remake it with openh-split make"
    )
    assert "AttributeError" not in msg and "KeyError" not in msg


def test_files_that_are_not_splits(tmp_path: Path):
    p = tmp_path / "s.json"
    p.write_text("[1, 2]")
    with pytest.raises(FormatError, match="schema is 'list', expected 'openh_kin.splits'"):
        load_splits(p)
    p.write_text('{"schema": "openh_kin.splits", "schema_version": 2, "seed": NaN}')
    with pytest.raises(FormatError, match="a value JSON does not allow"):
        load_splits(p)
    p.write_bytes(b'{"schema": "\xff"}')
    with pytest.raises(FormatError, match="is not UTF-8 text"):
        load_splits(p)
    (tmp_path / "d.json").mkdir()
    with pytest.raises(FormatError, match="is a folder"):
        load_splits(tmp_path / "d.json")


# --------------------------------------------------------------------------- empty validation


def test_empty_validation_set_is_an_error_with_the_counts(tmp_path: Path):
    table = small_main_table((2, 2, 2))  # 6 groups: each fold trains on 4 -> floor(4/5) = 0
    with pytest.raises(
        SplitError,
        match=r"validation set of folds 1, 2, 3 is empty: fold 1 trains on 4 groups and every "
        r"5th validates \(floor\(4 / 5\) = 0\); the cohort has 6 groups \(6 episodes\) in 3 "
        r"folds; add episodes, lower --val-every, or pass --allow-empty-val",
    ):
        make_splits_from_table(table)
    with pytest.warns(EmptyValidationWarning, match="made anyway"):
        splits = make_splits_from_table(table, allow_empty_val=True)
    assert splits.allow_empty_val and all(not splits.keys(f, "val") for f in splits.folds)
    path = splits.save(tmp_path / "s.json")
    assert json.loads(path.read_text())["parameters"]["allow_empty_val"] is True
    assert load_splits(path).allow_empty_val is True
    # lowering val_every gives validation data: 4 training groups, every 2nd validates
    assert all(
        len(make_splits_from_table(table, val_every=2).keys(f, "val")) == 2 for f in (1, 2, 3)
    )


def test_fixed_partition_with_no_validation_groups_is_not_an_error():
    cohort = Cohort.from_dict(
        {
            "name": "f",
            "policy": "fixed",
            "partition": {"train": 3, "val": 0, "test": 1},
            "leaves": ["X/a"],
        }
    )
    splits = make_splits_from_table(
        build_cohort_table(cohort, [LeafInventory("X/a", "a", {i: 3 for i in range(4)})])
    )
    assert [len(splits.keys(1, s)) for s in ("train", "val", "test")] == [3, 0, 1]


def test_query_errors_are_argument_errors():
    splits = make_splits_from_table(small_main_table(), seed=0)
    for call in (
        lambda: splits.keys(0, "train"),
        lambda: splits.keys(True, "train"),
        lambda: splits.fold_of("x"),
    ):
        with pytest.raises(SplitArgumentError) as err:
            call()
        assert isinstance(err.value, ArgumentError) and isinstance(err.value, SplitError)


def test_overview_agrees_with_the_summary():
    splits = make_splits_from_table(small_main_table(), seed=0)
    o = splits.overview()
    assert (o["episodes"], o["groups"], o["frames"]) == (
        27,
        27,
        sum(a.n_frames for a in splits.episodes.values()),
    )
    assert o["rows"] == splits.summary() and o["grouping"] == "episode"
    assert (o["policy"], o["n_folds"], o["val_every"], o["fit_on"]) == ("kfold", 3, 5, None)
