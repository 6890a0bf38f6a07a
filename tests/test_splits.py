"""Tests of openh_kin.splits: properties over random cohorts, a golden fixture, files, errors."""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from openh_kin.cohorts import Cohort, LeafInventory, build_cohort_table, get_cohort, load_manifest
from openh_kin.errors import FormatError, OutputExistsError, SplitError
from openh_kin.splits import (
    EpisodeAssignment,
    FixedGroupPartition,
    GroupKFoldBalanced,
    Splits,
    load_splits,
    make_splits_from_table,
    shuffle_keys,
)

# --------------------------------------------------------------------------- helpers


def random_table(draw_sizes: list[list[int]], frames_seed: int) -> dict[str, list]:
    """Columns for strata ``s`` with groups of ``draw_sizes[s][g]`` episodes each."""
    rng = np.random.default_rng(frames_seed)
    group, stratum, n_frames = [], [], []
    for s, sizes in enumerate(draw_sizes):
        for g, size in enumerate(sizes):
            for _ in range(size):
                group.append(f"s{s}/g{g:03d}")
                stratum.append(f"s{s}")
                n_frames.append(int(rng.integers(1, 500)))
    return {"group": group, "stratum": stratum, "n_frames": n_frames}


cohort_sizes = st.lists(
    st.lists(st.integers(1, 4), min_size=0, max_size=40), min_size=1, max_size=7
).filter(lambda s: sum(len(x) for x in s) >= 5)


def check_properties(table: dict[str, list], k: int, seed: int, val_every: int) -> None:
    splitter = GroupKFoldBalanced(k, seed=seed, val_every=val_every)
    groups = np.asarray(table["group"])
    strata = np.asarray(table["stratum"])
    n = len(groups)
    g_stratum = dict(zip(table["group"], table["stratum"], strict=True))
    n_groups_s = Counter(g_stratum.values())
    test_count = np.zeros(n, dtype=int)
    fold_groups = []
    for fold, (train, val, test) in enumerate(splitter.split(table), start=1):
        test_count[test] += 1
        sets = [set(train.tolist()), set(val.tolist()), set(test.tolist())]
        assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
        assert len(train) + len(val) + len(test) == n
        g_train, g_val, g_test = (set(groups[ix].tolist()) for ix in (train, val, test))
        # no group in two partitions of one fold
        assert not (g_train & g_val) and not (g_train & g_test) and not (g_val & g_test)
        fold_groups.append(g_test)
        # validation is floor(n_train / val_every) groups: 1/val_every of training, +-1 group
        n_trainval = len(g_train) + len(g_val)
        assert len(g_val) == n_trainval // val_every
        assert abs(len(g_val) - n_trainval / val_every) < 1
        # per-stratum validation within one group of its share
        tv_s = Counter(g_stratum[g] for g in g_train | g_val)
        val_s = Counter(g_stratum[g] for g in g_val)
        for s, m in tv_s.items():
            assert abs(val_s[s] - m / val_every) < 1, (s, val_s[s], m)
        # strata per test fold within one group of the ideal n_s / K
        test_s = Counter(g_stratum[g] for g in g_test)
        for s, m in n_groups_s.items():
            assert abs(test_s[s] - m / k) < 1, (fold, s, test_s[s], m)
        assert set(strata[test].tolist()) <= set(n_groups_s)
    # every row in exactly one test fold; no group in two folds
    assert (test_count == 1).all()
    for a in range(k):
        for b in range(a + 1, k):
            assert not (fold_groups[a] & fold_groups[b])
    sizes = [len(g) for g in fold_groups]
    assert max(sizes) - min(sizes) <= 1


# --------------------------------------------------------------------------- properties


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    sizes=cohort_sizes,
    k=st.integers(2, 5),
    seed=st.integers(0, 2**31),
    val_every=st.sampled_from([5, 5, 5, 2, 3, 4, 6]),
    frames_seed=st.integers(0, 1000),
)
def test_fold_properties_random_cohorts(sizes, k, seed, val_every, frames_seed):
    table = random_table(sizes, frames_seed)
    n_groups = len(set(table["group"]))
    if k > n_groups:
        with pytest.raises(SplitError, match=f"n_splits={k} is greater than"):
            GroupKFoldBalanced(k, seed=seed).assign(table)
        return
    check_properties(table, k, seed, val_every)


@settings(max_examples=40, deadline=None)
@given(sizes=cohort_sizes, seed=st.integers(0, 2**31), perm_seed=st.integers(0, 2**31))
def test_assignment_ignores_row_order(sizes, seed, perm_seed):
    table = random_table(sizes, 0)
    perm = np.random.default_rng(perm_seed).permutation(len(table["group"]))
    shuffled = {c: [v[i] for i in perm] for c, v in table.items()}
    splitter = GroupKFoldBalanced(3, seed=seed)
    if len(set(table["group"])) < 3:
        return
    a, b = splitter.assign(table), splitter.assign(shuffled)
    assert a.groups == b.groups
    np.testing.assert_array_equal(a.group_fold, b.group_fold)
    np.testing.assert_array_equal(a.group_val, b.group_val)


@settings(max_examples=40, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 300), min_size=6, max_size=90),
    seed=st.integers(0, 1000),
)
def test_regeneration_is_byte_identical(lengths, seed):
    cohort = get_cohort("main")
    invs = [
        LeafInventory(spec.path, spec.stratum, {i: n for i, n in enumerate(lengths) if i % 3 == j})
        for j, spec in enumerate(cohort.leaves)
    ]
    table = build_cohort_table(cohort, invs)
    one = make_splits_from_table(table, seed=seed).to_json()
    two = make_splits_from_table(build_cohort_table(cohort, invs[::-1]), seed=seed).to_json()
    assert one == two
    assert one.encode() == make_splits_from_table(table, seed=seed).to_json().encode()


@settings(max_examples=60, deadline=None)
@given(
    indices=st.sets(st.integers(0, 400), min_size=3, max_size=200),
    excluded_every=st.integers(2, 11),
    seed=st.integers(0, 100),
)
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
        splits = make_splits_from_table(table, seed=seed)
        splits.validate()
        for fold in splits.folds:
            for split in ("train", "val", "test"):
                groups = {splits.group_of(k) for k in splits.keys(fold, split)}
                for g in groups:  # whole blocks only
                    assert all(splits.split_of(r.key, fold) == split for r in members[g])


# --------------------------------------------------------------------------- golden

GOLDEN_TABLE = {
    "group": ["a0", "a1", "a2", "a3", "a4", "a5", "a6", "b0", "b1", "b1", "b2", "b3", "b4"],
    "stratum": ["A"] * 7 + ["B"] * 6,
    "n_frames": [100, 90, 80, 70, 60, 50, 40, 300, 10, 20, 200, 100, 50],
}


def test_golden_assignment_small_fixture():
    """Pins the exact folds; the module docstring's steps reproduce them by hand.

    Stratum A (sorted by frames): a0 a1 a2 -> folds 1 2 3; a3 -> 3, a4 -> 2, a5 -> 1 (fewest
    frames); a6 is a remainder -> fold 1 (all tied). Stratum B: b0 (300) -> 2, b2 -> 3,
    b3 -> 1; remainders b4 -> 3 (fewer groups, fewer frames than 2), b1 -> 2.
    """
    splitter = GroupKFoldBalanced(3, seed=0, val_every=2)
    a = splitter.assign(GOLDEN_TABLE)
    assert a.groups == ("a0", "a1", "a2", "a3", "a4", "a5", "a6", "b0", "b1", "b2", "b3", "b4")
    assert a.group_fold.tolist() == [1, 2, 3, 3, 2, 1, 1, 2, 2, 3, 1, 3]
    assert a.group_val.astype(int).tolist() == [
        [0, 0, 1, 1, 0, 0, 0, 1, 1, 0, 0, 0],
        [0, 0, 1, 1, 0, 0, 1, 0, 0, 1, 0, 0],
        [0, 1, 0, 0, 1, 0, 1, 0, 0, 0, 1, 0],
    ]
    got = [tuple(ix.tolist() for ix in t) for t in splitter.split(GOLDEN_TABLE)]
    assert got == [
        ([1, 4, 10, 12], [2, 3, 7, 8, 9], [0, 5, 6, 11]),
        ([0, 5, 11, 12], [2, 3, 6, 10], [1, 4, 7, 8, 9]),
        ([0, 5, 7, 8, 9], [1, 4, 6, 11], [2, 3, 10, 12]),
    ]


def test_shuffle_keys_are_pinned_sha256():
    assert shuffle_keys(["a0", "b1"], 0).tolist() == [1865780098935512609, 17546377736467491083]
    import hashlib

    digest = hashlib.sha256(b"openh-kin/splits/7/x").digest()[:8]
    assert shuffle_keys(["x"], 7)[0] == int.from_bytes(digest, "big")


def test_frames_are_balanced_greedily():
    rng = np.random.default_rng(3)
    n = 600
    table = {
        "group": [f"g{i}" for i in range(n)],
        "stratum": ["s"] * n,
        "n_frames": rng.integers(50, 2000, n).tolist(),
    }
    a = GroupKFoldBalanced(3, seed=0).assign(table)
    totals = np.bincount(a.group_fold, weights=a.group_frames, minlength=4)[1:]
    # greedy largest-first: the spread is at most the largest group
    assert totals.max() - totals.min() <= max(table["n_frames"])
    assert totals.max() / totals.min() < 1.01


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


# --------------------------------------------------------------------------- API and errors


def test_repr_and_keyword_only():
    assert repr(GroupKFoldBalanced(4, seed=2)) == (
        "GroupKFoldBalanced(n_splits=4, seed=2, val_every=5, balance=True)"
    )
    with pytest.raises(TypeError):
        GroupKFoldBalanced(3, 0)  # type: ignore[misc]
    assert GroupKFoldBalanced().get_n_splits() == 3
    assert "train=18" in repr(FixedGroupPartition(train=18, val=4, test=4))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_splits": 1}, "n_splits=1 must be an integer >= 2"),
        ({"n_splits": 3, "val_every": 1}, "val_every=1"),
        ({"n_splits": 3, "seed": 1.5}, "seed=1.5"),
    ],
)
def test_bad_arguments_quote_the_value(kwargs, match):
    with pytest.raises(SplitError, match=match):
        GroupKFoldBalanced(**kwargs)


def test_more_folds_than_groups_quotes_counts():
    with pytest.raises(SplitError, match="n_splits=3 is greater than the number of groups: 2"):
        list(GroupKFoldBalanced(3).split({"group": ["a", "a", "b"]}))


def test_group_in_two_strata_and_empty_table():
    with pytest.raises(SplitError, match="group 'a' holds episodes of two strata"):
        GroupKFoldBalanced(2).assign({"group": ["a", "a", "b"], "stratum": ["x", "y", "x"]})
    with pytest.raises(SplitError, match="no rows"):
        GroupKFoldBalanced(2).assign({"group": []})
    with pytest.raises(SplitError, match="differ in length"):
        GroupKFoldBalanced(2).assign({"group": ["a", "b"], "stratum": ["x"]})


def test_balance_false_ignores_strata():
    table = {"group": [f"g{i}" for i in range(9)], "stratum": ["x"] * 3 + ["y"] * 6}
    a = GroupKFoldBalanced(3, balance=False).assign(table)
    assert set(a.group_stratum) == {""}
    assert sorted(Counter(a.group_fold.tolist()).values()) == [3, 3, 3]


def test_trainval_view_is_train_plus_val():
    sp = GroupKFoldBalanced(3, seed=1)
    for (train, val, test), (tv, test2) in zip(
        sp.split(GOLDEN_TABLE), sp.trainval(GOLDEN_TABLE), strict=True
    ):
        assert tv.tolist() == sorted([*train.tolist(), *val.tolist()])
        assert test.tolist() == test2.tolist()


def test_fixed_partition_counts():
    table = {"group": [f"src{i:02d}" for i in range(26)]}
    ((train, val, test),) = list(FixedGroupPartition(train=18, val=4, test=4).split(table))
    assert (len(train), len(val), len(test)) == (18, 4, 4)
    with pytest.raises(SplitError, match=r"needs 26 groups .* but the table has 6"):
        FixedGroupPartition(train=18, val=4, test=4).assign({"group": list("abcdef")})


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
    assert obj["schema"] == "openh-kin.splits"
    assert obj["schema_version"] == 1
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
