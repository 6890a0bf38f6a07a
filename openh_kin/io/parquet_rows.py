"""Parquet rows of one episode: open files cached, and only the episode's row groups read.

:class:`ParquetFiles` keeps a few parquet files open (an LRU, so memory stays flat over any
number of episodes) with their row-group offsets; :func:`read_episode_rows` reads the columns
asked for of one episode, v2.1 the whole per-episode file, v3.0 only the row groups holding the
episode's ``row_range``. Failures are :class:`EpisodeRejectedError`: the reader records the
episode as rejected with the reason.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from openh_kin.errors import FormatError
from openh_kin.io.episode_table import EpisodeMeta

__all__ = [
    "ColumnsAbsentError",
    "EpisodeRejectedError",
    "ParquetFile",
    "ParquetFiles",
    "read_episode_rows",
    "where_of",
]


class EpisodeRejectedError(FormatError):
    """An episode that cannot be read at all; the reader records it in ``LeafReader.rejected``.

    Raised by :meth:`LeafReader.read_episode <openh_kin.io.lerobot.LeafReader.read_episode>`,
    ``read_columns`` and ``read_clock`` with the reason (data file missing or unreadable, rows
    of another episode, rows outside the file, a column that cannot be converted...).
    """


class ColumnsAbsentError(EpisodeRejectedError):
    """Columns asked for are not in the episode's data file."""


def where_of(meta: EpisodeMeta) -> str:
    """``"<data file> (episode <index>)"``: how messages name an episode's rows."""
    return f"{meta.data_file} (episode {meta.episode_index})"


@dataclass
class ParquetFile:
    """One open parquet file with its row-group offsets.

    Attributes:
        pf: The open ``pyarrow.parquet.ParquetFile`` (memory-mapped).
        rg_starts: ``(G + 1,)`` int64 first row of each row group, then the row count.
        names: The file's column names.
    """

    pf: pq.ParquetFile
    rg_starts: NDArray[np.int64]
    names: frozenset[str]

    @property
    def num_rows(self) -> int:
        """Rows in the file."""
        return int(self.rg_starts[-1])


class ParquetFiles:
    """A small LRU of open parquet files and their row-group offsets (memory stays flat).

    Entries are dropped (not closed) in a forked child, so DataLoader workers open their own
    files; pickling (spawned workers) carries no open file.

    Args:
        maxsize: Files kept open at most.
    """

    def __init__(self, maxsize: int = 8) -> None:
        self.maxsize = maxsize
        self._entries: OrderedDict[str, ParquetFile] = OrderedDict()
        self._pid = os.getpid()

    def __getstate__(self) -> dict[str, Any]:
        return {"maxsize": self.maxsize}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["maxsize"])  # type: ignore[misc]

    def get(self, path: Path) -> ParquetFile:
        """The open file at ``path`` (opened, and the oldest closed, when not cached).

        Raises:
            OSError, pyarrow.ArrowException: the file cannot be opened.
        """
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
        entry = ParquetFile(pf, starts, frozenset(pf.schema_arrow.names))
        self._entries[key] = entry
        while len(self._entries) > self.maxsize:
            _, old = self._entries.popitem(last=False)
            old.pf.close()
        return entry

    def clear(self) -> None:
        """Close every cached file."""
        for e in self._entries.values():
            e.pf.close()
        self._entries.clear()


def read_episode_rows(
    files: ParquetFiles,
    meta: EpisodeMeta,
    columns: Sequence[str],
    *,
    is_v3: bool,
    required: Sequence[str] = (),
) -> tuple[pa.Table, int]:
    """Rows of one episode, only those of ``columns`` that the file has.

    Args:
        files: The open-file cache.
        meta: The episode (its ``data_file`` and, v3.0, ``row_range``).
        columns: Columns wanted; absent ones are left out.
        is_v3: Whether the leaf is v3.0 (many episodes per file).
        required: Columns that must exist.

    Returns:
        The table of the episode's rows and its row count on disk.

    Raises:
        ColumnsAbsentError: a ``required`` column is absent.
        EpisodeRejectedError: the file is missing or unreadable, or the row range lies outside.
    """
    where = where_of(meta)
    try:
        entry = files.get(meta.data_file)
    except FileNotFoundError as exc:
        raise EpisodeRejectedError(f"{where}: data file missing") from exc
    except (OSError, pa.ArrowException) as exc:
        raise EpisodeRejectedError(f"{where}: cannot open parquet: {exc}") from exc
    absent = [c for c in required if c not in entry.names]
    if absent:
        raise ColumnsAbsentError(
            f"{where}: required columns {absent} are absent (file has {sorted(entry.names)})"
        )
    cols = [c for c in dict.fromkeys(columns) if c in entry.names]
    try:
        if not is_v3:
            return entry.pf.read(columns=cols), entry.num_rows
        a, b = meta.row_range
        starts = entry.rg_starts
        if not 0 <= a <= b <= entry.num_rows:
            raise EpisodeRejectedError(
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
        raise EpisodeRejectedError(f"{where}: cannot read parquet: {exc}") from exc
