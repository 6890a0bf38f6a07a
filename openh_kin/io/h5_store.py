"""Generic HDF5 store of per-frame arrays keyed by episode (base of every ``openh_kin`` store).

One HDF5 file: root attributes are the provenance header
(:meth:`openh_kin.files.Schema.h5_attrs`) plus whatever a store adds; one group per episode key
(``<leaf>/episode_NNNNNN``, nested groups as h5py makes them from the slash path) with
attributes ``frames`` (``T``) and ``complete`` (true once every dataset is written and
flushed), and datasets whose leading axis is ``T``, written with Fletcher-32 checksums.

**Crash behaviour.** The file is created atomically with its root header (temporary file, then
rename), then episodes are added in place: each episode's datasets are written, its
``complete`` attribute set and the file flushed. A run that stops leaves every finished episode
readable; a half-written episode has ``complete = False`` and is not listed by
:meth:`ArrayStore.keys` (reading it raises a :class:`~openh_kin.errors.FormatError` naming the
file and the episode), and a resumed writer replaces it.

A concrete store subclasses :class:`ArrayStore` (class attributes :attr:`ArrayStore.schema`,
:attr:`ArrayStore.arrays`, :attr:`ArrayStore.dtypes`, :attr:`ArrayStore.tool`, method
:meth:`ArrayStore.trailing_shapes`) and :class:`ArrayStoreWriter` (:attr:`ArrayStoreWriter.reader`,
:meth:`ArrayStoreWriter.trailing_shapes`, and the hooks ``_root_attrs``, ``_check_settings``,
``_cast``, ``_check_values``, ``_group_attrs``, ``_dataset_options``). See
:mod:`openh_kin.io.stores` (landmarks) and :mod:`openh_kin.io.array_stores` (features, visual).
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
    "ArrayStore",
    "ArrayStoreWriter",
    "check_key",
    "decode_attr",
    "episode_groups",
    "open_h5",
]

_S = TypeVar("_S")

_KEY_RE = re.compile(r"^(?:[^/]+/)*[^/]+/episode_\d{6,}$")
_RESERVED = frozenset({"frames", "complete"})


def check_key(key: object) -> str:
    """``key`` if it is ``<leaf>/episode_NNNNNN`` (six or more digits), else ArgumentError."""
    if not isinstance(key, str) or not _KEY_RE.match(key) or key.startswith("/"):
        raise ArgumentError(
            f"episode key {key!r} is not '<leaf>/episode_<index:06d>' (e.g. "
            "'Surgical/jhu/lcsr/arcade/cholecystectomy/episode_000012')"
        )
    return key


def decode_attr(value: Any) -> Any:
    """An HDF5 attribute value as Python: bytes -> ``str``, NumPy scalars -> Python scalars."""
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


def open_h5(path: Path, mode: str, *, noun: str, tool: str) -> Any:
    """``h5py.File(path, mode)`` with the library's errors.

    Args:
        path: The store.
        mode: h5py mode (``r``, ``r+``, ...).
        noun: What the file is, for messages (``landmark store``).
        tool: The command that writes it, for messages (```openh-kin landmarks```).

    Raises:
        DatasetNotFoundError: ``path`` does not exist.
        ArgumentError: the file is locked by another reader or writer.
        FormatError: the file is not readable HDF5 (truncated or damaged).
    """
    import h5py

    try:
        return h5py.File(path, mode)
    except FileNotFoundError:
        raise DatasetNotFoundError(f"{noun} {path} does not exist") from None
    except OSError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "already open" in msg or "unable to lock" in msg.lower():
            raise ArgumentError(
                f"{path}: cannot open for {'reading' if mode == 'r' else 'writing'} ({msg}); "
                "close the readers or writers of this file (close()) first"
            ) from None
        raise FormatError(
            f"{path}: not a readable HDF5 {noun} ({msg}); the file is truncated or "
            f"damaged: re-run {tool} with --force (or restore the file)"
        ) from None


def episode_groups(f: Any) -> Iterator[tuple[str, Any]]:
    """``(key, group)`` of every episode group under the open file ``f``, complete or not."""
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


def _is_complete(g: Any) -> bool:
    return bool(g.attrs.get("complete", False))


class _Closing:
    """``with`` support: ``__exit__`` calls :meth:`close`."""

    def close(self) -> object:
        """Release the file (each subclass says what it returns)."""
        raise NotImplementedError

    def __enter__(self: _S) -> _S:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class ArrayStore(_Closing):
    """Read side of a per-episode array store. Lazy: the file is opened on first use per process.

    Opening checks the schema and version and lists the complete episodes, then closes the
    file; :meth:`episode` reopens it on first use in the calling process (after a fork or in a
    spawned DataLoader worker). Pickling keeps only the path.

    Args:
        path: The ``.h5`` store.

    Raises:
        DatasetNotFoundError: ``path`` does not exist.
        FormatError: not an HDF5 file, damaged, or not of this store's schema and version.
    """

    schema: ClassVar[Schema]
    """Schema id and version of the files this class reads."""
    arrays: ClassVar[tuple[str, ...]]
    """The datasets of an episode group, in writing order (the first one gives ``T``)."""
    dtypes: ClassVar[Mapping[str, np.dtype[Any]]]
    """Stored dtype of each dataset."""
    tool: ClassVar[str] = "openh-kin"
    """The command that writes this store (named in messages)."""
    noun: ClassVar[str | None] = None
    """What the file is called in messages; ``None``: ``<schema id> store``."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._file: Any = None
        self._pid = -1
        if not self.path.is_file():
            raise DatasetNotFoundError(
                f"{self.label()} {self.path} does not exist; write it with {self.tool}"
            )
        f = self._open("r")
        try:
            self.schema.check_h5(f.attrs, where=str(self.path))
            self._attrs = self._read_attrs(f)
            complete: list[str] = []
            incomplete: list[str] = []
            for key, g in episode_groups(f):
                (complete if _is_complete(g) else incomplete).append(key)
        finally:
            f.close()
        self._keys = sorted(complete)
        self._key_set = frozenset(self._keys)
        self.incomplete: tuple[str, ...] = tuple(sorted(incomplete))
        """Episode groups left half-written by an interrupted run (not readable)."""

    @classmethod
    def label(cls) -> str:
        """What the file is called in messages (``landmark store``)."""
        return cls.noun if cls.noun is not None else f"{cls.schema.id} store"

    def _open(self, mode: str) -> Any:
        return open_h5(self.path, mode, noun=self.label(), tool=self.tool)

    def _read_attrs(self, f: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in f.attrs.items():
            v = decode_attr(v)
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
            self._file = self._open("r")
            self._pid = os.getpid()
        return self._file

    def close(self) -> None:
        """Close this process's HDF5 handle (reopened on next use)."""
        if self._file is not None and self._pid == os.getpid():
            with contextlib.suppress(Exception):
                self._file.close()
        self._file = None
        self._pid = -1

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r}, episodes={len(self._keys)})"

    # -- contents ---------------------------------------------------------------------------

    @property
    def attrs(self) -> dict[str, Any]:
        """Root provenance: schema, versions, ``parameters``, ``inputs`` and store extras."""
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
        return int(decode_attr(self._group(key).attrs.get("frames", -1)))

    def episode(self, key: str, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The arrays of one episode (:attr:`arrays`; shapes in the store's module docstring).

        ``names``: only these of :attr:`arrays` (each dataset costs a read).

        Raises:
            DatasetNotFoundError: no such episode.
            FormatError: the episode is incomplete, a dataset is missing, has the wrong shape
                or dtype, or its bytes are damaged (checksum); the message names the file and
                the episode.
        """
        g = self._group(key)
        frames = int(decode_attr(g.attrs.get("frames", -1)))
        trailing = self.trailing_shapes()
        out: dict[str, np.ndarray] = {}
        if names is not None:
            unknown = sorted(set(names) - set(self.arrays))
            if unknown:
                raise ArgumentError(
                    f"{self.path}: no arrays {unknown}; this store has {list(self.arrays)}"
                )
        for name in self.arrays if names is None else [a for a in self.arrays if a in names]:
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
                    f"expected {want} {self.dtypes[name]} for frames={frames}"
                )
            try:
                out[name] = np.asarray(d[()])
            except OSError as exc:
                first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise FormatError(
                    f"{self.path}: episode {key}: {name} cannot be read ({first}); the file is "
                    f"damaged: re-run this episode ({self.tool} --force)"
                ) from None
        return out

    def episode_attrs(self, key: str) -> dict[str, Any]:
        """An episode group's attributes."""
        return {k: decode_attr(v) for k, v in self._group(key).attrs.items()}


class ArrayStoreWriter(_Closing):
    """Write side of a per-episode array store, one episode at a time.

    Args:
        path: The ``.h5`` file.
        parameters: Run parameters (JSON-serialisable) for the provenance header.
        inputs: Input hashes (JSON-serialisable) for the provenance header.
        force: Replace an existing file.
        resume: Continue an existing store: complete episodes are kept (:attr:`done`),
            half-written ones removed; its settings (parameters, inputs) must equal these.
            Without ``resume`` or ``force`` an existing file is an error.

    Raises:
        OutputExistsError: ``path`` exists and neither ``force`` nor ``resume``.
        ArgumentError: ``resume`` on a store of other settings; both flags; the file is open
            elsewhere.
        FormatError: ``resume`` on a file that is not a readable store of this schema.
    """

    reader: ClassVar[type[ArrayStore]]
    """The reader class: gives the schema, dataset names, dtypes and messages."""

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
            k for k, g in episode_groups(self._file) if _is_complete(g)
        )
        """Complete episodes at open (a resumed run skips these)."""
        self._added: set[str] = set(self.done)

    @property
    def schema(self) -> Schema:
        """The schema of the store written."""
        return self.reader.schema

    def _h5(self, mode: str) -> Any:
        return open_h5(self.path, mode, noun=self.reader.label(), tool=self.reader.tool)

    # -- hooks of concrete stores -----------------------------------------------------------

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of each dataset after its leading ``T`` axis."""
        raise NotImplementedError

    def _root_attrs(self) -> dict[str, Any]:
        """Root attributes written after the provenance header."""
        return {}

    def _check_settings(self, f: Any) -> None:
        """On resume: raise ArgumentError if the open store ``f`` has other settings."""
        for what, want in (("parameters", self.parameters), ("inputs", self.inputs)):
            found = json.loads(str(decode_attr(f.attrs.get(what, "{}"))))
            if found != want:
                diff = sorted(k for k in set(found) | set(want) if found.get(k) != want.get(k))
                raise ArgumentError(
                    f"{self.path} was written with other {what} ({', '.join(diff)} differ: "
                    f"store {[found.get(k) for k in diff]}, this run "
                    f"{[want.get(k) for k in diff]}); pass --force to start over or choose "
                    "another --out"
                )

    def _cast(self, name: str, a: np.ndarray) -> np.ndarray:
        """Dataset ``name`` (shape checked) in its stored dtype."""
        return a.astype(self.reader.dtypes[name], copy=False)

    def _check_values(self, key: str, data: Mapping[str, np.ndarray]) -> None:
        """Reject bad values (ArgumentError); default: every float dataset is finite."""
        for name, a in data.items():
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise ArgumentError(
                    f"{self.path}: episode {key}: {name} has {int((~np.isfinite(a)).sum())} "
                    "non-finite values (overflow in the backbone or a diverged model)"
                )

    def _group_attrs(self, key: str, attrs: dict[str, Any]) -> dict[str, Any]:
        """The group attributes to write from the caller's ``attrs`` (reserved ones refused)."""
        clash = sorted(set(attrs) & _RESERVED)
        if clash:
            raise ArgumentError(f"{self.path}: episode {key}: attributes {clash} are reserved")
        return attrs

    def _dataset_options(self, a: np.ndarray) -> dict[str, Any]:
        """``create_dataset`` options of one non-empty dataset: ~1 MiB chunks, Fletcher-32."""
        t = a.shape[0]
        per_frame = max(1, int(np.prod(a.shape[1:])) * a.dtype.itemsize)
        rows = max(1, min(t, (1 << 20) // per_frame))
        return {"chunks": (rows, *a.shape[1:]), "fletcher32": True}

    # -- writing ----------------------------------------------------------------------------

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
                header = self.schema.h5_attrs(self.parameters, self.inputs)
                for k, v in {**header, **self._root_attrs()}.items():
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
            self._check_settings(f)
            for key, g in list(episode_groups(f)):
                if not _is_complete(g):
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
        """Write one episode's arrays (``T`` first), then mark it complete and flush.

        Args:
            key: ``<leaf>/episode_NNNNNN``.
            arrays: Exactly the reader's :attr:`ArrayStore.arrays`, each ``(T, *trailing)``
                (``T`` from the first); values are cast to the stored dtypes.
            attrs: Extra group attributes: scalars are stored as they are, other values as
                JSON text. ``frames`` and ``complete`` are set here.

        Raises:
            ArgumentError: bad key, episode already written, missing or mis-shaped arrays,
                bad values (see the store), reserved attribute names, a closed writer.
        """
        if self._file is None:
            raise ArgumentError(f"{self.path}: the writer is closed")
        key = check_key(key)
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
            data[name] = self._cast(name, a)
        self._check_values(key, data)
        group_attrs = self._group_attrs(key, dict(attrs or {}))
        f = self._file
        if key in f:  # an unfinished group (removed at resume; here only if added twice)
            del f[key]
        g = f.create_group(key, track_order=True)
        g.attrs["complete"] = False
        g.attrs["frames"] = t
        for k, v in group_attrs.items():
            scalar = isinstance(v, (str, int, float, bool, np.generic))
            g.attrs[k] = v if scalar else dumps_json(v).strip()
        f.flush()  # the unfinished group is on disk before its data: a crash leaves it marked
        for name in names:
            a = data[name]
            g.create_dataset(name, data=a, **(self._dataset_options(a) if t > 0 else {}))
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
