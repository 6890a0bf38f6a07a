"""The on-disk cache of prepared episodes (``OpenHKinematics(cache="disk")``).

One folder per split and set of inputs, ``<cache_dir>/<cohort>-fold<k>-<split>-<digest>/``:

* ``index.json`` (schema ``openh_kin.dataset.cache`` version 1, with the provenance header:
  package version, parameters and the hash of every input) holding the per-episode frame
  offsets ``(N + 1,)``, the per-episode metadata and, per array file, its dtype, its shape, its
  size in bytes and the sha256 of its bytes;
* one raw little-endian array file per field, every episode concatenated along the frames:
  ``frame.<name>`` ``(T_total, ...)``, ``arm.<name>`` ``(T_total, 2, ...)`` (frames first, so an
  episode is one contiguous block; samples get ``(2, T, ...)`` by a transposed copy),
  ``static.<name>`` ``(N, ...)``, ``pair_mask`` ``(T_total,)`` (the pair ``(t, t + 1)`` of an
  episode; its last frame's entry is false) and ``quat_neg`` ``(T_total, 2)``.

The folder is written under a temporary name and renamed into place in one step, so a reader
never sees a partial cache; when several processes build at once, the first rename wins and the
others drop their copy and use it. Readers memory-map the files read-only (``numpy.memmap``)
once per process, so forked and spawned DataLoader workers share the page cache.
"""

from __future__ import annotations

import hashlib
import mmap
import os
import shutil
import uuid
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import FormatError
from openh_kin.files import Schema, dumps_json, hash_bytes

from ._episode import PreparedEpisode
from ._setup import default_cache_dir

__all__ = [
    "CACHE_SCHEMA",
    "ENV_CACHE",
    "DiskCache",
    "cache_folder",
    "default_disk_cache_dir",
    "discard",
    "open_or_build",
]

CACHE_SCHEMA = Schema("openh_kin.dataset.cache", 1)
"""The index of a prepared-episode disk cache (``index.json``)."""

ENV_CACHE = "OPENH_CACHE"
"""Environment variable naming the disk cache's folder (default ``<default_cache_dir>/dataset``)."""

_PROBE = 1 << 20
"""Bytes hashed at each end of an array file when a cache is opened (the whole file at build)."""


def default_disk_cache_dir() -> Path:
    """``$OPENH_CACHE``, else ``${XDG_CACHE_HOME:-~/.cache}/openh-kin/dataset``."""
    env = os.environ.get(ENV_CACHE)
    if env:
        return Path(env).expanduser()
    return default_cache_dir() / "dataset"


def _probe_hash(path: Path, size: int) -> str:
    """sha256 of the first and last ``_PROBE`` bytes of a file of ``size`` bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        h.update(fh.read(_PROBE))
        if size > _PROBE:
            fh.seek(max(size - _PROBE, _PROBE))
            h.update(fh.read(_PROBE))
    return "sha256:" + h.hexdigest()


def _map_file(path: Path, dtype: str, shape: tuple[int, ...]) -> NDArray[Any]:
    """A read-only array over a memory map of ``path``, its pages faulted in at once.

    ``MAP_POPULATE`` (Linux) reads the file's pages into the map in one call, instead of one
    page fault per 4 kB on a first epoch; elsewhere a plain ``numpy.memmap``.
    """
    populate = getattr(mmap, "MAP_POPULATE", 0)
    if not populate:
        return np.asarray(np.memmap(path, dtype=dtype, mode="r", shape=shape))
    with open(path, "rb") as fh:
        m = mmap.mmap(fh.fileno(), 0, flags=mmap.MAP_SHARED | populate, prot=mmap.PROT_READ)
    return np.frombuffer(m, dtype=dtype).reshape(shape)  # the array keeps the map alive


class _Writer:
    """Streams prepared episodes into raw array files under ``folder`` (one pass, flat memory)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.files: dict[str, Any] = {}
        self.spec: dict[str, tuple[str, tuple[int, ...]]] = {}
        self.hashes: dict[str, Any] = {}
        self.rows: dict[str, int] = {}
        self.offsets = [0]
        self.meta: list[dict[str, Any]] = []

    def _put(self, name: str, a: NDArray[Any]) -> None:
        a = np.ascontiguousarray(a)
        dt, tail = a.dtype.newbyteorder("<").str, tuple(int(x) for x in a.shape[1:])
        if name not in self.files:
            self.files[name] = open(self.folder / name, "wb")  # noqa: SIM115 - closed in finish
            self.spec[name] = (dt, tail)
            self.hashes[name] = hashlib.sha256()
            self.rows[name] = 0
        elif self.spec[name] != (dt, tail):
            raise FormatError(
                f"disk cache {self.folder}: field {name} is {dt} {tail} in episode "
                f"{len(self.meta)} but {self.spec[name]} before; the episodes disagree"
            )
        data = a.astype(dt, copy=False).tobytes()
        self.files[name].write(data)
        self.hashes[name].update(data)
        self.rows[name] += int(a.shape[0])

    def add(self, p: PreparedEpisode) -> None:
        for name, a in p.frame.items():
            self._put(f"frame.{name}", a)
        for name, a in p.arm.items():
            self._put(f"arm.{name}", np.swapaxes(a, 0, 1))
        for name, a in p.static.items():
            self._put(f"static.{name}", a[None])
        pm = np.zeros(p.n_frames, dtype=bool)
        pm[: max(p.n_frames - 1, 0)] = p.pair_mask
        self._put("pair_mask", pm)
        self._put("quat_neg", np.swapaxes(p.quat_neg, 0, 1))
        self.offsets.append(self.offsets[-1] + p.n_frames)
        self.meta.append(dict(p.meta))

    def finish(self) -> dict[str, Any]:
        arrays = {}
        for name, fh in self.files.items():
            fh.flush()
            os.fsync(fh.fileno())
            fh.close()
            dt, tail = self.spec[name]
            shape = (self.rows[name], *tail)
            size = int(np.prod(shape)) * np.dtype(dt).itemsize
            arrays[name] = {
                "dtype": dt,
                "shape": list(shape),
                "bytes": size,
                "sha256": "sha256:" + self.hashes[name].hexdigest(),
                "probe": _probe_hash(self.folder / name, size),
            }
        return {"offsets": self.offsets, "episodes": self.meta, "arrays": arrays}

    def abort(self) -> None:
        for fh in self.files.values():
            fh.close()


class DiskCache:
    """A built cache folder: its index, and per-process read-only memory maps of its arrays."""

    def __init__(self, folder: Path, index: Mapping[str, Any]) -> None:
        self.folder = folder
        self.offsets = np.asarray(index["offsets"], dtype=np.int64)
        self.meta: list[dict[str, Any]] = list(index["episodes"])
        self.arrays: dict[str, dict[str, Any]] = dict(index["arrays"])
        self.nbytes = int(sum(int(a["bytes"]) for a in self.arrays.values()))
        self._pid = -1
        self._maps: dict[str, NDArray[Any]] = {}
        self._views: dict[int, PreparedEpisode] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_maps"], state["_views"], state["_pid"] = {}, {}, -1  # each process maps its own
        return state

    @property
    def n_episodes(self) -> int:
        return len(self.meta)

    def _map(self) -> dict[str, NDArray[Any]]:
        if self._pid != os.getpid():
            maps: dict[str, NDArray[Any]] = {}
            for name, spec in self.arrays.items():
                shape = tuple(int(x) for x in spec["shape"])
                if int(np.prod(shape)) == 0:
                    maps[name] = np.zeros(shape, dtype=spec["dtype"])
                else:
                    maps[name] = _map_file(self.folder / name, spec["dtype"], shape)
            self._maps, self._views, self._pid = maps, {}, os.getpid()
        return self._maps

    def prepared(self, pos: int) -> PreparedEpisode:
        """Episode ``pos`` as read-only views into the maps (samples copy them)."""
        m = self._map()
        hit = self._views.get(pos)
        if hit is None:
            hit = self._views[pos] = self._make(m, pos)
        return hit

    def _make(self, m: Mapping[str, NDArray[Any]], pos: int) -> PreparedEpisode:
        a, b = int(self.offsets[pos]), int(self.offsets[pos + 1])
        frame: dict[str, NDArray[Any]] = {}
        arm: dict[str, NDArray[Any]] = {}
        static: dict[str, NDArray[Any]] = {}
        for name, arr in m.items():
            group, _, field = name.partition(".")
            if group == "frame":
                frame[field] = arr[a:b]
            elif group == "arm":
                arm[field] = np.swapaxes(arr[a:b], 0, 1)
            elif group == "static":
                static[field] = arr[pos]
        return PreparedEpisode(
            n_frames=b - a,
            frame=frame,
            arm=arm,
            static=static,
            pair_mask=m["pair_mask"][a : max(b - 1, a)],
            quat_neg=np.swapaxes(m["quat_neg"][a:b], 0, 1),
            meta=dict(self.meta[pos]),
        )

    # ------------------------------------------------------------------ open / build
    @classmethod
    def open(cls, folder: Path, inputs: Mapping[str, Any], n_episodes: int) -> DiskCache:
        """The cache in ``folder`` if it was built from ``inputs`` and is intact.

        Raises:
            FileNotFoundError: no cache there.
            FormatError: a cache of other inputs, or a damaged one (the message names the file).
        """
        path = folder / "index.json"
        if not path.is_file():
            raise FileNotFoundError(path)
        obj = CACHE_SCHEMA.read_json(path)
        if obj.get("inputs") != dict(inputs):
            raise FormatError(f"{path}: built from other inputs")
        try:
            cache = cls(folder, obj)
            ok = cache.offsets.shape == (n_episodes + 1,) and cache.n_episodes == n_episodes
        except (KeyError, TypeError, ValueError) as exc:
            raise FormatError(f"{path}: malformed index ({exc})") from exc
        if not ok:
            raise FormatError(f"{path}: holds {cache.n_episodes} episodes, not {n_episodes}")
        total = int(cache.offsets[-1])
        for name, spec in cache.arrays.items():
            f = folder / name
            if not f.is_file() or f.stat().st_size != int(spec["bytes"]):
                got = f.stat().st_size if f.is_file() else "missing"
                raise FormatError(f"{f}: {got} bytes, the index says {spec['bytes']}")
            rows = int(spec["shape"][0])
            if rows != (n_episodes if name.startswith("static.") else total):
                raise FormatError(f"{f}: {rows} rows do not match the index's offsets")
            if _probe_hash(f, int(spec["bytes"])) != spec["probe"]:
                raise FormatError(f"{f}: its bytes do not match the hash in the index")
        return cache

    @classmethod
    def build(
        cls,
        folder: Path,
        episodes: Iterable[PreparedEpisode],
        *,
        inputs: Mapping[str, Any],
        parameters: Mapping[str, Any],
        n_episodes: int,
    ) -> DiskCache:
        """Write ``episodes`` under a temporary name, rename it to ``folder`` (first one wins)."""
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        writer = _Writer(tmp)
        try:
            for p in episodes:
                writer.add(p)
            payload = writer.finish()
            CACHE_SCHEMA.write_json(
                tmp / "index.json", payload, parameters=parameters, inputs=inputs
            )
            try:
                os.rename(tmp, folder)
            except OSError:
                if not (folder / "index.json").is_file():
                    raise
                # another process renamed its copy first: use that one
                shutil.rmtree(tmp, ignore_errors=True)
                return cls.open(folder, inputs, n_episodes)
        except BaseException:
            writer.abort()
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return cls(folder, payload)


def open_or_build(
    folder: Path,
    episodes: Callable[[], Iterable[PreparedEpisode]],
    *,
    inputs: Mapping[str, Any],
    parameters: Mapping[str, Any],
    n_episodes: int,
) -> tuple[DiskCache, bool]:
    """The cache in ``folder`` and whether it was built now.

    An intact cache of ``inputs`` is opened; a missing one is built from ``episodes()``; a
    stale or damaged one is discarded with a warning (stack level: the dataset's user, two
    frames above the dataset method calling this) and built again.

    Raises:
        OSError: the cache cannot be written.
    """
    try:
        return DiskCache.open(folder, inputs, n_episodes), False
    except FileNotFoundError:
        pass
    except (FormatError, OSError, ValueError) as exc:
        discard(folder, f"{exc}", stacklevel=5)
    cache = DiskCache.build(
        folder, episodes(), inputs=inputs, parameters=parameters, n_episodes=n_episodes
    )
    return cache, True


def cache_folder(base: Path, name: str, inputs: Mapping[str, Any]) -> Path:
    """``<base>/<name>-<16 hex digits of the inputs' hash>``."""
    digest = hash_bytes(dumps_json(dict(inputs)).encode("utf-8")).split(":", 1)[1][:16]
    return base / f"{name}-{digest}"


def discard(folder: Path, why: str, *, stacklevel: int = 4) -> None:
    """Move a damaged or stale cache aside and delete it, with a warning naming it.

    ``stacklevel`` is the warning's, counted from this function (default: the caller of the
    caller of the dataset method that calls it, i.e. the dataset's user).
    """
    warnings.warn(f"rebuilding the dataset disk cache: {why}", UserWarning, stacklevel=stacklevel)
    aside = folder.parent / f".{folder.name}.stale-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        os.rename(folder, aside)
    except OSError:
        return  # already gone (another process), or not ours to move
    shutil.rmtree(aside, ignore_errors=True)
