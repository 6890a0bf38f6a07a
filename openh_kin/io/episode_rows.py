"""From an episode's rows to clock, states and repairs: what the reader does once it has rows.

:class:`RowDecoder` holds the settings of a :class:`~openh_kin.io.lerobot.LeafReader`
(``strict``, ``gap_factor``, ``quat_norm_tol``, the leaf's features, fps and tasks) and turns
the rows of one episode, read from parquet or loaded by another library, into numpy columns,
the repaired clock, gap-aware intervals and each arm's states, recording every defect it works
around as a :class:`~openh_kin.episode.Repair` (``strict`` raises
:class:`~openh_kin.errors.RepairError` instead). The clock is repaired before gaps are looked
for, so a broken clock is never taken for a gap.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from openh_kin.episode import ArmStates, Intervals, Repair, repair_timestamps
from openh_kin.errors import FormatError, RepairError
from openh_kin.io.arm_map import ArmSource
from openh_kin.io.columns import check_declared, to_numpy
from openh_kin.io.episode_table import EpisodeMeta
from openh_kin.io.leaf_layout import TASK_COLUMN
from openh_kin.io.leaf_meta import DEFAULT_FEATURES, LeafInfo
from openh_kin.io.parquet_rows import EpisodeRejectedError
from openh_kin.quaternion import ZERO_NORM_TOL

__all__ = ["EpisodeClock", "RowDecoder", "first_str"]


@dataclass(frozen=True)
class EpisodeClock:
    """The recording clock of one episode, read without its arm columns.

    Attributes:
        timestamp_s: ``(T,)`` float64 seconds, repaired as ``LeafReader.read_episode``
            repairs them (a broken clock is replaced by ``frame_index / fps``).
        frame_index: ``(T,)`` int64.
        intervals: Gap-aware intervals of that clock.
        repairs: What was repaired in the rows and the clock (``length_mismatch``,
            ``frame_index_missing``, ``timestamps_missing``, ``timestamps_broken``,
            ``singleton_list_column``).
    """

    timestamp_s: NDArray[np.float64]
    frame_index: NDArray[np.int64]
    intervals: Intervals
    repairs: tuple[Repair, ...]

    @property
    def n_frames(self) -> int:
        """``T``."""
        return int(self.timestamp_s.shape[0])


@dataclass(frozen=True)
class RowDecoder:
    """Turns one episode's rows into clock, intervals and arm states, with repairs.

    Attributes:
        info: The leaf's ``info.json`` (features, fps, version).
        strict: Raise :class:`RepairError` instead of repairing.
        gap_factor: A timestamp step above ``gap_factor / fps`` is a recording gap.
        quat_norm_tol: Renormalise quaternions whose norm is off 1 by more than this.
        tasks: ``task_index -> task`` of the leaf.
    """

    info: LeafInfo
    strict: bool
    gap_factor: float
    quat_norm_tol: float
    tasks: Mapping[int, str]

    def strict_check(self, repair: Repair, where: str) -> None:
        """Raise :class:`RepairError` for ``repair`` under ``strict``; else do nothing."""
        if self.strict:
            detail = repair.detail if where in repair.detail else f"{where}: {repair.detail}"
            raise RepairError(
                f"{repair.kind}: {detail} (strict=True turns repairs into errors; "
                "without it the reader repairs this and records it)"
            )

    def is_scalar(self, name: str) -> bool:
        """Whether the feature ``name`` is declared a scalar (``shape [1]``)."""
        spec = self.info.features.get(name)
        return name in DEFAULT_FEATURES or (spec is not None and spec.shape in ((1,), ()))

    def to_numpy(self, table: pa.Table, where: str) -> tuple[dict[str, NDArray[Any]], list[Repair]]:
        """Every column of ``table`` as numpy, with the ``singleton_list_column`` repairs.

        See :func:`openh_kin.io.columns.to_numpy`.

        Raises:
            EpisodeRejectedError: a column cannot be converted (ragged lists) or contradicts
                its ``info.json`` declaration (:func:`openh_kin.io.columns.check_declared`).
            RepairError: ``strict`` and a repair was needed.
        """
        out: dict[str, NDArray[Any]] = {}
        repairs: list[Repair] = []
        for name in table.column_names:
            try:
                col = table.column(name)
                arr, rep = to_numpy(col, name, scalar=self.is_scalar(name), where=where)
                spec = self.info.features.get(name)
                check_declared(
                    col,
                    arr,
                    name,
                    dtype=spec.dtype if spec is not None else None,
                    width=int(np.prod(spec.shape)) if spec is not None and spec.shape else None,
                    where=where,
                )
            except FormatError as exc:
                raise EpisodeRejectedError(str(exc)) from exc
            out[name] = arr
            if rep is not None:
                self.strict_check(rep, where)
                repairs.append(rep)
        return out, repairs

    def check_rows(
        self,
        cols: Mapping[str, NDArray[Any]],
        n: int,
        episode_index: int,
        meta: EpisodeMeta | None,
        *,
        where: str,
        source: str,
    ) -> list[Repair]:
        """Reject rows of another episode; a ``length_mismatch`` repair when ``n`` is off.

        Raises:
            EpisodeRejectedError: an ``episode_index`` column holds another episode.
            RepairError: ``strict`` and the length is off.
        """
        repairs: list[Repair] = []
        ep_col = cols.get("episode_index")
        if ep_col is None and source == "file":
            rep = Repair(
                "episode_index_missing",
                f"{where}: no episode_index column; the rows are taken as episode "
                f"{episode_index} from the episode table",
            )
            self.strict_check(rep, where)
            repairs.append(rep)
        if ep_col is not None:
            ep_col = np.asarray(ep_col).reshape(n, -1)[:, 0]
            wrong = ep_col != episode_index
            if wrong.any():
                other = np.unique(ep_col[wrong])
                raise EpisodeRejectedError(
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
            self.strict_check(rep, where)
            repairs.append(rep)
        return repairs

    def clock(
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
            self.strict_check(rep, where)
            repairs.append(rep)
        fps = self.info.fps
        if "timestamp" in cols:
            ts_raw = np.asarray(cols["timestamp"]).reshape(n, -1)[:, 0]
            ts, rep_ts = repair_timestamps(ts_raw, fi, fps)
            if rep_ts is not None:
                rep_ts = Repair(rep_ts.kind, f"{where}: {rep_ts.detail}", rep_ts.count)
                self.strict_check(rep_ts, where)
                repairs.append(rep_ts)
        else:
            ts = (fi - fi[0]).astype(np.float64) / fps
            rep = Repair(
                "timestamps_missing", f"{where}: no timestamp column; frame_index/fps used"
            )
            self.strict_check(rep, where)
            repairs.append(rep)
        return np.asarray(ts, dtype=np.float64), fi, repairs

    def arm_states(
        self, cols: Mapping[str, NDArray[Any]], src: ArmSource, arm: str, where: str
    ) -> tuple[ArmStates, list[Repair]]:
        """One arm's states from the columns, with the repairs made (``strict`` not applied).

        Quaternions are put in ``xyzw`` order and renormalised when their norm is off 1 by
        more than ``quat_norm_tol``; zero quaternions (norm below
        :data:`~openh_kin.quaternion.ZERO_NORM_TOL`), non-finite ones and non-finite
        positions or jaws mark their frames invalid.
        """
        repairs: list[Repair] = []
        pos = src.position.gather(cols)
        q = src.quaternion.gather(cols)[:, list(src.to_xyzw)]
        jaw = src.jaw.gather(cols)[:, 0]
        norm = np.sqrt(np.sum(q * q, axis=1))
        finite_q = np.all(np.isfinite(q), axis=1)
        bad_q = ~finite_q | ~(norm >= ZERO_NORM_TOL)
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

    def task(
        self, meta: EpisodeMeta | None, cols: Mapping[str, NDArray[Any]], tbl: pa.Table
    ) -> str:
        """The episode's task: from the episode table, else ``task_index``, else the rows."""
        if meta is not None and meta.tasks:
            return meta.tasks[0]
        ti = cols.get("task_index")
        if ti is not None and ti.size:
            t = self.tasks.get(int(np.asarray(ti).reshape(len(ti), -1)[0, 0]))
            if t is not None:
                return t
        return first_str(tbl, TASK_COLUMN)

    def intervals(
        self, timestamp_s: NDArray[np.float64], frame_index: NDArray[np.int64]
    ) -> Intervals:
        """Gap-aware intervals of a repaired clock (``gap_factor`` frame periods)."""
        return Intervals.from_timestamps(
            timestamp_s, self.info.fps, frame_index=frame_index, gap_factor=self.gap_factor
        )


def first_str(tbl: pa.Table, name: str) -> str:
    """The first row's value of string column ``name`` (``""`` when absent or null)."""
    if name not in tbl.column_names or tbl.num_rows == 0:
        return ""
    col = tbl.column(name)
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
        col = pa.chunked_array([c.flatten() for c in col.chunks], type=col.type.value_type)
    v = col[0].as_py() if len(col) else None
    return "" if v is None else str(v)
