"""Pair video frames with recorded states under an offset: :func:`apply_offsets`.

Convention (docs/conventions.md, tested in ``tests/sync/test_sync_align.py``): ``offset_frames =
k`` means video frame ``t`` (episode row ``t``) shows the arm state recorded ``k`` frame periods
later on the **repaired recording clock**. The clock is counted in whole frame periods
(:func:`recording_clock`): one period per row inside a recording interval, and across a gap the
timestamp jump rounded to whole periods. Pairing is by clock, never by ``frame_index`` arithmetic
alone, so both gap encodings work: leaves where ``frame_index`` jumps with the timestamp (the
synthetic generator) and leaves made by Open-H's own converter, where ``frame_index`` stays
``0..T-1`` and only ``timestamp`` jumps.

A partner state exists only where a row was recorded at that clock value: a video frame whose
partner falls before the first row, after the last row or inside a recording gap has none and is
dropped. A fractional offset interpolates between the two recorded neighbours (position and jaw
linearly, the quaternion by slerp), and only when both lie in one recording interval, so no state
is ever interpolated across a gap.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin import quaternion as quat
from openh_kin.episode import ARMS, ArmStates, Episode, Intervals
from openh_kin.errors import ArgumentError

__all__ = [
    "INTEGER_TOL",
    "Aligned",
    "apply_offsets",
    "check_row_ranges",
    "clock_lookup",
    "recording_clock",
    "slerp",
    "split_offset",
]

INTEGER_TOL = 1e-9
"""An offset within this many frames of an integer is applied as that integer (a pure shift)."""

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def recording_clock(episode: Episode) -> IntArray:
    """``(T,)`` int64: the recording clock of each row in whole frame periods, row 0 at 0.

    Inside a recording interval consecutive rows are one period apart (an interval's timestamp
    steps are at most ``gap_factor`` periods and its frame index steps by one). Between
    intervals the clock advances by the timestamp step rounded to whole periods, at least one,
    so the clock is strictly increasing. ``episode.timestamp_s`` is already repaired (a broken
    clock was replaced by ``frame_index / fps`` when the episode was read), so a leaf whose
    ``frame_index`` stays ``0..T-1`` across a gap still gets the gap from its timestamps.
    """
    n = episode.n_frames
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    steps = np.ones(n - 1, dtype=np.int64)
    gaps = episode.intervals.gap_after
    if gaps.size:
        dt = episode.timestamp_s[gaps + 1] - episode.timestamp_s[gaps]
        periods = np.rint(dt * float(episode.fps))
        steps[gaps] = np.maximum(np.nan_to_num(periods, nan=1.0), 1.0).astype(np.int64)
    return np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)


def clock_lookup(clock: IntArray, values: NDArray[Any]) -> IntArray:
    """Rows recorded at the clock ``values`` (any shape, int64), ``-1`` where no row was.

    ``clock`` is the strictly increasing ``(T,)`` output of :func:`recording_clock`.
    """
    v = np.asarray(values, dtype=np.int64)
    if clock.size == 0:
        return np.full(v.shape, -1, dtype=np.int64)
    pos = np.clip(np.searchsorted(clock, v), 0, clock.size - 1)
    return np.where(clock[pos] == v, pos, -1).astype(np.int64)


def slerp(q0: FloatArray, q1: FloatArray, weight: FloatArray) -> FloatArray:
    """Spherical linear interpolation of unit ``xyzw`` quaternions ``(N, 4)``, ``weight`` ``(N,)``.

    ``q(w) = q0 ⊗ exp(w log(q0⁻¹ ⊗ q1))``: the shortest rotation path (``q1`` is taken in
    ``q0``'s hemisphere), ``q(0) = q0``, ``q(1) = ±q1``; the result lies in ``q0``'s hemisphere.
    """
    a = np.asarray(quat.normalize(np.asarray(q0, dtype=np.float64)))
    b = np.asarray(quat.normalize(np.asarray(q1, dtype=np.float64)))
    w = np.asarray(weight, dtype=np.float64)
    rel = np.asarray(quat.multiply(quat.inverse(a), b))
    step = np.asarray(quat.from_rotvec(np.asarray(quat.to_rotvec(rel)) * w[..., None]))
    return np.asarray(quat.align_hemisphere(np.asarray(quat.multiply(a, step)), a))


def check_row_ranges(
    ranges: Sequence[tuple[int, int]] | NDArray[Any], n_frames: int, *, where: str
) -> IntArray:
    """Validate half-open ``[start, stop)`` row ranges; return them ``(K, 2)`` int64, sorted.

    Raises:
        ArgumentError: A range is not two integers with ``0 <= start < stop <= n_frames``, or
            two ranges overlap.
    """
    r = np.asarray(ranges, dtype=np.float64).reshape(-1, 2) if len(ranges) else np.zeros((0, 2))
    if r.size and (not np.all(np.isfinite(r)) or np.any(r != np.round(r))):
        raise ArgumentError(f"{where}: retained ranges {np.asarray(ranges).tolist()} must be ints")
    ri = r.astype(np.int64)
    ri = ri[np.argsort(ri[:, 0], kind="stable")] if ri.size else ri
    for start, stop in ri:
        if not 0 <= start < stop <= n_frames:
            raise ArgumentError(
                f"{where}: retained range [{start}, {stop}) is not within the episode's "
                f"{n_frames} rows (need 0 <= start < stop <= {n_frames})"
            )
    if ri.shape[0] > 1 and np.any(ri[1:, 0] < ri[:-1, 1]):
        raise ArgumentError(f"{where}: retained ranges {ri.tolist()} overlap")
    return ri


@dataclass(frozen=True, eq=False)
class Aligned:
    """Video frames of one episode paired with the states they show.

    Attributes:
        rows: ``(N,)`` int64 video-frame rows kept, increasing (index into landmark-store arrays
            and into the input episode's rows).
        episode: The paired states as an :class:`~openh_kin.episode.Episode` with ``n_frames =
            N``: ``timestamp_s`` and ``frame_index`` are the kept video frames' (unchanged, so
            they still match the video), the arm states are the partners (interpolated for a
            fractional offset), ``valid`` is false where a partner state used is invalid, and the
            intervals are re-derived: a dropped video frame, a recording gap between two video
            frames or between their partners opens a gap. Key, leaf, task, tools, cohort,
            repairs and flags are the input's; ``provenance["offset_frames"]`` records the
            offset applied (not as a repair: the recorded states are not changed).
        partner_rows: ``(N, 2)`` int64 recorded rows interpolated for each kept frame (lower,
            upper); equal for an integer offset.
        partner_weight: ``(N,)`` float64 weight of the upper row, in ``[0, 1)`` (0 for an
            integer offset).
    """

    rows: IntArray
    episode: Episode
    partner_rows: IntArray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    partner_weight: FloatArray = field(default_factory=lambda: np.zeros(0, dtype=np.float64))

    @property
    def n_frames(self) -> int:
        """Kept frames ``N``."""
        return int(self.rows.shape[0])


def split_offset(offset: float) -> tuple[int, float]:
    """``(base, frac)`` with ``offset = base + frac``, ``frac`` in ``[0, 1)`` (frames).

    An offset within ``INTEGER_TOL`` of an integer is that integer (``frac = 0``).
    """
    nearest = float(np.rint(offset))
    if abs(offset - nearest) <= INTEGER_TOL:
        return int(nearest), 0.0
    base = int(np.floor(offset))
    return base, float(offset - base)


def _partners(
    episode: Episode, offset: float, keep: NDArray[np.bool_]
) -> tuple[IntArray, IntArray, IntArray, float]:
    """Kept rows, their lower and upper partner rows and the interpolation weight."""
    clock = recording_clock(episode)
    base, frac = split_offset(offset)
    lo = clock_lookup(clock, clock + base)
    ok = keep & (lo >= 0)
    if frac > 0.0:
        hi = clock_lookup(clock, clock + base + 1)
        ids = episode.intervals.interval_id
        same = (hi >= 0) & (ids[np.maximum(lo, 0)] == ids[np.maximum(hi, 0)])
        ok &= same
    else:
        hi = lo
    rows = np.flatnonzero(ok).astype(np.int64)
    return rows, lo[rows], hi[rows], frac


def apply_offsets(
    episode: Episode,
    offset_frames: float,
    *,
    retained: Sequence[tuple[int, int]] | None = None,
) -> Aligned:
    """Pair each video frame of ``episode`` with the state it shows under ``offset_frames``.

    Args:
        episode: The episode as read (rows = video frames, paired by the released data).
        offset_frames: ``k`` in frame periods (finite; fractional values interpolate).
            Use :attr:`OffsetRecord.applied_offset <openh_kin.sync.OffsetRecord.applied_offset>`
            of an offsets file.
        retained: Optional half-open ``[start, stop)`` video-frame row ranges to keep (from a
            retained-interval manifest, :func:`openh_kin.sync.load_retained`); frames outside
            are dropped.

    Returns:
        :class:`Aligned`: the kept rows and the paired episode. Video frames whose partner
        falls outside the episode, in a recording gap, or (fractional offsets) whose two
        neighbours straddle a gap are dropped, as are frames outside ``retained``.

    Raises:
        ArgumentError: ``offset_frames`` is not finite, or ``retained`` is malformed.
    """
    try:
        offset = float(offset_frames)
    except (TypeError, ValueError):
        raise ArgumentError(
            f"{episode.key}: offset_frames={offset_frames!r} is not a number"
        ) from None
    if not np.isfinite(offset):
        raise ArgumentError(f"{episode.key}: offset_frames={offset_frames!r} must be finite")
    n = episode.n_frames
    keep = np.ones(n, dtype=bool)
    if retained is not None:
        keep[:] = False
        for start, stop in check_row_ranges(retained, n, where=episode.key):
            keep[start:stop] = True
    rows, lo, hi, frac = _partners(episode, offset, keep)
    w = np.full(rows.shape, frac, dtype=np.float64)
    arms: dict[str, ArmStates] = {}
    for arm in ARMS:
        st = episode.arms[arm]
        if frac == 0.0:
            arms[arm] = st.take(lo)
            continue
        pos = (1.0 - frac) * st.position_m[lo] + frac * st.position_m[hi]
        jaw = (1.0 - frac) * st.jaw_rad[lo] + frac * st.jaw_rad[hi]
        valid = st.valid[lo] & st.valid[hi]
        q = st.quat_xyzw[lo].copy()
        if np.any(valid):
            q[valid] = slerp(st.quat_xyzw[lo][valid], st.quat_xyzw[hi][valid], w[valid])
        arms[arm] = ArmStates(pos, q, jaw, valid)
    ids = episode.intervals.interval_id
    if rows.size >= 2:
        joined = (
            (np.diff(rows) == 1)
            & (np.diff(ids[rows]) == 0)
            & (np.diff(lo) == 1)
            & (np.diff(ids[lo]) == 0)
        )
        intervals = Intervals.from_pair_mask(joined)
    else:
        intervals = Intervals.single(rows.size)
    aligned = Episode(
        key=episode.key,
        leaf=episode.leaf,
        episode_index=episode.episode_index,
        fps=episode.fps,
        timestamp_s=episode.timestamp_s[rows],
        frame_index=episode.frame_index[rows],
        arms=arms,
        intervals=intervals,
        task=episode.task,
        tools=dict(episode.tools),
        cohort=episode.cohort,
        repairs=episode.repairs,
        flags=episode.flags,
        provenance={**dict(episode.provenance), "offset_frames": offset},
    )
    return Aligned(
        rows=rows,
        episode=aligned,
        partner_rows=np.stack([lo, hi], axis=1).astype(np.int64),
        partner_weight=w,
    )
