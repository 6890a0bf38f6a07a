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
* Arms are located by feature names (see :mod:`openh_kin.io.arm_locate`); Hamlyn's
  ``left_arm_cartesian`` is PSM2 and ``right_arm_cartesian`` is PSM1.
* Every defect worked around is a :class:`~openh_kin.episode.Repair` (kinds listed in
  ``docs/formats.md``), on the episode (``Episode.repairs``) or on the leaf
  (``LeafReader.repairs``); ``strict=True`` raises :class:`~openh_kin.errors.RepairError`
  instead. Episodes that cannot be read are never dropped silently: iteration records them in
  ``LeafReader.rejected`` with the reason and :meth:`LeafReader.read_episode` raises it.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from openh_kin.episode import (
    ARMS,
    DEFAULT_GAP_FACTOR,
    ArmStates,
    Episode,
    Repair,
    check_gap_factor,
    episode_key,
)
from openh_kin.errors import (
    ArgumentError,
    DatasetNotFoundError,
    FormatError,
    OpenHError,
    RepairError,
)
from openh_kin.io._errors import LeafArgumentError
from openh_kin.io._text import index_runs
from openh_kin.io.arm_locate import locate_arms
from openh_kin.io.arm_map import ArmMap, ArmSource, FieldRef
from openh_kin.io.episode_rows import EpisodeClock, RowDecoder, first_str
from openh_kin.io.episode_table import EpisodeMeta, VideoRef, load_episode_table, load_tasks
from openh_kin.io.leaf_layout import TASK_COLUMN, TOOL_COLUMNS
from openh_kin.io.leaf_meta import FeatureSpec, LeafInfo, find_leaves, flatten_names, read_info
from openh_kin.io.leaf_splits import parse_splits
from openh_kin.io.leaf_stats import ImageStats
from openh_kin.io.leaf_videos import EncodedVideo, VideoSpec
from openh_kin.io.leaf_writer import LeafWriter
from openh_kin.io.parquet_rows import (
    ColumnsAbsentError,
    EpisodeRejectedError,
    ParquetFiles,
    read_episode_rows,
    where_of,
)
from openh_kin.quaternion import ZERO_NORM_TOL
from openh_kin.user_files import is_present, read_user_json

if TYPE_CHECKING:
    from openh_kin.io.video import VideoReader

__all__ = [
    "ArmMap",
    "ArmSource",
    "EncodedVideo",
    "EpisodeClock",
    "EpisodeMeta",
    "EpisodeRejectedError",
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
    "open_h_root",
]

QUAT_NORM_TOL = 1e-3
"""A quaternion whose norm differs from 1 by more than this is renormalised (and counted)."""
QUAT_ZERO_EPS = ZERO_NORM_TOL
"""Kept for old imports; the one zero-quaternion tolerance is ``quaternion.ZERO_NORM_TOL``."""
PREFERRED_CAMERAS = ("observation.images.endoscope.left", "observation.images.color")


class LeafReader:
    """Read one leaf: metadata, episode table, columns and :class:`Episode` objects.

    Args:
        path: The leaf folder (with ``meta/info.json``).
        strict: Raise :class:`RepairError` instead of repairing (leaf-level repairs raise here,
            episode-level ones when the episode is read).
        gap_factor: A timestamp step above ``gap_factor / fps`` is a recording gap.
        arm_map: Explicit column mapping (:class:`ArmMap`, its JSON ``dict`` form, or a path
            to a JSON file) for leaves whose names say nothing.
        root: Open-H root; ``leaf`` is then the path relative to it. Without it, a leaf below
            a ``Surgical`` folder is named relative to that folder's parent (the Open-H root,
            :func:`open_h_root`), so keys match splits and manifests whatever folder is opened.
        cohort: Cohort name stamped on every episode.
        quat_order: Stored quaternion order (``"xyzw"`` or ``"wxyz"``) to use where the names
            locate the quaternion but do not say its order.
        quat_norm_tol: Renormalise quaternions whose norm is off 1 by more than this.

    Raises:
        ArgumentError: ``gap_factor`` is not a finite number > 1, ``quat_norm_tol`` not a
            finite number >= 0, or ``quat_order`` not ``"xyzw"``/``"wxyz"`` (that one also a
            ``FormatError``, as it was when raised later, on reading).
        DatasetNotFoundError: ``path`` has no ``meta/info.json``.
        FormatError: invalid ``info.json`` or episode table, or an invalid ``arm_map``.
        RepairError: ``strict=True`` and the leaf needed a leaf-level repair.

    Attributes:
        info: Validated ``info.json``.
        leaf: Leaf name (relative to ``root``, posix); without ``root``, relative to the Open-H
            root above the leaf (:func:`open_h_root`), else the folder name.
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
        check_gap_factor(gap_factor)
        if (
            isinstance(quat_norm_tol, bool)
            or not isinstance(quat_norm_tol, (int, float, np.number))
            or not math.isfinite(quat_norm_tol)
            or quat_norm_tol < 0
        ):
            raise ArgumentError(f"quat_norm_tol={quat_norm_tol!r} must be a finite number >= 0")
        if quat_order is not None and (
            not isinstance(quat_order, str) or sorted(quat_order.lower()) != sorted("wxyz")
        ):
            raise LeafArgumentError(f"quat_order={quat_order!r} must be 'xyzw' or 'wxyz'")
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
        self._files = ParquetFiles()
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
        resolved = self.path.resolve()
        found = open_h_root(resolved)
        if found is not None:
            return resolved.relative_to(found).as_posix()
        return resolved.name

    def episode_key(self, episode_index: int) -> str:
        """``f"{leaf}/episode_{episode_index:06d}"`` (:func:`openh_kin.episode.episode_key`)."""
        return episode_key(self.leaf, episode_index)

    def __repr__(self) -> str:
        return (
            f"LeafReader({self.leaf!r}, {self.info.codebase_version}, "
            f"episodes={len(self.episodes)}, rejected={len(self._rejected)})"
        )

    # -- metadata ---------------------------------------------------------------------------
    def _read_modality(self) -> Mapping[str, Any] | None:
        p = self.path / "meta" / "modality.json"
        if not is_present(p):
            return None
        try:
            obj = read_user_json(p, what="modality file")
        except OpenHError as exc:
            raise FormatError(
                f"{exc}; restore it from the dataset source, or remove it and pass an arm map "
                "(--arm-map)"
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
    def arm_map_error(self) -> FormatError | None:
        """Why the arms could not be located, or ``None`` when :attr:`arm_map` works."""
        return None if self._arm_map is not None else self._arm_map_error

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
    @property
    def _rows(self) -> RowDecoder:
        """The row decoder with this reader's current settings."""
        return RowDecoder(
            info=self.info,
            strict=self.strict,
            gap_factor=self.gap_factor,
            quat_norm_tol=self.quat_norm_tol,
            tasks=self._tasks,
        )

    def _read_rows(
        self, meta: EpisodeMeta, columns: Sequence[str], *, required: Sequence[str] = ()
    ) -> tuple[pa.Table, int]:
        """Rows of one episode, only ``columns`` that exist; returns the table and file rows."""
        return read_episode_rows(
            self._files, meta, columns, is_v3=self.info.is_v3, required=required
        )

    def read_columns(self, episode_index: int, columns: Sequence[str]) -> dict[str, NDArray[Any]]:
        """Columns of one episode as numpy arrays, reading nothing else.

        Vectors are ``(T, D)`` in their stored dtype, scalars ``(T,)``, strings object arrays.
        One-element list columns of scalar features are unwrapped (``strict=True`` raises
        :class:`RepairError` instead). v3.0 reads only the episode's row group(s).

        Raises:
            DatasetNotFoundError: no such episode, or a column is not in the file.
            EpisodeRejectedError: the file cannot be read (the episode is recorded as rejected).
        """
        meta = self.meta(episode_index)
        try:
            tbl, _ = self._read_rows(meta, columns, required=columns)
            out, _ = self._rows.to_numpy(tbl, where_of(meta))
        except ColumnsAbsentError as exc:
            raise DatasetNotFoundError(str(exc)) from exc
        except EpisodeRejectedError as exc:
            self._rejected[meta.episode_index] = str(exc)
            raise
        return {c: out[c] for c in columns}

    def read_clock(self, episode_index: int) -> EpisodeClock:
        """The recording clock of one episode, without reading its arm columns.

        The rows are checked and the clock repaired by the code of :meth:`read_episode`, so
        frames, gaps and repair counts are the same whether or not the arms can be located
        (the inspect report uses it for leaves whose arms are not found).

        Raises:
            DatasetNotFoundError: no such episode.
            EpisodeRejectedError: the episode cannot be read (reason in the message; recorded
                in :attr:`rejected`).
            RepairError: ``strict=True`` and the rows or clock needed a repair.
        """
        meta = self.meta(episode_index)
        reason = self._rejected.get(meta.episode_index)
        if reason is not None:
            raise EpisodeRejectedError(
                f"{self.episode_key(meta.episode_index)} is rejected: {reason}"
            )
        where = where_of(meta)
        rows = self._rows
        try:
            tbl, _ = self._read_rows(meta, ["timestamp", "frame_index", "episode_index"])
            n = tbl.num_rows
            if n == 0:
                raise EpisodeRejectedError(f"{where}: no rows")
            cols, repairs = rows.to_numpy(tbl, where)
            repairs.extend(
                rows.check_rows(cols, n, meta.episode_index, meta, where=where, source="file")
            )
        except EpisodeRejectedError as exc:
            self._rejected[meta.episode_index] = str(exc)
            raise
        ts, fi, clock_reps = rows.clock(cols, n, where)
        repairs.extend(clock_reps)
        return EpisodeClock(ts, fi, rows.intervals(ts, fi), tuple(repairs))

    # -- episodes ---------------------------------------------------------------------------
    def read_episode(self, episode_index: int) -> Episode:
        """Read one episode as an :class:`Episode` (SI units, ``xyzw``, gap-aware intervals).

        Raises:
            DatasetNotFoundError: no such episode.
            EpisodeRejectedError: the episode cannot be read (reason in the message; recorded
                in :attr:`rejected`).
            FormatError: the arms cannot be located.
            RepairError: ``strict=True`` and the episode needed a repair.
        """
        meta = self.meta(episode_index)
        reason = self._rejected.get(meta.episode_index)
        if reason is not None:
            raise EpisodeRejectedError(
                f"{self.episode_key(meta.episode_index)} is rejected: {reason}"
            )
        amap = self.arm_map
        try:
            return self._build_episode(meta, amap)
        except EpisodeRejectedError as exc:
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
            except EpisodeRejectedError:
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
            tbl, meta.episode_index, meta, amap, where=where_of(meta), source="file", extra=extra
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
        rows = self._rows
        n = tbl.num_rows
        if n == 0:
            raise EpisodeRejectedError(f"{where}: no rows")
        cols, repairs = rows.to_numpy(
            tbl.drop_columns(
                [c for c in (*TOOL_COLUMNS.values(), TASK_COLUMN) if c in tbl.column_names]
            ),
            where,
        )
        repairs.extend(rows.check_rows(cols, n, episode_index, meta, where=where, source=source))
        ts, fi, clock_reps = rows.clock(cols, n, where)
        repairs.extend(clock_reps)
        fps = self.info.fps
        intervals = rows.intervals(ts, fi)
        arms: dict[str, ArmStates] = {}
        for arm, src in amap.arms.items():
            st, reps = rows.arm_states(cols, src, arm, where)
            for r in reps:
                rows.strict_check(r, where)
            repairs.extend(reps)
            arms[arm] = st
        task = rows.task(meta, cols, tbl)
        tools = {a: first_str(tbl, c) for a, c in TOOL_COLUMNS.items()}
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

        Where the mp4 is missing but the converter left the frames as PNG files under
        ``images/`` (flag ``video_from_images:<key>``), an
        :class:`~openh_kin.io.video.reader.ImageSequenceReader` over them.

        Raises:
            DatasetNotFoundError: no such episode, camera, or video file (``missing_video``).
        """
        from openh_kin.io.video import VideoReader
        from openh_kin.io.video.reader import ImageSequenceReader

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
        if ref.images:
            return ImageSequenceReader(ref.path, fps=self.info.fps)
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
                if ref.images:
                    self._check_images(out, meta.episode_index, cam, ref, rows)
                    continue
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
                        "unreadable": bad,
                        "message": res.message,
                    }
        return out

    def _check_images(
        self,
        out: dict[int, dict[str, dict[str, Any]]],
        idx: int,
        cam: str,
        ref: VideoRef,
        rows: int,
    ) -> None:
        """The frame-count check of a PNG folder (files counted, the first decoded)."""
        from openh_kin.errors import OpenHError
        from openh_kin.io.video.reader import ImageSequenceReader

        try:
            with ImageSequenceReader(ref.path, fps=self.info.fps) as r:
                n, found, missing = len(r), r.n_found, r.missing
        except OpenHError as exc:
            out.setdefault(idx, {})[cam] = {
                "video_frames": -1, "window": -1, "rows": rows, "unreadable": True,
                "message": f"{self.episode_key(idx)}: {cam} images unreadable: {exc}",
            }  # fmt: skip
            return
        if found == n == rows:
            return
        gaps = f"; frames {index_runs(missing)} have no file" if missing else ""
        out.setdefault(idx, {})[cam] = {
            "video_frames": found, "window": n, "rows": rows, "unreadable": False,
            "message": (
                f"{self.episode_key(idx)}: {cam} has {found} PNG frames under {ref.path} for "
                f"{rows} parquet rows{gaps}"
            ),
        }  # fmt: skip

    # -- summary (deprecated) -----------------------------------------------------------------
    def summary(
        self,
        *,
        check_videos: bool = False,
        read_data: bool = True,
        progress: Callable[[Iterable[EpisodeMeta]], Iterable[EpisodeMeta]] | None = None,
    ) -> dict[str, Any]:
        """Deprecated: use :func:`openh_kin.io.inspect.summarize_leaf` ``(reader, ...)``.

        What ``openh-kin inspect`` prints, as JSON-ready data; the report moved to the inspect
        layer (:mod:`openh_kin.io.inspect`), which this calls with the same arguments.
        """
        from openh_kin.io.inspect import summarize_leaf

        warnings.warn(
            "LeafReader.summary() is deprecated; use openh_kin.io.inspect.summarize_leaf(reader)",
            DeprecationWarning,
            stacklevel=2,
        )
        return summarize_leaf(
            self, check_videos=check_videos, read_data=read_data, progress=progress
        )


def open_h_root(path: str | os.PathLike[str]) -> Path | None:
    """The Open-H root above ``path`` (the parent of its ``Surgical`` folder), else ``None``.

    Used so that a leaf opened by its own path keys its episodes as a reader opened from the
    root does (``Surgical/jhu/.../episode_000012``), whatever folder the user opened.
    """
    p = Path(path)
    for parent in (p, *p.parents):
        if parent.name == "Surgical" and parent != p:
            return parent.parent
    return None


def _coerce_arm_map(arm_map: ArmMap | Mapping[str, Any] | str | os.PathLike[str]) -> ArmMap:
    if isinstance(arm_map, ArmMap):
        return arm_map
    if isinstance(arm_map, Mapping):
        return ArmMap.from_dict(arm_map)
    return ArmMap.from_json(arm_map)
