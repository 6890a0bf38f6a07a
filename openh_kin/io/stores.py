"""HDF5 landmark store: per-frame landmarks and descriptors of both arms, one file per cohort run.

Format ``openh_kin.stores.landmarks`` version 1 (:data:`LANDMARKS_SCHEMA`), documented in
``docs/perception.md``. Root attributes are the library's provenance header
(:meth:`openh_kin.files.Schema.h5_attrs`: ``schema``, ``schema_version``, ``openh_kin_version``,
``parameters`` and ``inputs`` as JSON text) plus ``segmenter``. One group per episode key
(``<leaf>/episode_NNNNNN``, nested groups as h5py makes them from the slash path) holds, for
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
instead of returning wrong numbers.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError, OutputExistsError
from openh_kin.files import Schema, current_umask, dumps_json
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

_KEY_RE = re.compile(r"^(?:[^/]+/)*[^/]+/episode_\d{6,}$")
_CHUNK_FRAMES = 1024
_RESERVED_ATTRS = frozenset({"frames", "complete", "tracking_events"})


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


def _check_key(key: object) -> str:
    if not isinstance(key, str) or not _KEY_RE.match(key) or key.startswith("/"):
        raise ArgumentError(
            f"episode key {key!r} is not '<leaf>/episode_<index:06d>' (e.g. "
            "'Surgical/jhu/lcsr/arcade/cholecystectomy/episode_000012')"
        )
    return key


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


def _open_h5(path: Path, mode: str) -> Any:
    import h5py

    try:
        return h5py.File(path, mode)
    except FileNotFoundError:
        raise DatasetNotFoundError(f"landmark store {path} does not exist") from None
    except OSError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "already open" in msg or "unable to lock" in msg.lower():
            raise ArgumentError(
                f"{path}: cannot open for {'reading' if mode == 'r' else 'writing'} ({msg}); "
                "close the readers or writers of this file (LandmarkStore.close()) first"
            ) from None
        raise FormatError(
            f"{path}: not a readable HDF5 landmark store ({msg}); the file is truncated or "
            "damaged: re-run `openh-kin landmarks` with --force (or restore the file)"
        ) from None


def _episode_groups(f: Any) -> Iterator[tuple[str, Any]]:
    """``(key, group)`` of every episode group under ``f``, complete or not."""
    import h5py

    stack: list[tuple[str, Any]] = [("", f)]
    while stack:
        prefix, g = stack.pop()
        for name in g:
            try:
                obj = g[name]
            except (KeyError, OSError):  # a link to a dangling object of an interrupted write
                continue
            if not isinstance(obj, h5py.Group):
                continue
            path = f"{prefix}{name}"
            if "complete" in obj.attrs or name.startswith("episode_"):
                yield path, obj
            else:
                stack.append((f"{path}/", obj))


class LandmarkStore:
    """Read a landmark store. Lazy: the HDF5 file is opened on first use in each process.

    Opening checks the schema and version (and reads the episode list); the handle is then
    closed, and :meth:`episode` reopens it on first use in the calling process (after a fork
    or in a spawned DataLoader worker). Pickling keeps only the path.

    Args:
        path: The ``.h5`` store.

    Raises:
        DatasetNotFoundError: ``path`` does not exist.
        FormatError: the file is not an HDF5 file, is damaged, or is not an
            ``openh_kin.stores.landmarks`` file of a version this code reads.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._file: Any = None
        self._pid = -1
        if not self.path.is_file():
            raise DatasetNotFoundError(
                f"landmark store {self.path} does not exist; write it with `openh-kin landmarks`"
            )
        f = _open_h5(self.path, "r")
        try:
            LANDMARKS_SCHEMA.check_h5(f.attrs, where=str(self.path))
            self._attrs = self._read_attrs(f)
            complete: list[str] = []
            incomplete: list[str] = []
            for key, g in _episode_groups(f):
                (complete if bool(g.attrs.get("complete", False)) else incomplete).append(key)
        finally:
            f.close()
        self._keys = sorted(complete)
        self._key_set = frozenset(self._keys)
        self.incomplete: tuple[str, ...] = tuple(sorted(incomplete))
        """Episode groups left half-written by an interrupted run (not readable)."""

    def _read_attrs(self, f: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in f.attrs.items():
            v = _decode(v)
            if k in ("parameters", "inputs") and isinstance(v, str):
                try:
                    v = json.loads(v)
                except json.JSONDecodeError as exc:
                    raise FormatError(
                        f"{self.path}: root attribute {k!r} is not JSON ({exc})"
                    ) from None
            out[k] = v
        return out

    # -- pickling and lifecycle -------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        return {"path": str(self.path)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["path"])  # type: ignore[misc]

    def _h5(self) -> Any:
        if self._file is None or self._pid != os.getpid():
            # a handle inherited through fork is never used (nor closed) in the child
            self._file = _open_h5(self.path, "r")
            self._pid = os.getpid()
        return self._file

    def close(self) -> None:
        """Close the HDF5 handle of this process (reopened on next use)."""
        if self._file is not None and self._pid == os.getpid():
            with contextlib.suppress(Exception):
                self._file.close()
        self._file = None
        self._pid = -1

    def __enter__(self) -> LandmarkStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    def __repr__(self) -> str:
        return f"LandmarkStore({str(self.path)!r}, episodes={len(self._keys)})"

    # -- contents ---------------------------------------------------------------------------

    @property
    def attrs(self) -> dict[str, Any]:
        """Root provenance: schema, versions, ``segmenter``, ``parameters`` and ``inputs``."""
        return dict(self._attrs)

    @property
    def segmenter(self) -> str:
        """The segmenter that produced the store (``gt``, ``classical``, ``masks``, ``sam3``)."""
        return str(self._attrs.get("segmenter", ""))

    def keys(self) -> list[str]:
        """Complete episodes' keys, sorted."""
        return list(self._keys)

    def __contains__(self, key: object) -> bool:
        return key in self._key_set

    def __len__(self) -> int:
        return len(self._keys)

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def _group(self, key: str) -> Any:
        if key not in self._key_set:
            if key in self.incomplete:
                raise FormatError(
                    f"{self.path}: episode {key} is incomplete (the run writing it was "
                    "interrupted); resume the run (`openh-kin landmarks` without --force) to "
                    "finish it"
                )
            raise DatasetNotFoundError(
                f"{self.path}: no episode {key!r} ({len(self._keys)} complete episodes)"
            )
        try:
            return self._h5()[key]
        except (KeyError, OSError) as exc:
            raise FormatError(f"{self.path}: episode {key}: group unreadable ({exc})") from None

    def episode(self, key: str) -> dict[str, np.ndarray]:
        """The six arrays of one episode (``EPISODE_ARRAYS``; shapes in the module docstring).

        Raises:
            DatasetNotFoundError: no such episode.
            FormatError: the episode is incomplete, a dataset is missing, has the wrong shape
                or dtype, or its bytes are damaged (checksum); the message names the file and
                the episode.
        """
        g = self._group(key)
        frames = int(_decode(g.attrs.get("frames", -1)))
        shapes = episode_array_shapes(frames)
        out: dict[str, np.ndarray] = {}
        for name in EPISODE_ARRAYS:
            if name not in g:
                raise FormatError(
                    f"{self.path}: episode {key}: dataset {name!r} is missing; re-run "
                    "`openh-kin landmarks --force`"
                )
            d = g[name]
            if tuple(d.shape) != shapes[name] or d.dtype != _DTYPES[name]:
                raise FormatError(
                    f"{self.path}: episode {key}: {name} has shape {tuple(d.shape)} {d.dtype}, "
                    f"expected {shapes[name]} {_DTYPES[name]} for frames={frames}"
                )
            try:
                out[name] = np.asarray(d[()])
            except OSError as exc:
                first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise FormatError(
                    f"{self.path}: episode {key}: {name} cannot be read ({first}); the file is "
                    "damaged: re-run this episode (`openh-kin landmarks --force`)"
                ) from None
        return out

    def episode_attrs(self, key: str) -> dict[str, Any]:
        """An episode group's attributes (``tracking_events`` decoded from JSON)."""
        g = self._group(key)
        out = {k: _decode(v) for k, v in g.attrs.items()}
        if isinstance(out.get("tracking_events"), str):
            out["tracking_events"] = json.loads(out["tracking_events"])
        return out


class LandmarkStoreWriter:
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
    """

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
        self.path = Path(path)
        self.segmenter = str(segmenter)
        self.parameters = dict(parameters)
        self.inputs = dict(inputs)
        if force and resume:
            raise ArgumentError(
                f"{self.path}: force=True (start over) and resume=True (continue) exclude each "
                "other; pass one"
            )
        self._file: Any = None
        self.resumed = False
        if self.path.exists() and resume:
            self._file = self._open_resume()
            self.resumed = True
        else:
            if self.path.exists() and not force:
                raise OutputExistsError(
                    f"{self.path} already exists; pass --force (force=True) to overwrite it or "
                    "resume it (resume=True)"
                )
            self._create()
            self._file = _open_h5(self.path, "r+")
        self.done: frozenset[str] = frozenset(
            k for k, g in _episode_groups(self._file) if bool(g.attrs.get("complete", False))
        )
        """Complete episodes at open (a resumed run skips these)."""
        self._added: set[str] = set(self.done)

    def _create(self) -> None:
        import h5py

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent
        )
        os.close(fd)
        tmp_path = Path(tmp)
        try:
            os.chmod(tmp_path, 0o666 & ~current_umask())
            with h5py.File(tmp_path, "w", track_order=True) as f:
                for k, v in LANDMARKS_SCHEMA.h5_attrs(self.parameters, self.inputs).items():
                    f.attrs[k] = v
                f.attrs["segmenter"] = self.segmenter
            os.replace(tmp_path, self.path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                tmp_path.unlink()
            raise

    def _open_resume(self) -> Any:
        f = _open_h5(self.path, "r+")
        try:
            LANDMARKS_SCHEMA.check_h5(f.attrs, where=str(self.path))
            found_seg = str(_decode(f.attrs.get("segmenter", "")))
            found_par = json.loads(str(_decode(f.attrs.get("parameters", "{}"))))
            want_par = json.loads(dumps_json(self.parameters))
            found_in = json.loads(str(_decode(f.attrs.get("inputs", "{}"))))
            want_in = json.loads(dumps_json(self.inputs))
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
            for key, g in list(_episode_groups(f)):
                if not bool(g.attrs.get("complete", False)):
                    del f[key]  # half-written by an interrupted run: redo it
            f.flush()
        except BaseException:
            f.close()
            raise
        return f

    def __contains__(self, key: object) -> bool:
        return key in self._added

    def add_episode(
        self,
        key: str,
        arrays: Mapping[str, np.ndarray],
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        """Write one episode's six arrays (``EPISODE_ARRAYS``), then mark it complete and flush.

        Args:
            key: ``<leaf>/episode_NNNNNN``.
            arrays: The six arrays with shapes of :func:`episode_array_shapes` (``T`` from
                ``landmarks``); values are cast to the stored dtypes. Landmarks must be finite
                and in ``[0, 1]`` exactly where ``available`` is true, NaN elsewhere.
            attrs: Extra group attributes: ``tracking_events`` (any JSON value, stored as JSON
                text) and other scalars or JSON values. ``frames`` and ``complete`` are set
                here.

        Raises:
            ArgumentError: bad key, an episode already written, missing or mis-shaped arrays,
                landmarks that disagree with ``available``.
        """
        if self._file is None:
            raise ArgumentError(f"{self.path}: the writer is closed")
        key = _check_key(key)
        if key in self._added:
            raise ArgumentError(f"{self.path}: episode {key} is already in the store")
        missing = [n for n in EPISODE_ARRAYS if n not in arrays]
        extra = sorted(set(arrays) - set(EPISODE_ARRAYS))
        if missing or extra:
            raise ArgumentError(
                f"{self.path}: episode {key}: arrays must be exactly {list(EPISODE_ARRAYS)}; "
                f"missing {missing}, unexpected {extra}"
            )
        t = int(np.shape(arrays["landmarks"])[0]) if np.ndim(arrays["landmarks"]) else -1
        shapes = episode_array_shapes(max(t, 0))
        data: dict[str, np.ndarray] = {}
        for name in EPISODE_ARRAYS:
            a = np.asarray(arrays[name])
            if a.shape != shapes[name]:
                raise ArgumentError(
                    f"{self.path}: episode {key}: {name} has shape {a.shape}, expected "
                    f"{shapes[name]}"
                )
            if name == "n_instances":
                a = np.minimum(a, 255)
            data[name] = a.astype(_DTYPES[name], copy=False)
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
        extra_attrs = dict(attrs or {})
        clash = sorted(set(extra_attrs) & (_RESERVED_ATTRS - {"tracking_events"}))
        if clash:
            raise ArgumentError(f"{self.path}: episode {key}: attributes {clash} are reserved")
        events = extra_attrs.pop("tracking_events", [])
        f = self._file
        if key in f:  # an unfinished group (removed at resume; here only if added twice)
            del f[key]
        g = f.create_group(key, track_order=True)
        g.attrs["complete"] = False
        g.attrs["frames"] = t
        g.attrs["tracking_events"] = dumps_json(events).strip()
        for k, v in extra_attrs.items():
            scalar = isinstance(v, (str, int, float, bool, np.generic))
            g.attrs[k] = v if scalar else dumps_json(v).strip()
        f.flush()  # the unfinished group is on disk before its data: a crash leaves it marked
        for name in EPISODE_ARRAYS:
            a = data[name]
            kw: dict[str, Any] = {}
            if t > 0:
                kw = {
                    "chunks": (min(t, _CHUNK_FRAMES), *a.shape[1:]),
                    "compression": "gzip",
                    "compression_opts": 4,
                    "shuffle": True,
                    "fletcher32": True,
                }
            g.create_dataset(name, data=a, **kw)
        f.flush()
        g.attrs["complete"] = True
        f.flush()
        self._added.add(key)

    def keys(self) -> list[str]:
        """Episodes complete so far (sorted)."""
        return sorted(self._added)

    def close(self) -> Path:
        """Flush and close the file; returns its path."""
        if self._file is not None:
            try:
                self._file.flush()
            finally:
                self._file.close()
                self._file = None
        return self.path

    def __enter__(self) -> LandmarkStoreWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
