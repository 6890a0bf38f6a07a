"""The one two-arm state type: states of PSM1 and PSM2 over the frames of one episode.

A :class:`Trajectory` is what a reference (recorded states), a prediction and every metric share:
frozen, with read-only arrays, checked once here. An :class:`~openh_kin.episode.Episode` gives its
recorded states as one (:meth:`Trajectory.from_episode`, or ``episode.trajectory()``); a
method's predictions are Trajectories on the reference's frames; metrics take Trajectories.

Shapes (``A = 2`` arms in ``ARMS`` order, ``T`` frames):

* ``timestamp_s`` ``(T,)`` float64 seconds;
* ``position_m`` ``(A, T, 3)`` float64 metres;
* ``quat_xyzw`` ``(A, T, 4)`` float64 scalar-last quaternions;
* ``jaw_rad`` ``(A, T)`` float64 radians;
* ``interval_id`` ``(T,)`` int64 recording intervals (a change between frames is a gap);
* ``valid`` ``(A, T)`` bool; false frames are excluded from scoring (as if non-finite).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from openh_kin.episode import ARMS, Intervals
from openh_kin.errors import FormatError

if TYPE_CHECKING:
    from openh_kin.episode import Episode

__all__ = ["Trajectory"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def _readonly(a: ArrayLike, dtype: Any) -> NDArray[Any]:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


def _interval_ids(interval_id: ArrayLike | Intervals, n: int, key: str) -> IntArray:
    if isinstance(interval_id, Intervals):
        ids = interval_id.interval_id
    else:
        ids = np.asarray(interval_id)
        if ids.size and not np.issubdtype(ids.dtype, np.integer):
            raise FormatError(f"{key}: interval_id must be integers, got dtype {ids.dtype}")
    if ids.shape != (n,):
        raise FormatError(f"{key}: interval_id must have shape ({n},), got {ids.shape}")
    return _readonly(ids, np.int64)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """States of both arms over one episode (a reference or a reconstruction).

    Attributes:
        key: Episode key (``"<leaf>/episode_NNNNNN"``).
        timestamp_s: ``(T,)`` seconds.
        position_m: ``(A, T, 3)`` metres, arms in ``ARMS`` order.
        quat_xyzw: ``(A, T, 4)`` scalar-last quaternions.
        jaw_rad: ``(A, T)`` radians.
        interval_id: ``(T,)`` int64 recording intervals (a change is a gap); an
            :class:`~openh_kin.episode.Intervals` is accepted too.
        valid: ``(A, T)`` bool; false frames are excluded. Empty (the default) means all true.

    Raises:
        FormatError: A shape does not match ``T`` and ``A``.
    """

    key: str
    timestamp_s: FloatArray
    position_m: FloatArray
    quat_xyzw: FloatArray
    jaw_rad: FloatArray
    interval_id: IntArray
    valid: BoolArray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))

    def __post_init__(self) -> None:
        ts = _readonly(self.timestamp_s, np.float64)
        if ts.ndim != 1:
            raise FormatError(f"{self.key}: timestamp_s must be (T,), got shape {ts.shape}")
        t = ts.shape[0]
        a = len(ARMS)
        p = _readonly(self.position_m, np.float64)
        q = _readonly(self.quat_xyzw, np.float64)
        j = _readonly(self.jaw_rad, np.float64)
        ids = _interval_ids(self.interval_id, t, self.key)
        v = np.asarray(self.valid, dtype=bool)
        v = _readonly(np.ones((a, t), dtype=bool) if v.size == 0 and t else v, bool)
        if t == 0 and v.size == 0:
            v = _readonly(np.zeros((a, 0), dtype=bool), bool)
        if p.shape != (a, t, 3) or q.shape != (a, t, 4) or j.shape != (a, t) or v.shape != (a, t):
            raise FormatError(
                f"{self.key}: expected position (2,{t},3), quat (2,{t},4), jaw (2,{t}), valid "
                f"(2,{t}); got {p.shape}, {q.shape}, {j.shape}, {v.shape}"
            )
        for name, val in (
            ("timestamp_s", ts),
            ("position_m", p),
            ("quat_xyzw", q),
            ("jaw_rad", j),
            ("interval_id", ids),
            ("valid", v),
        ):
            object.__setattr__(self, name, val)

    @classmethod
    def from_episode(cls, episode: Episode) -> Trajectory:
        """The recorded states of an :class:`~openh_kin.episode.Episode`."""
        return cls(
            key=episode.key,
            timestamp_s=episode.timestamp_s,
            position_m=episode.position_m,
            quat_xyzw=episode.quat_xyzw,
            jaw_rad=episode.jaw_rad,
            interval_id=episode.intervals.interval_id,
            valid=episode.valid,
        )

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.timestamp_s.shape[0])

    @property
    def intervals(self) -> Intervals:
        """The recording intervals as :class:`~openh_kin.episode.Intervals` (ids from 0)."""
        return Intervals.from_pair_mask(np.diff(self.interval_id) == 0)

    def frame_ok(self) -> BoolArray:
        """``(A, T)``: valid and every value finite."""
        return np.asarray(
            self.valid
            & np.all(np.isfinite(self.position_m), axis=-1)
            & np.all(np.isfinite(self.quat_xyzw), axis=-1)
            & np.isfinite(self.jaw_rad)
            & np.isfinite(self.timestamp_s)[None, :],
            dtype=bool,
        )

    def with_invalid_as_nan(self) -> Trajectory:
        """The same trajectory with invalid frames' states replaced by NaN (all valid)."""
        v = self.valid
        return Trajectory(
            key=self.key,
            timestamp_s=self.timestamp_s,
            position_m=np.where(v[..., None], self.position_m, np.nan),
            quat_xyzw=np.where(v[..., None], self.quat_xyzw, np.nan),
            jaw_rad=np.where(v, self.jaw_rad, np.nan),
            interval_id=self.interval_id,
        )

    def __repr__(self) -> str:
        n_int = int(np.count_nonzero(np.diff(self.interval_id))) + 1 if self.n_frames else 0
        return f"Trajectory(key={self.key!r}, T={self.n_frames}, intervals={n_int})"
