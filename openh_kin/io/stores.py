"""HDF5 landmark store: per-frame landmarks and descriptors of both arms, one file per cohort run.

Format ``openh_kin.stores.landmarks`` version 1 (:data:`LANDMARKS_SCHEMA`), documented in
``docs/perception.md``. Root attributes are the library's provenance header
(:meth:`openh_kin.files.Schema.h5_attrs`: ``schema``, ``schema_version``, ``openh_kin_version``,
``parameters`` and ``inputs`` as JSON text) plus ``segmenter`` and, after a run, ``failures``
(JSON text: the episodes it skipped with ``keep_going``, :attr:`LandmarkStore.failures`).
One group per episode key (``<leaf>/episode_NNNNNN``, nested groups as h5py makes them from
the slash path) holds, for
``T`` video frames and arms ``("psm1", "psm2")``:

============== ================= =====================================================
dataset        shape, dtype      content
============== ================= =====================================================
``landmarks``  (T, 2, 6, 2) f4   normalised image coordinates in [0, 1] (x right, y down),
                                 NaN where unavailable; order ``LANDMARK_NAMES``
``available``  (T, 2, 6) bool    landmark availability (true exactly where finite)
``mask_desc``  (T, 2, 46) f4     ``x^mask`` (``perception.MASK_DESC_NAMES``)
``depth_desc`` (T, 2, 41) f4     ``x^depth`` (``perception.DEPTH_DESC_NAMES``)
``score``      (T, 2) f4         segmentation score of the assigned instance, 0 if none
``n_instances`` (T,) u1          instances the segmenter returned in the frame
============== ================= =====================================================

Group attributes: ``frames`` (``T``), ``complete`` (true once every dataset is written and
flushed) and ``tracking_events`` (JSON text), plus any attributes the writer was given.

**Crash behaviour.** The file at ``path`` is created atomically with its root header (temporary
file, then rename), then episodes are added in place: each episode's datasets are written, its
``complete`` attribute set and the file flushed. A run that stops leaves every finished episode
readable; a half-written episode has ``complete = False`` and is not listed by
:meth:`LandmarkStore.keys` (reading it raises a :class:`~openh_kin.errors.FormatError` that
names the file and the episode), and a resumed writer replaces it. Datasets carry Fletcher-32
checksums, so damaged bytes are reported as a ``FormatError`` naming the file and episode
instead of returning wrong numbers. The reading, writing and crash handling are the generic
store's (:mod:`openh_kin.io.h5_store`); this module adds the landmark layout, the ``segmenter``
attribute, the landmark checks and gzip compression.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from openh_kin.errors import ArgumentError
from openh_kin.files import Schema, dumps_json
from openh_kin.io.h5_store import ArrayStore, ArrayStoreWriter, decode_attr
from openh_kin.io.landmark_layout import (
    ARMS,
    DEPTH_DESC_NAMES,
    LANDMARK_NAMES,
    MASK_DESC_NAMES,
)

__all__ = [
    "EPISODE_ARRAYS",
    "LANDMARKS_SCHEMA",
    "LANDMARK_NAMES",
    "LandmarkStore",
    "LandmarkStoreWriter",
    "episode_array_shapes",
]

LANDMARKS_SCHEMA = Schema("openh_kin.stores.landmarks", 1)
"""Schema of the landmark store."""

EPISODE_ARRAYS: tuple[str, ...] = (
    "landmarks",
    "available",
    "mask_desc",
    "depth_desc",
    "score",
    "n_instances",
)
"""The six datasets of an episode group, in writing order."""

_DTYPES: dict[str, np.dtype[Any]] = {
    "landmarks": np.dtype(np.float32),
    "available": np.dtype(np.bool_),
    "mask_desc": np.dtype(np.float32),
    "depth_desc": np.dtype(np.float32),
    "score": np.dtype(np.float32),
    "n_instances": np.dtype(np.uint8),
}

_CHUNK_FRAMES = 1024


def episode_array_shapes(n_frames: int) -> dict[str, tuple[int, ...]]:
    """The shape of each episode dataset for ``n_frames`` video frames."""
    a, k = len(ARMS), len(LANDMARK_NAMES)
    return {
        "landmarks": (n_frames, a, k, 2),
        "available": (n_frames, a, k),
        "mask_desc": (n_frames, a, len(MASK_DESC_NAMES)),
        "depth_desc": (n_frames, a, len(DEPTH_DESC_NAMES)),
        "score": (n_frames, a),
        "n_instances": (n_frames,),
    }


def _trailing_shapes() -> dict[str, tuple[int, ...]]:
    return {k: v[1:] for k, v in episode_array_shapes(0).items()}


class LandmarkStore(ArrayStore):
    """Read a landmark store. Lazy: the HDF5 file is opened on first use in each process.

    Opening checks the schema and version (and reads the episode list); the handle is then
    closed, and :meth:`episode` reopens it on first use in the calling process (after a fork
    or in a spawned DataLoader worker). Pickling keeps only the path. The generic behaviour is
    :class:`openh_kin.io.h5_store.ArrayStore`'s.

    Args:
        path: The ``.h5`` store.

    Raises:
        DatasetNotFoundError: ``path`` does not exist.
        FormatError: the file is not an HDF5 file, is damaged, or is not an
            ``openh_kin.stores.landmarks`` file of a version this code reads.
    """

    schema = LANDMARKS_SCHEMA
    arrays = EPISODE_ARRAYS
    dtypes: ClassVar[Mapping[str, np.dtype[Any]]] = _DTYPES
    tool = "`openh-kin landmarks`"
    noun = "landmark store"

    @property
    def segmenter(self) -> str:
        """The segmenter that produced the store (``gt``, ``classical``, ``masks``, ``sam3``)."""
        return str(self._attrs.get("segmenter", ""))

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:  # noqa: D102
        return _trailing_shapes()

    @property
    def failures(self) -> list[dict[str, Any]]:
        """Episodes the last run skipped (``keep_going``): ``[{"key", "error", "kind"}]``.

        Root attribute ``failures`` (JSON text); empty when the run skipped none or the
        attribute is absent (stores of runs without ``keep_going``).
        """
        raw = self._attrs.get("failures")
        if raw is None:
            return []
        try:
            out = json.loads(raw) if isinstance(raw, str) else raw
        except json.JSONDecodeError as exc:
            from openh_kin.errors import FormatError

            raise FormatError(
                f"{self.path}: root attribute 'failures' is not JSON ({exc})"
            ) from None
        return list(out)

    def episode_attrs(self, key: str) -> dict[str, Any]:
        """An episode group's attributes (``tracking_events`` decoded from JSON)."""
        out = super().episode_attrs(key)
        if isinstance(out.get("tracking_events"), str):
            out["tracking_events"] = json.loads(out["tracking_events"])
        return out


class LandmarkStoreWriter(ArrayStoreWriter):
    """Write a landmark store, one episode at a time.

    Args:
        path: The ``.h5`` store to write.
        parameters: Run parameters (JSON-serialisable) for the provenance header.
        inputs: Input hashes (JSON-serialisable) for the provenance header.
        segmenter: The segmenter name, stored as the root attribute ``segmenter``.
        force: Replace an existing file.
        resume: Continue an existing store: its complete episodes are kept (see
            :attr:`done`) and half-written ones are removed. Its ``segmenter``,
            ``parameters`` and ``inputs`` must equal the given ones. Without ``resume`` or
            ``force`` an existing file is an error.

    Raises:
        OutputExistsError: ``path`` exists and neither ``force`` nor ``resume`` is given.
        ArgumentError: ``resume`` with a store written with another segmenter, parameters or
            inputs;
            both ``force`` and ``resume``.
        FormatError: ``resume`` on a file that is not a readable store of this schema.

    :meth:`add_episode` takes the six arrays (``EPISODE_ARRAYS``) with the shapes of
    :func:`episode_array_shapes` (``T`` from ``landmarks``), cast to the stored dtypes
    (``n_instances`` clipped to 255); landmarks must be finite and in ``[0, 1]`` exactly where
    ``available`` is true, NaN elsewhere (else ArgumentError). Its ``attrs`` may hold
    ``tracking_events`` (any JSON value, stored as JSON text; ``[]`` when absent) and other
    scalars or JSON values.
    """

    reader = LandmarkStore

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        parameters: Mapping[str, Any],
        inputs: Mapping[str, Any],
        segmenter: str,
        force: bool = False,
        resume: bool = False,
    ) -> None:
        self.segmenter = str(segmenter)
        super().__init__(path, parameters=parameters, inputs=inputs, force=force, resume=resume)

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:  # noqa: D102
        return _trailing_shapes()

    def _root_attrs(self) -> dict[str, Any]:
        return {"segmenter": self.segmenter}

    def set_failures(self, failures: Sequence[Mapping[str, Any]]) -> None:
        """Record the episodes this run skipped as the root attribute ``failures``.

        Stored as JSON text and flushed; a later run replaces the list (episodes it finishes
        drop out of it).
        """
        f = self._file
        f.attrs["failures"] = dumps_json([dict(x) for x in failures]).strip()
        f.flush()

    def _check_settings(self, f: Any) -> None:
        found_seg = str(decode_attr(f.attrs.get("segmenter", "")))
        found_par = json.loads(str(decode_attr(f.attrs.get("parameters", "{}"))))
        want_par = self.parameters
        found_in = json.loads(str(decode_attr(f.attrs.get("inputs", "{}"))))
        want_in = self.inputs
        if found_in != want_in and found_seg == self.segmenter and found_par == want_par:
            changed = sorted(
                k for k in set(found_in) | set(want_in) if found_in.get(k) != want_in.get(k)
            )
            raise ArgumentError(
                f"{self.path} was written from other inputs ({', '.join(changed)} differ); "
                "pass --force to start over or choose another --out"
            )
        if found_seg != self.segmenter or found_par != want_par:
            diff = sorted(
                k for k in set(found_par) | set(want_par) if found_par.get(k) != want_par.get(k)
            )
            if found_seg != self.segmenter:
                diff.insert(0, "segmenter")
            raise ArgumentError(
                f"{self.path} was written with other settings ({', '.join(diff)} differ: "
                f"store {found_seg!r} {found_par}, this run {self.segmenter!r} {want_par}); "
                "pass --force to start over or choose another --out"
            )

    def _cast(self, name: str, a: np.ndarray) -> np.ndarray:
        if name == "n_instances":
            a = np.minimum(a, 255)
        return super()._cast(name, a)

    def _check_values(self, key: str, data: Mapping[str, np.ndarray]) -> None:
        lm, av = data["landmarks"], data["available"]
        finite = np.isfinite(lm).all(axis=-1)
        if not np.array_equal(finite, av) or np.isfinite(lm[~av]).any():
            raise ArgumentError(
                f"{self.path}: episode {key}: landmarks must be finite exactly where available "
                "is true and NaN elsewhere"
            )
        if av.any() and (lm[av].min() < 0.0 or lm[av].max() > 1.0):
            raise ArgumentError(
                f"{self.path}: episode {key}: landmark coordinates must lie in [0, 1], found "
                f"{float(lm[av].min()):.4g}..{float(lm[av].max()):.4g}"
            )

    def _group_attrs(self, key: str, attrs: dict[str, Any]) -> dict[str, Any]:
        out = super()._group_attrs(key, attrs)
        events = out.pop("tracking_events", [])
        return {"tracking_events": dumps_json(events).strip(), **out}

    def _dataset_options(self, a: np.ndarray) -> dict[str, Any]:
        return {
            "chunks": (min(a.shape[0], _CHUNK_FRAMES), *a.shape[1:]),
            "compression": "gzip",
            "compression_opts": 4,
            "shuffle": True,
            "fletcher32": True,
        }
