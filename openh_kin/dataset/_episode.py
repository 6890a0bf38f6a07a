"""One episode inside the dataset: paired (:class:`AlignedEpisode`), then ready to slice.

:class:`PreparedEpisode` holds every array of an episode in its final dtype, quaternions
sign-aligned and fields normalised, so that a sample is a slice and a copy of each array
(:func:`cut_sample`). Prepared episodes are what the in-memory and disk caches keep.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import NDArray

from openh_kin.episode import find_runs

if TYPE_CHECKING:
    from ._stats import NormStats

__all__ = [
    "NO_ANCHOR",
    "NUMPY_DTYPES",
    "STATE_BYTES_PER_FRAME",
    "STATE_FLOATS_PER_FRAME",
    "AlignedEpisode",
    "PreparedEpisode",
    "align_quats",
    "cut_sample",
    "estimate_bytes",
    "own",
    "prepare_episode",
    "windows",
]

NO_ANCHOR = np.array([0.0, 0.0, 0.0, 1.0])
"""The sign reference of quaternions without statistics (``w >= 0``)."""

NUMPY_DTYPES: dict[torch.dtype, Any] = {
    torch.float16: np.float16,
    torch.float32: np.float32,
    torch.float64: np.float64,
}
"""The numpy dtype a prepared episode stores for each floating torch dtype."""

STATE_BYTES_PER_FRAME = 8 + 8 + 2 + 8 + 1 + 2 + 2
"""Per frame, besides the floating arrays: timestamp, interval id, C/S masks, video frame,
pair mask, validity and the quaternion sign bits (bytes)."""

STATE_FLOATS_PER_FRAME = 2 * (3 + 4 + 1) + 2 * (3 + 1)
"""Floating values per frame: position, quaternion, jaw per arm, plus their normalised forms."""


@dataclass
class AlignedEpisode:
    """One episode after offsets and retained intervals, with its store fields (numpy)."""

    key: str
    timestamp_s: NDArray[np.float64]
    position_m: NDArray[np.float64]
    quat_xyzw: NDArray[np.float64]
    jaw_rad: NDArray[np.float64]
    valid: NDArray[np.bool_]
    interval_id: NDArray[np.int64]
    video_rows: NDArray[np.int64]
    calibration: NDArray[np.bool_]
    offset_frames: float
    offset_status: str
    fields: dict[str, NDArray[Any]] = field(default_factory=dict)
    features_raw: NDArray[np.float32] | None = None

    @property
    def n_frames(self) -> int:
        return int(self.timestamp_s.shape[0])

    @property
    def center_m(self) -> NDArray[np.float64]:
        """``(2, 3)`` mean valid position per arm (zeros for an arm without valid frames)."""
        out = np.zeros((2, 3))
        for a in range(2):
            v = self.valid[a]
            if v.any():
                out[a] = self.position_m[a][v].mean(axis=0)
        return out

    @property
    def pair_mask(self) -> NDArray[np.bool_]:
        return np.asarray(np.diff(self.interval_id) == 0)


@dataclass
class PreparedEpisode:
    """One episode as samples are cut from it: every array in its final dtype.

    ``frame`` arrays are ``(T, ...)``, ``arm`` arrays ``(2, T, ...)``; quaternions are already
    sign-aligned over the whole episode (``quat_neg`` ``(2, T)``: ``<q, anchor> < 0``, which a
    window starting inside an interval flips), normalised fields already computed, so a sample
    is a slice and a copy of each array.
    """

    n_frames: int
    frame: dict[str, NDArray[Any]]
    arm: dict[str, NDArray[Any]]
    static: dict[str, NDArray[Any]]
    pair_mask: NDArray[np.bool_]
    quat_neg: NDArray[np.bool_]
    meta: dict[str, Any]

    @property
    def nbytes(self) -> int:
        arrays = [*self.frame.values(), *self.arm.values(), *self.static.values()]
        return int(sum(a.nbytes for a in arrays) + self.pair_mask.nbytes + self.quat_neg.nbytes)


def prepare_episode(
    al: AlignedEpisode, stats: NormStats | None, dtype: torch.dtype, meta: dict[str, Any]
) -> PreparedEpisode:
    """Sign alignment, normalisation and dtypes, once per episode (see :class:`PreparedEpisode`).

    ``meta`` becomes the episode's per-sample metadata (key, cohort, fold, split, fps, ...).
    """
    np_dt = NUMPY_DTYPES.get(dtype, np.float32)

    def f(a: Any) -> NDArray[Any]:
        return np.ascontiguousarray(a, dtype=np_dt)

    st = stats
    anchor = st.q_anchor_xyzw if st is not None else None
    quat = align_quats(al.quat_xyzw, al.valid, al.interval_id, anchor)
    ref = np.broadcast_to(NO_ANCHOR if anchor is None else anchor, (2, 4))
    neg = np.einsum("atk,ak->at", quat, ref) < 0
    c = np.ascontiguousarray(al.calibration, dtype=bool)
    frame = {
        "timestamp_s": np.ascontiguousarray(al.timestamp_s, dtype=np.float64),
        "interval_id": np.ascontiguousarray(al.interval_id, dtype=np.int64),
        "calibration_mask": c,
        "scoring_mask": ~c,
        "video_frame": np.ascontiguousarray(al.video_rows, dtype=np.int64),
    }
    arm: dict[str, NDArray[Any]] = {
        "position_m": f(al.position_m),
        "quat_xyzw": f(quat),
        "jaw_rad": f(al.jaw_rad),
        "state_valid": np.ascontiguousarray(al.valid, dtype=bool),
    }
    for name, a in al.fields.items():
        arm[name] = np.ascontiguousarray(a) if a.dtype == bool else f(a)
    static: dict[str, NDArray[Any]] = {}
    if st is not None:
        center = al.center_m
        arm["position_norm"] = f(st.normalize_position(al.position_m, center[:, None, :]))
        arm["jaw_norm"] = f(np.asarray(st.normalize_jaw(al.jaw_rad)))
        static["position_center_m"] = f(center)
        if al.features_raw is not None:
            feats, ok = st.normalize_features(al.features_raw)
            arm["features"] = f(feats)
            arm["features_available"] = np.ascontiguousarray(ok)
    return PreparedEpisode(
        n_frames=al.n_frames,
        frame=frame,
        arm=arm,
        static=static,
        pair_mask=np.asarray(np.diff(frame["interval_id"]) == 0),
        quat_neg=np.ascontiguousarray(neg),
        meta=meta,
    )


def estimate_bytes(frames: int, dtype: torch.dtype, store_features: Sequence[int]) -> int:
    """Bytes of ``frames`` prepared frames in ``dtype`` with stores of these feature counts."""
    item = torch.empty(0, dtype=dtype).element_size()
    per = STATE_BYTES_PER_FRAME + STATE_FLOATS_PER_FRAME * item
    per += sum(2 * n * (2 * item + 1) for n in store_features)
    return int(frames * per)


def windows(p: PreparedEpisode, window_s: float, stride_s: float) -> list[tuple[int, int]]:
    """``[start, stop)`` frames of the windows of ``p``, none crossing an interval boundary.

    ``window_s`` and ``stride_s`` (seconds) are rounded to frames at the episode's fps (at
    least one frame each); a window starts every stride inside each interval long enough.
    """
    fps = float(p.meta["fps"])
    w = max(round(window_s * fps), 1)
    step = max(round(stride_s * fps), 1)
    out = []
    for a, b in find_runs(p.frame["interval_id"]).tolist():
        for s in range(a, b - w + 1, step):
            out.append((s, s + w))
    return out


def cut_sample(p: PreparedEpisode, s: int, e: int, dtype: torch.dtype) -> dict[str, Any]:
    """The arrays of frames ``[s, e)`` of a prepared episode, each copied into its own tensor.

    Interval ids start at 0 in the cut; a window starting inside an interval has its
    quaternions flipped to the anchor's side. Frames and metadata are the caller's to add.
    """
    whole = s == 0 and e == p.n_frames
    post = None if dtype in NUMPY_DTYPES else dtype
    fr = p.frame
    t = own
    ids = fr["interval_id"] if whole else fr["interval_id"][s:e]
    ids_t = t(ids)
    if ids.size and ids[0] != 0:
        ids_t -= int(ids[0])
    out: dict[str, Any] = {
        "timestamp_s": t(fr["timestamp_s"] if whole else fr["timestamp_s"][s:e]),
        "interval_id": ids_t,
        "pair_mask": t(p.pair_mask if whole else p.pair_mask[s : max(e - 1, s)]),
    }
    for name in ("calibration_mask", "scoring_mask", "video_frame"):
        out[name] = t(fr[name] if whole else fr[name][s:e])
    for name, arr in p.arm.items():
        out[name] = t(arr if whole else arr[:, s:e], post)
    for name, arr in p.static.items():
        out[name] = t(arr, post)
    if not whole:  # a window inside an interval starts on the anchor's side
        q = out["quat_xyzw"]
        valid = p.arm["state_valid"][:, s:e]
        for a in range(valid.shape[0]):
            v = valid[a]
            if v.any() and p.quat_neg[a, s + int(np.argmax(v))]:
                m = torch.from_numpy(v)
                q[a, m] = -q[a, m]
    return out


def own(a: NDArray[Any], dtype: torch.dtype | None = None) -> torch.Tensor:
    """A tensor owning a copy of ``a`` (a sample never aliases the cached episode)."""
    out = torch.from_numpy(a.copy())
    return out if dtype is None or not out.is_floating_point() else out.to(dtype)


def align_quats(
    quat: NDArray[np.float64],
    valid: NDArray[np.bool_],
    interval_id: NDArray[np.int64],
    anchor: NDArray[np.float64] | None,
) -> NDArray[np.float64]:
    """Quaternions ``(2, T, 4)`` with signs aligned to the anchor and continuous in intervals.

    Each interval's first valid frame gets ``<q, anchor> >= 0`` (``w >= 0`` without an anchor);
    the interval's later valid frames are made hemisphere-continuous from it (consecutive valid
    frames ``<q_t, q_{t-1}> >= 0``, as :func:`~openh_kin.quaternion.align_hemisphere`); invalid
    frames are left as they are. Vectorised over the frames: one pass per arm.
    """
    out = np.array(quat, dtype=np.float64, copy=True)
    for a in range(out.shape[0]):
        idx = np.flatnonzero(valid[a])
        if idx.size == 0:
            continue
        ref = NO_ANCHOR if anchor is None else anchor[a]
        q = out[a, idx]
        ids = interval_id[idx]
        start = np.ones(idx.size, dtype=bool)
        start[1:] = ids[1:] != ids[:-1]
        flip = np.ones(idx.size)
        flip[1:] = np.where(np.sum(q[1:] * q[:-1], axis=-1) < 0, -1.0, 1.0)
        flip[start] = 1.0
        run = np.cumprod(flip)  # the sign products since the first frame, reset below
        first = np.flatnonzero(start)
        seg = np.cumsum(start) - 1
        s0 = np.where(np.sum(q[first] * ref, axis=-1) < 0, -1.0, 1.0)
        sign = (s0 * run[first])[seg] * run
        out[a, idx] = q * sign[:, None]
    return out
