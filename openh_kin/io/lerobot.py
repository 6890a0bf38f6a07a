"""Read and write Open-H leaves (LeRobot v2.1 and v3.0) with pyarrow only.

A *leaf* is a folder with ``meta/info.json``. :class:`LeafReader` parses its metadata into a
validated :class:`LeafInfo`, lists its episodes (:class:`EpisodeMeta`) without reading data,
reads only the columns asked for, for one episode (v3.0: only that episode's row groups), and
builds :class:`~openh_kin.episode.Episode` objects in SI units with scalar-last ``xyzw``
quaternions and gap-aware intervals. :class:`LeafWriter` writes leaves that lerobot loads.
lerobot itself is never imported.

Conventions:

* Paths come from the ``data_path``/``video_path`` templates of ``info.json`` with
  ``episode_chunk = episode_index // chunks_size`` (the JHU SMARTS ``case-000`` folders work the
  same way).
* Arms are located by feature names (see :mod:`openh_kin.io._arm_map`); Hamlyn's
  ``left_arm_cartesian`` is PSM2 and ``right_arm_cartesian`` is PSM1.
* Every defect worked around is a :class:`~openh_kin.episode.Repair` (kinds listed in
  ``docs/formats.md``), on the episode (``Episode.repairs``) or on the leaf
  (``LeafReader.repairs``); ``strict=True`` raises :class:`~openh_kin.errors.RepairError`
  instead. Episodes that cannot be read are never dropped silently: iteration records them in
  ``LeafReader.rejected`` with the reason and :meth:`LeafReader.read_episode` raises it.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from openh_kin.episode import (
    ARMS,
    DEFAULT_GAP_FACTOR,
    ArmStates,
    Episode,
    Intervals,
    Repair,
    repair_timestamps,
)
from openh_kin.errors import DatasetNotFoundError, FormatError, RepairError

from ._arm_map import ArmMap, ArmSource, FieldRef, locate_arms
from ._columns import to_numpy
from ._leaf_meta import (
    DEFAULT_FEATURES,
    EpisodeMeta,
    FeatureSpec,
    LeafInfo,
    VideoRef,
    flatten_names,
    load_episode_table,
    load_tasks,
    parse_splits,
    read_info,
)
from ._leaf_writer import EncodedVideo, ImageStats, LeafWriter, VideoSpec

if TYPE_CHECKING:
    from openh_kin.io.video import VideoReader

__all__ = [
    "ArmMap",
    "ArmSource",
    "EncodedVideo",
    "EpisodeMeta",
    "FeatureSpec",
    "FieldRef",
    "ImageStats",
    "LeafInfo",
    "LeafReader",
    "LeafWriter",
    "VideoRef",
    "VideoSpec",
    "find_leaves",
    "flatten_names",
]

QUAT_NORM_TOL = 1e-3
"""A quaternion whose norm differs from 1 by more than this is renormalised (and counted)."""
QUAT_ZERO_EPS = 1e-6
"""A quaternion with a norm below this is unusable: its frame is marked invalid."""
TOOL_COLUMNS = {"psm1": "observation.meta.tool.psm1", "psm2": "observation.meta.tool.psm2"}
TASK_COLUMN = "instruction.text"
PREFERRED_CAMERAS = ("observation.images.endoscope.left", "observation.images.color")


def find_leaves(path: str | os.PathLike[str]) -> list[Path]:
    """Every folder under ``path`` (``path`` included) with ``meta/info.json``, sorted.

    A leaf's own sub-folders are not searched.

    Raises:
        DatasetNotFoundError: ``path`` does not exist.
    """
    root = Path(path).expanduser()
    if not root.exists():
        raise DatasetNotFoundError(f"{root} does not exist")
    if (root / "meta" / "info.json").is_file():
        return [root]
    out: list[Path] = []
    for dirpath, dirs, _files in os.walk(root):
        d = Path(dirpath)
        if (d / "meta" / "info.json").is_file():
            out.append(d)
            dirs[:] = []
            continue
        dirs[:] = sorted(x for x in dirs if not x.startswith("."))
    return sorted(out)


class _Rejected(FormatError):
    """An episode that cannot be read at all (recorded in ``LeafReader.rejected``)."""


class _ColumnsAbsent(_Rejected):
    """Columns asked for are not in the episode's data file."""


@dataclass
class _FileEntry:
    pf: pq.ParquetFile
    rg_starts: NDArray[np.int64]
    names: frozenset[str]

    @property
    def num_rows(self) -> int:
        return int(self.rg_starts[-1])


class _FileCache:
    """A small LRU of open parquet files and their row-group offsets (memory stays flat).

    Entries are dropped (not closed) in a forked child, so DataLoader workers open their own
    files; pickling a reader (spawned workers) carries no open file.
    """

    def __init__(self, maxsize: int = 8) -> None:
        self.maxsize = maxsize
        self._entries: OrderedDict[str, _FileEntry] = OrderedDict()
        self._pid = os.getpid()

    def __getstate__(self) -> dict[str, Any]:
        return {"maxsize": self.maxsize}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["maxsize"])  # type: ignore[misc]

    def get(self, path: Path) -> _FileEntry:
        if self._pid != os.getpid():
            self._entries = OrderedDict()
            self._pid = os.getpid()
        key = os.fspath(path)  # str keys: no hash state cached on the table's Path objects
        entry = self._entries.get(key)
        if entry is not None:
            self._entries.move_to_end(key)
            return entry
        pf = pq.ParquetFile(path, memory_map=True)
        md = pf.metadata
        sizes = [md.row_group(i).num_rows for i in range(md.num_row_groups)]
        starts = np.concatenate([[0], np.cumsum(sizes, dtype=np.int64)]).astype(np.int64)
        entry = _FileEntry(pf, starts, frozenset(pf.schema_arrow.names))
        self._entries[key] = entry
        while len(self._entries) > self.maxsize:
            _, old = self._entries.popitem(last=False)
            old.pf.close()
        return entry

    def clear(self) -> None:
        for e in self._entries.values():
            e.pf.close()
        self._entries.clear()


class LeafReader:
    """Read one leaf: metadata, episode table, columns and :class:`Episode` objects.

    Args:
        path: The leaf folder (with ``meta/info.json``).
        strict: Raise :class:`RepairError` instead of repairing (leaf-level repairs raise here,
            episode-level ones when the episode is read).
        gap_factor: A timestamp step above ``gap_factor / fps`` is a recording gap.
        arm_map: Explicit column mapping (:class:`ArmMap`, its JSON ``dict`` form, or a path
            to a JSON file) for leaves whose names say nothing.
        root: Open-H root; ``leaf`` is then the path relative to it.
        cohort: Cohort name stamped on every episode.
        quat_order: Stored quaternion order (``"xyzw"`` or ``"wxyz"``) to use where the names
            locate the quaternion but do not say its order.
        quat_norm_tol: Renormalise quaternions whose norm is off 1 by more than this.

    Raises:
        DatasetNotFoundError: ``path`` has no ``meta/info.json``.
        FormatError: invalid ``info.json`` or episode table, or an invalid ``arm_map``.
        RepairError: ``strict=True`` and the leaf needed a leaf-level repair.

    Attributes:
        info: Validated ``info.json``.
        leaf: Leaf name (relative to ``root``, posix), else the folder name.
        episodes: Episode table sorted by ``episode_index`` (may be non-contiguous), including
            episodes rejected so far.
        repairs: Leaf-level repairs (fps, splits, missing episode table, duplicates).
        notes: Leaf-level observations that change nothing returned (uncovered splits,
            non-contiguous indices, declared totals that disagree).
        split_ranges: Parsed ``splits``: ``{name: (start, stop)}`` end-exclusive (LeRobot's
            reading, the one used), clipped to ``max(total_episodes, largest index + 1)``.
        split_ranges_inclusive: The same strings read end-inclusive, ``"a:b"`` as
            ``(a, b + 1)`` (same clipping), for leaves whose writer meant ``a..b``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        strict: bool = False,
        gap_factor: float = DEFAULT_GAP_FACTOR,
        arm_map: ArmMap | Mapping[str, Any] | str | os.PathLike[str] | None = None,
        root: str | os.PathLike[str] | None = None,
        cohort: str | None = None,
        quat_order: str | None = None,
        quat_norm_tol: float = QUAT_NORM_TOL,
    ) -> None:
        if gap_factor <= 1.0:
            raise ValueError(f"gap_factor={gap_factor} must be > 1 (a factor of 1/fps)")
        self.path = Path(path).expanduser()
        self.strict = strict
        self.gap_factor = float(gap_factor)
        self.cohort = cohort
        self.quat_norm_tol = float(quat_norm_tol)
        self.leaf = self._leaf_name(root)
        info, repairs, notes = read_info(self.path)
        self.info: LeafInfo = info
        table = load_episode_table(info)
        self.episodes: tuple[EpisodeMeta, ...] = tuple(table.episodes)
        self.episode_table_source = table.source
        self._pos = {m.episode_index: i for i, m in enumerate(self.episodes)}
        self._rejected: dict[int, str] = dict(table.rejected)
        indices = [m.episode_index for m in self.episodes]
        (self.split_ranges, self.split_ranges_inclusive, split_repairs, split_notes) = parse_splits(
            info, indices
        )
        self.repairs: tuple[Repair, ...] = (*repairs, *table.repairs, *split_repairs)
        extra: list[str] = []
        if indices and indices != list(range(indices[0], indices[0] + len(indices))):
            missing = sorted(set(range(indices[0], indices[-1] + 1)) - set(indices))
            extra.append(
                f"episode indices are not contiguous: {len(missing)} missing between "
                f"{indices[0]} and {indices[-1]} (first {missing[:5]})"
            )
        if info.total_episodes != len(indices):
            extra.append(
                f"info.json declares {info.total_episodes} episodes, the episode table "
                f"({table.source}) lists {len(indices)}"
            )
        self.notes: tuple[str, ...] = (*notes, *table.notes, *split_notes, *extra)
        if strict and self.repairs:
            r = self.repairs[0]
            raise RepairError(
                f"{self.path}: {r.kind}: {r.detail} (strict=True turns repairs into errors; "
                "without it the reader repairs this and records it)"
            )
        self._tasks = load_tasks(info)
        self.modality = self._read_modality()
        self._arm_map: ArmMap | None = None
        self._arm_map_error: FormatError | None = None
        if arm_map is not None:
            self._arm_map = _coerce_arm_map(arm_map)
            self._arm_map.check(info.features, self.leaf)
        else:
            try:
                self._arm_map = locate_arms(
                    info.features, self.modality, leaf=self.leaf, quat_order=quat_order
                )
            except FormatError as exc:
                self._arm_map_error = exc
        self._arm_map_dict: Mapping[str, Any] = self._arm_map.to_dict() if self._arm_map else {}
        self._files = _FileCache()
        for m in self.episodes:  # build the paths' lazily cached strings now, not while iterating
            os.fspath(m.data_file)

    # -- naming -----------------------------------------------------------------------------
    def _leaf_name(self, root: str | os.PathLike[str] | None) -> str:
        if root is not None:
            try:
                rel = self.path.resolve().relative_to(Path(root).expanduser().resolve())
            except ValueError:
                rel = None
            if rel is not None and rel.parts:
                return rel.as_posix()
        return self.path.resolve().name

    def episode_key(self, episode_index: int) -> str:
        """``f"{leaf}/episode_{episode_index:06d}"``."""
        return f"{self.leaf}/episode_{episode_index:06d}"

    def __repr__(self) -> str:
        return (
            f"LeafReader({self.leaf!r}, {self.info.codebase_version}, "
            f"episodes={len(self.episodes)}, rejected={len(self._rejected)})"
        )

    # -- metadata ---------------------------------------------------------------------------
    def _read_modality(self) -> Mapping[str, Any] | None:
        p = self.path / "meta" / "modality.json"
        if not p.is_file():
            return None
        try:
            obj = json.loads(p.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise FormatError(
                f"{p} is not valid JSON: {exc}; restore it from the dataset source, or remove "
                "it and pass an arm map (--arm-map)"
            ) from exc
        return obj if isinstance(obj, dict) else None

    @property
    def arm_map(self) -> ArmMap:
        """The arm column mapping in use.

        Raises:
            FormatError: arms could not be located (names ambiguous, quaternion order unknown);
                the message says how to pass an override.
        """
        if self._arm_map is None:
            raise self._arm_map_error or FormatError(f"{self.leaf}: arms could not be located")
        return self._arm_map

    @property
    def rejected(self) -> Mapping[int, str]:
        """``episode_index -> reason`` of the episodes found unreadable so far."""
        return MappingProxyType(self._rejected)

    @property
    def tasks(self) -> Mapping[int, str]:
        """``task_index -> task`` from ``tasks.jsonl`` / ``tasks.parquet``."""
        return MappingProxyType(self._tasks)

    def meta(self, episode_index: int) -> EpisodeMeta:
        """The episode table row of ``episode_index``.

        Raises:
            DatasetNotFoundError: the leaf has no such episode.
        """
        pos = self._pos.get(int(episode_index))
        if pos is None:
            shown = [m.episode_index for m in self.episodes[:10]]
            raise DatasetNotFoundError(
                f"{self.leaf}: no episode {episode_index} (episodes: {shown}"
                f"{'...' if len(self.episodes) > 10 else ''})"
            )
        return self.episodes[pos]

    def __len__(self) -> int:
        return len(self.episodes)

    def close(self) -> None:
        """Close the cached parquet files."""
        self._files.clear()

    def __enter__(self) -> LeafReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- raw rows ---------------------------------------------------------------------------
    def _strict_check(self, repair: Repair, where: str) -> None:
        if self.strict:
            detail = repair.detail if where in repair.detail else f"{where}: {repair.detail}"
            raise RepairError(
                f"{repair.kind}: {detail} (strict=True turns repairs into errors; "
                "without it the reader repairs this and records it)"
            )

    def _read_rows(
        self, meta: EpisodeMeta, columns: Sequence[str], *, required: Sequence[str] = ()
    ) -> tuple[pa.Table, int]:
        """Rows of one episode, only ``columns`` that exist; returns the table and file rows."""
        where = f"{meta.data_file} (episode {meta.episode_index})"
        try:
            entry = self._files.get(meta.data_file)
        except FileNotFoundError as exc:
            raise _Rejected(f"{where}: data file missing") from exc
        except (OSError, pa.ArrowException) as exc:
            raise _Rejected(f"{where}: cannot open parquet: {exc}") from exc
        absent = [c for c in required if c not in entry.names]
        if absent:
            raise _ColumnsAbsent(
                f"{where}: required columns {absent} are absent (file has {sorted(entry.names)})"
            )
        cols = [c for c in dict.fromkeys(columns) if c in entry.names]
        try:
            if not self.info.is_v3:
                return entry.pf.read(columns=cols), entry.num_rows
            a, b = meta.row_range
            starts = entry.rg_starts
            if not 0 <= a <= b <= entry.num_rows:
                raise _Rejected(
                    f"{where}: rows {a}:{b} lie outside the file's {entry.num_rows} rows"
                )
            g0 = int(np.searchsorted(starts, a, side="right")) - 1
            g1 = int(np.searchsorted(starts, b, side="left"))
            g1 = max(g1, g0 + 1)
            if g1 - g0 == 1:
                tbl = entry.pf.read_row_group(g0, columns=cols)
            else:
                tbl = entry.pf.read_row_groups(list(range(g0, g1)), columns=cols)
            off = a - int(starts[g0])
            if off or tbl.num_rows != b - a:
                tbl = tbl.slice(off, b - a)
            return tbl, b - a
        except (OSError, pa.ArrowException) as exc:
            raise _Rejected(f"{where}: cannot read parquet: {exc}") from exc

    def _is_scalar(self, name: str) -> bool:
        spec = self.info.features.get(name)
        return name in DEFAULT_FEATURES or (spec is not None and spec.shape in ((1,), ()))

    def _columns_to_numpy(
        self, table: pa.Table, where: str
    ) -> tuple[dict[str, NDArray[Any]], list[Repair]]:
        out: dict[str, NDArray[Any]] = {}
        repairs: list[Repair] = []
        for name in table.column_names:
            try:
                arr, rep = to_numpy(
                    table.column(name), name, scalar=self._is_scalar(name), where=where
                )
            except FormatError as exc:
                raise _Rejected(str(exc)) from exc
            out[name] = arr
            if rep is not None:
                self._strict_check(rep, where)
                repairs.append(rep)
        return out, repairs

    def read_columns(self, episode_index: int, columns: Sequence[str]) -> dict[str, NDArray[Any]]:
        """Columns of one episode as numpy arrays, reading nothing else.

        Vectors are ``(T, D)`` in their stored dtype, scalars ``(T,)``, strings object arrays.
        One-element list columns of scalar features are unwrapped (``strict=True`` raises
        :class:`RepairError` instead). v3.0 reads only the episode's row group(s).

        Raises:
            DatasetNotFoundError: no such episode, or a column is not in the file.
            FormatError: the file cannot be read (the episode is recorded as rejected).
        """
        meta = self.meta(episode_index)
        try:
            tbl, _ = self._read_rows(meta, columns, required=columns)
            out, _ = self._columns_to_numpy(tbl, _where(meta))
        except _ColumnsAbsent as exc:
            raise DatasetNotFoundError(str(exc)) from exc
        except _Rejected as exc:
            self._rejected[meta.episode_index] = str(exc)
            raise
        return {c: out[c] for c in columns}

    # -- episodes ---------------------------------------------------------------------------
    def read_episode(self, episode_index: int) -> Episode:
        """Read one episode as an :class:`Episode` (SI units, ``xyzw``, gap-aware intervals).

        Raises:
            DatasetNotFoundError: no such episode.
            FormatError: the episode cannot be read (reason in the message; recorded in
                :attr:`rejected`), or the arms cannot be located.
            RepairError: ``strict=True`` and the episode needed a repair.
        """
        meta = self.meta(episode_index)
        reason = self._rejected.get(meta.episode_index)
        if reason is not None:
            raise _Rejected(f"{self.episode_key(meta.episode_index)} is rejected: {reason}")
        amap = self.arm_map
        try:
            return self._build_episode(meta, amap)
        except _Rejected as exc:
            self._rejected[meta.episode_index] = str(exc)
            raise

    def __iter__(self) -> Iterator[Episode]:
        """Every readable episode in ``episode_index`` order.

        Unreadable ones go to :attr:`rejected` with the reason; ``RepairError`` under ``strict``
        propagates.
        """
        for meta in self.episodes:
            if meta.episode_index in self._rejected:
                continue
            try:
                yield self.read_episode(meta.episode_index)
            except _Rejected:
                continue

    def _wanted_columns(self, amap: ArmMap, meta: EpisodeMeta | None) -> list[str]:
        wanted = [
            *amap.columns,
            "timestamp",
            "frame_index",
            "episode_index",
            "task_index",
            *TOOL_COLUMNS.values(),
        ]
        if (meta is None or not meta.tasks) and not self._tasks:
            wanted.append(TASK_COLUMN)  # the task string is needed from the rows only here
        return wanted

    def _build_episode(self, meta: EpisodeMeta, amap: ArmMap) -> Episode:
        tbl, _ = self._read_rows(
            meta, self._wanted_columns(amap, meta), required=list(amap.columns)
        )
        extra = {
            "data_file": str(meta.data_file),
            "row_range": (int(meta.row_range[0]), int(meta.row_range[0]) + tbl.num_rows),
            "videos": {k: str(v.path) for k, v in meta.videos.items()},
        }
        return self._episode_from_rows(
            tbl, meta.episode_index, meta, amap, where=_where(meta), source="file", extra=extra
        )

    def episode_from_table(
        self,
        table: pa.Table,
        episode_index: int,
        *,
        where: str | None = None,
        provenance: Mapping[str, Any] | None = None,
    ) -> Episode:
        """Build the :class:`Episode` of ``episode_index`` from rows loaded elsewhere.

        Exactly what :meth:`read_episode` does once it has read the parquet rows, applied to
        ``table``: arms located with :attr:`arm_map`; one-element list columns unwrapped; the
        clock repaired before gaps are found (:func:`~openh_kin.episode.repair_timestamps`,
        then ``Intervals.from_timestamps`` with ``gap_factor``); quaternions put in ``xyzw``
        order and renormalised when their norm is off 1 by more than ``quat_norm_tol``; zero
        or non-finite quaternions and non-finite positions or jaws marked invalid; each defect
        recorded as a :class:`~openh_kin.episode.Repair` (``strict=True`` raises instead); the
        task from the episode table, else ``task_index``, else ``instruction.text``, and the
        tools from ``observation.meta.tool.psm1/2``. For the same rows the result equals
        :meth:`read_episode`'s (only ``provenance`` differs). Use it for rows another library
        loaded, e.g. lerobot's ``hf_dataset``
        (:func:`openh_kin.io.lerobot_adapter.episode_from_lerobot`).

        Args:
            table: The episode's ``T`` rows in order. Columns the episode does not use
                (images, other features) are ignored.
            episode_index: The episode the rows belong to. It names the episode, gives its
                tasks, declared length and flags when the episode table lists it, and must
                match an ``episode_index`` column when there is one.
            where: Names the rows' origin in messages and repairs (default
                ``"<leaf>/episode_<index> (table)"``).
            provenance: Entries added to ``Episode.provenance`` (``"source"`` defaults to
                ``"table"``).

        Returns:
            The episode in SI units with ``xyzw`` quaternions and gap-aware intervals.

        Raises:
            FormatError: arm columns are absent (the message lists them), the table has no
                rows or rows of another episode, a column cannot be converted, or the arms
                cannot be located (the message says how to pass an ``arm_map``).
            RepairError: ``strict=True`` and the rows needed a repair.
        """
        amap = self.arm_map
        idx = int(episode_index)
        pos = self._pos.get(idx)
        meta = self.episodes[pos] if pos is not None else None
        here = where or f"{self.episode_key(idx)} (table)"
        names = set(table.column_names)
        absent = [c for c in amap.columns if c not in names]
        if absent:
            raise FormatError(
                f"{here}: required columns {absent} are absent (the table has "
                f"{sorted(names)}); pass the episode's rows with every arm column"
            )
        wanted = [c for c in dict.fromkeys(self._wanted_columns(amap, meta)) if c in names]
        extra = {"source": "table", **dict(provenance or {})}
        return self._episode_from_rows(
            table.select(wanted), idx, meta, amap, where=here, source="table", extra=extra
        )

    def _check_rows(
        self,
        cols: Mapping[str, NDArray[Any]],
        n: int,
        episode_index: int,
        meta: EpisodeMeta | None,
        *,
        where: str,
        source: str,
    ) -> list[Repair]:
        """Reject rows of another episode; a ``length_mismatch`` repair when ``n`` is off."""
        repairs: list[Repair] = []
        ep_col = cols.get("episode_index")
        if ep_col is not None:
            ep_col = np.asarray(ep_col).reshape(n, -1)[:, 0]
            wrong = ep_col != episode_index
            if wrong.any():
                other = np.unique(ep_col[wrong])
                raise _Rejected(
                    f"{where}: rows hold episode_index values {other[:5].tolist()}, not "
                    f"{episode_index}"
                )
        if meta is not None and n != meta.length:
            if source == "table":
                detail = (
                    f"{where}: declared length {meta.length} but the table has {n} rows; "
                    "the table is used"
                )
            elif self.info.is_v3:
                detail = (
                    f"{where}: declared length {meta.length} but dataset_from/to_index give {n} "
                    "rows; the row range is used"
                )
            else:
                detail = (
                    f"{where}: declared length {meta.length} but the file has {n} rows; "
                    "the file is used"
                )
            rep = Repair("length_mismatch", detail)
            self._strict_check(rep, where)
            repairs.append(rep)
        return repairs

    def _clock(
        self, cols: Mapping[str, NDArray[Any]], n: int, where: str
    ) -> tuple[NDArray[np.float64], NDArray[np.int64], list[Repair]]:
        """Timestamps (s, ``(n,)``), frame indices ``(n,)`` and the clock repairs of ``n`` rows.

        ``frame_index_missing`` (0..n-1 used), ``timestamps_missing`` (frame_index / fps) or
        ``timestamps_broken`` (see :func:`openh_kin.episode.repair_timestamps`); with
        ``strict`` each raises :class:`RepairError`. Repairing the clock comes before gap
        detection, so a broken clock is never taken for a gap.
        """
        repairs: list[Repair] = []
        if "frame_index" in cols:
            fi = np.asarray(cols["frame_index"]).reshape(n, -1)[:, 0].astype(np.int64)
        else:
            fi = np.arange(n, dtype=np.int64)
            rep = Repair("frame_index_missing", f"{where}: no frame_index column; 0..T-1 used")
            self._strict_check(rep, where)
            repairs.append(rep)
        fps = self.info.fps
        if "timestamp" in cols:
            ts_raw = np.asarray(cols["timestamp"]).reshape(n, -1)[:, 0]
            ts, rep_ts = repair_timestamps(ts_raw, fi, fps)
            if rep_ts is not None:
                rep_ts = Repair(rep_ts.kind, f"{where}: {rep_ts.detail}", rep_ts.count)
                self._strict_check(rep_ts, where)
                repairs.append(rep_ts)
        else:
            ts = (fi - fi[0]).astype(np.float64) / fps
            rep = Repair(
                "timestamps_missing", f"{where}: no timestamp column; frame_index/fps used"
            )
            self._strict_check(rep, where)
            repairs.append(rep)
        return np.asarray(ts, dtype=np.float64), fi, repairs

    def _episode_from_rows(
        self,
        tbl: pa.Table,
        episode_index: int,
        meta: EpisodeMeta | None,
        amap: ArmMap,
        *,
        where: str,
        source: str,
        extra: Mapping[str, Any],
    ) -> Episode:
        """The Episode from the rows ``tbl`` (wanted columns only); see episode_from_table."""
        n = tbl.num_rows
        if n == 0:
            raise _Rejected(f"{where}: no rows")
        cols, repairs = self._columns_to_numpy(
            tbl.drop_columns(
                [c for c in (*TOOL_COLUMNS.values(), TASK_COLUMN) if c in tbl.column_names]
            ),
            where,
        )
        repairs.extend(self._check_rows(cols, n, episode_index, meta, where=where, source=source))
        ts, fi, clock_reps = self._clock(cols, n, where)
        repairs.extend(clock_reps)
        fps = self.info.fps
        intervals = Intervals.from_timestamps(ts, fps, frame_index=fi, gap_factor=self.gap_factor)
        arms: dict[str, ArmStates] = {}
        for arm, src in amap.arms.items():
            st, reps = self._arm_states(cols, src, arm, where)
            for r in reps:
                self._strict_check(r, where)
            repairs.extend(reps)
            arms[arm] = st
        task = self._episode_task(meta, cols, tbl)
        tools = {a: _first_str(tbl, c) for a, c in TOOL_COLUMNS.items()}
        provenance = {
            "leaf_path": str(self.path),
            "format_version": self.info.codebase_version,
            "arm_map": self._arm_map_dict,
            "arm_map_source": amap.source,
            "quat_order": amap.quat_order,
            **extra,
        }
        return Episode(
            key=self.episode_key(episode_index),
            leaf=self.leaf,
            episode_index=episode_index,
            fps=fps,
            timestamp_s=ts,
            frame_index=fi,
            arms={a: arms[a] for a in ARMS},
            intervals=intervals,
            task=task,
            tools=tools,
            cohort=self.cohort,
            repairs=tuple(repairs),
            flags=meta.flags if meta is not None else (),
            provenance=provenance,
        )

    def _arm_states(
        self, cols: Mapping[str, NDArray[Any]], src: ArmSource, arm: str, where: str
    ) -> tuple[ArmStates, list[Repair]]:
        repairs: list[Repair] = []
        pos = src.position.gather(cols)
        q = src.quaternion.gather(cols)[:, list(src.to_xyzw)]
        jaw = src.jaw.gather(cols)[:, 0]
        norm = np.sqrt(np.sum(q * q, axis=1))
        finite_q = np.all(np.isfinite(q), axis=1)
        bad_q = ~finite_q | ~(norm >= QUAT_ZERO_EPS)
        bad_state = ~np.all(np.isfinite(pos), axis=1) | ~np.isfinite(jaw)
        off = ~bad_q & (np.abs(norm - 1.0) > self.quat_norm_tol)
        if np.any(off):
            k = int(off.sum())
            worst = float(norm[off][np.argmax(np.abs(norm[off] - 1.0))])
            q[off] /= norm[off, None]
            repairs.append(
                Repair(
                    "quaternion_renormalized",
                    f"{where}: {arm}: {k} quaternions with norm off 1 by more than "
                    f"{self.quat_norm_tol:g} (worst {worst:.6g}) renormalised",
                    k,
                )
            )
        if np.any(bad_q):
            k = int(bad_q.sum())
            first = int(np.flatnonzero(bad_q)[0])
            repairs.append(
                Repair(
                    "quaternion_invalid",
                    f"{where}: {arm}: {k} zero or non-finite quaternions (first at row {first}, "
                    f"value {q[first].tolist()}); frames marked invalid",
                    k,
                )
            )
        if np.any(bad_state):
            k = int(bad_state.sum())
            repairs.append(
                Repair(
                    "state_non_finite",
                    f"{where}: {arm}: {k} frames with non-finite position or jaw; marked invalid",
                    k,
                )
            )
        valid = ~(bad_q | bad_state)
        return ArmStates(pos, q, jaw, valid), repairs

    def _episode_task(
        self, meta: EpisodeMeta | None, cols: Mapping[str, NDArray[Any]], tbl: pa.Table
    ) -> str:
        if meta is not None and meta.tasks:
            return meta.tasks[0]
        ti = cols.get("task_index")
        if ti is not None and ti.size:
            t = self._tasks.get(int(np.asarray(ti).reshape(len(ti), -1)[0, 0]))
            if t is not None:
                return t
        return _first_str(tbl, TASK_COLUMN)

    # -- video ------------------------------------------------------------------------------
    def default_camera(self) -> str | None:
        """The camera used when none is named: ``endoscope.left``, else ``color``, else first."""
        keys = self.info.video_keys
        for k in PREFERRED_CAMERAS:
            if k in keys:
                return k
        return keys[0] if keys else None

    def open_video(self, episode_index: int, key: str | None = None) -> VideoReader:
        """A :class:`~openh_kin.io.video.VideoReader` over one episode's frames of one camera.

        Raises:
            DatasetNotFoundError: no such episode, camera, or video file (``missing_video``).
        """
        from openh_kin.io.video import VideoReader

        meta = self.meta(episode_index)
        cam = key or self.default_camera()
        if cam is None or cam not in self.info.video_keys:
            raise DatasetNotFoundError(
                f"{self.leaf}: no camera {cam!r}; cameras are {list(self.info.video_keys)}"
            )
        ref = meta.videos.get(cam)
        if ref is None:
            raise DatasetNotFoundError(
                f"{self.episode_key(meta.episode_index)}: video of {cam} is missing "
                f"(flag missing_video:{cam})"
            )
        return VideoReader(
            ref.path,
            fps=self.info.fps,
            from_timestamp_s=ref.from_timestamp_s,
            to_timestamp_s=ref.to_timestamp_s,
        )

    def _rows_on_disk(self, meta: EpisodeMeta) -> int:
        if self.info.is_v3:
            return meta.row_range[1] - meta.row_range[0]
        return self._files.get(meta.data_file).num_rows

    def check_videos(
        self, progress: Callable[[Iterable[EpisodeMeta]], Iterable[EpisodeMeta]] | None = None
    ) -> dict[int, dict[str, dict[str, Any]]]:
        """Compare each camera's frame count with the episode's parquet rows.

        Uses :func:`openh_kin.io.video.check_frame_count` (demuxes packets, decodes nothing).

        Returns:
            Mismatches only: ``{episode_index: {camera: {"video_frames": n, "window": w,
            "rows": T, "message": "..."}}}``; ``video_frames`` is the frames present in the
            episode's window, ``window`` the frames the window should hold (v3.0) and ``-1``
            for both when the video cannot be read. Episodes already rejected are skipped;
            missing files are flags (``missing_video:<key>``), not listed here.
        """
        from openh_kin.io.video import check_frame_count

        out: dict[int, dict[str, dict[str, Any]]] = {}
        metas: Iterable[EpisodeMeta] = self.episodes
        if progress is not None:
            metas = progress(metas)
        for meta in metas:
            if meta.episode_index in self._rejected or not meta.videos:
                continue
            try:
                rows = self._rows_on_disk(meta)
            except (OSError, pa.ArrowException):
                continue
            for cam, ref in meta.videos.items():
                res = check_frame_count(
                    ref.path,
                    rows,
                    fps=self.info.fps,
                    from_timestamp_s=ref.from_timestamp_s,
                    to_timestamp_s=ref.to_timestamp_s,
                    episode_index=meta.episode_index,
                    key=cam,
                )
                if not res.ok:
                    bad = res.error is not None
                    out.setdefault(meta.episode_index, {})[cam] = {
                        "video_frames": -1 if bad else res.n_frames,
                        "window": -1 if bad else res.n_window,
                        "rows": rows,
                        "message": res.message,
                    }
        return out

    # -- summary ----------------------------------------------------------------------------
    def _scan_clock(self, meta: EpisodeMeta) -> tuple[int, int, list[Repair]]:
        """Frames, gaps and repairs of one episode without the arm columns.

        Used by :meth:`summary` when the arms cannot be located. The rows are checked and the
        clock repaired by the same code as :meth:`read_episode` (``length_mismatch``,
        ``frame_index_missing``, ``timestamps_missing``, ``timestamps_broken``,
        ``singleton_list_column``), so repair counts do not depend on whether the arms were
        found. Raises ``_Rejected`` as :meth:`read_episode` would for these rows.
        """
        where = _where(meta)
        tbl, _ = self._read_rows(meta, ["timestamp", "frame_index", "episode_index"])
        n = tbl.num_rows
        if n == 0:
            raise _Rejected(f"{where}: no rows")
        cols, repairs = self._columns_to_numpy(tbl, where)
        repairs.extend(
            self._check_rows(cols, n, meta.episode_index, meta, where=where, source="file")
        )
        ts, fi, clock_reps = self._clock(cols, n, where)
        repairs.extend(clock_reps)
        iv = Intervals.from_timestamps(
            ts, self.info.fps, frame_index=fi, gap_factor=self.gap_factor
        )
        return n, iv.n_gaps, repairs

    def summary(
        self,
        *,
        check_videos: bool = False,
        read_data: bool = True,
        progress: Callable[[Iterable[EpisodeMeta]], Iterable[EpisodeMeta]] | None = None,
    ) -> dict[str, Any]:
        """What ``openh-kin inspect`` prints, as JSON-ready data.

        Args:
            check_videos: Also compare video frame counts with parquet rows (decodes headers).
            read_data: Read every episode (repairs, gaps, rejections); else metadata only.
            progress: Wraps the episode iterable (e.g. a progress bar); used for the data
                pass and again for the video check.

        Returns:
            A dict with ``leaf``, ``path``, ``format_version``, ``robot_type``, ``fps``,
            ``episodes``, ``declared_episodes``, ``frames``, ``declared_frames``, ``duration_s``,
            ``cameras``, ``arms``, ``gaps``, ``repairs`` (``{kind: count}``), ``leaf_repairs``,
            ``notes``, ``rejected``, ``flagged``, ``splits``, ``splits_inclusive`` and, with
            ``check_videos``, ``video_mismatches``, ``videos_checked`` (episode-camera files
            present in episodes not rejected) and ``videos_missing`` (episode-camera pairs
            with no file, in episodes not rejected).
        """
        info = self.info
        cameras = {}
        for k in info.video_keys:
            vi = info.features[k].info or {}
            shape = info.features[k].shape
            cameras[k] = {
                "codec": vi.get("video.codec"),
                "height": vi.get("video.height", shape[0] if len(shape) == 3 else None),
                "width": vi.get("video.width", shape[1] if len(shape) == 3 else None),
                "pix_fmt": vi.get("video.pix_fmt"),
                "fps": vi.get("video.fps"),
                "files_present": sum(1 for m in self.episodes if k in m.videos),
            }
        arms: dict[str, Any]
        if self._arm_map is not None:
            arms = {
                "source": self._arm_map.source,
                "quat_order": self._arm_map.quat_order,
                "fields": self._arm_map.describe(),
            }
        else:
            arms = {"error": str(self._arm_map_error)}
        repair_counts: dict[str, int] = {}
        for r in self.repairs:
            repair_counts[r.kind] = repair_counts.get(r.kind, 0) + r.count
        repaired_episodes: dict[str, int] = {}
        frames = 0
        gaps = 0
        with_gaps = 0
        metas: Iterable[EpisodeMeta] = self.episodes
        if progress is not None and read_data:
            metas = progress(metas)
        if read_data:
            for meta in metas:
                if meta.episode_index in self._rejected:
                    continue
                try:
                    if self._arm_map is not None:
                        ep = self.read_episode(meta.episode_index)
                        n, g, reps = ep.n_frames, ep.intervals.n_gaps, list(ep.repairs)
                    else:
                        n, g, reps = self._scan_clock(meta)
                except _Rejected as exc:
                    self._rejected.setdefault(meta.episode_index, str(exc))
                    continue
                frames += n
                gaps += g
                with_gaps += int(g > 0)
                for kind in {r.kind for r in reps}:
                    repaired_episodes[kind] = repaired_episodes.get(kind, 0) + 1
                for r in reps:
                    repair_counts[r.kind] = repair_counts.get(r.kind, 0) + r.count
        else:
            frames = sum(m.length for m in self.episodes if m.episode_index not in self._rejected)
        out: dict[str, Any] = {
            "leaf": self.leaf,
            "path": str(self.path),
            "format_version": info.codebase_version,
            "robot_type": info.robot_type,
            "fps": info.fps,
            "episodes": len(self.episodes),
            "declared_episodes": info.total_episodes,
            "episode_table": self.episode_table_source,
            "frames": frames,
            "declared_frames": info.total_frames,
            "duration_s": frames / info.fps,
            "cameras": cameras,
            "arms": arms,
            "gaps": {"total": gaps, "episodes_with_gaps": with_gaps} if read_data else None,
            "repairs": repair_counts,
            "repaired_episodes": repaired_episodes,
            "leaf_repairs": [r.to_dict() for r in self.repairs],
            "notes": list(self.notes),
            "rejected": {int(k): v for k, v in sorted(self._rejected.items())},
            "flagged": {m.episode_index: list(m.flags) for m in self.episodes if m.flags},
            "splits": {k: list(v) for k, v in self.split_ranges.items()},
            "splits_inclusive": {k: list(v) for k, v in self.split_ranges_inclusive.items()},
            "read_data": read_data,
        }
        if check_videos:
            out["video_mismatches"] = self.check_videos(progress=progress)
            live = [m for m in self.episodes if m.episode_index not in self._rejected]
            out["videos_checked"] = sum(len(m.videos) for m in live)
            out["videos_missing"] = sum(
                1 for m in live for k in info.video_keys if k not in m.videos
            )
        return out


def _where(meta: EpisodeMeta) -> str:
    return f"{meta.data_file} (episode {meta.episode_index})"


def _first_str(tbl: pa.Table, name: str) -> str:
    if name not in tbl.column_names or tbl.num_rows == 0:
        return ""
    col = tbl.column(name)
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
        col = pa.chunked_array([c.flatten() for c in col.chunks], type=col.type.value_type)
    v = col[0].as_py() if len(col) else None
    return "" if v is None else str(v)


def _coerce_arm_map(arm_map: ArmMap | Mapping[str, Any] | str | os.PathLike[str]) -> ArmMap:
    if isinstance(arm_map, ArmMap):
        return arm_map
    if isinstance(arm_map, Mapping):
        return ArmMap.from_dict(arm_map)
    return ArmMap.from_json(arm_map)
