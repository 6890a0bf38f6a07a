"""Input checks and flattened-run helpers shared by the metrics modules (private).

Everything here works on plain numpy arrays; runs come from the library's one run-finder,
:func:`openh_kin.episode.find_runs`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from openh_kin.episode import Intervals, find_runs
from openh_kin.errors import FormatError
from openh_kin.quaternion import ZERO_NORM_TOL
from openh_kin.trajectory import Trajectory

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def as_float(a: ArrayLike, shape_tail: tuple[int, ...], name: str) -> FloatArray:
    """``a`` as float64 of shape ``(T, *shape_tail)``; :class:`FormatError` otherwise."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = "(T" + "".join(f", {s}" for s in shape_tail) + ")"
        raise FormatError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def as_mask(a: ArrayLike, n: int, name: str) -> BoolArray:
    """``a`` as a ``(n,)`` boolean mask (its dtype must already be bool)."""
    m = np.asarray(a)
    if m.dtype != np.bool_:
        raise FormatError(f"{name} must be a boolean mask, got dtype {m.dtype}")
    if m.shape != (n,):
        raise FormatError(f"{name} must have shape ({n},), got {m.shape}")
    return m


def same_length(n: int, **arrays: NDArray[Any]) -> None:
    """Raise unless every array has ``n`` frames (first axis)."""
    for name, a in arrays.items():
        if a.shape[0] != n:
            raise FormatError(f"{name} has {a.shape[0]} frames, expected {n}")


def finite_rows(a: FloatArray) -> BoolArray:
    """``(T,)``: every value of the frame is finite."""
    if a.ndim == 1:
        return np.isfinite(a)
    return np.asarray(np.all(np.isfinite(a), axis=tuple(range(1, a.ndim))), dtype=bool)


def wsum(index: IntArray, *, weights: NDArray[Any], minlength: int) -> FloatArray:
    """``np.bincount`` with weights, typed: per-bin sums of ``weights``, length ``minlength``."""
    return np.asarray(np.bincount(index, weights=weights, minlength=minlength), dtype=np.float64)


def interval_array(interval_id: ArrayLike | Intervals | None, n: int) -> IntArray:
    """``(n,)`` int64 interval ids from ids or an :class:`Intervals`; ``None`` is one interval."""
    if interval_id is None:
        return np.zeros(n, dtype=np.int64)
    if isinstance(interval_id, Intervals):
        ids = interval_id.interval_id
    else:
        ids = np.asarray(interval_id)
        if ids.size and not np.issubdtype(ids.dtype, np.integer):
            raise FormatError(f"interval_id must be integers, got dtype {ids.dtype}")
    if ids.shape != (n,):
        raise FormatError(f"interval_id must have shape ({n},), got {ids.shape}")
    return ids.astype(np.int64, copy=False)


def change_labels(*keys: NDArray[Any]) -> IntArray:
    """``(T,)`` labels that change exactly where any of the ``(T,)`` ``keys`` changes."""
    n = keys[0].shape[0]
    change = np.zeros(n, dtype=bool)
    for k in keys:
        change[1:] |= k[1:] != k[:-1]
    return np.cumsum(change).astype(np.int64)


def run_ids(seq_id: IntArray, interval_id: IntArray, ok: BoolArray) -> IntArray:
    """Global run id per frame (``-1`` for excluded frames) of concatenated sequences.

    A run is a maximal stretch of ``ok`` frames of one sequence and one interval
    (:func:`~openh_kin.episode.find_runs` on the combined labels).
    """
    n = ok.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    runs = find_runs(change_labels(seq_id, interval_id), ok)
    out = np.full(n, -1, dtype=np.int64)
    out[ok] = np.repeat(np.arange(runs.shape[0], dtype=np.int64), runs[:, 1] - runs[:, 0])
    return out


def check_pairs(preds: Sequence[Trajectory], refs: Sequence[Trajectory]) -> None:
    """Raise unless predictions and references pair up one to one with equal frame counts."""
    if len(preds) != len(refs):
        raise FormatError(f"{len(preds)} predictions for {len(refs)} reference episodes")
    for p, r in zip(preds, refs, strict=True):
        if p.n_frames != r.n_frames:
            raise FormatError(
                f"{r.key}: prediction has {p.n_frames} frames, reference {r.n_frames}; "
                "predictions must use the reference's frames and timestamps"
            )


def prediction_ok(p: Trajectory) -> tuple[BoolArray, BoolArray, BoolArray]:
    """``(A, T)`` masks of frames where the prediction has a position, orientation and jaw.

    An orientation needs a finite quaternion of norm at least
    :data:`~openh_kin.quaternion.ZERO_NORM_TOL` (a zero quaternion is no orientation).
    """
    nq = np.linalg.norm(p.quat_xyzw, axis=-1)
    pos = p.valid & np.all(np.isfinite(p.position_m), axis=-1)
    ori = p.valid & np.isfinite(nq) & (nq >= ZERO_NORM_TOL)
    jaw = p.valid & np.isfinite(p.jaw_rad)
    return pos, ori, jaw
