"""Grouped, stratified cross-validation splitters: the paper's fold assignment, as algorithms.

The paper ("Training and evaluation splits"): main endoscopy, CAO and Hamlyn use three-fold
cross-validation; each run reserves one fold for testing; every fifth training group forms the
validation set; stages are refitted on both training folds (``trainval``). An episode's frames
and both arms stay together (a group never straddles two partitions); main folds balance the
setting, Hamlyn folds the task, CAO groups blocks of 20 consecutive source episodes, and
validation keeps the grouping and the task balance. This module implements that assignment
itself, so that it cannot change with a third-party library's version. It works on any table
of ``group``, ``stratum`` and ``n_frames``; the splits file is :mod:`openh_kin.splits`.

Algorithm (:class:`GroupKFoldBalanced`; the golden test pins its output):

1. **Groups.** Rows are collapsed into groups; a group's stratum must be unique, its size is
   the sum of its rows' frames. Groups are processed by name, so the result does not depend on
   the order of the rows.
2. **Seeded order.** Each group gets a 64-bit key, the first 8 bytes (big endian) of
   ``sha256(f"openh-kin/splits/{seed}/{group}")``. Sorting by key is the seeded shuffle. The
   key of a group depends only on the seed and the group's name, never on a random-number
   library's stream or on the other groups.
3. **Folds.** Strata are taken in sorted order (one stratum ``""`` when ``balance=False``).
   Within a stratum the groups are sorted by frames, largest first, ties by key, and dealt in
   rounds of ``K``: each group goes to the fold that (a) holds the fewest groups of its
   stratum, then (b) in a remainder round (the last ``n_s mod K`` groups) holds the fewest
   groups overall, then (c) holds the fewest frames, then (d) has the lowest number. So every
   fold holds ``floor`` or ``ceil`` of ``n_s / K`` groups of each stratum, fold sizes differ by
   at most one group, and frames are balanced greedily (largest first).
4. **Validation.** For test fold ``k`` the training groups of each stratum are listed in key
   order (the seeded shuffle) and every ``val_every``-th one (positions 4, 9, 14, ... for
   ``val_every=5``) is validation. To make the total exactly
   ``floor(n_train / val_every)`` with each stratum within one group of its share, the strata
   with the largest remainders ``n_s mod val_every`` (ties: more groups, then name) also give
   their last group. Validation therefore keeps the grouping and the stratum balance.
   ``trainval`` is train plus validation: every group outside the test fold.
"""

from __future__ import annotations

import hashlib
import warnings
from collections import defaultdict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError, SplitError

if TYPE_CHECKING:
    from openh_kin.cohorts import Cohort

__all__ = [
    "EmptyValidationWarning",
    "EvaluateOnly",
    "FixedGroupPartition",
    "FoldAssignment",
    "GroupKFoldBalanced",
    "PolicyAssignment",
    "SplitArgumentError",
    "assign_policy",
    "check_validation",
    "shuffle_keys",
]

IntArray = NDArray[np.int64]


class SplitArgumentError(ArgumentError, SplitError):
    """A bad argument to a splitter or a splits query (also a :class:`SplitError`, as before)."""


class EmptyValidationWarning(UserWarning):
    """Splits were made with an empty validation set in some fold (``allow_empty_val``)."""


class _Row(Protocol):
    @property
    def group(self) -> str: ...
    @property
    def stratum(self) -> str: ...
    @property
    def n_frames(self) -> int: ...


def shuffle_keys(groups: Sequence[str], seed: int) -> NDArray[np.uint64]:
    """The seeded sort key of each group: ``sha256(f"openh-kin/splits/{seed}/{group}")[:8]``.

    Args:
        groups: Group names ``(G,)``.
        seed: Any integer.

    Returns:
        ``(G,)`` uint64, big-endian first 8 digest bytes.
    """
    prefix = f"openh-kin/splits/{int(seed)}/".encode()
    raw = b"".join(hashlib.sha256(prefix + g.encode("utf-8")).digest()[:8] for g in groups)
    return np.frombuffer(raw, dtype=">u8").astype(np.uint64)


def _columns(table: Any) -> tuple[list[str], list[str], IntArray]:
    """``(group, stratum, n_frames)`` per row from rows with attributes or a column mapping."""
    if not isinstance(table, Mapping) and hasattr(table, "rows"):
        table = table.rows  # a CohortTable
    if isinstance(table, Mapping):
        if "group" not in table:
            raise SplitArgumentError(
                f"the table has columns {sorted(table)}; it needs 'group' "
                "(and optionally 'stratum' and 'n_frames')"
            )
        groups = [str(g) for g in table["group"]]
        n = len(groups)
        strata = [str(s) for s in table["stratum"]] if "stratum" in table else [""] * n
        frames_in: Any = table["n_frames"] if "n_frames" in table else np.ones(n, np.int64)
    else:
        rows: Sequence[_Row] = list(table)
        groups = [str(r.group) for r in rows]
        strata = [str(r.stratum) for r in rows]
        frames_in = [int(r.n_frames) for r in rows]
    frames = np.asarray(frames_in, dtype=np.int64).reshape(-1)
    if not (len(groups) == len(strata) == frames.shape[0]):
        raise SplitArgumentError(
            f"table columns differ in length: group {len(groups)}, stratum {len(strata)}, "
            f"n_frames {frames.shape[0]}"
        )
    if frames.size and frames.min() < 0:
        raise SplitArgumentError(f"n_frames holds a negative value: {int(frames.min())}")
    return groups, strata, frames


@dataclass(frozen=True)
class _Groups:
    names: tuple[str, ...]  # sorted
    stratum: tuple[str, ...]
    frames: IntArray  # (G,)
    row_group: IntArray  # (N,) index into names
    keys: NDArray[np.uint64]  # (G,)


def _collapse(table: Any, seed: int, balance: bool) -> _Groups:
    groups, strata, frames = _columns(table)
    if not groups:
        raise SplitError("the table has no rows: there is nothing to split")
    names_arr, inverse = np.unique(np.asarray(groups, dtype=object), return_inverse=True)
    names = tuple(str(x) for x in names_arr)
    row_group = inverse.astype(np.int64).reshape(-1)
    g_frames = np.bincount(row_group, weights=frames, minlength=len(names)).astype(np.int64)
    g_stratum: list[str | None] = [None] * len(names)
    for gi, s in zip(row_group.tolist(), strata, strict=True):
        prev = g_stratum[gi]
        if prev is None:
            g_stratum[gi] = s
        elif prev != s:
            raise SplitError(
                f"group {names[gi]!r} holds episodes of two strata, {prev!r} and {s!r}; a group "
                "must lie in one stratum (check the cohort's grouping)"
            )
    final = tuple(s if balance else "" for s in g_stratum if s is not None)
    return _Groups(names, final, g_frames, row_group, shuffle_keys(names, seed))


@dataclass(frozen=True)
class FoldAssignment:
    """Where every group and row goes, for all folds at once.

    Attributes:
        groups: Group names, sorted ``(G,)``.
        group_stratum: Stratum per group (``""`` everywhere when balancing is off).
        group_frames: ``(G,)`` frames per group.
        group_fold: ``(G,)`` test fold of each group, ``1..K``.
        group_val: ``(K, G)`` bool: group is validation when fold ``k + 1`` is the test fold.
        row_group: ``(N,)`` group index of each input row.
    """

    groups: tuple[str, ...]
    group_stratum: tuple[str, ...]
    group_frames: IntArray
    group_fold: IntArray
    group_val: NDArray[np.bool_]
    row_group: IntArray

    @property
    def n_splits(self) -> int:
        """Number of folds ``K``."""
        return int(self.group_val.shape[0])

    @property
    def row_fold(self) -> IntArray:
        """``(N,)`` test fold of each row."""
        return self.group_fold[self.row_group]

    def indices(self, fold: int) -> tuple[IntArray, IntArray, IntArray]:
        """Row indices ``(train, val, test)`` for test fold ``fold`` (1-based), sorted."""
        test_g = self.group_fold == fold
        val_g = self.group_val[fold - 1]
        test = self.row_group_mask(test_g)
        val = self.row_group_mask(val_g)
        train = ~(test | val)
        return (
            np.flatnonzero(train).astype(np.int64),
            np.flatnonzero(val).astype(np.int64),
            np.flatnonzero(test).astype(np.int64),
        )

    def row_group_mask(self, group_mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Per-row mask from a per-group mask ``(G,) -> (N,)``."""
        return np.asarray(group_mask[self.row_group], dtype=bool)

    def group_counts(self) -> IntArray:
        """``(K, 3)`` number of groups in train, val and test when fold ``k + 1`` tests."""
        out = np.zeros((self.n_splits, 3), dtype=np.int64)
        for k in range(self.n_splits):
            test = self.group_fold == k + 1
            val = self.group_val[k] & ~test
            out[k] = (int((~test & ~val).sum()), int(val.sum()), int(test.sum()))
        return out


class GroupKFoldBalanced:
    """Grouped K-fold cross-validation balanced on a stratum and on frames, with validation.

    Configured in the constructor, like scikit-learn's splitters; :meth:`split` yields
    ``(train, val, test)`` row-index arrays per fold. The algorithm is in the module
    docstring; it is deterministic for a seed and independent of the order of the rows.

    Args:
        n_splits: Number of folds ``K >= 2``.
        seed: Seed of the group order (any integer).
        val_every: Every ``val_every``-th training group (per stratum) is validation;
            ``val_every >= 2``.
        balance: Balance folds and validation on the stratum (``False``: one stratum).

    Raises:
        SplitError: invalid arguments (quoted); from :meth:`split`, more folds than groups,
            an empty table, or a group in two strata.
    """

    def __init__(
        self, n_splits: int = 3, *, seed: int = 0, val_every: int = 5, balance: bool = True
    ) -> None:
        for name, val, low in (("n_splits", n_splits, 2), ("val_every", val_every, 2)):
            if not isinstance(val, (int, np.integer)) or isinstance(val, bool) or val < low:
                raise SplitArgumentError(f"{name}={val!r} must be an integer >= {low}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            raise SplitArgumentError(f"seed={seed!r} must be an integer")
        self.n_splits = int(n_splits)
        self.seed = int(seed)
        self.val_every = int(val_every)
        self.balance = bool(balance)

    def __repr__(self) -> str:
        return (
            f"GroupKFoldBalanced(n_splits={self.n_splits}, seed={self.seed}, "
            f"val_every={self.val_every}, balance={self.balance})"
        )

    def get_n_splits(self) -> int:
        """Number of folds (scikit-learn's name)."""
        return self.n_splits

    def assign(self, table: Any) -> FoldAssignment:
        """Assign every group of ``table`` to a test fold and to the validation sets.

        Args:
            table: Rows with ``group``, ``stratum`` and ``n_frames`` attributes (e.g.
                :class:`~openh_kin.inventory.EpisodeRow`), a
                :class:`~openh_kin.inventory.CohortTable`, or a mapping
                of columns ``{"group": (N,), "stratum": (N,), "n_frames": (N,)}`` (``stratum``
                and ``n_frames`` optional).
        """
        g = _collapse(table, self.seed, self.balance)
        n_groups = len(g.names)
        k_folds = self.n_splits
        if k_folds > n_groups:
            raise SplitError(f"n_splits={k_folds} is greater than the number of groups: {n_groups}")
        by_stratum: dict[str, list[int]] = defaultdict(list)
        for gi, s in enumerate(g.stratum):
            by_stratum[s].append(gi)
        fold = np.zeros(n_groups, dtype=np.int64)
        total_count = [0] * k_folds
        total_frames = [0] * k_folds
        frames = g.frames.tolist()
        for s in sorted(by_stratum):
            members = np.asarray(by_stratum[s], dtype=np.int64)
            order = members[np.lexsort((g.keys[members], -g.frames[members]))].tolist()
            count = [0] * k_folds
            full = (len(order) // k_folds) * k_folds
            for pos, gi in enumerate(order):
                low = min(count)
                cand = [k for k in range(k_folds) if count[k] == low]
                if pos >= full:
                    fewest = min(total_count[k] for k in cand)
                    cand = [k for k in cand if total_count[k] == fewest]
                best = min(cand, key=lambda k: (total_frames[k], k))
                fold[gi] = best + 1
                count[best] += 1
                total_count[best] += 1
                total_frames[best] += frames[gi]
        val = np.zeros((k_folds, n_groups), dtype=bool)
        for k in range(1, k_folds + 1):
            val[k - 1, self._validation(g, fold, k, by_stratum)] = True
        return FoldAssignment(
            groups=g.names,
            group_stratum=g.stratum,
            group_frames=g.frames,
            group_fold=fold,
            group_val=val,
            row_group=g.row_group,
        )

    def _validation(
        self, g: _Groups, fold: IntArray, k: int, by_stratum: Mapping[str, list[int]]
    ) -> list[int]:
        """Validation groups for test fold ``k`` (step 4 of the module docstring)."""
        every = self.val_every
        listed: dict[str, list[int]] = {}
        for s in sorted(by_stratum):
            members = np.asarray(by_stratum[s], dtype=np.int64)
            train = members[fold[members] != k]
            listed[s] = train[np.argsort(g.keys[train], kind="stable")].tolist()
        n_train = sum(len(v) for v in listed.values())
        extra = n_train // every - sum(len(v) // every for v in listed.values())
        ranked = sorted(listed, key=lambda s: (-(len(listed[s]) % every), -len(listed[s]), s))
        bonus = set(ranked[:extra])
        out: list[int] = []
        for s, groups in listed.items():
            out.extend(groups[every - 1 :: every])
            if s in bonus:
                out.append(groups[-1])
        return out

    def split(self, table: Any) -> Iterator[tuple[IntArray, IntArray, IntArray]]:
        """Yield ``(train, val, test)`` sorted row-index arrays for folds ``1..K`` in order.

        Train, val and test are disjoint, cover every row, and never split a group.
        """
        assignment = self.assign(table)
        for k in range(1, self.n_splits + 1):
            yield assignment.indices(k)

    def trainval(self, table: Any) -> Iterator[tuple[IntArray, IntArray]]:
        """Yield ``(trainval, test)`` row indices per fold: the refit view (train + val)."""
        for train, val, test in self.split(table):
            yield np.sort(np.concatenate([train, val])), test


class FixedGroupPartition:
    """One fixed train/val/test partition of groups with given group counts (not k-fold).

    Groups are taken in the seeded key order of :func:`shuffle_keys`: the first ``test``
    groups are test, the next ``val`` validation, the rest training (the Sanoscience depth
    partition of 18/4/4 source groups, paper "Rendered depth data").

    Args:
        train, val, test: Group counts; they must add up to the number of groups.
        seed: Seed of the group order.

    Raises:
        SplitError: from :meth:`split`, when the counts do not add up to the groups found.
    """

    def __init__(self, *, train: int, val: int, test: int, seed: int = 0) -> None:
        counts = (train, val, test)
        if (
            not all(isinstance(c, (int, np.integer)) and not isinstance(c, bool) for c in counts)
            or min(counts) < 0
            or train < 1
            or test < 1
        ):
            raise SplitArgumentError(f"partition train={train}, val={val}, test={test} is invalid")
        self.counts = {"train": int(train), "val": int(val), "test": int(test)}
        self.seed = int(seed)

    def __repr__(self) -> str:
        c = self.counts
        return (
            f"FixedGroupPartition(train={c['train']}, val={c['val']}, test={c['test']}, "
            f"seed={self.seed})"
        )

    def assign(self, table: Any) -> FoldAssignment:
        """Partition the groups; one "fold" whose test set is the test partition."""
        g = _collapse(table, self.seed, balance=False)
        need = sum(self.counts.values())
        if need != len(g.names):
            c = self.counts
            raise SplitError(
                f"the fixed partition needs {need} groups (train {c['train']}, val {c['val']}, "
                f"test {c['test']}) but the table has {len(g.names)}; check the cohort's "
                "grouping, or register a cohort with your own partition"
            )
        order = np.argsort(g.keys, kind="stable")
        fold = np.zeros(len(g.names), dtype=np.int64)
        val = np.zeros((1, len(g.names)), dtype=bool)
        n_test, n_val = self.counts["test"], self.counts["val"]
        fold[order[:n_test]] = 1
        val[0, order[n_test : n_test + n_val]] = True
        return FoldAssignment(g.names, g.stratum, g.frames, fold, val, g.row_group)

    def split(self, table: Any) -> Iterator[tuple[IntArray, IntArray, IntArray]]:
        """Yield the single ``(train, val, test)`` row-index triple."""
        yield self.assign(table).indices(1)


class EvaluateOnly:
    """Every group is test data of one fold, nothing trains or validates (``evaluate_only``).

    The networks evaluated on such a cohort were fitted on another cohort's split.
    """

    def __repr__(self) -> str:
        return "EvaluateOnly()"

    def assign(self, table: Any) -> FoldAssignment:
        """One fold whose test set is every group of ``table``."""
        g = _collapse(table, 0, balance=False)
        n = len(g.names)
        return FoldAssignment(
            g.names,
            g.stratum,
            g.frames,
            np.ones(n, dtype=np.int64),
            np.zeros((1, n), dtype=bool),
            g.row_group,
        )

    def split(self, table: Any) -> Iterator[tuple[IntArray, IntArray, IntArray]]:
        """Yield the single ``(train, val, test)`` triple: train and val are empty."""
        yield self.assign(table).indices(1)


# --------------------------------------------------------------------------- cohort policies


@dataclass(frozen=True)
class PolicyAssignment:
    """A cohort's policy applied to a table.

    Attributes:
        cohort: The cohort as applied (``val_every`` overridden when asked).
        assignment: Where every group and row goes.
        n_folds: Folds made (1 for ``fixed`` and ``evaluate_only``).
        policy: ``"kfold"``, ``"fixed"`` or ``"evaluate_only"``.
    """

    cohort: Cohort
    assignment: FoldAssignment
    n_folds: int
    policy: str


def assign_policy(
    cohort: Cohort, table: Any, *, n_folds: int | None, seed: int, val_every: int | None
) -> PolicyAssignment:
    """Apply ``cohort``'s policy to ``table`` with the splitter it names.

    ``kfold``: :class:`GroupKFoldBalanced` (``n_folds`` and ``val_every`` override the
    cohort's; folds balance the stratum unless ``balance`` is ``none``); ``fixed``:
    :class:`FixedGroupPartition` of the cohort's partition; ``evaluate_only``:
    :class:`EvaluateOnly`.

    Raises:
        SplitArgumentError: ``n_folds`` given for a cohort that is not k-fold.
        SplitError: from the splitter; an ``evaluate_only`` table with no rows.
    """
    if cohort.policy != "kfold" and n_folds is not None and n_folds != 1:
        raise SplitArgumentError(
            f"cohort {cohort.name!r} has policy {cohort.policy!r}; n_folds={n_folds} does not "
            "apply (leave --folds out)"
        )
    if cohort.policy == "kfold":
        if val_every is not None:
            cohort = replace(cohort, val_every=int(val_every))
        k = cohort.n_folds if n_folds is None else int(n_folds)
        splitter = GroupKFoldBalanced(
            k, seed=seed, val_every=cohort.val_every, balance=cohort.balance != "none"
        )
        return PolicyAssignment(cohort, splitter.assign(table), k, "kfold")
    if cohort.policy == "fixed":
        parts = dict(cohort.partition or ())
        if set(parts) != {"train", "val", "test"}:
            raise SplitError(f"cohort {cohort.name!r}: a fixed cohort needs a partition")
        fixed = FixedGroupPartition(
            train=parts["train"], val=parts["val"], test=parts["test"], seed=seed
        )
        return PolicyAssignment(cohort, fixed.assign(table), 1, "fixed")
    if not len(getattr(table, "rows", table)):
        raise SplitError(f"cohort {cohort.name!r} has no episodes to evaluate")
    return PolicyAssignment(cohort, EvaluateOnly().assign(table), 1, "evaluate_only")


def check_validation(p: PolicyAssignment, *, n_rows: int, allow_empty_val: bool) -> None:
    """An empty validation set in a k-fold assignment is an error (a warning when allowed).

    Raises:
        SplitError: a fold has no validation group and ``allow_empty_val`` is false; the
            message gives the fold, its training groups, ``val_every`` and the cohort's size.
    """
    counts = p.assignment.group_counts()
    empty = [k + 1 for k in range(counts.shape[0]) if counts[k, 1] == 0]
    if not empty:
        return
    k0 = empty[0] - 1
    n_tv = int(counts[k0, 0] + counts[k0, 1])
    every = p.cohort.val_every
    what = (
        f"cohort {p.cohort.name!r}: the validation set of fold{'s' if len(empty) > 1 else ''} "
        f"{', '.join(map(str, empty))} is empty: fold {empty[0]} trains on {n_tv} groups and "
        f"every {every}th validates (floor({n_tv} / {every}) = 0); the cohort has "
        f"{len(p.assignment.groups)} groups ({n_rows} episodes) in {p.assignment.n_splits} folds"
    )
    if not allow_empty_val:
        raise SplitError(
            what + "; add episodes, lower --val-every, or pass --allow-empty-val "
            "(allow_empty_val=True) to make the splits without validation data"
        )
    warnings.warn(what + "; made anyway (allow_empty_val)", EmptyValidationWarning, stacklevel=3)
