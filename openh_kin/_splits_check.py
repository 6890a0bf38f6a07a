"""Checking a splits file against the leaves on disk: :func:`check_splits`.

Each leaf's inventory is taken again by the function that made the file, so an episode that
became unreadable, a new leaf or a changed frame count is named; the assignment is re-run on
the file's own episode table to say whether this openh-kin regenerates it. Import these from
:mod:`openh_kin.splits`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from openh_kin._splits_file import InputsModel, LeafRecordModel, Splits, load_splits
from openh_kin._splits_make import apply_policy, splits_from_assignment
from openh_kin.cohorts import Cohort
from openh_kin.episode import episode_key
from openh_kin.errors import DatasetNotFoundError, SplitError
from openh_kin.files import validate_model
from openh_kin.inventory import (
    CohortTable,
    EpisodeRow,
    LeafInventory,
    Progress,
    open_leaf,
    resolve_leaves,
    root_hint,
)
from openh_kin.manifests import parse_episode_key

__all__ = ["CheckReport", "check_splits"]


@dataclass(frozen=True)
class CheckReport:
    """What :func:`check_splits` verified, as lines for the CLI."""

    lines: tuple[str, ...]
    reproduces: bool


def _leaf_changed(
    where: str, leaf: str, info: LeafRecordModel, inv: LeafInventory, s: Splits
) -> SplitError:
    """The error for a leaf whose inventory differs from the recorded one."""
    frames = None
    if s.inputs.get("manifest") is None:  # the splits hold every usable episode's frames
        frames = {
            i: s.episodes[episode_key(leaf, i)].n_frames
            for a, b in info.indices
            for i in range(a, b + 1)
            if episode_key(leaf, i) in s.episodes
        }
    then = {i for a, b in info.indices for i in range(a, b + 1)}
    parts = inv.changes_since(then, excluded=info.excluded, frames=frames)
    return SplitError(
        f"{where}leaf {leaf} changed since the splits were made: {info.episodes} usable "
        f"episodes then, {len(inv.lengths)} now; "
        + "; ".join(parts)
        + "; remake the splits (openh-split make --force)"
    )


def check_splits(
    splits: Splits | str | os.PathLike[str],
    root: str | os.PathLike[str],
    *,
    progress: Progress | None = None,
) -> CheckReport:
    """Verify a splits file against the leaves under ``root``.

    Checks, in order: the checksum and the assignment (coverage, no leakage; see
    :meth:`Splits.validate`); that every leaf still holds the same usable episodes with the
    same frame counts (its inventory is taken again, every episode read, by the function that
    made the file; per-leaf hashes); that no episode of the file is missing or unreadable on
    disk and, when no manifest narrowed the cohort, that no usable episode on disk is missing
    from the file; and whether this openh-kin regenerates the same assignment from the
    recorded seed.

    Args:
        splits: A :class:`Splits` or the path of its file.
        root: The Open-H root the splits were made from.
        progress: Wraps each leaf's episodes while they are read.

    Raises:
        DatasetNotFoundError: ``root`` does not exist.
        SplitError: any check but the last fails; the message names the leaf, the episodes
            and the counts (and, for a missing leaf, whether ``root`` is one level off).
    """
    s = splits if isinstance(splits, Splits) else load_splits(splits)
    if isinstance(splits, Splits):
        s.validate()
    where = f"{s.path}: " if s.path else ""
    source = str(s.path or "<splits>")
    cohort = Cohort.from_dict(s.cohort_definition, source=f"{source}: cohort_definition")
    inputs = validate_model(InputsModel, dict(s.inputs), where=f"{source}: inputs")
    lines = [
        f"checksum ok ({s.checksum or 'not saved'})",
        f"assignment ok: {len(s)} episodes, {len({a.group for a in s.episodes.values()})} "
        f"groups, {s.n_folds} fold(s), no group in two partitions",
    ]
    base = Path(root).expanduser()
    if not base.is_dir():
        raise DatasetNotFoundError(f"Open-H root {base} does not exist")
    if not inputs.leaves:
        raise SplitError(
            f"{where}the splits record no leaves, so they cannot be checked against {base}; "
            "make them with openh-split make"
        )
    invs: list[LeafInventory] = []
    for leaf, info in inputs.leaves.items():
        path = base / leaf
        if not (path / "meta" / "info.json").is_file():
            held = sum(1 for k in s.episodes if parse_episode_key(k)[0] == leaf)
            raise SplitError(
                f"{where}leaf {leaf} is missing under {base}; the splits hold {held} of its "
                f"episodes" + root_hint(base, leaf)
            )
        with open_leaf(path, root=base, cohort=s.cohort) as reader:
            inv = LeafInventory.from_reader(
                reader,
                stratum=info.stratum,
                camera_key=cohort.camera_of(leaf),
                leaf=leaf,
                progress=progress,
            )
        invs.append(inv)
        if inv.digest() != info.hash:
            raise _leaf_changed(where, leaf, info, inv, s)
    # Leaves matching the cohort now but not recorded (a new leaf under a wildcard).
    if cohort.leaves:
        try:
            now_leaves = {sp.path for sp, _ in resolve_leaves(base, cohort)}
        except DatasetNotFoundError:
            now_leaves = set(inputs.leaves)
        new = sorted(now_leaves - set(inputs.leaves))
        if new:
            raise SplitError(
                f"{where}leaves {new} now belong to cohort {s.cohort!r} but are not in the "
                "splits; remake the splits (openh-split make --force)"
            )
    on_disk = {episode_key(inv.leaf, i) for inv in invs for i in inv.lengths}
    missing = sorted(k for k in s.episodes if k not in on_disk)
    if missing:
        by_leaf = {inv.leaf: inv for inv in invs}
        why = []
        for key in missing[:3]:
            leaf, idx = parse_episode_key(key)
            inv_of = by_leaf.get(leaf)
            if inv_of is not None and idx in inv_of.excluded:
                why.append(f"{key}: {inv_of.explain(idx)}")
        raise SplitError(
            f"{where}{len(missing)} episodes of the splits are missing or unusable on disk "
            f"under {base}: {missing[:5]}"
            + (" ..." if len(missing) > 5 else "")
            + (f" ({'; '.join(why)})" if why else "")
        )
    if inputs.manifest is None:
        extra = sorted(on_disk - set(s.episodes))
        if extra:
            raise SplitError(
                f"{where}{len(extra)} episodes on disk are missing from the splits: {extra[:5]}"
                + (" ..." if len(extra) > 5 else "")
                + "; remake the splits (openh-split make --force)"
            )
    lines.append(
        f"leaves ok: {len(invs)} leaves hold the same {sum(len(i.lengths) for i in invs)} "
        f"usable episodes as when the splits were made (every episode read again)"
        + (f" (narrowed by manifest {inputs.manifest.path})" if inputs.manifest else "")
    )
    reproduces = _reproduces(s, cohort, invs)
    lines.append(
        "regenerates identically with this openh-kin"
        if reproduces
        else "note: this openh-kin assigns differently from the recorded seed (the file stays "
        "authoritative)"
    )
    return CheckReport(tuple(lines), reproduces)


def _reproduces(s: Splits, cohort: Cohort, invs: Sequence[LeafInventory]) -> bool:
    """Whether re-running the assignment on the file's own episode table gives the file."""
    rows = []
    for key, a in s.episodes.items():
        leaf, idx = parse_episode_key(key)
        rows.append(EpisodeRow(key, leaf, idx, a.n_frames, a.stratum, 0, a.group))
    table = CohortTable(cohort, tuple(rows), tuple(invs), None, {})
    try:
        table, p = apply_policy(
            table,
            n_folds=s.n_folds if s.policy == "kfold" else None,
            seed=s.seed,
            val_every=s.val_every,
        )
    except SplitError:
        return False
    again = splits_from_assignment(
        table, p.assignment, n_folds=p.n_folds, seed=s.seed, policy=p.policy
    )
    return dict(again.episodes) == dict(s.episodes)
