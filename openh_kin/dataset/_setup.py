"""What :class:`~openh_kin.dataset.OpenHKinematics` checks and resolves before it reads anything.

The constructor's argument checks (``cache=``, ``window_s=``), the Open-H root and its cohort's
leaves (fetched with ``download=True``), the cohort's splits file, and which of the split's
episodes are usable (on disk, not rejected, retained, with their offsets and store rows).
"""

from __future__ import annotations

import os
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from openh_kin.cohorts import Cohort, parse_episode_key
from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError, SplitError

from ._sources import Pairing, StoreSource

if TYPE_CHECKING:
    from openh_kin.io.lerobot import LeafReader
    from openh_kin.splits import Splits

__all__ = [
    "CACHE_MODES",
    "ENV_ROOT",
    "SPLITS",
    "check_cache",
    "check_review",
    "check_window",
    "default_cache_dir",
    "ensure_data",
    "fit_partition",
    "load_cohort_splits",
    "resolve_root",
    "usable_keys",
]

ENV_ROOT = "OPENH_ROOT"
"""Environment variable holding the Open-H root when ``root`` is not given."""

SPLITS: tuple[str, ...] = ("train", "val", "trainval", "test", "all")
"""Accepted ``split`` values; ``all`` is every episode of the splits file."""

CACHE_MODES: tuple[str, ...] = ("lazy", "preload", "disk")
"""String values of ``cache=`` (``True`` is ``"lazy"``)."""


def default_cache_dir() -> Path:
    """``${XDG_CACHE_HOME:-~/.cache}/openh-kin``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "openh-kin"


def check_cache(cache: bool | str | None, in_memory: bool) -> str:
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


def check_window(
    window_s: float | None, stride_s: float | None
) -> tuple[float | None, float | None]:
    """``(window_s, stride_s)`` in seconds (``stride_s`` defaults to ``window_s``), or both None.

    Raises:
        ArgumentError: a stride without a window, or a length that is not a positive number.
    """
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


def resolve_root(root: str | os.PathLike[str] | None, cohort: str, *, create: bool) -> Path:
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


def ensure_data(
    root: Path,
    cohort: Cohort,
    *,
    download: bool,
    options: Mapping[str, Any] | None,
    progress: bool,
) -> None:
    """The cohort's leaves are under the root, or fetched (``download``), or an error."""
    if options is not None and not isinstance(options, Mapping):
        raise ArgumentError(
            f"download_options={options!r} must be a mapping of openh_kin.hub.download "
            "options (revision, jobs, endpoint, token)"
        )
    if not cohort.leaves:  # episodes not identified in the release: nothing to check
        if download:
            raise ArgumentError(
                f"cohort {cohort.name!r} lists no leaves, so download=True cannot "
                "fetch it; fetch its leaves with openh-kin download --leaves ... --root "
                f"{root}"
            )
        return
    from openh_kin.hub import ensure_cohort

    kwargs = {"progress": bool(progress), **dict(options or {})} if download else {}
    try:
        ensure_cohort(root, cohort, download=download, **kwargs)
    except DatasetNotFoundError as exc:
        env = os.environ.get(ENV_ROOT)
        src = f"${ENV_ROOT}" if env and Path(env).expanduser() == root else "the root= argument"
        raise DatasetNotFoundError(
            f"{exc}. The root {root} comes from {src}: point root= or the environment "
            f"variable {ENV_ROOT} at the Open-H root that holds the cohort"
        ) from exc


def load_cohort_splits(root: Path, cohort: Cohort, splits: Any) -> Splits:
    """``splits`` (a file or :class:`~openh_kin.splits.Splits`), else the root's splits file.

    Without either, the splits are made on the fly (seed 0) with a warning that prints the
    ``openh-split make`` command; the stack level of that warning is the dataset's caller.

    Raises:
        SplitError: the splits are of another cohort.
    """
    from openh_kin.splits import Splits, load_splits, make_splits

    name = cohort.name
    if isinstance(splits, Splits):
        splits.validate()
        s = splits
    elif splits is not None:
        s = load_splits(Path(splits).expanduser())
    else:
        default = root / "splits" / f"{name}.json"
        if default.is_file():
            s = load_splits(default)
        else:
            cmd = f"openh-split make --root {root} --cohort {name} --seed 0 --out {default}"
            warnings.warn(
                f"no splits file for cohort {name!r} at {default}; making the splits on the "
                f"fly (seed 0). Make them reproducibly once with: {cmd}",
                UserWarning,
                stacklevel=3,
            )
            s = make_splits(root, cohort)
    if s.cohort != name:
        raise SplitError(
            f"the splits {s.path or ''} are of cohort {s.cohort!r}, not {name!r}; pass the "
            f"splits file of {name!r}"
        )
    return s


def usable_keys(
    keys: Iterable[str],
    reader_of: Callable[[str], LeafReader],
    pairing: Pairing,
    sources: Sequence[StoreSource],
    *,
    strict: bool,
) -> tuple[list[str], dict[str, str], dict[str, int]]:
    """Keys that are on disk and retained, the others with their reasons, store misses by kind.

    ``reader_of(leaf)`` gives the leaf's reader. Called by the dataset's constructor (the stack
    level of the warning about store misses counts from there).

    Raises:
        SplitError: an episode of the splits is not in its leaf.
        FormatError: with ``strict``, an episode without an offset or a complete store entry.
    """
    out = []
    excluded: dict[str, str] = {}
    missing_store: Counter[str] = Counter()
    for key in keys:
        leaf, idx = parse_episode_key(key)
        reader = reader_of(leaf)
        try:
            reader.meta(idx)
        except DatasetNotFoundError:
            raise SplitError(
                f"episode {key} of the splits is not in {reader.path}; the leaf changed "
                "since the splits were made: remake them (openh-split make --force)"
            ) from None
        if idx in reader.rejected:
            excluded[key] = f"rejected by the reader: {reader.rejected[idx]}"
            continue
        if pairing.retained is not None and not pairing.retained_of(key):
            excluded[key] = "no retained interval (openh-sync review left it out)"
            continue
        if strict and pairing.offsets is not None and key not in pairing.offsets:
            raise FormatError(
                f"{pairing.offsets_source}: no offset for {key} (strict=True); "
                "re-run openh-sync estimate over the cohort"
            )
        for src in sources:
            if key not in src:
                if strict:
                    raise FormatError(
                        f"store {src.path} has no complete episode {key} (strict=True); "
                        "finish or rebuild the store"
                    )
                missing_store[src.kind] += 1
        out.append(key)
    if missing_store:
        warnings.warn(
            f"{dict(missing_store)} episodes of the split are missing from the stores; "
            "their store fields are NaN and marked unavailable",
            UserWarning,
            stacklevel=4,
        )
    return out, excluded, dict(missing_store)


def check_review(pairing: Pairing, keys: Sequence[str], *, strict: bool) -> None:
    """Warn (raise with ``strict``) when the retained intervals were reviewed at other offsets.

    Raises:
        FormatError: with ``strict``, an episode reviewed at another offset than the applied one.
    """
    bad = pairing.review_mismatches(keys)
    if not bad:
        return
    k = bad[0]
    msg = (
        f"{len(bad)} episodes' retained intervals ({pairing.retained_source}) were "
        f"reviewed at other offsets than the ones applied, e.g. {k}: reviewed at "
        f"{pairing.reviewed_offsets[k]:g} frames, applied {pairing.offset_of(k)[0]:g}"
        f" ({pairing.offsets_source or 'no offsets given'}); pass the offsets file the "
        "review used"
    )
    if strict:
        raise FormatError(msg + " (strict=True)")
    warnings.warn(msg, UserWarning, stacklevel=4)


def fit_partition(
    splits: Splits, cohort_name: str, fold: int, split: str, fit_split: str | None
) -> tuple[str, list[str]]:
    """The partition the statistics are fitted on and its keys, ``(fit_split, keys)``.

    ``fit_split`` defaults to ``"trainval"`` for ``split="trainval"``, else ``"train"``.

    Raises:
        ArgumentError: ``fit_split`` is not ``"train"`` or ``"trainval"``.
        SplitError: the cohort is evaluate-only (it has no training partition).
    """
    fs = fit_split or ("trainval" if split == "trainval" else "train")
    if fs not in ("train", "trainval"):
        raise ArgumentError(f"fit_split={fit_split!r} must be 'train' or 'trainval'")
    if splits.policy == "evaluate_only":
        fit = splits.fit_on
        hint = (
            f"OpenHKinematics(cohort={fit.cohort!r}, fold={fit.fold}, split={fit.split!r}, "
            "...).stats"
            if fit is not None
            else "the statistics of the cohort its networks were fitted on"
        )
        raise SplitError(
            f"cohort {cohort_name!r} is evaluate-only: it has no training partition to "
            f"fit normalisation on; pass stats={hint}"
        )
    keys = list(splits.keys(fold, fs))
    return fs, keys
