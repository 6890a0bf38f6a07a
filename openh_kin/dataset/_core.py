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
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset

from openh_kin.cohorts import Cohort, parse_episode_key, resolve_cohort
from openh_kin.episode import Episode, find_runs
from openh_kin.errors import (
    ArgumentError,
    DatasetNotFoundError,
    FormatError,
    SplitError,
)
from openh_kin.files import dumps_json, hash_bytes, package_version

from ._batching import (
    EpisodeSampler,
    LengthBucketBatchSampler,
    ShardedIterable,
    collate,
)
from ._disk import ENV_CACHE, DiskCache, cache_folder, default_disk_cache_dir, discard
from ._sources import Pairing, StoreSource, check_unique, open_source, sync_module
from ._stats import STATS_SCHEMA, NormStats, StatsAccumulator

if TYPE_CHECKING:
    from openh_kin.io.lerobot import LeafReader
    from openh_kin.io.video import VideoReader
    from openh_kin.splits import Splits
    from openh_kin.trajectory import Trajectory

__all__ = ["ENV_ROOT", "SPLITS", "OpenHKinematics", "default_cache_dir"]

ENV_ROOT = "OPENH_ROOT"
"""Environment variable holding the Open-H root when ``root`` is not given."""

SPLITS: tuple[str, ...] = ("train", "val", "trainval", "test", "all")
"""Accepted ``split`` values; ``all`` is every episode of the splits file."""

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

CACHE_MODES: tuple[str, ...] = ("lazy", "preload", "disk")
"""String values of ``cache=`` (``True`` is ``"lazy"``)."""

_NO_ANCHOR = np.array([0.0, 0.0, 0.0, 1.0])

_NUMPY_DTYPES: dict[torch.dtype, Any] = {
    torch.float16: np.float16,
    torch.float32: np.float32,
    torch.float64: np.float64,
}

_STATE_BYTES_PER_FRAME = 8 + 8 + 2 + 8 + 1 + 2 + 2
"""Per frame, besides the floating arrays: timestamp, interval id, C/S masks, video frame,
pair mask, validity and the quaternion sign bits (bytes)."""

_STATE_FLOATS_PER_FRAME = 2 * (3 + 4 + 1) + 2 * (3 + 1)
"""Floating values per frame: position, quaternion, jaw per arm, plus their normalised forms."""


def default_cache_dir() -> Path:
    """``${XDG_CACHE_HOME:-~/.cache}/openh-kin``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "openh-kin"


@dataclass
class _Aligned:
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
class _Prepared:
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


class _Process:
    """Per-process handles and caches (rebuilt in every DataLoader worker)."""

    def __init__(self) -> None:
        self.pid = os.getpid()
        self.episodes: OrderedDict[int, _Prepared] = OrderedDict()
        self.aligned: OrderedDict[int, _Aligned] = OrderedDict()
        self.files: OrderedDict[str, pa.Table | None] = OrderedDict()
        self.videos: OrderedDict[str, VideoReader] = OrderedDict()


class OpenHKinematics(Dataset[dict[str, Any]]):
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
        self.root = _resolve_root(root, self.cohort.name, create=bool(download))
        self._ensure_data(bool(download), download_options)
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
        self.cache_mode = _check_cache(cache, in_memory)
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
        self.window_s, self.stride_s = _check_window(window_s, stride_s)
        self.splits = self._load_splits(splits)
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
        self.excluded: dict[str, str] = {}
        self.store_missing: dict[str, int] = {}
        keys = self._split_keys(split)
        self.keys: tuple[str, ...] = tuple(self._usable(keys))
        self._check_review(self.keys)
        self._pos = {k: i for i, k in enumerate(self.keys)}
        self._proc = _Process()
        self._cache: dict[int, _Prepared] = {}
        self.cache_estimate_bytes = self._estimate_bytes()
        self.cached = self.cache_mode in CACHE_MODES or (
            self.cache_mode == "auto" and self.cache_estimate_bytes <= CACHE_AUTO_BYTES
        )
        self._fitted: dict[str, _Aligned] = {}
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
    def _ensure_data(self, download: bool, options: Mapping[str, Any] | None) -> None:
        """The cohort's leaves are under the root, or fetched (``download``), or an error."""
        if options is not None and not isinstance(options, Mapping):
            raise ArgumentError(
                f"download_options={options!r} must be a mapping of openh_kin.hub.download "
                "options (revision, jobs, endpoint, token)"
            )
        if not self.cohort.leaves:  # episodes not identified in the release: nothing to check
            if download:
                raise ArgumentError(
                    f"cohort {self.cohort.name!r} lists no leaves, so download=True cannot "
                    "fetch it; fetch its leaves with openh-kin download --leaves ... --root "
                    f"{self.root}"
                )
            return
        from openh_kin.hub import ensure_cohort

        kwargs = {"progress": bool(self.progress), **dict(options or {})} if download else {}
        try:
            ensure_cohort(self.root, self.cohort, download=download, **kwargs)
        except DatasetNotFoundError as exc:
            env = os.environ.get(ENV_ROOT)
            src = (
                f"${ENV_ROOT}"
                if env and Path(env).expanduser() == self.root
                else "the root= argument"
            )
            raise DatasetNotFoundError(
                f"{exc}. The root {self.root} comes from {src}: point root= or the environment "
                f"variable {ENV_ROOT} at the Open-H root that holds the cohort"
            ) from exc

    def _load_splits(self, splits: Any) -> Splits:
        from openh_kin.splits import Splits, load_splits, make_splits

        name = self.cohort.name
        if isinstance(splits, Splits):
            splits.validate()
            s = splits
        elif splits is not None:
            s = load_splits(Path(splits).expanduser())
        else:
            default = self.root / "splits" / f"{name}.json"
            if default.is_file():
                s = load_splits(default)
            else:
                cmd = (
                    f"openh-split make --root {self.root} --cohort {name} --seed 0 --out {default}"
                )
                warnings.warn(
                    f"no splits file for cohort {name!r} at {default}; making the splits on the "
                    f"fly (seed 0). Make them reproducibly once with: {cmd}",
                    UserWarning,
                    stacklevel=3,
                )
                s = make_splits(self.root, self.cohort)
        if s.cohort != name:
            raise SplitError(
                f"the splits {s.path or ''} are of cohort {s.cohort!r}, not {name!r}; pass the "
                f"splits file of {name!r}"
            )
        return s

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

    def _usable(self, keys: Iterable[str]) -> list[str]:
        """Keys that are on disk and retained; records the others in ``excluded``."""
        out = []
        missing_store: Counter[str] = Counter()
        for key in keys:
            leaf, idx = parse_episode_key(key)
            reader = self._reader(leaf)
            try:
                reader.meta(idx)
            except DatasetNotFoundError:
                raise SplitError(
                    f"episode {key} of the splits is not in {reader.path}; the leaf changed "
                    "since the splits were made: remake them (openh-split make --force)"
                ) from None
            if idx in reader.rejected:
                self.excluded[key] = f"rejected by the reader: {reader.rejected[idx]}"
                continue
            if self.pairing.retained is not None and not self.pairing.retained_of(key):
                self.excluded[key] = "no retained interval (openh-sync review left it out)"
                continue
            if self.strict and self.pairing.offsets is not None and key not in self.pairing.offsets:
                raise FormatError(
                    f"{self.pairing.offsets_source}: no offset for {key} (strict=True); "
                    "re-run openh-sync estimate over the cohort"
                )
            for src in self.sources:
                if key not in src:
                    if self.strict:
                        raise FormatError(
                            f"store {src.path} has no complete episode {key} (strict=True); "
                            "finish or rebuild the store"
                        )
                    missing_store[src.kind] += 1
            out.append(key)
        self.store_missing = dict(missing_store)
        if missing_store:
            warnings.warn(
                f"{dict(missing_store)} episodes of the split are missing from the stores; "
                "their store fields are NaN and marked unavailable",
                UserWarning,
                stacklevel=4,
            )
        return out

    def _check_review(self, keys: Sequence[str]) -> None:
        bad = self.pairing.review_mismatches(keys)
        if not bad:
            return
        k = bad[0]
        msg = (
            f"{len(bad)} episodes' retained intervals ({self.pairing.retained_source}) were "
            f"reviewed at other offsets than the ones applied, e.g. {k}: reviewed at "
            f"{self.pairing.reviewed_offsets[k]:g} frames, applied {self.pairing.offset_of(k)[0]:g}"
            f" ({self.pairing.offsets_source or 'no offsets given'}); pass the offsets file the "
            "review used"
        )
        if self.strict:
            raise FormatError(msg + " (strict=True)")
        warnings.warn(msg, UserWarning, stacklevel=4)

    def _iter_progress(self, items: Iterable[Any], desc: str) -> Iterable[Any]:
        if not self.progress:
            return items
        from tqdm import tqdm

        seq = list(items)
        bar: Iterable[Any] = tqdm(seq, desc=desc, leave=False, disable=len(seq) < 2)
        return bar

    # ------------------------------------------------------------------ statistics
    def _fit_keys(self, fit_split: str | None) -> tuple[str, list[str]]:
        fs = fit_split or ("trainval" if self.split == "trainval" else "train")
        if fs not in ("train", "trainval"):
            raise ArgumentError(f"fit_split={fit_split!r} must be 'train' or 'trainval'")
        if self.splits.policy == "evaluate_only":
            fit = self.splits.fit_on
            hint = (
                f"OpenHKinematics(cohort={fit.cohort!r}, fold={fit.fold}, split={fit.split!r}, "
                "...).stats"
                if fit is not None
                else "the statistics of the cohort its networks were fitted on"
            )
            raise SplitError(
                f"cohort {self.cohort.name!r} is evaluate-only: it has no training partition to "
                f"fit normalisation on; pass stats={hint}"
            )
        keys = list(self.splits.keys(self.fold, fs))
        return fs, keys

    def _stats_inputs(self, fs: str, keys: Sequence[str]) -> dict[str, Any]:
        files = []
        for key in keys:
            leaf, idx = parse_episode_key(key)
            meta = self._reader(leaf).meta(idx)
            st = meta.data_file.stat() if meta.data_file.exists() else None
            files.append(
                f"{key}\t{meta.data_file.name}\t{st.st_size if st else -1}\t"
                f"{st.st_mtime_ns if st else -1}"
            )
        return {
            "cohort": self.cohort.name,
            "cohort_definition": self.cohort.definition_hash(),
            "splits_checksum": self.splits_checksum,
            "fold": self.fold,
            "fit_split": fs,
            "offsets": self.pairing.offsets_hash,
            "retained": self.pairing.retained_hash,
            "stores": {s.kind: s.digest() for s in self.sources},
            "fit_data_files": hash_bytes("\n".join(sorted(files)).encode("utf-8")),
            "openh_kin_version": package_version(),
        }

    def _fit_or_load(
        self, fit_split: str | None, cache: str | os.PathLike[str] | bool
    ) -> NormStats:
        fs, keys = self._fit_keys(fit_split)
        inputs = self._stats_inputs(fs, keys)
        path = None
        if cache is not False:
            folder = default_cache_dir() / "stats" if cache is True else Path(cache).expanduser()
            digest = hash_bytes(dumps_json(inputs).encode("utf-8")).split(":", 1)[1][:16]
            path = folder / f"{self.cohort.name}-fold{self.fold}-{fs}-{digest}.json"
            cached = _read_cached(path, inputs)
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
            p = self._prepared(pos)
            fps = float(p.meta["fps"])
            w = max(round(self.window_s * fps), 1)
            step = max(round(self.stride_s * fps), 1)
            for a, b in find_runs(p.frame["interval_id"]).tolist():
                for s in range(a, b - w + 1, step):
                    index.append((pos, s, s + w))
                    lengths.append(w)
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
        data = []
        for key in self.keys:
            leaf, idx = parse_episode_key(key)
            f = self._reader(leaf).meta(idx).data_file
            st = f.stat() if f.exists() else None
            data.append(
                f"{key}\t{f.name}\t{st.st_size if st else -1}\t{st.st_mtime_ns if st else -1}"
            )
        st_hash = (
            hash_bytes(dumps_json(self.stats.to_dict()).encode("utf-8")) if self.stats else None
        )
        return {
            "cohort": self.cohort.name,
            "cohort_definition": self.cohort.definition_hash(),
            "splits_checksum": self.splits_checksum,
            "fold": self.fold,
            "split": self.split,
            "keys": hash_bytes("\n".join(self.keys).encode("utf-8")),
            "leaf_meta": meta,
            "data_files": hash_bytes("\n".join(data).encode("utf-8")),
            "offsets": self.pairing.offsets_hash,
            "retained": self.pairing.retained_hash,
            "stores": {s.kind: s.digest() for s in self.sources},
            "stats": st_hash,
            "dtype": str(self.dtype),
            "strict": self.strict,
            "openh_kin_version": package_version(),
        }

    def _open_disk_cache(self) -> None:
        """Open this split's disk cache, building it when missing, stale or damaged."""
        assert self.cache_dir is not None
        inputs = self._disk_inputs()
        name = f"{self.cohort.name}-fold{self.fold}-{self.split}"
        folder = cache_folder(self.cache_dir, name, inputs)
        self.disk_cache_path = folder
        n = len(self.keys)
        try:
            self._disk = DiskCache.open(folder, inputs, n)
            self._fitted.clear()
            return
        except FileNotFoundError:
            pass
        except (FormatError, OSError, ValueError) as exc:
            discard(folder, f"{exc}")

        def episodes() -> Iterable[_Prepared]:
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
            self._disk = DiskCache.build(
                folder, episodes(), inputs=inputs, parameters=params, n_episodes=n
            )
            self.disk_cache_built = True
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
        item = torch.empty(0, dtype=self.dtype).element_size()
        per = _STATE_BYTES_PER_FRAME + _STATE_FLOATS_PER_FRAME * item
        per += sum(2 * len(s.feature_names) * (2 * item + 1) for s in self.sources)
        return int(frames * per)

    def _prepared(self, pos: int) -> _Prepared:
        """Episode ``pos`` ready to slice: from the cache, else read, paired and prepared."""
        hit = self._cache.get(pos)
        if hit is not None:
            return hit
        if self._disk is not None:
            return self._disk.prepared(pos)
        proc = self._process()
        hit = proc.episodes.get(pos)
        if hit is not None:
            proc.episodes.move_to_end(pos)
            return hit
        p = self._prepare(self._load(self.keys[pos]))
        if self.cached and self._disk is None:
            self._cache[pos] = p
            if len(self._cache) == len(self.keys):
                proc.files.clear()  # every episode is prepared: no file is read again
        else:
            proc.episodes[pos] = p
            while len(proc.episodes) > _LRU:
                proc.episodes.popitem(last=False)
        return p

    def _aligned(self, pos: int) -> _Aligned:
        """Episode ``pos`` paired, in float64 (a few kept per process; for :meth:`trajectory`)."""
        proc = self._process()
        hit = proc.aligned.get(pos)
        if hit is not None:
            proc.aligned.move_to_end(pos)
            return hit
        al = self._load(self.keys[pos])
        proc.aligned[pos] = al
        while len(proc.aligned) > _LRU:
            proc.aligned.popitem(last=False)
        return al

    def _prepare(self, al: _Aligned) -> _Prepared:
        """Sign alignment, normalisation and dtypes, once per episode (see :class:`_Prepared`)."""
        np_dt = _NUMPY_DTYPES.get(self.dtype, np.float32)

        def f(a: Any) -> NDArray[Any]:
            return np.ascontiguousarray(a, dtype=np_dt)

        st = self.stats
        anchor = st.q_anchor_xyzw if st is not None else None
        quat = _align_quats(al.quat_xyzw, al.valid, al.interval_id, anchor)
        ref = np.broadcast_to(_NO_ANCHOR if anchor is None else anchor, (2, 4))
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
        return _Prepared(
            n_frames=al.n_frames,
            frame=frame,
            arm=arm,
            static=static,
            pair_mask=np.asarray(np.diff(frame["interval_id"]) == 0),
            quat_neg=np.ascontiguousarray(neg),
            meta=meta,
        )

    def _read_episode(self, leaf: str, idx: int) -> Episode:
        """``LeafReader.read_episode``'s episode, its rows cut from one read of its data file.

        The state columns of a parquet file are read once per process (a few files kept) and
        each episode's rows go through ``LeafReader.episode_from_table``, the reader's own
        checks and repairs; anything unusual (a missing column, rows that do not match the
        episode table, an unreadable file) falls back to ``read_episode``, which then gives
        the reader's own result or error.
        """
        from openh_kin.io.parquet_rows import where_of

        reader = self._reader(leaf)
        meta = reader.meta(idx)
        if idx not in reader.rejected:
            tbl = self._file_table(reader, meta)
            if tbl is not None:
                if reader.info.is_v3:
                    a, b = (int(x) for x in meta.row_range)
                else:
                    a, b = 0, tbl.num_rows
                if 0 <= a < b <= tbl.num_rows and b - a == meta.length:
                    prov = {
                        "source": "file",
                        "data_file": str(meta.data_file),
                        "row_range": (a, b),
                        "videos": {k: str(v.path) for k, v in meta.videos.items()},
                    }
                    try:
                        return reader.episode_from_table(
                            tbl.slice(a, b - a), idx, where=where_of(meta), provenance=prov
                        )
                    except FormatError:
                        pass  # read_episode below raises (or repairs) as the reader does
        return reader.read_episode(idx)

    def _file_table(self, reader: LeafReader, meta: Any) -> pa.Table | None:
        """The columns an episode uses, of every row of its data file (``None``: not usable)."""
        from openh_kin.io.leaf_layout import TASK_COLUMN, TOOL_COLUMNS

        path = os.fspath(meta.data_file)
        proc = self._process()
        if path in proc.files:
            proc.files.move_to_end(path)
            return proc.files[path]
        tbl: pa.Table | None = None
        try:
            import pyarrow.parquet as pq

            cols = list(reader.arm_map.columns)
            pf = pq.ParquetFile(path, memory_map=True)
            try:
                names = set(pf.schema_arrow.names)
                most = _FILE_ROWS_CACHED if self.cached else _FILE_ROWS_UNCACHED
                small = not reader.info.is_v3 or pf.metadata.num_rows <= most
                if small and all(c in names for c in cols) and "episode_index" in names:
                    want = [*cols, "timestamp", "frame_index", "episode_index", "task_index"]
                    want += list(TOOL_COLUMNS.values())
                    if not reader.tasks:
                        want.append(TASK_COLUMN)
                    use = [c for c in dict.fromkeys(want) if c in names]
                    tbl = pf.read(columns=use).combine_chunks()
            finally:
                pf.close()
        except (OSError, pa.ArrowException, FormatError):
            tbl = None
        proc.files[path] = tbl
        if not self.cached:  # cached: kept until every episode of the split is (_prepared)
            while len(proc.files) > _FILE_LRU:
                proc.files.popitem(last=False)
        return tbl

    def _load(self, key: str) -> _Aligned:
        """Read one episode, pair it (``apply_offsets`` once) and read its store rows."""
        from openh_kin.metrics import calibration_masks

        leaf, idx = parse_episode_key(key)
        ep: Episode = self._read_episode(leaf, idx)
        off, status = self.pairing.offset_of(key)
        if self.pairing.active:
            sync = sync_module()
            aligned = sync.apply_offsets(ep, off, retained=self.pairing.retained_of(key))
            epi: Episode = aligned.episode
            rows = np.asarray(aligned.rows, dtype=np.int64)
        else:
            epi = ep
            rows = np.arange(ep.n_frames, dtype=np.int64)
        fields: dict[str, NDArray[Any]] = {}
        feats: list[NDArray[np.float32]] = []
        for src in self.sources:
            f = src.fields(key, rows, ep.n_frames) if key in src else src.missing_fields(rows.size)
            fields.update(f)
            feats.append(src.features(f))
        c, _ = calibration_masks(epi.timestamp_s)
        return _Aligned(
            key=key,
            timestamp_s=np.asarray(epi.timestamp_s, np.float64),
            position_m=epi.position_m,
            quat_xyzw=epi.quat_xyzw,
            jaw_rad=epi.jaw_rad,
            valid=epi.valid,
            interval_id=np.asarray(epi.intervals.interval_id, np.int64),
            video_rows=rows,
            calibration=np.asarray(c, bool),
            offset_frames=float(off),
            offset_status=status,
            fields=fields,
            features_raw=np.concatenate(feats, axis=-1) if feats else None,
        )

    def _video(self, key: str) -> VideoReader:
        proc = self._process()
        v = proc.videos.get(key)
        if v is not None:
            proc.videos.move_to_end(key)
            return v
        leaf, idx = parse_episode_key(key)
        reader = self._reader(leaf)
        cam = self.camera or self._camera_of(leaf) or reader.default_camera()
        v = reader.open_video(idx, cam)
        if torch.utils.data.get_worker_info() is not None:
            v.threads = 1  # keep the cores for the other workers
        proc.videos[key] = v
        while len(proc.videos) > 2:
            _, old = proc.videos.popitem(last=False)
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

    def _sample(self, p: _Prepared, s: int, e: int, i: int) -> dict[str, Any]:
        """Slices ``[s, e)`` of a prepared episode, each copied into a tensor of its own."""
        whole = s == 0 and e == p.n_frames
        post = None if self.dtype in _NUMPY_DTYPES else self.dtype
        fr = p.frame
        t = _own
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
        if self.with_frames:
            out["frames"] = t(self._video(p.meta["key"]).read(fr["video_frame"][s:e]))
        out.update(p.meta)
        out["window_start"] = int(s)
        out["index"] = i
        return out

    # ------------------------------------------------------------------ batching
    collate = staticmethod(collate)

    def sampler(
        self,
        *,
        shuffle: bool = True,
        seed: int = 0,
        num_replicas: int | None = None,
        rank: int | None = None,
        drop_last: bool = False,
        pad: bool = True,
    ) -> EpisodeSampler:
        """A ``DistributedSampler``-compatible sampler sharding samples by frames.

        Ranks (default ``torch.distributed``'s) get disjoint shards whose sizes differ by at
        most one before padding and whose frames are balanced; see
        :class:`~openh_kin.dataset.EpisodeSampler`.
        """
        return EpisodeSampler(
            self.lengths,
            num_replicas=num_replicas,
            rank=rank,
            shuffle=shuffle,
            seed=seed,
            drop_last=drop_last,
            pad=pad,
        )

    def batch_sampler(
        self,
        batch_size: int,
        *,
        bucket_size: int | None = None,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
        num_replicas: int | None = None,
        rank: int | None = None,
        pad: bool = True,
    ) -> LengthBucketBatchSampler:
        """Length-bucketed batches of this rank's shard (``DataLoader(batch_sampler=...)``)."""
        return LengthBucketBatchSampler(
            self.lengths,
            batch_size,
            bucket_size=bucket_size,
            shuffle=shuffle,
            seed=seed,
            drop_last=drop_last,
            num_replicas=num_replicas,
            rank=rank,
            pad=pad,
        )

    def iterable(
        self,
        *,
        shuffle: bool = False,
        seed: int = 0,
        num_replicas: int | None = None,
        rank: int | None = None,
        drop_last: bool = False,
        pad: bool = True,
    ) -> ShardedIterable:
        """An ``IterableDataset`` over this dataset, sharded by rank and DataLoader worker."""
        return ShardedIterable(
            self,
            shuffle=shuffle,
            seed=seed,
            num_replicas=num_replicas,
            rank=rank,
            drop_last=drop_last,
            pad=pad,
        )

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
        out: dict[str, Any] = {}
        if "position_norm" in values:
            c = center_m
            if c is not None:
                c = c.unsqueeze(-2) if hasattr(c, "unsqueeze") else np.asarray(c)[..., None, :]
            out["position_m"] = st.denormalize_position(values["position_norm"], c)
        if "jaw_norm" in values:
            out["jaw_rad"] = st.denormalize_jaw(values["jaw_norm"], clip=clip_jaw)
        if "features" in values:
            out["features_raw"] = st.denormalize_features(values["features"])
        if "quat_xyzw" in values:
            from openh_kin.quaternion import normalize

            out["quat_xyzw"] = normalize(values["quat_xyzw"])
        return out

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


# ---------------------------------------------------------------------- helpers
def _own(a: NDArray[Any], dtype: torch.dtype | None = None) -> torch.Tensor:
    """A tensor owning a copy of ``a`` (a sample never aliases the cached episode)."""
    out = torch.from_numpy(a.copy())
    return out if dtype is None or not out.is_floating_point() else out.to(dtype)


def _check_cache(cache: bool | str | None, in_memory: bool) -> str:
    """``"auto"``, ``"lazy"``, ``"preload"`` or ``"off"`` from ``cache=`` and ``in_memory=``."""
    if in_memory:
        if cache not in (None, "preload"):
            raise ArgumentError(
                f"in_memory=True is cache='preload', and cache={cache!r} was given too; drop "
                "in_memory"
            )
        return "preload"
    if cache is None:
        return "auto"
    if cache is True:
        return "lazy"
    if cache is False:
        return "off"
    if isinstance(cache, str) and cache in CACHE_MODES:
        return cache
    raise ArgumentError(
        f"cache={cache!r} must be None (automatic), True, False, 'lazy', 'preload' or 'disk'"
    )


def _resolve_root(root: str | os.PathLike[str] | None, cohort: str, *, create: bool) -> Path:
    """The Open-H root: ``root``, else ``$OPENH_ROOT``; created when ``create`` (downloads)."""
    if root is None:
        env = os.environ.get(ENV_ROOT)
        if not env:
            raise DatasetNotFoundError(
                f"no Open-H root: pass root=... or set the environment variable {ENV_ROOT} to "
                f"the folder that holds Surgical/; fetch cohort {cohort!r} into it with "
                f"openh-kin download --cohort {cohort} --root DIR (or download=True), or make "
                "a synthetic one with openh-kin demo"
            )
        root = env
    p = Path(root).expanduser()
    if create and not p.exists():
        p.mkdir(parents=True)
    if not p.is_dir():
        src = f" (from ${ENV_ROOT})" if os.environ.get(ENV_ROOT) == str(root) else ""
        raise DatasetNotFoundError(
            f"Open-H root {p}{src} does not exist or is not a folder; fetch cohort {cohort!r} "
            f"there with openh-kin download --cohort {cohort} --root {p} (or pass "
            f"download=True), or set {ENV_ROOT} to the folder that holds Surgical/"
        )
    return p


def _check_window(
    window_s: float | None, stride_s: float | None
) -> tuple[float | None, float | None]:
    if window_s is None:
        if stride_s is not None:
            raise ArgumentError(f"stride_s={stride_s!r} needs window_s")
        return None, None
    w = float(window_s)
    if not (np.isfinite(w) and w > 0):
        raise ArgumentError(f"window_s={window_s!r} must be a positive number of seconds")
    s = w if stride_s is None else float(stride_s)
    if not (np.isfinite(s) and s > 0):
        raise ArgumentError(f"stride_s={stride_s!r} must be a positive number of seconds")
    return w, s


def _read_cached(path: Path, inputs: Mapping[str, Any]) -> NormStats | None:
    if not path.is_file():
        return None
    try:
        obj = STATS_SCHEMA.read_json(path)
        if obj.get("inputs") != dict(inputs):
            return None
        return NormStats.from_dict(obj["stats"], inputs)
    except (FormatError, KeyError, TypeError, ValueError) as exc:
        warnings.warn(
            f"ignoring the unreadable statistics cache {path} ({exc}); refitting",
            UserWarning,
            stacklevel=4,
        )
        return None


def _align_quats(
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
        ref = _NO_ANCHOR if anchor is None else anchor[a]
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
