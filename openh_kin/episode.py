"""Episodes of two dVRK arms, with gap-aware recording intervals, in SI units.

Conventions (stated once here, tested in ``tests/test_episode.py``):

* Units are SI: metres, radians, seconds; names carry them (``position_m``, ``jaw_rad``,
  ``timestamp_s``).
* Quaternions are scalar-last ``xyzw`` (see :mod:`openh_kin.quaternion`).
* Arms are always ordered ``ARMS = ("psm1", "psm2")``; stacked arrays are ``(A, T, ...)``.
* An *interval* is a maximal run of frames with no recording gap. Motion pairs (consecutive
  frames), temporal convolutions, path length and jerk never cross an interval boundary.
  ``Intervals.pair_mask[t]`` is true when frames ``t`` and ``t + 1`` are in one interval.
* A recording clock is *broken* (see :func:`timestamps_broken`) when it cannot be trusted for
  gap detection; it is then replaced by ``frame_index / fps`` before gaps are looked for, so a
  broken clock is never mistaken for a gap, and the repair is recorded.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError, FormatError

if TYPE_CHECKING:
    from openh_kin.trajectory import Trajectory

__all__ = [
    "ARMS",
    "DEFAULT_GAP_FACTOR",
    "MOTION_CLASSES",
    "ArmStates",
    "Episode",
    "Intervals",
    "Repair",
    "check_gap_factor",
    "episode_key",
    "find_runs",
    "repair_timestamps",
    "timestamps_broken",
]

ARMS: tuple[str, str] = ("psm1", "psm2")
"""Arm order of every stacked array: ``(A, T, ...)`` with ``A = 0`` for PSM1."""

MOTION_CLASSES: tuple[str, ...] = (
    "idle",
    "open_jaw_motion",
    "jaw_closing",
    "closed_jaw_motion",
    "jaw_opening",
)
"""The paper's five motion classes; a class label is an index into this tuple.

Used by the synthetic ground truth (:mod:`openh_kin.synth`) and the motion classes and
segmentation (:mod:`openh_kin.metrics.classes`, :mod:`openh_kin.models.mstcn`),
so both always number the classes the same way.
"""

DEFAULT_GAP_FACTOR = 1.5
"""A timestamp step larger than this many frame periods ``1/fps`` is a recording gap."""

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def episode_key(leaf: str, episode_index: int) -> str:
    """The episode key ``f"{leaf}/episode_{episode_index:06d}"`` used by every file we write.

    ``leaf`` is the leaf path relative to the Open-H root (``Surgical/jhu/lcsr/arcade/cautery``);
    splits, manifests, offsets and stores all key episodes this way, so it is built only here.
    """
    return f"{leaf}/episode_{int(episode_index):06d}"


def find_runs(labels: NDArray[Any], keep: NDArray[np.bool_] | None = None) -> IntArray:
    """Maximal runs of equal consecutive ``labels``, as half-open ``(start, stop)`` rows.

    The one run-finder of the library (intervals, metrics, segments, smoothing, inventories).

    Args:
        labels: ``(T,)`` values (interval ids, class labels...); a run is a stretch of equal
            consecutive values.
        keep: Optional ``(T,)`` bool; frames where it is false belong to no run and end the run
            they interrupt (so two kept frames on either side of a dropped one are never joined).

    Returns:
        ``(K, 2)`` int64 ``(start, stop)`` in increasing order; ``K = 0`` when nothing is kept.
    """
    lab = np.asarray(labels)
    n = lab.shape[0]
    if lab.ndim != 1:
        raise ValueError(f"labels must be 1-D, got shape {lab.shape}")
    k = np.ones(n, dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
    if k.shape != (n,):
        raise ValueError(f"keep has shape {k.shape}, expected ({n},)")
    if n == 0:
        return np.zeros((0, 2), dtype=np.int64)
    same = np.zeros(n, dtype=bool)
    same[1:] = (lab[1:] == lab[:-1]) & k[1:] & k[:-1]
    starts = np.flatnonzero(k & ~same)
    # a run ends before the next start or before the first dropped frame after it
    ends_mask = np.zeros(n, dtype=bool)
    ends_mask[:-1] = k[:-1] & ~same[1:]
    ends_mask[-1] = k[-1]
    stops = np.flatnonzero(ends_mask) + 1
    return np.stack([starts, stops], axis=1).astype(np.int64)


@dataclass(frozen=True)
class Repair:
    """One repair the reader made to an episode (or a leaf), recorded and countable.

    Attributes:
        kind: Stable machine-readable name, e.g. ``"timestamps_broken"``,
            ``"quaternion_renormalized"``, ``"singleton_list_column"``.
        detail: Human-readable sentence with the value found and what was done.
        count: How many values (frames, columns) the repair touched.
    """

    kind: str
    detail: str
    count: int = 1

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"kind": self.kind, "detail": self.detail, "count": self.count}


def timestamps_broken(timestamp_s: NDArray[Any], fps: float) -> str | None:
    """Say why a recording clock cannot be trusted, or return ``None`` when it can.

    A clock ``(T,)`` is broken when any of these holds (the workaround used by groups that load
    Open-H, made precise):

    * a value is not finite;
    * the first value exceeds ``1e6`` s (Unix epoch seconds, often stored as float32 with a
      resolution of about 128 s so that frames share values);
    * it is not strictly increasing (constant or non-monotonic);
    * fewer than half of its values are unique;
    * its range is below ``0.9 (T - 1) / fps`` (compressed or near-zero clock; a clock with real
      gaps only ever spans *more* than ``(T - 1) / fps``);
    * its mean spacing exceeds ``10 / fps``.

    Args:
        timestamp_s: Timestamps of one episode in seconds, shape ``(T,)``.
        fps: Nominal frame rate of the leaf (frames per second, > 0).

    Returns:
        A short reason naming the value found, or ``None`` for a usable clock.
    """
    ts = np.asarray(timestamp_s, dtype=np.float64)
    n = ts.shape[0]
    if n == 0:
        return None
    if not np.all(np.isfinite(ts)):
        return f"{int(np.sum(~np.isfinite(ts)))} non-finite timestamps"
    if ts[0] > 1e6:
        return f"first timestamp {ts[0]:.6g} s looks like Unix epoch seconds"
    if n < 2:
        return None
    d = np.diff(ts)
    if np.any(d <= 0):
        bad = int(np.sum(d <= 0))
        return f"timestamps not strictly increasing ({bad} of {n - 1} steps <= 0)"
    if np.unique(ts).size < n / 2:
        return f"only {np.unique(ts).size} of {n} timestamps are unique"
    span = float(ts[-1] - ts[0])
    if span < 0.9 * (n - 1) / fps:
        return (
            f"timestamps span {span:.6g} s, less than 0.9*(T-1)/fps = {0.9 * (n - 1) / fps:.6g} s"
        )
    if float(np.mean(d)) > 10.0 / fps:
        return (
            f"mean timestamp spacing {float(np.mean(d)):.6g} s exceeds 10/fps = {10.0 / fps:.6g} s"
        )
    return None


def check_gap_factor(gap_factor: object) -> float:
    """``gap_factor`` as a float when it is a finite number > 1, else :class:`ArgumentError`.

    A step above ``gap_factor / fps`` is a recording gap; 1 or less would make every step a
    gap and NaN none (or all), so both are refused.
    """
    if (
        isinstance(gap_factor, bool)
        or not isinstance(gap_factor, (int, float, np.number))
        or not math.isfinite(float(gap_factor))
        or float(gap_factor) <= 1.0
    ):
        raise ArgumentError(
            f"gap_factor={gap_factor!r} must be a finite number > 1 (a factor of the frame "
            f"period 1/fps; the default is {DEFAULT_GAP_FACTOR:g})"
        )
    return float(gap_factor)


def repair_timestamps(
    timestamp_s: NDArray[Any], frame_index: NDArray[Any], fps: float
) -> tuple[FloatArray, Repair | None]:
    """Return usable timestamps ``(T,)`` in seconds and the repair made, if any.

    A broken clock (:func:`timestamps_broken`) is replaced by ``frame_index / fps`` measured from
    the episode's first frame index, so frame-index jumps still show as gaps; the repair says
    when ``frame_index`` has no jump, since gaps then cannot be detected at all (converter-made
    leaves with a float32 epoch clock). A sound clock is
    returned as float64, measured from its first value.
    """
    ts = np.asarray(timestamp_s, dtype=np.float64)
    reason = timestamps_broken(ts, fps)
    if reason is None:
        return (ts - ts[0]) if ts.size else ts.copy(), None
    fi = np.asarray(frame_index, dtype=np.int64)
    fixed = (fi - (fi[0] if fi.size else 0)).astype(np.float64) / float(fps)
    jumps = int(np.sum(np.diff(fi) > 1)) if fi.size > 1 else 0
    if jumps:
        gaps = f"gaps are found only from the {jumps} frame_index jumps"
    else:
        gaps = (
            "gaps could not be detected in this episode (frame_index runs 0..T-1 without a "
            "jump, so a dropped run of frames is invisible)"
        )
    return fixed, Repair(
        kind="timestamps_broken",
        detail=f"{reason}; replaced by frame_index/fps; {gaps}",
        count=int(ts.size),
    )


@dataclass(frozen=True, eq=False)
class Intervals:
    """Maximal gap-free runs of frames of one episode.

    Attributes:
        interval_id: ``(T,)`` int64, ``0, 0, ..., 1, 1, ...``: which interval each frame is in.
            Ids are consecutive from 0 and non-decreasing.
    """

    interval_id: IntArray

    def __post_init__(self) -> None:
        ids = np.asarray(self.interval_id, dtype=np.int64)
        if ids.ndim != 1:
            raise FormatError(f"interval_id must be 1-D, got shape {ids.shape}")
        if ids.size:
            d = np.diff(ids)
            if ids[0] != 0 or np.any((d != 0) & (d != 1)):
                raise FormatError(
                    "interval_id must start at 0 and step by 0 or 1, "
                    f"got {ids[:10].tolist()}{'...' if ids.size > 10 else ''}"
                )
        ids.setflags(write=False)
        object.__setattr__(self, "interval_id", ids)

    # -- constructors -------------------------------------------------------------------
    @classmethod
    def single(cls, n_frames: int) -> Intervals:
        """One interval covering ``n_frames`` frames."""
        return cls(np.zeros(n_frames, dtype=np.int64))

    @classmethod
    def from_pair_mask(cls, pair_mask: NDArray[np.bool_]) -> Intervals:
        """From a ``(T-1,)`` mask that is true where frames ``t`` and ``t+1`` are joined."""
        pm = np.asarray(pair_mask, dtype=bool)
        ids = np.concatenate([[0], np.cumsum(~pm)]).astype(np.int64)
        return cls(ids)

    @classmethod
    def from_runs(cls, runs: Sequence[tuple[int, int]] | NDArray[Any], n_frames: int) -> Intervals:
        """From half-open ``(start, stop)`` runs that tile ``range(n_frames)`` in order."""
        r = np.asarray(runs, dtype=np.int64).reshape(-1, 2)
        if n_frames == 0 and r.size == 0:
            return cls(np.zeros(0, dtype=np.int64))
        if (
            r[0, 0] != 0
            or r[-1, 1] != n_frames
            or np.any(r[1:, 0] != r[:-1, 1])
            or np.any(r[:, 1] <= r[:, 0])
        ):
            raise FormatError(f"runs {r.tolist()} do not tile range({n_frames}) in order")
        return cls(np.repeat(np.arange(r.shape[0], dtype=np.int64), r[:, 1] - r[:, 0]))

    @classmethod
    def from_timestamps(
        cls,
        timestamp_s: NDArray[Any],
        fps: float,
        *,
        frame_index: NDArray[Any] | None = None,
        gap_factor: float = DEFAULT_GAP_FACTOR,
    ) -> Intervals:
        """Detect recording gaps from (already repaired) timestamps and frame indices.

        A gap lies between frames ``t`` and ``t + 1`` when the timestamp step exceeds
        ``gap_factor / fps`` or the frame index does not step by exactly one.

        Args:
            timestamp_s: ``(T,)`` seconds; repair broken clocks first (:func:`repair_timestamps`).
            fps: Nominal frame rate (> 0).
            frame_index: Optional ``(T,)`` int frame indices.
            gap_factor: Threshold in frame periods (> 1).
        """
        check_gap_factor(gap_factor)
        ts = np.asarray(timestamp_s, dtype=np.float64)
        if ts.size < 2:
            return cls.single(ts.size)
        joined = np.diff(ts) <= gap_factor / float(fps)
        if frame_index is not None:
            joined &= np.diff(np.asarray(frame_index, dtype=np.int64)) == 1
        return cls.from_pair_mask(joined)

    # -- views ----------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.interval_id.shape[0])

    @property
    def n_intervals(self) -> int:
        """Number of intervals (0 for an empty episode)."""
        return int(self.interval_id[-1]) + 1 if self.interval_id.size else 0

    @property
    def n_gaps(self) -> int:
        """Number of recording gaps, ``n_intervals - 1`` (0 when empty)."""
        return max(self.n_intervals - 1, 0)

    @property
    def runs(self) -> IntArray:
        """``(K, 2)`` int64 half-open ``(start, stop)`` frame ranges of the intervals."""
        return find_runs(self.interval_id)

    @property
    def lengths(self) -> IntArray:
        """``(K,)`` frames per interval."""
        r = self.runs
        return (r[:, 1] - r[:, 0]).astype(np.int64)

    @property
    def pair_mask(self) -> BoolArray:
        """``(T-1,)`` bool: true where frames ``t`` and ``t+1`` are a motion pair (the set A)."""
        ids = self.interval_id
        if ids.size < 2:
            return np.zeros(0, dtype=bool)
        return np.asarray(np.diff(ids) == 0)

    @property
    def gap_after(self) -> IntArray:
        """Frame indices ``t`` with a gap between ``t`` and ``t + 1``."""
        return np.flatnonzero(~self.pair_mask).astype(np.int64)

    def split(self, array: NDArray[Any], axis: int = 0) -> list[NDArray[Any]]:
        """Split ``array`` along ``axis`` (length ``T``) into one view per interval."""
        a = np.asarray(array)
        if a.shape[axis] != self.n_frames:
            raise ValueError(
                f"array has {a.shape[axis]} frames on axis {axis}, intervals have {self.n_frames}"
            )
        return np.split(a, self.runs[1:, 0], axis=axis) if self.n_frames else []

    def __iter__(self) -> Iterator[slice]:
        """Iterate over the intervals as frame slices."""
        for start, stop in self.runs:
            yield slice(int(start), int(stop))

    def select(self, keep: NDArray[np.bool_]) -> Intervals:
        """Intervals of the frames where ``keep`` ``(T,)`` is true.

        Dropping frames opens a gap wherever a dropped frame stood, so motion pairs never
        join frames that were not consecutive.
        """
        k = np.asarray(keep, dtype=bool)
        if k.shape != (self.n_frames,):
            raise ValueError(f"keep has shape {k.shape}, expected ({self.n_frames},)")
        idx = np.flatnonzero(k)
        if idx.size < 2:
            return Intervals.single(idx.size)
        joined = (np.diff(idx) == 1) & (np.diff(self.interval_id[idx]) == 0)
        return Intervals.from_pair_mask(joined)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Intervals) and np.array_equal(self.interval_id, other.interval_id)

    def __hash__(self) -> int:
        return hash(self.interval_id.tobytes())

    def __repr__(self) -> str:
        return f"Intervals(n_frames={self.n_frames}, lengths={self.lengths.tolist()})"


def _frozen(a: NDArray[Any], dtype: Any) -> NDArray[Any]:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class ArmStates:
    """Recorded states of one arm over an episode.

    Attributes:
        position_m: ``(T, 3)`` float64 tool-tip position in the arm's base frame (camera frame
            for the JHU dVRK leaves), metres.
        quat_xyzw: ``(T, 4)`` float64 unit orientation quaternion, scalar last.
        jaw_rad: ``(T,)`` float64 jaw opening angle, radians.
        valid: ``(T,)`` bool; false where the recorded state is unusable (e.g. a zero
            quaternion or a non-finite value). Invalid frames keep their raw values.
    """

    position_m: FloatArray
    quat_xyzw: FloatArray
    jaw_rad: FloatArray
    valid: BoolArray

    def __post_init__(self) -> None:
        p = _frozen(self.position_m, np.float64)
        q = _frozen(self.quat_xyzw, np.float64)
        j = _frozen(self.jaw_rad, np.float64)
        v = _frozen(self.valid, bool)
        t = p.shape[0]
        if p.shape != (t, 3) or q.shape != (t, 4) or j.shape != (t,) or v.shape != (t,):
            raise FormatError(
                "ArmStates shapes must be position (T,3), quat (T,4), jaw (T,), valid (T,); got "
                f"{p.shape}, {q.shape}, {j.shape}, {v.shape}"
            )
        for name, value in (("position_m", p), ("quat_xyzw", q), ("jaw_rad", j), ("valid", v)):
            object.__setattr__(self, name, value)

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.position_m.shape[0])

    def take(self, index: NDArray[Any] | slice) -> ArmStates:
        """States at the given frames (an index array or slice)."""
        return ArmStates(
            self.position_m[index], self.quat_xyzw[index], self.jaw_rad[index], self.valid[index]
        )

    def state8(self) -> FloatArray:
        """``(T, 8)`` stacked ``[position_m (3), quat_xyzw (4), jaw_rad (1)]``."""
        return np.concatenate([self.position_m, self.quat_xyzw, self.jaw_rad[:, None]], axis=1)


@dataclass(frozen=True, eq=False)
class Episode:
    """One released recording window of a leaf, both arms, in SI units.

    Attributes:
        key: Unique id ``"<leaf>/episode_<index:06d>"``; stable across runs and used by splits,
            offsets and feature stores.
        leaf: Leaf path relative to the Open-H root
            (``Surgical/jhu/lcsr/arcade/cholecystectomy``), or the
            leaf folder's name when no root is known.
        episode_index: The leaf's ``episode_index``.
        fps: Nominal frame rate of the leaf.
        timestamp_s: ``(T,)`` float64 seconds from the first frame (repaired if broken).
        frame_index: ``(T,)`` int64 as stored.
        arms: ``{"psm1": ArmStates, "psm2": ArmStates}``.
        intervals: Gap-aware recording intervals.
        task: Task string of the episode (first task when several).
        tools: Tool name per arm (``""`` when the leaf has no tool columns).
        cohort: Cohort name when read through a cohort, else ``None``.
        repairs: Repairs made while reading.
        flags: Conditions that do not stop reading but matter downstream, e.g.
            ``"missing_video:observation.images.endoscope.left"``.
        provenance: Where it came from: file paths, format version, column mapping.
    """

    key: str
    leaf: str
    episode_index: int
    fps: float
    timestamp_s: FloatArray
    frame_index: IntArray
    arms: Mapping[str, ArmStates]
    intervals: Intervals
    task: str = ""
    tools: Mapping[str, str] = field(default_factory=dict)
    cohort: str | None = None
    repairs: tuple[Repair, ...] = ()
    flags: tuple[str, ...] = ()
    provenance: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        ts = _frozen(self.timestamp_s, np.float64)
        fi = _frozen(self.frame_index, np.int64)
        object.__setattr__(self, "timestamp_s", ts)
        object.__setattr__(self, "frame_index", fi)
        t = ts.shape[0]
        if fi.shape != (t,):
            raise FormatError(f"{self.key}: frame_index has shape {fi.shape}, expected ({t},)")
        if tuple(self.arms) != ARMS:
            raise FormatError(
                f"{self.key}: arms must be exactly {ARMS} in order, got {tuple(self.arms)}"
            )
        for arm, st in self.arms.items():
            if st.n_frames != t:
                raise FormatError(f"{self.key}: arm {arm} has {st.n_frames} frames, timestamps {t}")
        if self.intervals.n_frames != t:
            raise FormatError(
                f"{self.key}: intervals cover {self.intervals.n_frames} frames, not {t}"
            )

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.timestamp_s.shape[0])

    @property
    def duration_s(self) -> float:
        """Time from first to last frame, seconds (0 for fewer than two frames)."""
        return float(self.timestamp_s[-1] - self.timestamp_s[0]) if self.n_frames > 1 else 0.0

    @property
    def position_m(self) -> FloatArray:
        """``(A, T, 3)`` positions, arms in ``ARMS`` order."""
        return np.stack([self.arms[a].position_m for a in ARMS])

    @property
    def quat_xyzw(self) -> FloatArray:
        """``(A, T, 4)`` quaternions."""
        return np.stack([self.arms[a].quat_xyzw for a in ARMS])

    @property
    def jaw_rad(self) -> FloatArray:
        """``(A, T)`` jaw angles."""
        return np.stack([self.arms[a].jaw_rad for a in ARMS])

    @property
    def valid(self) -> BoolArray:
        """``(A, T)`` validity."""
        return np.stack([self.arms[a].valid for a in ARMS])

    def state8(self) -> FloatArray:
        """``(A, T, 8)`` stacked ``[position (3), quaternion (4), jaw (1)]``."""
        return np.stack([self.arms[a].state8() for a in ARMS])

    def trajectory(self) -> Trajectory:
        """The recorded states as the library's one two-arm type (:mod:`openh_kin.trajectory`)."""
        from openh_kin.trajectory import Trajectory

        return Trajectory.from_episode(self)

    def repair_counts(self) -> dict[str, int]:
        """``{kind: count}`` of the repairs made to this episode."""
        out: dict[str, int] = {}
        for r in self.repairs:
            out[r.kind] = out.get(r.kind, 0) + r.count
        return out

    def __repr__(self) -> str:
        return (
            f"Episode(key={self.key!r}, T={self.n_frames}, fps={self.fps:g}, "
            f"intervals={self.intervals.n_intervals}, repairs={len(self.repairs)}, "
            f"flags={list(self.flags)})"
        )
