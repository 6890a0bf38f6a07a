"""From a leaf to an :class:`~openh_kin.dataset._episode.AlignedEpisode`.

An episode's rows are cut from one read of its parquet data file (the state columns of every
row, read once and kept by the dataset's caller) and go through the reader's own checks and
repairs; the episode is then paired by the sync module's ``apply_offsets`` (once, nowhere
else) and joined with its store rows.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from openh_kin.episode import Episode
from openh_kin.errors import FormatError

from ._episode import AlignedEpisode
from ._sources import Pairing, StoreSource, sync_module

if TYPE_CHECKING:
    from openh_kin.io.lerobot import LeafReader

__all__ = [
    "data_file_line",
    "file_table",
    "lru_get",
    "lru_put",
    "pair_episode",
    "read_episode_rows",
]

K = TypeVar("K")
V = TypeVar("V")


def lru_get(cache: OrderedDict[K, V], key: K) -> V | None:
    """``cache[key]``, marked as the most recently used, or ``None`` when absent."""
    hit = cache.get(key)
    if hit is not None:
        cache.move_to_end(key)
    return hit


def lru_put(cache: OrderedDict[K, V], key: K, value: V, most: int | None) -> list[V]:
    """Store ``value`` as the most recent entry, keep at most ``most`` (``None``: all).

    Returns:
        The values evicted, oldest first (for the caller to close).
    """
    cache[key] = value
    evicted = []
    while most is not None and len(cache) > most:
        evicted.append(cache.popitem(last=False)[1])
    return evicted


def data_file_line(key: str, path: Path) -> str:
    """``key``, the data file's name, size and mtime (ns), tab-separated (-1: no file).

    One line of the fingerprints that key the statistics and disk caches.
    """
    st = path.stat() if path.exists() else None
    return f"{key}\t{path.name}\t{st.st_size if st else -1}\t{st.st_mtime_ns if st else -1}"


def file_table(
    path: str | os.PathLike[str], reader: LeafReader, *, max_rows: int
) -> pa.Table | None:
    """The columns an episode of ``reader`` uses, of every row of its data file ``path``.

    ``None`` (read per episode instead) when the file misses a column, is a v3.0 file of more
    than ``max_rows`` rows, or cannot be read.
    """
    from openh_kin.io.leaf_layout import TASK_COLUMN, TOOL_COLUMNS

    tbl: pa.Table | None = None
    try:
        import pyarrow.parquet as pq

        cols = list(reader.arm_map.columns)
        pf = pq.ParquetFile(os.fspath(path), memory_map=True)
        try:
            names = set(pf.schema_arrow.names)
            small = not reader.info.is_v3 or pf.metadata.num_rows <= max_rows
            if small and all(c in names for c in cols) and "episode_index" in names:
                want = [*cols, "timestamp", "frame_index", "episode_index", "task_index"]
                want += list(TOOL_COLUMNS.values())
                if not reader.tasks:
                    want.append(TASK_COLUMN)
                use = [c for c in dict.fromkeys(want) if c in names]
                tbl = pf.read(columns=use).combine_chunks()
        finally:
            pf.close()
    except (OSError, pa.ArrowException, FormatError):
        tbl = None
    return tbl


def read_episode_rows(
    reader: LeafReader, idx: int, table_of: Callable[[LeafReader, Any], pa.Table | None]
) -> Episode:
    """``LeafReader.read_episode``'s episode, its rows cut from one read of its data file.

    ``table_of(reader, meta)`` gives the data file's table (:func:`file_table`, cached by the
    caller). Each episode's rows go through ``LeafReader.episode_from_table``, the reader's own
    checks and repairs; anything unusual (a missing column, rows that do not match the episode
    table, an unreadable file) falls back to ``read_episode``, which then gives the reader's
    own result or error.
    """
    from openh_kin.io.parquet_rows import where_of

    meta = reader.meta(idx)
    if idx not in reader.rejected:
        tbl = table_of(reader, meta)
        if tbl is not None:
            if reader.info.is_v3:
                a, b = (int(x) for x in meta.row_range)
            else:
                a, b = 0, tbl.num_rows
            if 0 <= a < b <= tbl.num_rows and b - a == meta.length:
                prov = {
                    "source": "file",
                    "data_file": str(meta.data_file),
                    "row_range": (a, b),
                    "videos": {k: str(v.path) for k, v in meta.videos.items()},
                }
                try:
                    return reader.episode_from_table(
                        tbl.slice(a, b - a), idx, where=where_of(meta), provenance=prov
                    )
                except FormatError:
                    pass  # read_episode below raises (or repairs) as the reader does
    return reader.read_episode(idx)


def pair_episode(
    key: str, ep: Episode, pairing: Pairing, sources: Sequence[StoreSource]
) -> AlignedEpisode:
    """Episode ``key`` paired (``apply_offsets`` once), with its store rows and C/S masks."""
    from openh_kin.metrics import calibration_masks

    off, status = pairing.offset_of(key)
    if pairing.active:
        sync = sync_module()
        aligned = sync.apply_offsets(ep, off, retained=pairing.retained_of(key))
        epi: Episode = aligned.episode
        rows = np.asarray(aligned.rows, dtype=np.int64)
    else:
        epi = ep
        rows = np.arange(ep.n_frames, dtype=np.int64)
    fields: dict[str, NDArray[Any]] = {}
    feats: list[NDArray[np.float32]] = []
    for src in sources:
        f = src.fields(key, rows, ep.n_frames) if key in src else src.missing_fields(rows.size)
        fields.update(f)
        feats.append(src.features(f))
    c, _ = calibration_masks(epi.timestamp_s)
    return AlignedEpisode(
        key=key,
        timestamp_s=np.asarray(epi.timestamp_s, np.float64),
        position_m=epi.position_m,
        quat_xyzw=epi.quat_xyzw,
        jaw_rad=epi.jaw_rad,
        valid=epi.valid,
        interval_id=np.asarray(epi.intervals.interval_id, np.int64),
        video_rows=rows,
        calibration=np.asarray(c, bool),
        offset_frames=float(off),
        offset_status=status,
        fields=fields,
        features_raw=np.concatenate(feats, axis=-1) if feats else None,
    )
