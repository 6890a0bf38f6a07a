"""Grouped, stratified cross-validation folds exactly as the paper makes them, as data files.

The paper ("Training and evaluation splits"): main endoscopy, CAO and Hamlyn use three-fold
cross-validation; each run reserves one fold for testing; every fifth training group forms the
validation set; stages are refitted on both training folds (``trainval``). An episode's frames
and both arms stay together (a group never straddles two partitions); main folds balance the
setting, Hamlyn folds the task, CAO groups blocks of 20 consecutive source episodes, and
validation keeps the grouping and the task balance. This module implements that assignment
itself, so that it cannot change with a third-party library's version.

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

A splits file (:meth:`Splits.save`, schema ``openh-kin.splits``) records, per episode key, its
group, stratum, frames, test fold and the folds it validates, with the cohort definition, the
parameters, input hashes and a checksum (sha256 of the canonical JSON of everything else)
that :func:`load_splits` verifies.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
from collections import Counter, defaultdict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from openh_kin.cohorts import (
    SPLIT_NAMES,
    Cohort,
    CohortTable,
    FitOn,
    LeafInventory,
    open_leaf,
    resolve_leaves,
    scan_cohort,
)
from openh_kin.errors import DatasetNotFoundError, FormatError, SplitError
from openh_kin.files import atomic_write_text, dumps_json, hash_bytes, package_version

__all__ = [
    "SPLITS_SCHEMA",
    "SPLITS_SCHEMA_VERSION",
    "SPLIT_NAMES",
    "EpisodeAssignment",
    "FixedGroupPartition",
    "FoldAssignment",
    "GroupKFoldBalanced",
    "Splits",
    "check_splits",
    "load_splits",
    "make_splits",
    "make_splits_from_table",
    "shuffle_keys",
]

SPLITS_SCHEMA = "openh-kin.splits"
SPLITS_SCHEMA_VERSION = 1

IntArray = NDArray[np.int64]


# --------------------------------------------------------------------------- splitters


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
    if isinstance(table, CohortTable):
        table = table.rows
    if isinstance(table, Mapping):
        if "group" not in table:
            raise SplitError(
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
        raise SplitError(
            f"table columns differ in length: group {len(groups)}, stratum {len(strata)}, "
            f"n_frames {frames.shape[0]}"
        )
    if frames.size and frames.min() < 0:
        raise SplitError(f"n_frames holds a negative value: {int(frames.min())}")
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
                raise SplitError(f"{name}={val!r} must be an integer >= {low}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            raise SplitError(f"seed={seed!r} must be an integer")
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
                :class:`~openh_kin.cohorts.EpisodeRow`), a :class:`CohortTable`, or a mapping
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
        if min(train, val, test) < 0 or train < 1 or test < 1:
            raise SplitError(f"partition train={train}, val={val}, test={test} is invalid")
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


# --------------------------------------------------------------------------- splits files


@dataclass(frozen=True)
class EpisodeAssignment:
    """Where one episode goes.

    Attributes:
        group: Its group.
        stratum: Its stratum (setting or task).
        n_frames: Frames used.
        fold: The fold whose test set holds it; ``None`` for the training and validation
            partitions of a fixed partition (never tested).
        val: Folds whose validation set holds it.
    """

    group: str
    stratum: str
    n_frames: int
    fold: int | None
    val: tuple[int, ...] = ()

    def split_in(self, fold: int) -> str:
        """``"train"``, ``"val"`` or ``"test"`` when ``fold`` is the test fold."""
        if self.fold == fold:
            return "test"
        return "val" if fold in self.val else "train"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "group": self.group,
            "stratum": self.stratum,
            "n_frames": self.n_frames,
            "fold": self.fold,
            "val": list(self.val),
        }


@dataclass(frozen=True)
class Splits:
    """Folds of one cohort: what a splits file holds.

    Attributes:
        cohort: Cohort name.
        n_folds: Number of folds (1 for ``evaluate_only`` and ``fixed``).
        seed: Seed used.
        policy: ``"kfold"``, ``"evaluate_only"`` or ``"fixed"``.
        val_every: Validation spacing (``kfold``), else ``None``.
        episodes: Episode key -> :class:`EpisodeAssignment`, sorted by key.
        fit_on: For ``evaluate_only``: the split of another cohort the evaluated networks
            were fitted on.
        cohort_definition: The cohort's definition as used (``Cohort.to_dict``).
        inputs: Input hashes: ``episode_table``, ``cohort_definition``, ``manifest``,
            ``leaves`` (per leaf: episodes, index runs, hash) and ``excluded`` counts.
        checksum: ``sha256:`` of the canonical JSON of the file without ``checksum``.
        path: Where it was loaded from or saved to.
    """

    cohort: str
    n_folds: int
    seed: int
    policy: str = "kfold"
    val_every: int | None = 5
    episodes: Mapping[str, EpisodeAssignment] = field(default_factory=dict)
    fit_on: FitOn | None = None
    cohort_definition: Mapping[str, Any] = field(default_factory=dict)
    inputs: Mapping[str, Any] = field(default_factory=dict)
    checksum: str = ""
    path: Path | None = None

    def __len__(self) -> int:
        return len(self.episodes)

    def __contains__(self, key: object) -> bool:
        return key in self.episodes

    @property
    def folds(self) -> tuple[int, ...]:
        """Fold numbers ``1..n_folds``."""
        return tuple(range(1, self.n_folds + 1))

    def _check_fold(self, fold: int, split: str) -> None:
        if split not in SPLIT_NAMES:
            raise SplitError(f"split {split!r} is not one of {list(SPLIT_NAMES)}")
        if not isinstance(fold, (int, np.integer)) or not 1 <= fold <= self.n_folds:
            raise SplitError(
                f"fold {fold!r} is not a fold of {self.cohort!r}: folds are 1..{self.n_folds}"
            )

    def keys(self, fold: int, split: str) -> tuple[str, ...]:
        """Episode keys of ``split`` (``train``, ``val``, ``test``, ``trainval``), sorted.

        Raises:
            SplitError: unknown split or fold (quoted).
        """
        self._check_fold(fold, split)
        if split == "trainval":
            return tuple(k for k, a in self.episodes.items() if a.fold != fold)
        return tuple(k for k, a in self.episodes.items() if a.split_in(fold) == split)

    def fold_of(self, key: str) -> int:
        """The fold whose test set holds ``key``.

        Raises:
            SplitError: ``key`` is not in the splits, or is never tested (fixed partition).
        """
        a = self._get(key)
        if a.fold is None:
            raise SplitError(f"{key} is in the fixed training/validation partition, not a fold")
        return a.fold

    def split_of(self, key: str, fold: int) -> str:
        """``"train"``, ``"val"`` or ``"test"`` of ``key`` when ``fold`` is the test fold."""
        self._check_fold(fold, "train")
        return self._get(key).split_in(fold)

    def group_of(self, key: str) -> str:
        """The group of ``key``."""
        return self._get(key).group

    def stratum_of(self, key: str) -> str:
        """The stratum of ``key``."""
        return self._get(key).stratum

    def _get(self, key: str) -> EpisodeAssignment:
        try:
            return self.episodes[key]
        except KeyError:
            where = f" ({self.path})" if self.path else ""
            raise SplitError(
                f"episode {key!r} is not in the splits of cohort {self.cohort!r}{where}"
            ) from None

    @property
    def strata(self) -> tuple[str, ...]:
        """Strata present, sorted."""
        return tuple(sorted({a.stratum for a in self.episodes.values()}))

    # ---------------------------------------------------------------- file form

    def to_json_obj(self) -> dict[str, Any]:
        """The file's JSON object, checksum included (recomputed from the content)."""
        obj = self._body()
        obj["checksum"] = _checksum(obj)
        return obj

    def _body(self) -> dict[str, Any]:
        return {
            "schema": SPLITS_SCHEMA,
            "schema_version": SPLITS_SCHEMA_VERSION,
            "openh_kin_version": package_version(),
            "parameters": {
                "cohort": self.cohort,
                "policy": self.policy,
                "n_folds": self.n_folds,
                "seed": self.seed,
                "val_every": self.val_every,
                "grouping": self.cohort_definition.get("grouping"),
                "balance": self.cohort_definition.get("balance"),
            },
            "inputs": dict(self.inputs),
            "cohort": self.cohort,
            "policy": self.policy,
            "seed": self.seed,
            "n_folds": self.n_folds,
            "val_every": self.val_every,
            "fit_on": self.fit_on.to_dict() if self.fit_on is not None else None,
            "cohort_definition": dict(self.cohort_definition),
            "episodes": {k: a.to_dict() for k, a in self.episodes.items()},
        }

    def to_json(self) -> str:
        """The file's text: sorted keys, two-space indent, one line per episode, newline.

        Deterministic: the same splits give the same bytes. (One line per episode keeps files
        of tens of thousands of episodes fast to write and easy to diff.)
        """
        obj = self.to_json_obj()
        episodes = obj.pop("episodes")
        marker = "\u0000episodes\u0000"
        obj["episodes"] = marker
        lines = [
            f"    {json.dumps(k, ensure_ascii=False)}: "
            + json.dumps(v, sort_keys=True, ensure_ascii=False, allow_nan=False)
            for k, v in sorted(episodes.items())
        ]
        block = "{\n" + ",\n".join(lines) + "\n  }" if lines else "{}"
        return dumps_json(obj).replace(json.dumps(marker), block, 1)

    def save(self, path: str | os.PathLike[str], *, force: bool = False) -> Path:
        """Write the splits file atomically; an existing file needs ``force=True``.

        Raises:
            OutputExistsError: ``path`` exists and ``force`` is false.
        """
        atomic_write_text(path, self.to_json(), force=force)
        return Path(path)

    def validate(self) -> None:
        """Check coverage and leakage of the assignment itself (no disk access).

        Raises:
            SplitError: an episode's fold is out of range or it validates its own test fold;
                a group lies in two test folds or is split between train and val; an
                ``evaluate_only`` file has training data or a ``fixed`` one has several folds.
        """
        where = f"{self.path}: " if self.path else ""
        group_fold: dict[str, int | None] = {}
        group_val: dict[str, tuple[int, ...]] = {}
        group_stratum: dict[str, str] = {}
        for key, a in self.episodes.items():
            if a.fold is not None and not 1 <= a.fold <= self.n_folds:
                raise SplitError(f"{where}{key} has fold {a.fold}, outside 1..{self.n_folds}")
            if a.fold is None and self.policy != "fixed":
                raise SplitError(f"{where}{key} has no test fold (policy {self.policy})")
            bad = [v for v in a.val if not 1 <= v <= self.n_folds or v == a.fold]
            if bad or len(set(a.val)) != len(a.val):
                raise SplitError(f"{where}{key} has invalid validation folds {list(a.val)}")
            if self.policy == "evaluate_only" and (a.val or a.fold != 1):
                raise SplitError(f"{where}{key}: an evaluate_only split is all test data")
            if self.policy == "fixed" and a.fold is not None and a.val:
                raise SplitError(f"{where}{key} is both test and validation")
            if a.group in group_fold:
                if group_fold[a.group] != a.fold:
                    raise SplitError(
                        f"{where}leakage: group {a.group!r} lies in test folds "
                        f"{group_fold[a.group]} and {a.fold} (episode {key})"
                    )
                if group_val[a.group] != a.val:
                    raise SplitError(
                        f"{where}leakage: group {a.group!r} is split between train and val "
                        f"(episode {key} validates folds {list(a.val)}, another episode "
                        f"{list(group_val[a.group])})"
                    )
                if group_stratum[a.group] != a.stratum:
                    raise SplitError(f"{where}group {a.group!r} lies in two strata")
            else:
                group_fold[a.group] = a.fold
                group_val[a.group] = a.val
                group_stratum[a.group] = a.stratum
        if not self.episodes:
            raise SplitError(f"{where}the splits hold no episodes")
        if self.policy == "kfold":
            empty = [k for k in self.folds if k not in set(group_fold.values())]
            if empty:
                raise SplitError(f"{where}folds {empty} have no test episodes")

    # ---------------------------------------------------------------- summaries

    def summary(self) -> list[dict[str, Any]]:
        """One row per fold and split: episodes, groups, frames, episodes per stratum."""
        strata = self.strata
        rows: list[dict[str, Any]] = []
        for fold in self.folds:
            for split in SPLIT_NAMES:
                keys = self.keys(fold, split)
                recs = [self.episodes[k] for k in keys]
                per = Counter(a.stratum for a in recs)
                rows.append(
                    {
                        "fold": fold,
                        "split": split,
                        "episodes": len(recs),
                        "groups": len({a.group for a in recs}),
                        "frames": sum(a.n_frames for a in recs),
                        "strata": {s: per.get(s, 0) for s in strata},
                    }
                )
        return rows


def _checksum(obj: Mapping[str, Any]) -> str:
    """``sha256:`` of the compact canonical JSON of ``obj`` without ``checksum``.

    Canonical: sorted keys, separators ``","`` and ``":"``, UTF-8, no NaN. It does not depend
    on how the file is laid out, only on its content.
    """
    body = {k: v for k, v in obj.items() if k != "checksum"}
    text = json.dumps(
        body, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    )
    return hash_bytes(text.encode("utf-8"))


def _splits_from_assignment(
    table: CohortTable, assignment: FoldAssignment, *, n_folds: int, seed: int, policy: str
) -> Splits:
    cohort = table.cohort
    folds = [f if f > 0 else None for f in assignment.group_fold.tolist()]
    val_of: list[list[int]] = [[] for _ in folds]
    g_idx, k_idx = np.nonzero(assignment.group_val.T)  # sorted by group, then fold
    for gi, k in zip(g_idx.tolist(), k_idx.tolist(), strict=True):
        val_of[gi].append(k + 1)
    episodes: dict[str, EpisodeAssignment] = {}
    for row, gi in zip(table.rows, assignment.row_group.tolist(), strict=True):
        episodes[row.key] = EpisodeAssignment(
            group=row.group,
            stratum=row.stratum,
            n_frames=row.n_frames,
            fold=folds[gi],
            val=tuple(val_of[gi]),
        )
    return Splits(
        cohort=cohort.name,
        n_folds=n_folds,
        seed=seed,
        policy=policy,
        val_every=cohort.val_every if policy == "kfold" else None,
        episodes=dict(sorted(episodes.items())),
        fit_on=cohort.fit_on,
        cohort_definition=cohort.to_dict(),
        inputs=_inputs(table),
    )


def _inputs(table: CohortTable) -> dict[str, Any]:
    return {
        "episode_table": table.digest(),
        "episodes": len(table.rows),
        "frames": table.n_frames,
        "cohort_definition": table.cohort.definition_hash(),
        "manifest": table.manifest.to_dict() if table.manifest is not None else None,
        "leaves": {inv.leaf: inv.to_dict() for inv in table.inventories},
        "excluded": dict(table.excluded),
    }


def make_splits_from_table(
    table: CohortTable,
    *,
    n_folds: int | None = None,
    seed: int = 0,
    val_every: int | None = None,
) -> Splits:
    """Make the cohort's splits from its episode table (no disk access).

    Args:
        table: From :func:`~openh_kin.cohorts.scan_cohort` or
            :func:`~openh_kin.cohorts.build_cohort_table`.
        n_folds: Folds for a ``kfold`` cohort (default: the cohort's, 3); must be ``None``
            for other policies.
        seed: Seed of the group order.
        val_every: Overrides the cohort's validation spacing (``kfold``).

    Raises:
        SplitError: see :class:`GroupKFoldBalanced` and :class:`FixedGroupPartition`.
    """
    cohort = table.cohort
    if cohort.policy != "kfold" and n_folds is not None and n_folds != 1:
        raise SplitError(
            f"cohort {cohort.name!r} has policy {cohort.policy!r}; n_folds={n_folds} does not "
            "apply (leave --folds out)"
        )
    if val_every is not None and cohort.policy == "kfold":
        cohort = replace(cohort, val_every=int(val_every))
        table = CohortTable(cohort, table.rows, table.inventories, table.manifest, table.excluded)
    if cohort.policy == "kfold":
        k = cohort.n_folds if n_folds is None else int(n_folds)
        splitter = GroupKFoldBalanced(
            k, seed=seed, val_every=cohort.val_every, balance=cohort.balance != "none"
        )
        assignment = splitter.assign(table)
        return _splits_from_assignment(table, assignment, n_folds=k, seed=seed, policy="kfold")
    if cohort.policy == "fixed":
        assert cohort.partition is not None  # validated in Cohort.from_dict
        parts = dict(cohort.partition)
        fixed = FixedGroupPartition(
            train=parts["train"], val=parts["val"], test=parts["test"], seed=seed
        )
        return _splits_from_assignment(
            table, fixed.assign(table), n_folds=1, seed=seed, policy="fixed"
        )
    # evaluate_only: every episode is test data of the single fold.
    if not table.rows:
        raise SplitError(f"cohort {cohort.name!r} has no episodes to evaluate")
    g = _collapse(table, seed, balance=False)
    assignment = FoldAssignment(
        g.names,
        g.stratum,
        g.frames,
        np.ones(len(g.names), dtype=np.int64),
        np.zeros((1, len(g.names)), dtype=bool),
        g.row_group,
    )
    return _splits_from_assignment(table, assignment, n_folds=1, seed=seed, policy="evaluate_only")


def make_splits(
    root: str | os.PathLike[str],
    cohort: str | os.PathLike[str] | Cohort,
    *,
    n_folds: int | None = None,
    seed: int = 0,
    val_every: int | None = None,
    manifest: str | os.PathLike[str] | None = None,
) -> Splits:
    """Scan the cohort's leaves under ``root`` and make its splits.

    Args:
        root: The Open-H root (holds ``Surgical/``), or a synthetic set with the same layout.
        cohort: Name, cohort JSON file, or :class:`~openh_kin.cohorts.Cohort`.
        n_folds: Folds (``kfold`` cohorts; default the cohort's).
        seed: Seed of the group order.
        val_every: Overrides the cohort's validation spacing.
        manifest: Episode (or retained-interval) manifest; overrides the cohort's.

    Raises:
        DatasetNotFoundError: a leaf is missing. SplitError: see :func:`make_splits_from_table`.
    """
    table = scan_cohort(root, cohort, manifest=manifest)
    return make_splits_from_table(table, n_folds=n_folds, seed=seed, val_every=val_every)


def _splits_from_obj(obj: Mapping[str, Any], path: Path | None) -> Splits:
    where = str(path) if path else "<splits>"
    try:
        episodes = {
            str(k): EpisodeAssignment(
                group=str(v["group"]),
                stratum=str(v["stratum"]),
                n_frames=int(v["n_frames"]),
                fold=None if v["fold"] is None else int(v["fold"]),
                val=tuple(int(x) for x in v.get("val", [])),
            )
            for k, v in obj["episodes"].items()
        }
        fit = obj.get("fit_on")
        return Splits(
            cohort=str(obj["cohort"]),
            n_folds=int(obj["n_folds"]),
            seed=int(obj["seed"]),
            policy=str(obj["policy"]),
            val_every=None if obj.get("val_every") is None else int(obj["val_every"]),
            episodes=episodes,
            fit_on=FitOn(str(fit["cohort"]), int(fit["fold"]), str(fit["split"])) if fit else None,
            cohort_definition=dict(obj["cohort_definition"]),
            inputs=dict(obj["inputs"]),
            checksum=str(obj.get("checksum", "")),
            path=path,
        )
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise FormatError(f"{where} is not a valid splits file: {exc!r}") from exc


def load_splits(path: str | os.PathLike[str], *, verify: bool = True) -> Splits:
    """Read a splits file.

    Args:
        path: The file written by :meth:`Splits.save` / ``openh-split make``.
        verify: Check the checksum and the assignment's coverage and leakage.

    Raises:
        DatasetNotFoundError: no such file.
        FormatError: not JSON, wrong schema or version, missing fields.
        SplitError: the checksum does not match (the file was edited or damaged; expected and
            found checksums are quoted), or the assignment leaks.
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"splits file {p} does not exist; make it with openh-split make")
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(f"splits file {p} is not valid JSON: {exc}") from exc
    if not isinstance(obj, dict) or obj.get("schema") != SPLITS_SCHEMA:
        found = obj.get("schema") if isinstance(obj, dict) else type(obj).__name__
        raise FormatError(f"{p}: schema is {found!r}, expected {SPLITS_SCHEMA!r}")
    ver = obj.get("schema_version")
    if not isinstance(ver, int) or ver > SPLITS_SCHEMA_VERSION:
        raise FormatError(
            f"{p}: schema_version {ver!r} is not supported (this openh-kin reads up to "
            f"{SPLITS_SCHEMA_VERSION}); upgrade openh-kin"
        )
    if verify:
        stored = obj.get("checksum")
        actual = _checksum(obj)
        if stored != actual:
            raise SplitError(
                f"splits file {p} fails its checksum: the file says {stored!r}, its content "
                f"hashes to {actual!r}; it was edited or damaged — remake it with openh-split make"
            )
    splits = _splits_from_obj(obj, p)
    if verify:
        splits.validate()
    return splits


@dataclass(frozen=True)
class CheckReport:
    """What :func:`check_splits` verified, as lines for the CLI."""

    lines: tuple[str, ...]
    reproduces: bool


def check_splits(
    splits: Splits | str | os.PathLike[str], root: str | os.PathLike[str]
) -> CheckReport:
    """Verify a splits file against the leaves under ``root``.

    Checks, in order: the checksum and the assignment (coverage, no leakage; see
    :meth:`Splits.validate`); that every leaf still holds the same episodes with the same
    frame counts (per-leaf hashes); that no episode of the file is missing on disk and, when no
    manifest narrowed the cohort, that no usable episode on disk is missing from the file; and
    whether this openh-kin regenerates the same assignment from the recorded seed.

    Raises:
        SplitError: any check but the last fails; the message names the leaf, the episodes and
            the counts.
    """
    s = splits if isinstance(splits, Splits) else load_splits(splits)
    if isinstance(splits, Splits):
        s.validate()
    where = f"{s.path}: " if s.path else ""
    cohort = Cohort.from_dict(s.cohort_definition, source=str(s.path or "<splits>"))
    lines = [
        f"checksum ok ({s.checksum or 'not saved'})",
        f"assignment ok: {len(s)} episodes, {len({a.group for a in s.episodes.values()})} "
        f"groups, {s.n_folds} fold(s), no group in two partitions",
    ]
    base = Path(root).expanduser()
    stored_leaves: Mapping[str, Any] = s.inputs.get("leaves", {})
    manifest_info = s.inputs.get("manifest")
    invs: list[LeafInventory] = []
    found_leaves: set[str] = set()
    for leaf, info in stored_leaves.items():
        path = base / leaf
        if not (path / "meta" / "info.json").is_file():
            raise SplitError(
                f"{where}leaf {leaf} is missing under {base}; the splits hold "
                f"{info.get('episodes')} of its episodes"
            )
        reader = open_leaf(path, root=base, cohort=s.cohort)
        camera = _camera_of(cohort, leaf)
        inv = LeafInventory.from_reader(reader, stratum=str(info.get("stratum")), camera_key=camera)
        invs.append(inv)
        found_leaves.add(inv.leaf)
        if inv.digest() != info.get("hash"):
            then = {i for a, b in info.get("indices", []) for i in range(a, b + 1)}
            now = set(inv.lengths)
            added, removed = sorted(now - then), sorted(then - now)
            raise SplitError(
                f"{where}leaf {leaf} changed since the splits were made: "
                f"{info.get('episodes')} usable episodes then, {len(now)} now"
                + (f"; new on disk: {added[:5]}" if added else "")
                + (f"; gone from disk: {removed[:5]}" if removed else "")
                + ("" if added or removed else "; same indices, different frame counts")
                + "; remake the splits (openh-split make --force)"
            )
    # Leaves matching the cohort now but not recorded (a new leaf under a wildcard).
    if cohort.leaves:
        try:
            now_leaves = {sp.path for sp, _ in resolve_leaves(base, cohort)}
        except DatasetNotFoundError:
            now_leaves = set(stored_leaves)
        new = sorted(now_leaves - set(stored_leaves))
        if new:
            raise SplitError(
                f"{where}leaves {new} now belong to cohort {s.cohort!r} but are not in the "
                "splits; remake the splits (openh-split make --force)"
            )
    on_disk = {f"{inv.leaf}/episode_{i:06d}" for inv in invs for i in inv.lengths}
    missing = sorted(k for k in s.episodes if k not in on_disk)
    if missing:
        raise SplitError(
            f"{where}{len(missing)} episodes of the splits are missing on disk under {base}: "
            f"{missing[:5]}" + (" ..." if len(missing) > 5 else "")
        )
    if manifest_info is None:
        extra = sorted(on_disk - set(s.episodes))
        if extra:
            raise SplitError(
                f"{where}{len(extra)} episodes on disk are missing from the splits: {extra[:5]}"
                + (" ..." if len(extra) > 5 else "")
                + "; remake the splits (openh-split make --force)"
            )
    lines.append(
        f"leaves ok: {len(invs)} leaves hold the same {sum(len(i.lengths) for i in invs)} "
        f"usable episodes as when the splits were made"
        + (f" (narrowed by manifest {manifest_info.get('path')})" if manifest_info else "")
    )
    reproduces = _reproduces(s, cohort, invs)
    lines.append(
        "regenerates identically with this openh-kin"
        if reproduces
        else "note: this openh-kin assigns differently from the recorded seed (the file stays "
        "authoritative)"
    )
    return CheckReport(tuple(lines), reproduces)


def _camera_of(cohort: Cohort, leaf: str) -> str | None:
    """Camera key of ``leaf``: its spec's (exact path, or a wildcard spec it expands from)."""
    parts = leaf.split("/")
    for spec in cohort.leaves:
        pat = spec.path.split("/")
        if spec.path == leaf or (
            spec.is_pattern
            and len(parts) >= len(pat)
            and all(fnmatch.fnmatchcase(a, b) for a, b in zip(parts, pat, strict=False))
        ):
            return spec.camera_key
    return cohort.camera_key


def _reproduces(s: Splits, cohort: Cohort, invs: Sequence[LeafInventory]) -> bool:
    """Whether re-running the assignment on the file's own episode table gives the file."""
    from openh_kin.cohorts import EpisodeRow, parse_episode_key

    rows = []
    for key, a in s.episodes.items():
        leaf, idx = parse_episode_key(key)
        rows.append(EpisodeRow(key, leaf, idx, a.n_frames, a.stratum, 0, a.group))
    table = CohortTable(cohort, tuple(rows), tuple(invs), None, {})
    try:
        again = make_splits_from_table(
            table,
            n_folds=s.n_folds if s.policy == "kfold" else None,
            seed=s.seed,
            val_every=s.val_every,
        )
    except SplitError:
        return False
    return dict(again.episodes) == dict(s.episodes)
