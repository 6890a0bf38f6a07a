"""Making splits: a cohort's episode table through its policy into a :class:`Splits`.

:func:`make_splits` reads the leaves (every episode, through the inventory) and
:func:`make_splits_from_table` assigns the folds with the splitters of
:mod:`openh_kin.splitters`. Import these from :mod:`openh_kin.splits`.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from openh_kin._splits_file import EpisodeAssignment, Splits
from openh_kin.cohorts import Cohort
from openh_kin.inventory import (
    CohortTable,
    Progress,
    scan_cohort,
)
from openh_kin.splitters import (
    FoldAssignment,
    PolicyAssignment,
    assign_policy,
    check_validation,
)

__all__ = ["apply_policy", "make_splits", "make_splits_from_table", "splits_from_assignment"]


def splits_from_assignment(
    table: CohortTable,
    assignment: FoldAssignment,
    *,
    n_folds: int,
    seed: int,
    policy: str,
    allow_empty_val: bool = False,
) -> Splits:
    """The :class:`Splits` of ``table`` under a policy's fold ``assignment``."""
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
        allow_empty_val=allow_empty_val,
    )


def _inputs(table: CohortTable) -> dict[str, Any]:
    """The ``inputs`` record of splits made from ``table`` (hashes and counts)."""
    return {
        "episode_table": table.digest(),
        "episodes": len(table.rows),
        "frames": table.n_frames,
        "cohort_definition": table.cohort.definition_hash(),
        "manifest": table.manifest.to_dict() if table.manifest is not None else None,
        "leaves": {inv.leaf: inv.to_dict() for inv in table.inventories},
        "excluded": dict(table.excluded),
    }


def apply_policy(
    table: CohortTable, *, n_folds: int | None, seed: int, val_every: int | None
) -> tuple[CohortTable, PolicyAssignment]:
    """The cohort's policy applied to ``table`` (the table carries a ``val_every`` override)."""
    p = assign_policy(table.cohort, table, n_folds=n_folds, seed=seed, val_every=val_every)
    if p.cohort is not table.cohort:
        table = CohortTable(p.cohort, table.rows, table.inventories, table.manifest, table.excluded)
    return table, p


def make_splits_from_table(
    table: CohortTable,
    *,
    n_folds: int | None = None,
    seed: int = 0,
    val_every: int | None = None,
    allow_empty_val: bool = False,
) -> Splits:
    """Make the cohort's splits from its episode table (no disk access).

    Args:
        table: From :func:`~openh_kin.inventory.scan_cohort` or
            :func:`~openh_kin.inventory.build_cohort_table`.
        n_folds: Folds for a ``kfold`` cohort (default: the cohort's, 3); must be ``None``
            for other policies.
        seed: Seed of the group order.
        val_every: Overrides the cohort's validation spacing (``kfold``).
        allow_empty_val: Make k-fold splits even when a fold's validation set is empty
            (too few groups), with an :class:`EmptyValidationWarning`; else that is an error.

    Raises:
        SplitArgumentError: ``n_folds`` for a cohort that is not k-fold; bad ``val_every``.
        SplitError: an empty validation set (the message gives the counts), and see
            :class:`GroupKFoldBalanced` and :class:`FixedGroupPartition`.
    """
    table, p = apply_policy(table, n_folds=n_folds, seed=seed, val_every=val_every)
    if p.policy == "kfold":
        check_validation(p, n_rows=len(table.rows), allow_empty_val=allow_empty_val)
    return splits_from_assignment(
        table,
        p.assignment,
        n_folds=p.n_folds,
        seed=seed,
        policy=p.policy,
        allow_empty_val=bool(allow_empty_val),
    )


def make_splits(
    root: str | os.PathLike[str],
    cohort: str | os.PathLike[str] | Cohort,
    *,
    n_folds: int | None = None,
    seed: int = 0,
    val_every: int | None = None,
    manifest: str | os.PathLike[str] | None = None,
    allow_empty_val: bool = False,
    progress: Progress | None = None,
) -> Splits:
    """Read the cohort's leaves under ``root`` and make its splits.

    Every episode is read (:func:`~openh_kin.inventory.scan_cohort`): the splits hold exactly
    the episodes the reader accepts, with the rows it returns as their frame counts.

    Args:
        root: The Open-H root (holds ``Surgical/``), or a synthetic set with the same layout.
        cohort: Name, cohort JSON file, or :class:`~openh_kin.cohorts.Cohort`.
        n_folds: Folds (``kfold`` cohorts; default the cohort's).
        seed: Seed of the group order.
        val_every: Overrides the cohort's validation spacing.
        manifest: Episode (or retained-interval) manifest; overrides the cohort's.
        allow_empty_val: See :func:`make_splits_from_table`.
        progress: Wraps each leaf's episodes while they are read (a progress bar).

    Raises:
        DatasetNotFoundError: a leaf is missing. SplitError: see :func:`make_splits_from_table`.
    """
    table = scan_cohort(root, cohort, manifest=manifest, progress=progress)
    return make_splits_from_table(
        table, n_folds=n_folds, seed=seed, val_every=val_every, allow_empty_val=allow_empty_val
    )
