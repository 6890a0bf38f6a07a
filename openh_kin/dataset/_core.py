"""``OpenHKinematics``: the PyTorch dataset of one cohort, fold and split.

Conventions (the sample schema is documented once, in ``docs/dataset.md``):

* A sample is one whole episode, or with ``window_s`` one window that never crosses a recording
  gap (an interval boundary) or an episode. Its frames are the episode's video frames that keep a
  recorded partner after the sync module's :func:`~openh_kin.sync.apply_offsets` (offsets and
  retained intervals, applied exactly once, by that function only); ``video_frame`` says which.
* Arrays are ``(T, ...)`` per frame or ``(2, T, ...)`` per arm (``ARMS`` order). Timestamps are
  the video frames' (seconds from the episode's first video frame, as ``apply_offsets`` keeps
  them); the calibration interval ``C`` is the first second from the episode's first kept frame
  and ``S`` the rest, so inside windows they are the episode's, not the window's.
* Normalisation statistics are fitted on the training partition of the same fold only
  (``train``; ``trainval`` for ``split="trainval"``), never on validation or test episodes.
"""

from __future__ import annotations

import os
import warnings
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import torch
from torch.utils.data import Dataset

from openh_kin.cohorts import Cohort, parse_episode_key, resolve_cohort
from openh_kin.episode import Episode
from openh_kin.errors import ArgumentError, SplitError
from openh_kin.files import dumps_json, hash_bytes, package_version

from ._batching import BatchingMixin
from ._disk import ENV_CACHE, DiskCache, cache_folder, default_disk_cache_dir, open_or_build
from ._episode import (
    AlignedEpisode,
    PreparedEpisode,
    cut_sample,
    estimate_bytes,
    own,
    prepare_episode,
    windows,
)
from ._episode import align_quats as _align_quats
from ._reading import (
    data_file_line,
    file_table,
    lru_get,
    lru_put,
    pair_episode,
    read_episode_rows,
)
from ._setup import (
    CACHE_MODES,
    ENV_ROOT,
    SPLITS,
    check_cache,
    check_review,
    check_window,
    default_cache_dir,
    ensure_data,
    fit_partition,
    load_cohort_splits,
    resolve_root,
    usable_keys,
)
from ._sources import Pairing, StoreSource, check_unique, open_source
from ._stats import (
    STATS_SCHEMA,
    NormStats,
    StatsAccumulator,
    denormalize_values,
    read_cached_stats,
)

if TYPE_CHECKING:
    from openh_kin.io.lerobot import LeafReader
    from openh_kin.io.video import VideoReader
    from openh_kin.splits import Splits
    from openh_kin.trajectory import Trajectory

__all__ = [
    "CACHE_AUTO_BYTES",
    "CACHE_MODES",
    "ENV_ROOT",
    "SPLITS",
    "OpenHKinematics",
    "default_cache_dir",
]

_LRU = 4
"""Prepared episodes kept per process when the cache is off (windows of one episode are cut
from one read)."""

_FILE_LRU = 4
"""Parquet files whose state columns a process keeps with the cache off (one read per file)."""

_FILE_ROWS_UNCACHED = 250_000
"""With the cache off, a v3.0 file of more rows is read per episode (its row groups only)."""

_FILE_ROWS_CACHED = 2_000_000
"""With the cache on, a v3.0 file of more rows is read per episode (its row groups only)."""

CACHE_AUTO_BYTES = 512 * 2**20
"""``cache=None`` keeps prepared episodes when the split's estimate is at most this (bytes)."""


class _Process:
    """Per-process handles and caches (rebuilt in every DataLoader worker)."""

    def __init__(self) -> None:
        self.pid = os.getpid()
        self.episodes: OrderedDict[int, PreparedEpisode] = OrderedDict()
        self.aligned: OrderedDict[int, AlignedEpisode] = OrderedDict()
        self.files: OrderedDict[str, pa.Table | None] = OrderedDict()
        self.videos: OrderedDict[str, VideoReader] = OrderedDict()


class OpenHKinematics(BatchingMixin, Dataset[dict[str, Any]]):
    """Samples of one cohort, fold and split of Open-H (or synthetic) leaves, for training loops.

    Args:
        root: The Open-H root (the folder holding ``Surgical/``); default ``$OPENH_ROOT``.
        cohort: Cohort name (``openh-split cohorts``), cohort JSON file or
            :class:`~openh_kin.cohorts.Cohort`.
        fold: The test fold (1-based).
        split: ``"train"``, ``"val"``, ``"trainval"``, ``"test"`` or ``"all"``.
        splits: A splits file or :class:`~openh_kin.splits.Splits`; default
            ``<root>/splits/<cohort>.json``, else made on the fly with a warning that prints the
            ``openh-split make`` command that makes it reproducibly. Its checksum is verified.
        offsets: Offsets file (``openh-sync estimate``) or mapping ``key -> OffsetRecord`` (or
            frames); applied by :func:`openh_kin.sync.apply_offsets`. ``None``: released pairing.
        retained: Retained-intervals file (``openh-sync review``) or mapping
            ``key -> [(start, stop), ...]`` of video-frame rows; episodes it does not list are
            left out (counted in :attr:`excluded`).
        stores: HDF5 stores (paths or store objects) whose arrays become sample fields; so far
            the landmark store (``openh-kin landmarks``).
        window_s: Window length in seconds; ``None`` for whole episodes.
        stride_s: Step between window starts, seconds (default ``window_s``).
        normalize: Fit (or load) training statistics and add the normalised fields.
        transform: Called on every sample dict, last.
        strict: Reader repairs raise; episodes missing from a store or from the offsets raise.
        with_frames: Add ``frames`` ``(T, H, W, 3)`` uint8 decoded through
            :mod:`openh_kin.io.video` (state-only samples never open a video).
        camera: Video key for ``frames`` (default the cohort's camera for the leaf).
        stats: Statistics to use instead of fitting (e.g. ``train.stats`` for a test set, or a
            ``main`` fit for an ``evaluate_only`` cohort).
        fit_split: Partition the statistics are fitted on: ``"train"`` (default) or
            ``"trainval"`` (default for ``split="trainval"``).
        stats_cache: Folder of the statistics' JSON cache; ``True``: ``default_cache_dir() /
            "stats"``; ``False``: fit every time, write nothing.
        cache: Keep each episode, once read and prepared (offsets, retained intervals, sign
            alignment, normalisation, store rows, all in their final dtypes), in this process's
            memory, so later reads of it only slice and copy arrays. ``None`` (default): on when
            the split's estimate (:attr:`cache_estimate_bytes`) is at most
            ``CACHE_AUTO_BYTES`` (512 MiB); ``True`` or ``"lazy"``: on, filled at first touch;
            ``"preload"``: filled at construction (in the parent, so forked DataLoader workers
            share it copy-on-write and spawned ones receive a copy); ``False``: off (a few
            episodes are kept for windows). Each process holds at most the whole split:
            about 127 bytes per frame for the states plus ``2 F (2 s + 1)`` per store of ``F``
            features (``s`` bytes per value: 1.9 kB for the landmark store in float32).
            ``"disk"``: the prepared episodes of the split are written once to a folder of
            memory-mappable files under ``cache_dir`` (built at construction when missing,
            reused by every later process and DataLoader worker; see docs/dataset.md). Any
            change of an input (leaf files, splits, fold, offsets, retained intervals, stores,
            statistics, dtype, package version) selects another folder, so it is rebuilt; a
            damaged cache is rebuilt with a warning naming the file; an unwritable folder
            falls back to ``"lazy"`` with a warning.
        cache_dir: Folder of the disk caches; default ``$OPENH_CACHE``, else
            ``default_cache_dir() / "dataset"``. Only with ``cache="disk"``.
        in_memory: Old name of ``cache="preload"``.
        dtype: Floating dtype of state and feature tensors (timestamps are float64).
        progress: Show progress bars while fitting statistics, indexing windows or
            downloading.
        download: Fetch the cohort's leaves that are not under ``root`` from the Hugging Face
            Hub (:func:`openh_kin.hub.ensure_cohort`; ``root`` is created when missing). Without
            it, missing leaves raise :class:`~openh_kin.errors.DatasetNotFoundError` naming the
            ``openh-kin download`` command that fetches them.
        download_options: Passed to :func:`openh_kin.hub.download` (``revision``, ``jobs``,
            ``endpoint``, ``token``).

    Raises:
        ArgumentError: a bad argument (the message names it, the value and the accepted range).
        DatasetNotFoundError: no root, a leaf of the cohort not under it (with
            ``download=False``), or a file that does not exist.
        SplitError: the splits do not match the cohort, a split episode is not on disk, or the
            training partition cannot be fitted.
        FormatError: a file (store, offsets, leaf) that does not follow its format.

    Attributes:
        keys: Episode keys of the split (sorted), after exclusions.
        lengths: ``(N,)`` int64 frames per sample (whole episodes: before offsets drop edge
            frames, so a sample can be up to ``|offset|`` frames shorter).
        stats: The :class:`~openh_kin.dataset.NormStats`, or ``None`` with ``normalize=False``.
        feature_names: Names of the ``features`` vector (empty without stores).
        excluded: Episodes of the split left out, ``key -> reason``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str] | None = None,
        cohort: str | os.PathLike[str] | Cohort = "main",
        fold: int = 1,
        split: str = "train",
        *,
        splits: str | os.PathLike[str] | Splits | None = None,
        offsets: Any = None,
        retained: Any = None,
        stores: Sequence[Any] = (),
        window_s: float | None = None,
        stride_s: float | None = None,
        normalize: bool = True,
        transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        strict: bool = False,
        with_frames: bool = False,
        camera: str | None = None,
        stats: NormStats | None = None,
        fit_split: str | None = None,
        stats_cache: str | os.PathLike[str] | bool = True,
        cache: bool | str | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        in_memory: bool = False,
        dtype: torch.dtype = torch.float32,
        progress: bool = True,
        download: bool = False,
        download_options: Mapping[str, Any] | None = None,
    ) -> None:
        self.cohort = resolve_cohort(cohort)
        self.progress = progress
        self.root = resolve_root(root, self.cohort.name, create=bool(download))
        ensure_data(
            self.root,
            self.cohort,
            download=bool(download),
            options=download_options,
            progress=progress,
        )
        if split not in SPLITS:
            raise ArgumentError(f"split={split!r} is not one of {list(SPLITS)}")
        if isinstance(fold, bool) or not isinstance(fold, (int, np.integer)):
            raise ArgumentError(f"fold={fold!r} must be an integer (1-based)")
        self.fold = int(fold)
        self.split = split
        self.strict = bool(strict)
        self.normalize = bool(normalize)
        self.transform = transform
        self.with_frames = bool(with_frames)
        self.camera = camera
        self.cache_mode = check_cache(cache, in_memory)
        self.in_memory = self.cache_mode == "preload"
        if cache_dir is not None and self.cache_mode != "disk":
            raise ArgumentError(f"cache_dir={cache_dir!r} needs cache='disk'")
        self.cache_dir: Path | None = (
            (Path(cache_dir).expanduser() if cache_dir is not None else default_disk_cache_dir())
            if self.cache_mode == "disk"
            else None
        )
        self._disk: DiskCache | None = None
        self.disk_cache_path: Path | None = None
        self.disk_cache_built = False
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise ArgumentError(f"dtype={dtype!r} must be a floating torch dtype")
        self.dtype = dtype
        self.window_s, self.stride_s = check_window(window_s, stride_s)
        self.splits = load_cohort_splits(self.root, self.cohort, splits)
        self.splits_checksum = self.splits.checksum or self.splits.to_json_obj()["checksum"]
        if self.fold not in self.splits.folds:
            raise ArgumentError(
                f"fold={fold} is not a fold of {self.cohort.name!r}: folds are "
                f"1..{self.splits.n_folds}"
            )
        self.pairing = Pairing.build(offsets, retained)
        self.sources: tuple[StoreSource, ...] = tuple(open_source(s) for s in stores)
        check_unique(self.sources)
        self.feature_names: tuple[str, ...] = tuple(
            n for s in self.sources for n in s.feature_names
        )
        self._feature_standardize = (
            np.concatenate([s.feature_standardize for s in self.sources])
            if self.sources
            else np.zeros(0, dtype=bool)
        )
        self._readers: dict[str, LeafReader] = {}
        usable, self.excluded, self.store_missing = usable_keys(
            self._split_keys(split), self._reader, self.pairing, self.sources, strict=self.strict
        )
        self.keys: tuple[str, ...] = tuple(usable)
        check_review(self.pairing, self.keys, strict=self.strict)
        self._pos = {k: i for i, k in enumerate(self.keys)}
        self._proc = _Process()
        self._cache: dict[int, PreparedEpisode] = {}
        self.cache_estimate_bytes = self._estimate_bytes()
        self.cached = self.cache_mode in CACHE_MODES or (
            self.cache_mode == "auto" and self.cache_estimate_bytes <= CACHE_AUTO_BYTES
        )
        self._fitted: dict[str, AlignedEpisode] = {}
        self.stats: NormStats | None = None
        if self.normalize:
            self.stats = stats if stats is not None else self._fit_or_load(fit_split, stats_cache)
            if tuple(self.stats.feature_names) != self.feature_names:
                raise ArgumentError(
                    f"stats hold {len(self.stats.feature_names)} features, the stores give "
                    f"{len(self.feature_names)}; pass statistics fitted with the same stores"
                )
        elif stats is not None:
            raise ArgumentError("stats= was given with normalize=False; drop one of them")
        if self.cache_mode == "disk":
            self._open_disk_cache()
        if self.cached and self._disk is None:  # the fit's episodes are not read twice
            for pos, key in enumerate(self.keys):
                al = self._fitted.get(key)
                if al is not None:
                    self._cache[pos] = self._prepare(al)
        self._fitted.clear()
        self._index, lengths = self._build_index()
        self.lengths = np.asarray(lengths, dtype=np.int64)
        if self.cache_mode == "preload":
            for pos in self._iter_progress(range(len(self.keys)), "loading episodes"):
                self._prepared(pos)
        self._close_handles()

    # ------------------------------------------------------------------ construction
    def _split_keys(self, split: str) -> list[str]:
        if split == "all":
            return sorted(self.splits.episodes)
        return list(self.splits.keys(self.fold, split))

    def _reader(self, leaf: str) -> LeafReader:
        r = self._readers.get(leaf)
        if r is None:
            from openh_kin.io.lerobot import LeafReader

            path = self.root / leaf
            if not (path / "meta" / "info.json").is_file():
                raise SplitError(
                    f"leaf {leaf} of the splits is not under {self.root} (no "
                    f"{path / 'meta' / 'info.json'}); check root, or remake the splits "
                    "(openh-split make --force)"
                )
            r = LeafReader(path, root=self.root, cohort=self.cohort.name, strict=self.strict)
            self._readers[leaf] = r
        return r

    def _iter_progress(self, items: Iterable[Any], desc: str) -> Iterable[Any]:
        if not self.progress:
            return items
        from tqdm import tqdm

        seq = list(items)
        bar: Iterable[Any] = tqdm(seq, desc=desc, leave=False, disable=len(seq) < 2)
        return bar

    # ------------------------------------------------------------------ statistics
    def _common_inputs(self) -> dict[str, Any]:
        """The inputs both the statistics and the disk cache depend on (part of their keys)."""
        return {
            "cohort": self.cohort.name,
            "cohort_definition": self.cohort.definition_hash(),
            "splits_checksum": self.splits_checksum,
            "fold": self.fold,
            "offsets": self.pairing.offsets_hash,
            "retained": self.pairing.retained_hash,
            "stores": {s.kind: s.digest() for s in self.sources},
            "openh_kin_version": package_version(),
        }

    def _data_file_lines(self, keys: Iterable[str]) -> list[str]:
        """One :func:`~openh_kin.dataset._reading.data_file_line` per episode key."""
        lines = []
        for key in keys:
            leaf, idx = parse_episode_key(key)
            lines.append(data_file_line(key, self._reader(leaf).meta(idx).data_file))
        return lines

    def _stats_inputs(self, fs: str, keys: Sequence[str]) -> dict[str, Any]:
        files = self._data_file_lines(keys)
        return {
            **self._common_inputs(),
            "fit_split": fs,
            "fit_data_files": hash_bytes("\n".join(sorted(files)).encode("utf-8")),
        }

    def _fit_or_load(
        self, fit_split: str | None, cache: str | os.PathLike[str] | bool
    ) -> NormStats:
        fs, keys = fit_partition(self.splits, self.cohort.name, self.fold, self.split, fit_split)
        inputs = self._stats_inputs(fs, keys)
        path = None
        if cache is not False:
            folder = default_cache_dir() / "stats" if cache is True else Path(cache).expanduser()
            digest = hash_bytes(dumps_json(inputs).encode("utf-8")).split(":", 1)[1][:16]
            path = folder / f"{self.cohort.name}-fold{self.fold}-{fs}-{digest}.json"
            cached = read_cached_stats(path, inputs)
            if cached is not None:
                return cached
        stats = self.fit_stats(keys, fit_split=fs, inputs=inputs)
        if path is not None:
            try:
                STATS_SCHEMA.write_json(
                    path,
                    {"stats": stats.to_dict()},
                    parameters={"cohort": self.cohort.name, "fold": self.fold, "fit_split": fs},
                    inputs=inputs,
                    force=True,  # a cache entry: same inputs, same content
                )
            except OSError as exc:
                warnings.warn(
                    f"could not write the statistics cache {path}: {exc}", UserWarning, stacklevel=3
                )
        return stats

    def fit_stats(
        self,
        keys: Sequence[str],
        *,
        fit_split: str = "train",
        inputs: Mapping[str, Any] | None = None,
    ) -> NormStats:
        """Fit :class:`NormStats` on the episodes ``keys`` (their aligned, retained frames).

        The dataset calls it with the training partition of its fold; call it yourself only to
        fit on another set of training episodes.
        """
        acc = StatsAccumulator(self.feature_names, self._feature_standardize)
        for key in self._iter_progress(keys, "fitting normalisation"):
            leaf, idx = parse_episode_key(key)
            reader = self._reader(leaf)
            if idx in reader.rejected:
                continue
            if self.pairing.retained is not None and not self.pairing.retained_of(key):
                continue
            al = self._load(key)
            if self.cached and key in self._pos:
                self._fitted[key] = al
            acc.add(
                al.position_m, al.quat_xyzw, al.jaw_rad, al.valid, al.pair_mask, al.features_raw
            )
        return acc.finish(fold=self.fold, fit_split=fit_split, inputs=inputs or {})

    # ------------------------------------------------------------------ index
    def _build_index(self) -> tuple[list[tuple[int, int, int]], list[int]]:
        index: list[tuple[int, int, int]] = []
        lengths: list[int] = []
        if self.window_s is None:
            for pos, key in enumerate(self.keys):
                leaf, idx = parse_episode_key(key)
                ret = self.pairing.retained_of(key)
                n = sum(b - a for a, b in ret) if ret else self._reader(leaf).meta(idx).length
                index.append((pos, 0, -1))
                lengths.append(int(n))
            return index, lengths
        assert self.stride_s is not None
        for pos in self._iter_progress(range(len(self.keys)), "indexing windows"):
            for s, e in windows(self._prepared(pos), self.window_s, self.stride_s):
                index.append((pos, s, e))
                lengths.append(e - s)
        return index, lengths

    # ------------------------------------------------------------------ loading
    def _process(self) -> _Process:
        if self._proc.pid != os.getpid():
            self._proc = _Process()  # forked: the parent's video readers are not ours
        return self._proc

    def _close_handles(self) -> None:
        proc = self._process()
        for v in proc.videos.values():
            v.close()
        proc.videos.clear()
        proc.episodes.clear()
        proc.aligned.clear()
        proc.files.clear()
        for s in self.sources:
            s.close()
        for r in self._readers.values():
            r.close()

    def close(self) -> None:
        """Close open files of this process (they reopen on the next read); the cache stays."""
        self._close_handles()

    def clear_cache(self) -> None:
        """Drop this process's cached episodes (they are read again at the next touch)."""
        self._cache.clear()
        self._close_handles()

    @property
    def cache_bytes(self) -> int:
        """Bytes of the prepared episodes this process holds in its cache now."""
        return sum(p.nbytes for p in self._cache.values())

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_proc"] = None
        state["_fitted"] = {}
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._proc = _Process()

    # ------------------------------------------------------------------ disk cache
    def _disk_inputs(self) -> dict[str, Any]:
        """Everything a prepared episode depends on, hashed (the disk cache's key)."""
        from openh_kin.files import hash_files

        leaves = sorted({parse_episode_key(k)[0] for k in self.keys})
        meta = {}
        for leaf in leaves:
            r = self._reader(leaf)
            files = [p for p in (r.path / "meta").rglob("*") if p.is_file()]
            meta[leaf] = hash_files(files, root=r.path)
        data = self._data_file_lines(self.keys)
        st_hash = (
            hash_bytes(dumps_json(self.stats.to_dict()).encode("utf-8")) if self.stats else None
        )
        return {
            **self._common_inputs(),
            "split": self.split,
            "keys": hash_bytes("\n".join(self.keys).encode("utf-8")),
            "leaf_meta": meta,
            "data_files": hash_bytes("\n".join(data).encode("utf-8")),
            "stats": st_hash,
            "dtype": str(self.dtype),
            "strict": self.strict,
        }

    def _open_disk_cache(self) -> None:
        """Open this split's disk cache, building it when missing, stale or damaged."""
        assert self.cache_dir is not None
        inputs = self._disk_inputs()
        name = f"{self.cohort.name}-fold{self.fold}-{self.split}"
        folder = cache_folder(self.cache_dir, name, inputs)
        self.disk_cache_path = folder
        n = len(self.keys)

        def episodes() -> Iterable[PreparedEpisode]:
            for pos in self._iter_progress(range(n), "writing the disk cache"):
                al = self._fitted.pop(self.keys[pos], None)
                yield self._prepare(al if al is not None else self._load(self.keys[pos]))

        params = {
            "cohort": self.cohort.name,
            "fold": self.fold,
            "split": self.split,
            "dtype": str(self.dtype),
            "normalize": self.normalize,
            "episodes": n,
        }
        try:
            self._disk, self.disk_cache_built = open_or_build(
                folder, episodes, inputs=inputs, parameters=params, n_episodes=n
            )
        except OSError as exc:
            warnings.warn(
                f"cannot write the dataset disk cache under {self.cache_dir} ({exc}); keeping "
                "the prepared episodes in memory instead (cache='lazy'); pass a writable "
                f"cache_dir= or set ${ENV_CACHE}",
                UserWarning,
                stacklevel=4,
            )
            self.cache_mode = "lazy"
            self.disk_cache_path = None
        finally:
            self._process().files.clear()

    @property
    def disk_cache_bytes(self) -> int:
        """Bytes of the disk cache's array files (0 without ``cache="disk"``)."""
        return self._disk.nbytes if self._disk is not None else 0

    def _estimate_bytes(self) -> int:
        """Bytes the cache would hold for every episode of the split (declared lengths)."""
        frames = 0
        for key in self.keys:
            leaf, idx = parse_episode_key(key)
            frames += int(self._reader(leaf).meta(idx).length)
        return estimate_bytes(frames, self.dtype, [len(s.feature_names) for s in self.sources])

    def _prepared(self, pos: int) -> PreparedEpisode:
        """Episode ``pos`` ready to slice: from the cache, else read, paired and prepared."""
        hit = self._cache.get(pos)
        if hit is not None:
            return hit
        if self._disk is not None:
            return self._disk.prepared(pos)
        proc = self._process()
        hit = lru_get(proc.episodes, pos)
        if hit is not None:
            return hit
        p = self._prepare(self._load(self.keys[pos]))
        if self.cached and self._disk is None:
            self._cache[pos] = p
            if len(self._cache) == len(self.keys):
                proc.files.clear()  # every episode is prepared: no file is read again
        else:
            lru_put(proc.episodes, pos, p, _LRU)
        return p

    def _aligned(self, pos: int) -> AlignedEpisode:
        """Episode ``pos`` paired, in float64 (a few kept per process; for :meth:`trajectory`)."""
        proc = self._process()
        hit = lru_get(proc.aligned, pos)
        if hit is not None:
            return hit
        al = self._load(self.keys[pos])
        lru_put(proc.aligned, pos, al, _LRU)
        return al

    def _prepare(self, al: AlignedEpisode) -> PreparedEpisode:
        """Metadata of episode ``al``, then :func:`~openh_kin.dataset._episode.prepare_episode`."""
        key = al.key
        leaf, idx = parse_episode_key(key)
        asg = self.splits.episodes[key]
        meta = {
            "key": key,
            "cohort": self.cohort.name,
            "leaf": leaf,
            "episode_index": idx,
            "stratum": asg.stratum,
            "group": asg.group,
            "fold": self.fold,
            "split": asg.split_in(self.fold) if self.split in ("all", "trainval") else self.split,
            "fps": float(self._reader(leaf).info.fps),
            "offset_frames": al.offset_frames,
            "offset_status": al.offset_status,
        }
        return prepare_episode(al, self.stats, self.dtype, meta)

    def _read_episode(self, leaf: str, idx: int) -> Episode:
        """``LeafReader.read_episode``'s episode, its rows cut from one read of its data file.

        The state columns of a parquet file are read once per process (a few files kept; see
        :func:`~openh_kin.dataset._reading.read_episode_rows` for the fallbacks).
        """
        return read_episode_rows(self._reader(leaf), idx, self._file_table)

    def _file_table(self, reader: LeafReader, meta: Any) -> pa.Table | None:
        """The columns an episode uses, of every row of its data file (``None``: not usable)."""
        path = os.fspath(meta.data_file)
        proc = self._process()
        if path in proc.files:
            proc.files.move_to_end(path)
            return proc.files[path]
        most = _FILE_ROWS_CACHED if self.cached else _FILE_ROWS_UNCACHED
        tbl = file_table(path, reader, max_rows=most)
        # cached: kept until every episode of the split is (_prepared)
        lru_put(proc.files, path, tbl, None if self.cached else _FILE_LRU)
        return tbl

    def _load(self, key: str) -> AlignedEpisode:
        """Read one episode, pair it (``apply_offsets`` once) and read its store rows."""
        leaf, idx = parse_episode_key(key)
        ep: Episode = self._read_episode(leaf, idx)
        return pair_episode(key, ep, self.pairing, self.sources)

    def _video(self, key: str) -> VideoReader:
        proc = self._process()
        v = lru_get(proc.videos, key)
        if v is not None:
            return v
        leaf, idx = parse_episode_key(key)
        reader = self._reader(leaf)
        cam = self.camera or self._camera_of(leaf) or reader.default_camera()
        v = reader.open_video(idx, cam)
        if torch.utils.data.get_worker_info() is not None:
            v.threads = 1  # keep the cores for the other workers
        for old in lru_put(proc.videos, key, v, 2):
            old.close()
        return v

    def _camera_of(self, leaf: str) -> str | None:
        for spec in self.cohort.leaves:
            if spec.path == leaf and spec.camera_key:
                return spec.camera_key
        return self.cohort.camera_key

    # ------------------------------------------------------------------ samples
    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i: int) -> dict[str, Any]:
        """Sample ``i`` (see docs/dataset.md for every field)."""
        n = len(self._index)
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool) or not -n <= i < n:
            raise IndexError(f"sample index {i!r} out of range for {n} samples")
        pos, start, stop = self._index[int(i)]
        p = self._prepared(pos)
        sample = self._sample(p, start, p.n_frames if stop < 0 else stop, int(i))
        if self.transform is not None:
            sample = self.transform(sample)
        return sample

    def _sample(self, p: PreparedEpisode, s: int, e: int, i: int) -> dict[str, Any]:
        """Slices ``[s, e)`` of a prepared episode, each copied into a tensor of its own."""
        out = cut_sample(p, s, e, self.dtype)
        if self.with_frames:
            out["frames"] = own(self._video(p.meta["key"]).read(p.frame["video_frame"][s:e]))
        out.update(p.meta)
        out["window_start"] = int(s)
        out["index"] = i
        return out

    # ------------------------------------------------------------------ physical units
    def denormalize(
        self,
        values: Mapping[str, Any],
        *,
        center_m: Any = None,
        clip_jaw: bool = False,
    ) -> dict[str, Any]:
        """Physical units from normalised values (a sample, a batch or model outputs).

        ``position_norm`` becomes ``position_m`` (metres; plus ``center_m`` when given, e.g. a
        sample's ``position_center_m`` ``(2, 3)``, broadcast over time; without it positions are
        known up to a translation, which the paper's position metrics remove), ``jaw_norm``
        becomes ``jaw_rad`` (``clip_jaw`` projects onto the training jaw range, as the paper
        does at inference), ``features`` are returned in store units as ``features_raw``, and
        ``quat_xyzw`` is normalised to unit length. Other entries are left out.

        Raises:
            ArgumentError: the dataset was built with ``normalize=False``.
        """
        st = self.stats
        if st is None:
            raise ArgumentError("denormalize needs normalisation statistics (normalize=True)")
        return denormalize_values(st, values, center_m=center_m, clip_jaw=clip_jaw)

    def trajectory(self, i: int) -> Trajectory:
        """Sample ``i``'s recorded states as a float64 :class:`~openh_kin.trajectory.Trajectory`.

        The reference a method's predictions are scored against (same frames and intervals).
        """
        from openh_kin.trajectory import Trajectory

        pos, s, e = self._index[int(i)]
        al = self._aligned(pos)
        e = al.n_frames if e < 0 else e
        ids = al.interval_id[s:e]
        return Trajectory(
            key=al.key,
            timestamp_s=al.timestamp_s[s:e],
            position_m=al.position_m[:, s:e],
            quat_xyzw=_align_quats(
                al.quat_xyzw[:, s:e],
                al.valid[:, s:e],
                ids - (ids[0] if ids.size else 0),
                self.stats.q_anchor_xyzw if self.stats is not None else None,
            ),
            jaw_rad=al.jaw_rad[:, s:e],
            interval_id=ids - (ids[0] if ids.size else 0),
            valid=al.valid[:, s:e],
        )

    def summary(self) -> dict[str, Any]:
        """Counts for reports: samples, episodes, frames, exclusions, offset statuses."""
        statuses = Counter(self.pairing.offset_of(k)[1] for k in self.keys)
        return {
            "cohort": self.cohort.name,
            "fold": self.fold,
            "split": self.split,
            "samples": len(self),
            "episodes": len(self.keys),
            "frames": int(self.lengths.sum()) if self.lengths.size else 0,
            "excluded": len(self.excluded),
            "excluded_reasons": dict(Counter(r.split(":", 1)[0] for r in self.excluded.values())),
            "offset_status": dict(statuses),
            "store_missing": dict(self.store_missing),
            "stores": [str(s.path) for s in self.sources],
            "features": len(self.feature_names),
            "window_s": self.window_s,
        }

    def __repr__(self) -> str:
        mode = "episodes" if self.window_s is None else f"windows of {self.window_s:g} s"
        return (
            f"OpenHKinematics(cohort={self.cohort.name!r}, fold={self.fold}, "
            f"split={self.split!r}, {len(self)} samples ({mode}) from {len(self.keys)} episodes, "
            f"stores={[s.kind for s in self.sources]}, normalize={self.normalize})"
        )
