"""HDF5 stores of per-frame arrays keyed by episode: backbone features and stage-1 visual outputs.

Two stores follow the layout of the landmark store (:mod:`openh_kin.io.stores`): one HDF5 file,
root attributes = the provenance header (:meth:`openh_kin.files.Schema.h5_attrs`) plus a
``kind`` attribute, one group per episode key (``<leaf>/episode_NNNNNN``) with attributes
``frames`` (``T``) and ``complete`` (true once every dataset is written and flushed), datasets
with Fletcher-32 checksums, the file created atomically and episodes added in place, so a crash
leaves every finished episode readable and a resumed writer redoes only the unfinished one.

``openh_kin.stores.features`` version 1 (:class:`FeatureStore`, written by
``openh-kin features``), per episode:

============ ===================== ==========================================================
dataset      shape, dtype          content
============ ===================== ==========================================================
``features`` (T, h, w, 128) f2     frozen backbone patch grid after the fixed Gaussian
                                   projection (row ``i`` of the grid is the image's ``i``-th
                                   band from the top, column ``j`` from the left)
============ ===================== ==========================================================

Root ``parameters`` hold ``backbone``, ``weights_id``, ``weights_hash``, ``projection_seed``,
``projection_dim``, ``image_size`` ``[H, W]`` (pixels fed to the backbone), ``patch_size``,
``grid`` ``[h, w]`` and ``compute_dtype``.

``openh_kin.stores.visual`` version 1 (:class:`VisualStore`, written by stage-1 training,
:mod:`openh_kin.train.stage1`), per episode and arm (``psm1``, ``psm2``):

====================== ============== ======================================================
dataset                shape, dtype   content
====================== ============== ======================================================
``x_app``              (T, 2, 128) f4 appearance descriptor ``x^app`` of the visual network
``quat_xyzw``          (T, 2, 4) f4   orientation estimate ``q^v`` (unit, scalar last)
``jaw_rad``            (T, 2) f4      jaw estimate ``a^v`` in radians
``position_centered_m`` (T, 2, 3) f4  position estimate in metres, relative to the episode's
                                      mean position (the regressors predict centred targets)
====================== ============== ======================================================
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar, TypeVar

import numpy as np

from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError, OutputExistsError
from openh_kin.files import Schema, current_umask, dumps_json

__all__ = [
    "FEATURES_SCHEMA",
    "VISUAL_SCHEMA",
    "ArrayStore",
    "ArrayStoreWriter",
    "FeatureStore",
    "FeatureStoreWriter",
    "VisualStore",
    "VisualStoreWriter",
]

FEATURES_SCHEMA = Schema("openh_kin.stores.features", 1)
"""Schema of the backbone feature store."""

VISUAL_SCHEMA = Schema("openh_kin.stores.visual", 1)
"""Schema of the stage-1 visual store (``x^app``, ``q^v``, ``a^v``)."""

_S = TypeVar("_S")

_KEY_RE = re.compile(r"^(?:[^/]+/)*[^/]+/episode_\d{6,}$")
_RESERVED = frozenset({"frames", "complete"})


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


def _episode_groups(f: Any) -> Iterator[tuple[str, Any]]:
    import h5py

    stack: list[tuple[str, Any]] = [("", f)]
    while stack:
        prefix, g = stack.pop()
        for name in g:
            try:
                obj = g[name]
            except (KeyError, OSError):  # dangling link of an interrupted write
                continue
            if not isinstance(obj, h5py.Group):
                continue
            path = f"{prefix}{name}"
            if "complete" in obj.attrs or name.startswith("episode_"):
                yield path, obj
            else:
                stack.append((f"{path}/", obj))


class ArrayStore:
    """Read side of a per-episode array store (base of :class:`FeatureStore`, :class:`VisualStore`).

    Lazy: opening checks the schema and version and lists the complete episodes, then closes
    the file; :meth:`episode` reopens it on first use in the calling process (after a fork or
    in a spawned DataLoader worker). Pickling keeps only the path.

    Raises:
        DatasetNotFoundError: ``path`` does not exist.
        FormatError: not an HDF5 file, damaged, or not of this store's schema and version.
    """

    schema: ClassVar[Schema]
    arrays: ClassVar[tuple[str, ...]]
    dtypes: ClassVar[Mapping[str, np.dtype[Any]]]
    tool: ClassVar[str] = "openh-kin"

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._file: Any = None
        self._pid = -1
        if not self.path.is_file():
            raise DatasetNotFoundError(
                f"{self.schema.id} store {self.path} does not exist; write it with {self.tool}"
            )
        f = self._open("r")
        try:
            self.schema.check_h5(f.attrs, where=str(self.path))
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

    def _open(self, mode: str) -> Any:
        import h5py

        try:
            return h5py.File(self.path, mode)
        except FileNotFoundError:
            raise DatasetNotFoundError(f"store {self.path} does not exist") from None
        except OSError as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise FormatError(
                f"{self.path}: not a readable HDF5 {self.schema.id} store ({msg}); the file is "
                f"truncated or damaged: re-run {self.tool} with --force"
            ) from None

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

    def __getstate__(self) -> dict[str, Any]:
        return {"path": str(self.path)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["path"])  # type: ignore[misc]

    def _h5(self) -> Any:
        if self._file is None or self._pid != os.getpid():
            self._file = self._open("r")  # a handle inherited through fork is never used
            self._pid = os.getpid()
        return self._file

    def close(self) -> None:
        """Close this process's HDF5 handle (reopened on next use)."""
        if self._file is not None and self._pid == os.getpid():
            with contextlib.suppress(Exception):
                self._file.close()
        self._file = None
        self._pid = -1

    def __enter__(self: _S) -> _S:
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
        return f"{type(self).__name__}({str(self.path)!r}, episodes={len(self._keys)})"

    @property
    def attrs(self) -> dict[str, Any]:
        """Root provenance: schema, versions, ``kind``, ``parameters`` and ``inputs``."""
        return dict(self._attrs)

    @property
    def parameters(self) -> dict[str, Any]:
        """The run parameters of the provenance header."""
        return dict(self._attrs.get("parameters") or {})

    def keys(self) -> list[str]:
        """Complete episodes' keys, sorted."""
        return list(self._keys)

    def __contains__(self, key: object) -> bool:
        return key in self._key_set

    def __len__(self) -> int:
        return len(self._keys)

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of each dataset after its leading ``T`` axis."""
        raise NotImplementedError

    def _group(self, key: str) -> Any:
        if key not in self._key_set:
            if key in self.incomplete:
                raise FormatError(
                    f"{self.path}: episode {key} is incomplete (the run writing it was "
                    f"interrupted); resume the run ({self.tool} without --force) to finish it"
                )
            raise DatasetNotFoundError(
                f"{self.path}: no episode {key!r} ({len(self._keys)} complete episodes)"
            )
        try:
            return self._h5()[key]
        except (KeyError, OSError) as exc:
            raise FormatError(f"{self.path}: episode {key}: group unreadable ({exc})") from None

    def n_frames(self, key: str) -> int:
        """``T`` of an episode (its ``frames`` attribute; no dataset is read)."""
        return int(_decode(self._group(key).attrs.get("frames", -1)))

    def episode(self, key: str) -> dict[str, np.ndarray]:
        """The arrays of one episode (shapes in the module docstring).

        Raises:
            DatasetNotFoundError: no such episode.
            FormatError: incomplete episode, missing or mis-shaped dataset, damaged bytes; the
                message names the file and the episode.
        """
        g = self._group(key)
        frames = int(_decode(g.attrs.get("frames", -1)))
        trailing = self.trailing_shapes()
        out: dict[str, np.ndarray] = {}
        for name in self.arrays:
            if name not in g:
                raise FormatError(
                    f"{self.path}: episode {key}: dataset {name!r} is missing; re-run "
                    f"{self.tool} --force"
                )
            d = g[name]
            want = (frames, *trailing[name])
            if tuple(d.shape) != want or d.dtype != self.dtypes[name]:
                raise FormatError(
                    f"{self.path}: episode {key}: {name} has shape {tuple(d.shape)} {d.dtype}, "
                    f"expected {want} {self.dtypes[name]}"
                )
            try:
                out[name] = np.asarray(d[()])
            except OSError as exc:
                first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise FormatError(
                    f"{self.path}: episode {key}: {name} cannot be read ({first}); the file is "
                    f"damaged: re-run {self.tool} --force"
                ) from None
        return out

    def episode_attrs(self, key: str) -> dict[str, Any]:
        """An episode group's attributes."""
        return {k: _decode(v) for k, v in self._group(key).attrs.items()}


class ArrayStoreWriter:
    """Write side of a per-episode array store, one episode at a time.

    Args:
        path: The ``.h5`` file.
        parameters: Run parameters (JSON-serialisable) for the provenance header.
        inputs: Input hashes (JSON-serialisable) for the provenance header.
        force: Replace an existing file.
        resume: Continue an existing store: complete episodes are kept (:attr:`done`),
            half-written ones removed; its parameters and inputs must equal these.

    Raises:
        OutputExistsError: ``path`` exists and neither ``force`` nor ``resume``.
        ArgumentError: ``resume`` on a store of other parameters or inputs; both flags.
        FormatError: ``resume`` on a file that is not a store of this schema.
    """

    reader: ClassVar[type[ArrayStore]]

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        parameters: Mapping[str, Any],
        inputs: Mapping[str, Any],
        force: bool = False,
        resume: bool = False,
    ) -> None:
        self.path = Path(path)
        self.parameters = json.loads(dumps_json(dict(parameters)))
        self.inputs = json.loads(dumps_json(dict(inputs)))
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
            self._file = self._h5("r+")
        self.done: frozenset[str] = frozenset(
            k for k, g in _episode_groups(self._file) if bool(g.attrs.get("complete", False))
        )
        """Complete episodes at open (a resumed run skips these)."""
        self._added: set[str] = set(self.done)

    @property
    def schema(self) -> Schema:
        """The schema of the store written."""
        return self.reader.schema

    def _h5(self, mode: str) -> Any:
        import h5py

        try:
            return h5py.File(self.path, mode)
        except OSError as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise FormatError(
                f"{self.path}: cannot open the {self.schema.id} store for writing ({msg}); "
                "close its readers, or pass --force to start over"
            ) from None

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
                for k, v in self.schema.h5_attrs(self.parameters, self.inputs).items():
                    f.attrs[k] = v
            os.replace(tmp_path, self.path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                tmp_path.unlink()
            raise

    def _open_resume(self) -> Any:
        f = self._h5("r+")
        try:
            self.schema.check_h5(f.attrs, where=str(self.path))
            for what, want in (("parameters", self.parameters), ("inputs", self.inputs)):
                found = json.loads(str(_decode(f.attrs.get(what, "{}"))))
                if found != want:
                    diff = sorted(k for k in set(found) | set(want) if found.get(k) != want.get(k))
                    raise ArgumentError(
                        f"{self.path} was written with other {what} ({', '.join(diff)} differ: "
                        f"store {[found.get(k) for k in diff]}, this run "
                        f"{[want.get(k) for k in diff]}); pass --force to start over or choose "
                        "another --out"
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

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of each dataset after its leading ``T`` axis."""
        raise NotImplementedError

    def add_episode(
        self,
        key: str,
        arrays: Mapping[str, np.ndarray],
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        """Write one episode's arrays (``T`` first), then mark it complete and flush.

        Raises:
            ArgumentError: bad key, episode already written, missing or mis-shaped arrays,
                non-finite values, reserved attribute names.
        """
        if self._file is None:
            raise ArgumentError(f"{self.path}: the writer is closed")
        key = _check_key(key)
        if key in self._added:
            raise ArgumentError(f"{self.path}: episode {key} is already in the store")
        names = self.reader.arrays
        missing = [n for n in names if n not in arrays]
        extra = sorted(set(arrays) - set(names))
        if missing or extra:
            raise ArgumentError(
                f"{self.path}: episode {key}: arrays must be exactly {list(names)}; missing "
                f"{missing}, unexpected {extra}"
            )
        t = int(np.shape(arrays[names[0]])[0]) if np.ndim(arrays[names[0]]) else -1
        trailing = self.trailing_shapes()
        data: dict[str, np.ndarray] = {}
        for name in names:
            a = np.asarray(arrays[name])
            want = (max(t, 0), *trailing[name])
            if a.shape != want:
                raise ArgumentError(
                    f"{self.path}: episode {key}: {name} has shape {a.shape}, expected {want}"
                )
            a = a.astype(self.reader.dtypes[name], copy=False)
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise ArgumentError(
                    f"{self.path}: episode {key}: {name} has {int((~np.isfinite(a)).sum())} "
                    "non-finite values (overflow in the backbone or a diverged model)"
                )
            data[name] = a
        extra_attrs = dict(attrs or {})
        clash = sorted(set(extra_attrs) & _RESERVED)
        if clash:
            raise ArgumentError(f"{self.path}: episode {key}: attributes {clash} are reserved")
        f = self._file
        if key in f:
            del f[key]
        g = f.create_group(key, track_order=True)
        g.attrs["complete"] = False
        g.attrs["frames"] = t
        for k, v in extra_attrs.items():
            scalar = isinstance(v, (str, int, float, bool, np.generic))
            g.attrs[k] = v if scalar else dumps_json(v).strip()
        f.flush()  # the unfinished group is on disk before its data
        for name in names:
            a = data[name]
            kw: dict[str, Any] = {}
            if t > 0:
                per_frame = max(1, int(np.prod(a.shape[1:])) * a.dtype.itemsize)
                rows = max(1, min(t, (1 << 20) // per_frame))
                kw = {"chunks": (rows, *a.shape[1:]), "fletcher32": True}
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

    def __enter__(self: _S) -> _S:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _grid(parameters: Mapping[str, Any], where: str) -> tuple[int, int, int]:
    try:
        h, w = (int(v) for v in parameters["grid"])
        d = int(parameters["projection_dim"])
    except (KeyError, TypeError, ValueError):
        raise FormatError(
            f"{where}: parameters lack 'grid' [h, w] and 'projection_dim'; not a features store "
            "written by openh-kin features"
        ) from None
    return h, w, d


class FeatureStore(ArrayStore):
    """Backbone features (``openh_kin.stores.features`` v1): ``episode(key)["features"]``.

    ``features`` is ``(T, h, w, 128)`` float16 (see the module docstring); :attr:`grid` is
    ``(h, w)``.
    """

    schema = FEATURES_SCHEMA
    arrays = ("features",)
    dtypes: ClassVar[Mapping[str, np.dtype[Any]]] = {"features": np.dtype(np.float16)}
    tool = "`openh-kin features`"

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(path)
        self._shape = _grid(self.parameters, str(self.path))

    @property
    def grid(self) -> tuple[int, int]:
        """``(h, w)`` patch rows and columns."""
        return self._shape[0], self._shape[1]

    @property
    def dim(self) -> int:
        """Feature channels after the projection (128)."""
        return self._shape[2]

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:  # noqa: D102
        return {"features": self._shape}


class FeatureStoreWriter(ArrayStoreWriter):
    """Writer of :class:`FeatureStore` files.

    ``parameters`` must hold ``grid`` ``[h, w]`` and ``projection_dim``.
    """

    reader = FeatureStore

    def __init__(self, path: str | os.PathLike[str], **kw: Any) -> None:
        self._shape = _grid(kw.get("parameters", {}), str(path))
        super().__init__(path, **kw)

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:  # noqa: D102
        return {"features": self._shape}


_VISUAL_TRAILING: dict[str, tuple[int, ...]] = {
    "x_app": (2, 128),
    "quat_xyzw": (2, 4),
    "jaw_rad": (2,),
    "position_centered_m": (2, 3),
}


class VisualStore(ArrayStore):
    """Stage-1 outputs (``openh_kin.stores.visual`` v1), each ``(T, 2, ...)`` float32.

    ``x_app`` (128), ``quat_xyzw`` (``q^v``), ``jaw_rad`` (``a^v``), ``position_centered_m``.
    """

    schema = VISUAL_SCHEMA
    arrays = tuple(_VISUAL_TRAILING)
    dtypes: ClassVar[Mapping[str, np.dtype[Any]]] = {
        k: np.dtype(np.float32) for k in _VISUAL_TRAILING
    }
    tool = "openh_kin.train.stage1.train_stage1"

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:  # noqa: D102
        return dict(_VISUAL_TRAILING)


class VisualStoreWriter(ArrayStoreWriter):
    """Writer of :class:`VisualStore` files."""

    reader = VisualStore

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:  # noqa: D102
        return dict(_VISUAL_TRAILING)


def keys_digest(keys: Sequence[str]) -> str:
    """``sha256:`` of the sorted keys, one per line (shard bookkeeping)."""
    import hashlib

    h = hashlib.sha256()
    for k in sorted(keys):
        h.update(k.encode("utf-8") + b"\n")
    return "sha256:" + h.hexdigest()
