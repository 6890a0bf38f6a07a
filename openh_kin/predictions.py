"""The predictions file: one method's reconstructed states of many episodes (HDF5).

A method (a network, a smoother, a baseline) writes what it predicts for each test episode with
:func:`write_predictions`; ``openh-kin evaluate`` (:func:`openh_kin.evaluate.evaluate_fold`)
reads it with :func:`read_predictions` and puts it on the reference's frames with
:func:`align_predictions`. A :class:`Prediction` is a :class:`~openh_kin.trajectory.Trajectory`
(the library's one two-arm state type, checked once there).

File layout (schema :data:`PREDICTIONS`, ``openh_kin.predictions`` version 1):

* root attributes: the provenance header of :class:`openh_kin.files.Schema` (``schema``,
  ``schema_version``, ``openh_kin_version``, ``parameters`` and ``inputs`` as JSON text) and
  ``method`` (display name), ``arms = "psm1,psm2"``, ``quaternion_order = "xyzw"``;
* group ``episodes/<i>`` (``i`` = ``000000``, ``000001``, ... in key order) per episode, with
  attribute ``key`` (the episode key) and float64 datasets ``timestamp_s (T,)`` seconds,
  ``position_m (A, T, 3)`` metres, ``quat_xyzw (A, T, 4)`` and ``jaw_rad (A, T)`` radians, arms
  in ``ARMS`` order. ``NaN`` marks a frame the method did not predict; where the reference is
  usable that is an error unless ``allow_missing`` (docs/metrics.md, "Missing predictions").

Predictions use the reference's frames: the same ``T`` and timestamps (checked within
``time_tol_s``); the reference's intervals apply to both.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.episode import ARMS
from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError
from openh_kin.files import Schema, atomic_path
from openh_kin.trajectory import Trajectory

__all__ = [
    "PREDICTIONS",
    "PREDICTIONS_SCHEMA",
    "Prediction",
    "align_predictions",
    "read_predictions",
    "write_predictions",
]

PREDICTIONS = Schema("openh_kin.predictions", 1)
"""Schema of the predictions file (see the module docstring)."""
PREDICTIONS_SCHEMA = PREDICTIONS.id
PREDICTIONS_SCHEMA_VERSION = PREDICTIONS.version

DATASETS: tuple[str, ...] = ("timestamp_s", "position_m", "quat_xyzw", "jaw_rad")
"""The datasets of one episode group, in the order :class:`Prediction` takes them."""

IntArray = NDArray[np.int64]


def _no_intervals() -> IntArray:
    return np.zeros(0, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Prediction(Trajectory):
    """One method's predicted states of one episode: a :class:`Trajectory` without intervals.

    ``Prediction(key, timestamp_s, position_m, quat_xyzw, jaw_rad)`` with the shapes of
    :class:`~openh_kin.trajectory.Trajectory` (``(T,)``, ``(2, T, 3)``, ``(2, T, 4)``,
    ``(2, T)``). A predictions file stores no intervals (the reference's apply when it is
    scored), so ``interval_id`` defaults to one interval over all frames. ``NaN`` (or a false
    ``valid``) marks a frame the method did not predict; a zero quaternion is no orientation.

    Raises:
        FormatError: A shape does not match (the one shape check, :class:`Trajectory`'s).
    """

    interval_id: IntArray = field(default_factory=_no_intervals)

    def __post_init__(self) -> None:
        if np.size(self.interval_id) == 0:
            ts = np.asarray(self.timestamp_s)
            n = ts.shape[0] if ts.ndim == 1 else 0
            object.__setattr__(self, "interval_id", np.zeros(n, dtype=np.int64))
        super().__post_init__()

    @classmethod
    def from_trajectory(cls, tr: Trajectory) -> Prediction:
        """The states of a trajectory as a prediction (invalid frames become ``NaN``)."""
        t = tr.with_invalid_as_nan()
        return cls(t.key, t.timestamp_s, t.position_m, t.quat_xyzw, t.jaw_rad, t.interval_id)


def write_predictions(
    path: str | os.PathLike[str],
    predictions: Sequence[Trajectory] | Mapping[str, Trajectory],
    *,
    method: str,
    parameters: Mapping[str, Any] | None = None,
    inputs: Mapping[str, Any] | None = None,
    force: bool = False,
) -> Path:
    """Write one method's predictions to an HDF5 file (atomic; ``force`` to overwrite).

    Args:
        path: Output file (``.h5``).
        predictions: :class:`Prediction` (or any :class:`Trajectory`) per episode; frames
            whose ``valid`` is false are written as ``NaN`` (not predicted).
        method: Display name of the method (the row name in the tables).
        parameters: Settings of the method, recorded in the provenance header.
        inputs: Input hashes (checkpoints, data), recorded in the provenance header.
        force: Replace an existing file.

    Raises:
        OutputExistsError: ``path`` exists and ``force`` is false.
        FormatError: Two predictions share a key.
        ArgumentError: ``method`` is empty.
    """
    import h5py

    preds = list(predictions.values()) if isinstance(predictions, Mapping) else list(predictions)
    keys = [p.key for p in preds]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise FormatError(f"{path}: duplicate episode keys in predictions: {dup[:3]}")
    if not method:
        raise ArgumentError(f"{path}: method must be a non-empty display name")
    with atomic_path(path, force=force) as tmp, h5py.File(tmp, "w") as f:
        for name, value in PREDICTIONS.h5_attrs(parameters, inputs).items():
            f.attrs[name] = value
        f.attrs["method"] = method
        f.attrs["arms"] = ",".join(ARMS)
        f.attrs["quaternion_order"] = "xyzw"
        eps = f.create_group("episodes")
        for i, p in enumerate(sorted(preds, key=lambda x: x.key)):
            t = p.with_invalid_as_nan()
            g = eps.create_group(f"{i:06d}")
            g.attrs["key"] = p.key
            for name in DATASETS:
                g.create_dataset(name, data=getattr(t, name))
    return Path(path)


def _text(value: Any) -> str:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


def _read_episode(p: Path, name: str, g: Any) -> Prediction:
    """One episode group as a :class:`Prediction`; any defect is one :class:`FormatError`."""
    import h5py

    if not isinstance(g, h5py.Group):
        raise FormatError(f"{p}: episodes/{name} is not a group; rewrite the file")
    key = _text(g.attrs.get("key", name))
    arrays = []
    for ds in DATASETS:
        d = g.get(ds)
        if not isinstance(d, h5py.Dataset):
            raise FormatError(f"{p}: episode {key} lacks dataset {ds!r}; rewrite the file")
        if d.dtype.kind not in "fiu":
            raise FormatError(
                f"{p}: episode {key}: dataset {ds!r} holds {d.dtype} values, not numbers; "
                "write float seconds, metres and radians (write_predictions)"
            )
        try:
            arrays.append(d[()])
        except OSError as exc:
            raise FormatError(f"{p}: episode {key}: dataset {ds!r} is unreadable: {exc}") from exc
    try:
        return Prediction(key, *arrays)
    except FormatError as exc:
        raise FormatError(f"{p}: {exc}") from None


def read_predictions(path: str | os.PathLike[str]) -> tuple[str, dict[str, Prediction]]:
    """Read a predictions file: ``(method, {key: Prediction})``.

    Raises:
        DatasetNotFoundError: No such file.
        FormatError: Not a predictions file, a newer schema, or a malformed episode (missing
            or non-numeric dataset, wrong shape, duplicate key); the message names the file,
            the episode and the value.
    """
    import h5py

    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"predictions file {p} does not exist")
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise FormatError(f"{p} is not an HDF5 predictions file: {exc}") from exc
    with f:
        found = (f.attrs.get("schema"), f.attrs.get("schema_version"))
        PREDICTIONS.check_h5(
            f.attrs, where=f"{p} (schema {found[0]!r}, schema_version {found[1]!r})"
        )
        order = _text(f.attrs.get("quaternion_order", "xyzw"))
        if order != "xyzw":
            raise FormatError(f"{p}: quaternion_order is {order!r}; it must be 'xyzw'")
        arms = _text(f.attrs.get("arms", ",".join(ARMS)))
        if arms != ",".join(ARMS):
            raise FormatError(f"{p}: arms are {arms!r}; they must be {','.join(ARMS)!r}")
        method = _text(f.attrs.get("method", p.stem)) or p.stem
        eps = f.get("episodes")
        if not isinstance(eps, h5py.Group):
            raise FormatError(f"{p}: no 'episodes' group; write the file with write_predictions")
        out: dict[str, Prediction] = {}
        for name in sorted(eps):
            pred = _read_episode(p, name, eps[name])
            if pred.key in out:
                raise FormatError(f"{p}: episode {pred.key} is stored twice")
            out[pred.key] = pred
        return method, out


def align_predictions(
    predictions: Mapping[str, Trajectory],
    references: Sequence[Trajectory],
    *,
    time_tol_s: float = 1e-4,
    full_frames: Mapping[str, NDArray[np.bool_]] | None = None,
) -> list[Trajectory]:
    """Predicted trajectories on the references' frames and intervals, in reference order.

    Args:
        predictions: ``{key: Prediction}`` of one method.
        references: Reference trajectories.
        time_tol_s: Largest accepted timestamp difference, seconds.
        full_frames: Optional ``{key: keep (T_full,)}`` when references were restricted to
            some of their frames (:func:`openh_kin.evaluate.restrict_trajectory`): a
            prediction over all ``T_full`` frames is restricted the same way.

    Raises:
        FormatError: A reference episode has no prediction, or frame counts or timestamps
            differ (the message names the episode and the values).
    """
    if not time_tol_s >= 0:
        raise ArgumentError(f"time_tol_s={time_tol_s} must be a number >= 0 (seconds)")
    missing = [r.key for r in references if r.key not in predictions]
    if missing:
        raise FormatError(
            f"{len(missing)} of {len(references)} episodes have no prediction, e.g. "
            f"{missing[:3]}; predict every test episode of the fold"
        )
    out = []
    for r in references:
        p = predictions[r.key]
        ts, pos, q, j, v = p.timestamp_s, p.position_m, p.quat_xyzw, p.jaw_rad, p.valid
        keep = None if full_frames is None else full_frames.get(r.key)
        if keep is not None and ts.shape[0] == keep.shape[0] and ts.shape[0] != r.n_frames:
            ts, pos, q, j, v = ts[keep], pos[:, keep], q[:, keep], j[:, keep], v[:, keep]
        if ts.shape[0] != r.n_frames:
            raise FormatError(
                f"{r.key}: prediction has {ts.shape[0]} frames, the reference {r.n_frames}"
            )
        if r.n_frames:
            diff = np.abs(ts - r.timestamp_s)
            if not float(np.max(diff)) <= time_tol_s:
                i = int(np.argmax(np.where(np.isfinite(diff), diff, np.inf)))
                raise FormatError(
                    f"{r.key}: prediction timestamp {ts[i]:.6f} s differs from the reference's "
                    f"{r.timestamp_s[i]:.6f} s at frame {i} (tolerance {time_tol_s} s); "
                    "predictions must use the reference timestamps"
                )
        out.append(Trajectory(r.key, r.timestamp_s, pos, q, j, r.interval_id, v))
    return out
