"""Tests of openh_kin.splitters: properties over random cohorts, a golden fixture, errors."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from openh_kin.errors import ArgumentError, SplitError
from openh_kin.splitters import (
    EvaluateOnly,
    FixedGroupPartition,
    GroupKFoldBalanced,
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


def test_bad_arguments_are_argument_errors():
    for call in (
        lambda: GroupKFoldBalanced(1),
        lambda: GroupKFoldBalanced(3, seed="0"),  # type: ignore[arg-type]
        lambda: FixedGroupPartition(train=0, val=1, test=1),
        lambda: FixedGroupPartition(train=2.5, val=1, test=1),  # type: ignore[arg-type]
        lambda: GroupKFoldBalanced(2).assign({"stratum": ["x"]}),
    ):
        with pytest.raises(ArgumentError) as err:
            call()
        assert isinstance(err.value, SplitError)  # callers catching SplitError still do


def test_evaluate_only_and_group_counts():
    table = {"group": ["a", "a", "b", "c"], "stratum": ["x"] * 4}
    a = EvaluateOnly().assign(table)
    assert a.group_fold.tolist() == [1, 1, 1] and a.group_counts().tolist() == [[0, 0, 3]]
    ((train, val, test),) = list(EvaluateOnly().split(table))
    assert (train.tolist(), val.tolist(), test.tolist()) == ([], [], [0, 1, 2, 3])
    g = GroupKFoldBalanced(3, seed=0, val_every=2).assign(GOLDEN_TABLE)
    counts = g.group_counts()
    for k in range(3):  # train + val + test = all groups; val and test from the masks
        assert counts[k].sum() == len(g.groups)
        assert counts[k, 2] == int((g.group_fold == k + 1).sum())
        assert counts[k, 1] == int(g.group_val[k].sum())
