"""The episodes of a cohort on disk: what the reader accepts, with the rows it uses.

This is the only part of cohorts and splits that reads leaves (through
:class:`openh_kin.io.lerobot.LeafReader`, imported when a leaf is opened). One function,
:meth:`LeafInventory.from_reader`, takes a leaf's inventory; ``openh-split make`` builds the
episode table from it and ``openh-split check`` takes it again to compare, so both see the
same episodes:

* every episode is **read** with ``LeafReader.read_episode`` (all rows, arm columns included);
  an episode the reader rejects (missing or truncated data file, zero rows, rows of another
  ``episode_index``, v3.0 rows outside the file, unconvertible columns) is excluded with the
  reason, and so is an episode without the cohort's camera video
  (``missing_video:<camera_key>``);
* an episode's frame count is the number of rows the reader returns, never the declared
  ``length``; its ``frame_index`` values are kept as runs, so a retained-interval manifest
  (frame indices) counts the rows it retains even when ``frame_index`` jumps over a gap;
* a leaf whose arm columns cannot be located (no robot states, as the Sanoscience depth
  renderings; or names that need an arm map) is checked by its rows only: the data file must
  be readable and its rows present and of the right ``episode_index``.

Reading every episode is disk-bound: about the time of one pass over the state columns.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.cohorts import Cohort, LeafSpec, resolve_cohort
from openh_kin.episode import episode_key, find_runs
from openh_kin.errors import DatasetNotFoundError, FormatError, OpenHError, SplitError
from openh_kin.files import hash_bytes
from openh_kin.manifests import EpisodeManifest, load_manifest, parse_episode_key

if TYPE_CHECKING:
    from openh_kin.io.lerobot import LeafReader

__all__ = [
    "CohortTable",
    "EpisodeRow",
    "LeafInventory",
    "Progress",
    "build_cohort_table",
    "episode_table",
    "iter_cohort_leaves",
    "open_leaf",
    "resolve_leaves",
    "retained_rows",
    "root_hint",
    "scan_cohort",
]

Progress = Callable[[Sequence[Any], str], Iterable[Any]]
"""Wraps the episodes of one leaf while they are read: ``progress(items, leaf)`` returns an
iterable over ``items`` (e.g. a tqdm bar described by ``leaf``)."""

FrameRuns = tuple[tuple[int, int], ...]
"""Half-open ``(first, stop)`` runs of consecutive ``frame_index`` values of an episode."""

UNREADABLE = "unreadable"
_REASONS = (
    ("data file missing", "data file missing"),
    ("lie outside the file", "rows outside the file"),
    ("episode_index values", "rows of another episode_index"),
    ("no rows", "no rows"),
    ("cannot open parquet", "parquet cannot be opened"),
    ("cannot read parquet", "parquet cannot be read"),
    ("required columns", "columns absent"),
)


def _reason(message: str) -> str:
    """``"unreadable: <kind>"`` for a reader's rejection message (``"unreadable"`` if unknown)."""
    for phrase, kind in _REASONS:
        if phrase in message:
            return f"{UNREADABLE}: {kind}"
    return UNREADABLE


def _frame_runs(frame_index: NDArray[Any]) -> FrameRuns:
    """Runs of consecutive frame indices ``(T,)`` as ``((first, stop), ...)``."""
    fi = np.asarray(frame_index, dtype=np.int64).reshape(-1)
    pos = find_runs(fi - np.arange(fi.shape[0], dtype=np.int64))
    return tuple((int(fi[a]), int(fi[b - 1]) + 1) for a, b in pos.tolist())


def retained_rows(intervals: Sequence[tuple[int, int]], runs: FrameRuns) -> int:
    """Rows whose ``frame_index`` lies in the half-open ``intervals``, from the frame runs."""
    total = 0
    for a, b in intervals:
        for f0, f1 in runs:
            total += max(0, min(b, f1) - max(a, f0))
    return total


# --------------------------------------------------------------------------- inventories


@dataclass(frozen=True)
class LeafInventory:
    """The episodes of one leaf on disk, as the reader sees them.

    Attributes:
        leaf: Leaf path relative to the Open-H root (POSIX).
        stratum: The cohort stratum of this leaf.
        lengths: Usable episodes: ``episode_index -> n_frames`` (rows the reader returns).
        excluded: Episodes on disk that cannot be used: ``episode_index -> reason``
            (``unreadable: <kind>`` for a reader rejection, ``missing_video:<camera_key>``).
        frame_runs: ``episode_index -> ((first, stop), ...)``: runs of consecutive
            ``frame_index`` values of each usable episode; an episode left out has frame
            indices ``0..n_frames-1``.
        details: ``episode_index -> the reader's full message`` for rejected episodes.
        checked: How the episodes were checked: ``"episodes"`` (read with ``read_episode``),
            ``"rows"`` (arm columns not located: rows only) or ``"given"`` (built in memory).
    """

    leaf: str
    stratum: str
    lengths: Mapping[int, int]
    excluded: Mapping[int, str] = field(default_factory=dict)
    frame_runs: Mapping[int, FrameRuns] = field(default_factory=dict)
    details: Mapping[int, str] = field(default_factory=dict)
    checked: str = "given"

    def source_order(self) -> dict[int, int]:
        """``episode_index -> rank`` among all episodes of the leaf (usable or excluded)."""
        return {idx: pos for pos, idx in enumerate(sorted({*self.lengths, *self.excluded}))}

    def runs_of(self, episode_index: int) -> FrameRuns:
        """The frame-index runs of a usable episode (``((0, n_frames),)`` when not recorded)."""
        runs = self.frame_runs.get(episode_index)
        return runs if runs is not None else ((0, int(self.lengths[episode_index])),)

    def digest(self) -> str:
        """``sha256:`` over the usable ``(index, n_frames)`` and excluded ``(index, reason)``.

        Reader rejections enter as ``unreadable`` whatever their kind, so the digest does not
        change with the wording of the reader's messages.
        """
        lines = [f"{i}\t{n}" for i, n in sorted(self.lengths.items())]
        lines += [
            f"{i}\tx\t{UNREADABLE if r.startswith(UNREADABLE) else r}"
            for i, r in sorted(self.excluded.items())
        ]
        return hash_bytes(("\n".join(lines) + "\n").encode("utf-8"))

    def to_dict(self) -> dict[str, Any]:
        """What a splits file records about the leaf (compact index runs)."""
        return {
            "stratum": self.stratum,
            "episodes": len(self.lengths),
            "excluded": len(self.excluded),
            "indices": _index_runs(sorted(self.lengths)),
            "hash": self.digest(),
            "checked": self.checked,
        }

    def explain(self, episode_index: int) -> str:
        """Why an excluded episode is excluded: the reason and the reader's message."""
        reason = self.excluded.get(episode_index, "usable")
        detail = self.details.get(episode_index)
        return f"{reason} ({detail})" if detail else reason

    def changes_since(
        self, indices: set[int], *, excluded: int, frames: Mapping[int, int] | None = None
    ) -> list[str]:
        """How this inventory differs from a recorded one, as message parts.

        Args:
            indices: The usable episode indices recorded then.
            excluded: How many episodes were excluded then.
            frames: The frame counts recorded then, where known (``episode_index -> n``).
        """
        now = set(self.lengths)
        added, removed = sorted(now - indices), sorted(indices - now)
        parts = []
        if added:
            parts.append(f"new on disk: {added[:5]}")
        if removed:
            gone = f"gone from disk: {removed[:5]}"
            why = [f"{i}: {self.explain(i)}" for i in removed[:3] if i in self.excluded]
            if why:
                gone += f" (excluded now: {'; '.join(why)})"
            parts.append(gone)
        if parts:
            return parts
        moved = [
            f"episode {i}: {n} then, {self.lengths[i]} now"
            for i, n in sorted((frames or {}).items())
            if i in self.lengths and self.lengths[i] != n
        ]
        if moved or len(self.excluded) == excluded:
            return [
                "same indices, different frame counts"
                + (f" ({'; '.join(moved[:3])})" if moved else "")
            ]
        return [
            f"same usable episodes; excluded episodes changed ({excluded} then, "
            f"{len(self.excluded)} now)"
        ]

    @classmethod
    def from_reader(
        cls,
        reader: LeafReader,
        *,
        stratum: str,
        camera_key: str | None,
        leaf: str | None = None,
        progress: Progress | None = None,
    ) -> LeafInventory:
        """Inventory of an open ``LeafReader``: every episode is read (see the module docstring).

        Args:
            reader: The open leaf.
            stratum: The cohort stratum of the leaf.
            camera_key: The camera the cohort needs (``None``: no video needed).
            leaf: The leaf's path relative to the Open-H root (default ``reader.leaf``).
            progress: Wraps the episodes while they are read.
        """
        name = leaf if leaf is not None else reader.leaf
        excluded: dict[int, str] = {}
        details: dict[int, str] = {}
        for i, msg in reader.rejected.items():
            excluded[int(i)] = _reason(str(msg))
            details[int(i)] = str(msg)
        try:
            reader.arm_map  # noqa: B018 - raises when the arms cannot be located
            rows_only = False
        except FormatError:
            rows_only = True
        lengths: dict[int, int] = {}
        runs: dict[int, FrameRuns] = {}
        metas: Iterable[Any] = reader.episodes
        if progress is not None:
            metas = progress(reader.episodes, name)
        for meta in metas:
            idx = int(meta.episode_index)
            if idx in excluded:
                continue
            if camera_key is not None and camera_key not in meta.videos:
                excluded[idx] = f"missing_video:{camera_key}"
                continue
            try:
                fi = _rows_only(reader, idx) if rows_only else reader.read_episode(idx).frame_index
            except (FormatError, DatasetNotFoundError) as exc:
                excluded[idx] = _reason(str(exc))
                details[idx] = str(exc)
                continue
            lengths[idx] = int(fi.shape[0])
            runs[idx] = _frame_runs(fi)
        return cls(
            leaf=name,
            stratum=stratum,
            lengths=lengths,
            excluded=dict(sorted(excluded.items())),
            frame_runs=runs,
            details=details,
            checked="rows" if rows_only else "episodes",
        )


def _rows_only(reader: LeafReader, idx: int) -> NDArray[np.int64]:
    """Frame indices ``(T,)`` of an episode of a leaf whose arms are not located.

    Raises:
        FormatError: the rows cannot be read, there are none, or they hold another episode.
    """
    where = reader.episode_key(idx)
    declared = [c for c in ("episode_index", "frame_index") if c in reader.info.features]
    try:
        cols = reader.read_columns(idx, declared or ["timestamp"])
    except DatasetNotFoundError as exc:
        raise FormatError(f"{where}: required columns absent: {exc}") from exc
    n = len(next(iter(cols.values())))
    if n == 0:
        raise FormatError(f"{where}: no rows")
    ep = cols.get("episode_index")
    if ep is not None:
        ep = np.asarray(ep).reshape(n, -1)[:, 0]
        if np.any(ep != idx):
            raise FormatError(
                f"{where}: rows hold episode_index values "
                f"{np.unique(ep[ep != idx])[:5].tolist()}, not {idx}"
            )
    fi = cols.get("frame_index")
    if fi is None:
        return np.arange(n, dtype=np.int64)
    return np.asarray(fi).reshape(n, -1)[:, 0].astype(np.int64)


def _index_runs(indices: Sequence[int]) -> list[list[int]]:
    """Sorted integers as inclusive runs ``[[first, last], ...]`` (via ``find_runs``)."""
    idx = np.asarray(indices, dtype=np.int64)
    pos = find_runs(idx - np.arange(idx.shape[0], dtype=np.int64))
    return [[int(idx[a]), int(idx[b - 1])] for a, b in pos.tolist()]


# --------------------------------------------------------------------------- episode tables


@dataclass(frozen=True)
class EpisodeRow:
    """One episode of a cohort's episode table.

    Attributes:
        key: ``f"{leaf}/episode_{episode_index:06d}"``.
        leaf: Leaf path relative to the Open-H root.
        episode_index: The LeRobot episode index.
        n_frames: Rows used (rows inside the retained intervals under an interval manifest).
        stratum: Setting or task of the leaf.
        source_order: Rank of the episode among all episodes of its leaf on disk.
        group: The group the episode moves with (see :mod:`openh_kin.cohorts`).
    """

    key: str
    leaf: str
    episode_index: int
    n_frames: int
    stratum: str
    source_order: int
    group: str


@dataclass(frozen=True)
class CohortTable:
    """A cohort's episode table and what it was built from.

    Attributes:
        cohort: The definition (with the manifest actually used).
        rows: Episodes sorted by key.
        inventories: The leaves read, in sorted leaf order.
        manifest: The manifest that narrowed the episodes, if any.
        excluded: Episodes on disk left out, counted by reason (``not_in_manifest``,
            ``missing_video:<key>``, ``unreadable: <kind>``).
    """

    cohort: Cohort
    rows: tuple[EpisodeRow, ...]
    inventories: tuple[LeafInventory, ...]
    manifest: EpisodeManifest | None
    excluded: Mapping[str, int]

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def n_frames(self) -> int:
        """Frames over all rows."""
        return sum(r.n_frames for r in self.rows)

    @property
    def n_groups(self) -> int:
        """Distinct groups over all rows."""
        return len({r.group for r in self.rows})

    def digest(self) -> str:
        """``sha256:`` over ``key<TAB>n_frames`` lines of the rows (the input hash of a split)."""
        text = "".join(f"{r.key}\t{r.n_frames}\n" for r in self.rows)
        return hash_bytes(text.encode("utf-8"))


def _retained(manifest: EpisodeManifest, key: str, inv: LeafInventory, idx: int) -> int:
    """Rows of ``key`` inside its retained intervals (checked against the episode's frames)."""
    assert manifest.intervals is not None
    intervals = manifest.intervals[key]
    runs = inv.runs_of(idx)
    n = int(inv.lengths[idx])
    end = max(stop for _, stop in runs)
    last = intervals[-1][1]
    if last > end:
        tail = "" if end == n else f" (frame indices up to {end - 1})"
        raise SplitError(
            f"episode manifest {manifest.path}: retained interval of {key} ends at frame "
            f"{last} but the episode has {n} frames{tail}"
        )
    kept = retained_rows(intervals, runs)
    if kept == 0:
        raise SplitError(
            f"episode manifest {manifest.path}: the retained intervals of {key} "
            f"{[list(r) for r in intervals]} hold no recorded frame (frame index runs "
            f"{[list(r) for r in runs]}); fix the manifest"
        )
    return kept


def build_cohort_table(
    cohort: Cohort,
    inventories: Iterable[LeafInventory],
    *,
    manifest: EpisodeManifest | None = None,
) -> CohortTable:
    """Build the episode table of ``cohort`` from leaf inventories (no disk access).

    Args:
        cohort: The cohort definition.
        inventories: One per leaf; ``stratum`` is taken from each inventory.
        manifest: Narrows the episodes (``None``: every usable episode). Under retained
            intervals an episode's ``n_frames`` is the rows whose ``frame_index`` they hold.

    Returns:
        The table, rows sorted by key.

    Raises:
        SplitError: the manifest lists episodes that are not usable episodes of the leaves
            (quoted, with the reason when the episode is excluded), an interval runs past its
            episode's end or holds no recorded frame, or a declared stratum has no episode
            left.
    """
    invs = tuple(sorted(inventories, key=lambda inv: inv.leaf))
    leaves = {inv.leaf: inv for inv in invs}
    if len(leaves) != len(invs):
        raise SplitError(f"cohort {cohort.name!r}: a leaf is listed twice")
    excluded: Counter[str] = Counter()
    rows: list[EpisodeRow] = []
    wanted: set[str] | None = set(manifest.keys) if manifest is not None else None
    for inv in invs:
        order = inv.source_order()
        for reason in inv.excluded.values():
            excluded[reason] += 1
        for idx, n in sorted(inv.lengths.items()):
            key = episode_key(inv.leaf, idx)
            if wanted is not None:
                if key not in wanted:
                    excluded["not_in_manifest"] += 1
                    continue
                wanted.discard(key)
                if manifest is not None and manifest.intervals is not None:
                    n = _retained(manifest, key, inv, idx)
            src = order[idx]
            rows.append(
                EpisodeRow(
                    key=key,
                    leaf=inv.leaf,
                    episode_index=idx,
                    n_frames=int(n),
                    stratum=inv.stratum,
                    source_order=src,
                    group=cohort.group_of(inv.leaf, key, src),
                )
            )
    if wanted and manifest is not None:
        missing = sorted(wanted)
        why = []
        for key in missing[:5]:
            leaf, idx = parse_episode_key(key)
            owner = leaves.get(leaf)
            if owner is None:
                why.append(f"{key} (leaf not in cohort {cohort.name!r})")
            elif idx in owner.excluded:
                why.append(f"{key} ({owner.explain(idx)})")
            else:
                why.append(f"{key} (no such episode on disk)")
        raise SplitError(
            f"episode manifest {manifest.path} lists {len(missing)} episodes that cohort "
            f"{cohort.name!r} cannot use: {'; '.join(why)}"
            + (" ..." if len(missing) > 5 else "")
            + "; fix the manifest or the leaves (keys are relative to the Open-H root)"
        )
    present = Counter(r.stratum for r in rows)
    declared = list(dict.fromkeys(inv.stratum for inv in invs))
    empty = [s for s in declared if present[s] == 0]
    if empty:
        which = [inv.leaf for inv in invs if inv.stratum in empty]
        raise SplitError(
            f"cohort {cohort.name!r}: stratum {empty[0]!r} has no episodes "
            f"(leaves {which}; excluded on disk: {dict(excluded) or 'none'}); "
            "fix the manifest, or register a cohort without that stratum"
        )
    rows.sort(key=lambda r: r.key)
    return CohortTable(
        cohort=cohort.with_manifest(manifest.path) if manifest is not None else cohort,
        rows=tuple(rows),
        inventories=invs,
        manifest=manifest,
        excluded=dict(sorted(excluded.items())),
    )


# --------------------------------------------------------------------------- leaves on disk


def _is_leaf(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def resolve_leaves(
    root: str | os.PathLike[str], cohort: Cohort, manifest: EpisodeManifest | None = None
) -> list[tuple[LeafSpec, Path]]:
    """The cohort's leaves on disk: ``(spec with concrete path, absolute folder)``, sorted.

    Wildcard specs expand to every leaf matching under ``root``. A cohort without leaves
    (``jhu_extra``) takes its leaves from the manifest keys, with ``default_stratum``.

    Raises:
        DatasetNotFoundError: ``root`` or a leaf does not exist (the message suggests the
            root one level up when ``root`` looks like the ``Surgical/`` folder itself).
        SplitError: a cohort without leaves is given no manifest.
    """
    base = Path(root).expanduser()
    if not base.is_dir():
        raise DatasetNotFoundError(f"Open-H root {base} does not exist")
    specs = list(cohort.leaves)
    if not specs:
        if manifest is None:
            expected = cohort.paper.get("episodes")
            raise SplitError(
                f"cohort {cohort.name!r} lists no leaves"
                + (f": its {expected} episodes" if expected else ": its episodes")
                + " are not identified in the release; pass an episode manifest with their "
                "keys (--manifest FILE), or register a cohort that lists their leaves"
            )
        stratum = cohort.default_stratum or cohort.name
        leaf_paths = sorted({parse_episode_key(k)[0] for k in manifest.keys})
        specs = [LeafSpec(p, stratum, cohort.camera_key) for p in leaf_paths]
    out: list[tuple[LeafSpec, Path]] = []
    for spec in specs:
        if spec.is_pattern:
            found: list[Path] = []
            for match in sorted(base.glob(spec.path)):
                if not match.is_dir():
                    continue
                if _is_leaf(match):
                    found.append(match)
                else:
                    found.extend(sorted(i.parent.parent for i in match.rglob("meta/info.json")))
            if not found:
                raise DatasetNotFoundError(
                    f"cohort {cohort.name!r}: no leaf under {base} matches {spec.path!r}"
                    + root_hint(base, spec.path)
                )
            for p in found:
                rel = p.relative_to(base).as_posix()
                out.append((LeafSpec(rel, spec.stratum, spec.camera_key), p))
        else:
            p = base / spec.path
            if not _is_leaf(p):
                raise DatasetNotFoundError(
                    f"cohort {cohort.name!r}: leaf {spec.path} not found under {base} "
                    f"(no {p / 'meta' / 'info.json'})" + root_hint(base, spec.path)
                )
            out.append((spec, p))
    out.sort(key=lambda sp: sp[0].path)
    return out


def root_hint(base: Path, rel: str) -> str:
    """A hint for a leaf ``rel`` not found under ``base``: usually the root is one level off."""
    head, _, tail = rel.partition("/")
    if tail and base.name == head:
        return f"; {base} looks like the {head}/ folder itself: pass its parent {base.parent}"
    if tail and (base / tail).exists():
        return f"; found {base / tail}: leaf paths include {head}/, pass the folder above it"
    return "; --root must be the Open-H root (the folder that holds Surgical/)"


def open_leaf(path: Path, *, root: Path, cohort: str) -> LeafReader:
    """``openh_kin.io.lerobot.LeafReader(path, root=root, cohort=cohort)`` (imported lazily).

    Raises:
        DatasetNotFoundError, FormatError: as ``LeafReader``; a file error the reader lets
            through (``OSError``, a pyarrow error) becomes a :class:`FormatError` naming the
            leaf, so ``openh-split`` never shows a traceback for a damaged leaf.
    """
    import pyarrow as pa

    from openh_kin.io.lerobot import LeafReader

    try:
        return LeafReader(path, root=root, cohort=cohort)
    except OpenHError:
        raise
    except (OSError, pa.ArrowException) as exc:
        raise FormatError(
            f"leaf {path} cannot be opened: {exc}; repair the leaf or leave it out of the cohort"
        ) from exc


def iter_cohort_leaves(
    root: str | os.PathLike[str],
    cohort: str | Cohort,
    *,
    manifest: EpisodeManifest | None = None,
) -> Iterator[LeafReader]:
    """Open each leaf of ``cohort`` under ``root`` with ``LeafReader`` (sorted by path)."""
    c = resolve_cohort(cohort)
    base = Path(root).expanduser()
    for _, path in resolve_leaves(base, c, manifest):
        yield open_leaf(path, root=base, cohort=c.name)


def scan_cohort(
    root: str | os.PathLike[str],
    cohort: str | os.PathLike[str] | Cohort,
    *,
    manifest: str | os.PathLike[str] | None = None,
    progress: Progress | None = None,
) -> CohortTable:
    """Read the cohort's leaves under ``root`` and build its :class:`CohortTable`.

    Every episode is read (:meth:`LeafInventory.from_reader`), so the table holds exactly the
    episodes the reader accepts, with the rows it returns.

    Args:
        root: The Open-H root (or a synthetic leaf set written with the same layout).
        cohort: Name, path to a cohort JSON file, or a :class:`Cohort`.
        manifest: Overrides the cohort's ``episode_manifest``.
        progress: Wraps each leaf's episodes while they are read.

    Raises:
        DatasetNotFoundError, FormatError, SplitError: see :func:`resolve_leaves`,
            :func:`~openh_kin.manifests.load_manifest` and :func:`build_cohort_table`.
    """
    c = resolve_cohort(cohort)
    mpath = manifest if manifest is not None else c.episode_manifest
    man = load_manifest(mpath) if mpath is not None else None
    base = Path(root).expanduser()
    invs = []
    for spec, path in resolve_leaves(base, c, man):
        with open_leaf(path, root=base, cohort=c.name) as reader:
            invs.append(
                LeafInventory.from_reader(
                    reader,
                    stratum=spec.stratum,
                    camera_key=spec.camera_key,
                    leaf=spec.path,
                    progress=progress,
                )
            )
    return build_cohort_table(c, invs, manifest=man)


def episode_table(
    root: str | os.PathLike[str],
    cohort: str | os.PathLike[str] | Cohort,
    *,
    manifest: str | os.PathLike[str] | None = None,
) -> list[EpisodeRow]:
    """The cohort's episodes under ``root``, sorted by key (see :func:`scan_cohort`)."""
    return list(scan_cohort(root, cohort, manifest=manifest).rows)
