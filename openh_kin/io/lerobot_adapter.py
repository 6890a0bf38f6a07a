"""Optional bridge to the real ``lerobot`` package: load a local leaf, convert its episodes.

openh-kin reads and writes LeRobot leaves itself (:mod:`openh_kin.io.lerobot`); this module is
for users who also want lerobot's own :class:`LeRobotDataset` over the same folder, and for the
interoperability tests that prove both read the same values. ``lerobot`` is imported lazily
inside the functions, never at module import, so the rest of openh-kin works without it.

Which lerobot reads which format (checked by ``tests/io/test_lerobot_interop.py``):

* LeRobot **v2.1** leaves (Open-H as released): ``lerobot==0.3.3`` (Python >= 3.10, torch < 2.8).
  lerobot 0.4 and later refuse them (``BackwardCompatibilityError``).
* LeRobot **v3.0** leaves: ``lerobot>=0.4`` (0.5 and later need Python >= 3.12; 0.6 needs the
  ``lerobot[dataset]`` extra). lerobot 0.3.3 cannot read them.

Offline loading. ``LeRobotDataset(repo_id, root=leaf)`` reads a local folder without the network
only when every file it expects is there; when one is missing (a video of one episode, the v2.1
``episodes_stats.jsonl``, a non-contiguous episode index) it silently falls back to the Hugging
Face Hub. :func:`load_lerobot_dataset` checks those files first and raises
:class:`~openh_kin.errors.DatasetNotFoundError` naming them, so a local leaf never reaches the hub.
Set ``HF_HUB_OFFLINE=1`` in the environment as well to make any other hub access fail fast.

Timestamp gaps. LeRobot uses the ``timestamp`` column as the video clock: row ``r`` is served
the frame shown at ``from_timestamp + timestamp[r]``, while the video holds one frame per row at
``r / fps``. An episode with a recording gap (``frame_index`` and ``timestamp`` jump, the video
frames stay consecutive, as in Open-H and in synthetic leaves with ``gap_share > 0``) therefore
cannot be served by lerobot: 0.3.3 refuses the whole leaf at load (``check_timestamps_sync``),
0.4 and later load it and return the frame of a later row after each gap. openh-kin's own
reader pairs row ``r`` with video frame ``r`` and reports the gap.
:func:`load_lerobot_dataset` refuses such leaves with a :class:`~openh_kin.errors.FormatError`
naming the episodes (:func:`lerobot_clock_problems`) unless ``allow_timestamp_gaps=True``.

Frames: lerobot returns video frames as ``(3, H, W)`` float32 in ``[0, 1]`` (``uint8 / 255``);
:func:`frames_from_lerobot` turns them back into ``(N, H, W, 3)`` uint8 RGB, the layout of
:class:`openh_kin.io.video.VideoReader`.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import re
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from openh_kin.episode import Episode
from openh_kin.errors import (
    ArgumentError,
    DatasetNotFoundError,
    FormatError,
    MissingDependencyError,
)
from openh_kin.io.columns import to_numpy
from openh_kin.io.lerobot import LeafReader

__all__ = [
    "LEROBOT_INSTALL_HINT",
    "LeRobotUnavailableError",
    "episode_from_lerobot",
    "frames_from_lerobot",
    "installed_lerobot_version",
    "lerobot_clock_problems",
    "lerobot_format",
    "lerobot_missing_files",
    "load_lerobot_dataset",
]

LEROBOT_INSTALL_HINT = (
    "install lerobot in its own virtual environment (it pins torch): for LeRobot v3.0 leaves "
    "use Python >= 3.12 and `pip install -e '.[lerobot]'` (lerobot[dataset] >= 0.4, e.g. 0.6.1); "
    "for v2.1 leaves (Open-H as released) use Python 3.10-3.12 and `pip install lerobot==0.3.3`; "
    "see docs/lerobot.md"
)


class LeRobotUnavailableError(MissingDependencyError):
    """The ``lerobot`` package (or the part of it needed) cannot be imported.

    A :class:`~openh_kin.errors.MissingDependencyError` (an ``ImportError``); the message
    names the extra (``openh-kin[lerobot]``) and which lerobot reads which format.
    """


def installed_lerobot_version() -> str | None:
    """The installed lerobot distribution's version (``"0.3.3"``), or ``None``; imports nothing."""
    try:
        return importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError:
        return None


def _version_tuple(version: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", version)[:3])


def lerobot_format(version: str) -> str:
    """The LeRobot dataset format a lerobot release reads: ``"v2.1"`` (< 0.4) or ``"v3.0"``.

    Raises:
        ArgumentError: ``version`` has no numeric release part (a ``ValueError``).
    """
    parts = _version_tuple(version) if isinstance(version, str) else ()
    if not parts:
        raise ArgumentError(
            f"cannot parse lerobot version {version!r}; expected a release such as '0.3.3'"
        )
    return "v2.1" if parts[:2] < (0, 4) else "v3.0"


def _lerobot_dataset_class() -> Any:
    """``lerobot.datasets.lerobot_dataset.LeRobotDataset``, or a clear error."""
    try:
        module = importlib.import_module("lerobot.datasets.lerobot_dataset")
    except ImportError as exc:
        raise LeRobotUnavailableError(
            f"lerobot is not importable in this environment ({exc}); it is the optional extra "
            f"'openh-kin[lerobot]': {LEROBOT_INSTALL_HINT}"
        ) from exc
    return module.LeRobotDataset


def lerobot_missing_files(
    reader: LeafReader, episodes: Sequence[int] | None = None
) -> dict[int, list[str]]:
    """Files that ``LeRobotDataset`` expects but the leaf lacks, per episode (``-1``: leaf).

    These are exactly the conditions under which lerobot 0.3.3 and 0.6.x fall back to the
    Hugging Face Hub instead of reading the local folder: a meta file, a data file, or a video
    file of a selected episode is missing, or (all episodes selected) the episode indices are not
    ``0 .. total_episodes - 1``.

    Args:
        reader: A reader over the leaf (only its metadata is used).
        episodes: Episode indices to be loaded, ``None`` for all.

    Returns:
        ``{episode_index: [relative paths or reasons]}``; empty when lerobot can load offline.
    """
    info = reader.info
    leaf = reader.path
    out: dict[int, list[str]] = {}
    meta_files = (
        ["meta/episodes", "meta/tasks.parquet"]
        if info.is_v3
        else ["meta/episodes.jsonl", "meta/tasks.jsonl", "meta/episodes_stats.jsonl"]
    )
    for rel in meta_files:
        p = leaf / rel
        if not (p.is_dir() and any(p.glob("*/*.parquet"))) and not p.is_file():
            out.setdefault(-1, []).append(rel)
    indices = [m.episode_index for m in reader.episodes]
    if episodes is None:
        expected = list(range(info.total_episodes))
        if indices != expected:
            absent = sorted(set(expected) - set(indices))
            extra = sorted(set(indices) - set(expected))
            out.setdefault(-1, []).append(
                f"episode indices must be 0..{info.total_episodes - 1} (info.json total_episodes"
                f"={info.total_episodes}); absent {absent[:10]}, unexpected {extra[:10]}"
            )
        wanted = indices
    else:
        wanted = [int(e) for e in episodes]
    for e in wanted:
        try:
            meta = reader.meta(e)
        except DatasetNotFoundError:
            out.setdefault(e, []).append("episode not in the episode table")
            continue
        if not meta.data_file.is_file():
            out.setdefault(e, []).append(_rel(meta.data_file, leaf))
        for key in info.video_keys:
            ref = meta.videos.get(key)
            if ref is None or not Path(ref.path).is_file():
                out.setdefault(e, []).append(f"video {key}")
    return out


def lerobot_clock_problems(
    reader: LeafReader, episodes: Sequence[int] | None = None, *, tolerance_s: float = 1e-4
) -> dict[int, str]:
    """Episodes whose ``timestamp`` column lerobot cannot use as the clock, with the reason.

    lerobot serves parquet row ``r`` of an episode the video frame at ``timestamp[r]`` (plus the
    episode's ``from_timestamp`` in v3.0), and lerobot 0.3.3 requires consecutive timestamps to
    be ``1 / fps`` apart; both hold only when ``|timestamp[r] - r / fps| <= tolerance_s`` for
    every row, which this checks (for v2.1 leaves, or for leaves with video; a v3.0 leaf without
    video is served row by row whatever its clock). Episodes that cannot be read are left to
    lerobot.

    Args:
        reader: A reader over the leaf.
        episodes: Episode indices to check, ``None`` for all.
        tolerance_s: lerobot's ``tolerance_s`` (its default 1e-4 s).

    Returns:
        ``{episode_index: reason}``, e.g. ``"1 recording gap (frame_index 4 -> 8 after row 4);
        from row 5 the timestamp is 0.1 s ahead of row / fps"``; empty when lerobot can serve
        every row.
    """
    if reader.info.is_v3 and not reader.info.video_keys:
        return {}
    fps = reader.info.fps
    wanted = [m.episode_index for m in reader.episodes] if episodes is None else episodes
    out: dict[int, str] = {}
    for e in wanted:
        try:
            cols = reader.read_columns(int(e), ["timestamp", "frame_index"])
        except (DatasetNotFoundError, FormatError):
            continue
        ts = np.asarray(cols["timestamp"], dtype=np.float64).reshape(-1)
        fi = np.asarray(cols["frame_index"], dtype=np.int64).reshape(-1)
        off = ts - np.arange(ts.size) / fps
        bad = np.flatnonzero(~(np.abs(off) <= tolerance_s))
        if bad.size == 0:
            continue
        first = int(bad[0])
        jumps = np.flatnonzero(np.diff(fi) != 1)
        parts = []
        if jumps.size:
            j = int(jumps[0])
            noun = "recording gap" if jumps.size == 1 else "recording gaps"
            parts.append(
                f"{jumps.size} {noun} (first: frame_index {int(fi[j])} -> {int(fi[j + 1])} "
                f"after row {j})"
            )
        parts.append(f"from row {first} the timestamp is {float(off[first]):+.4g} s off row / fps")
        out[int(e)] = "; ".join(parts)
    return out


def _rel(path: Path, leaf: Path) -> str:
    try:
        return Path(path).relative_to(leaf).as_posix()
    except ValueError:
        return str(path)


def load_lerobot_dataset(
    leaf_path: str | os.PathLike[str],
    *,
    episodes: Sequence[int] | None = None,
    skip_missing_videos: bool = False,
    allow_timestamp_gaps: bool = False,
    video_backend: str | None = None,
    tolerance_s: float = 1e-4,
    repo_id: str | None = None,
    **kwargs: Any,
) -> Any:
    """A ``lerobot`` ``LeRobotDataset`` over a local leaf, read without the Hugging Face Hub.

    Args:
        leaf_path: The leaf folder (with ``meta/info.json``).
        episodes: Episode indices to load (lerobot's ``episodes=``), ``None`` for all.
        skip_missing_videos: With ``episodes=None``, load only the episodes whose data and video
            files all exist (e.g. ``cautery``: 22 episodes, 12 with video) instead of raising.
        allow_timestamp_gaps: Load a leaf whose episodes lerobot cannot serve correctly
            (recording gaps, see :func:`lerobot_clock_problems`) anyway, with a
            :class:`UserWarning` naming them. lerobot 0.3.3 still refuses it; lerobot >= 0.4
            serves the rows before each episode's first gap correctly and later frames after it.
        video_backend: ``"torchcodec"`` or ``"pyav"``; ``None`` lets lerobot choose
            (torchcodec when it loads, which needs the system FFmpeg libraries).
        tolerance_s: lerobot's timestamp tolerance in seconds (its default ``1e-4``).
        repo_id: Any name; defaults to ``"local/<leaf folder name>"`` (used in lerobot's
            messages only).
        **kwargs: Passed to ``LeRobotDataset`` (``delta_timestamps``, ``image_transforms``...).

    Returns:
        The ``LeRobotDataset``.

    Raises:
        LeRobotUnavailableError: lerobot is not installed (the message says how to install it).
        FormatError: the installed lerobot cannot read the leaf's format (v2.1 needs 0.3.3,
            v3.0 needs >= 0.4).
        DatasetNotFoundError: a file lerobot needs is missing (lerobot would go to the hub).
        FormatError: also when selected episodes have timestamp gaps and
            ``allow_timestamp_gaps`` is false (the message names them and the fixes).
    """
    leaf = Path(leaf_path).expanduser()
    reader = LeafReader(leaf)
    version = installed_lerobot_version()
    cls = _lerobot_dataset_class()
    if version is None:  # importable but without distribution metadata (source checkout)
        version = str(getattr(importlib.import_module("lerobot"), "__version__", "0"))
    fmt = reader.info.codebase_version
    reads = lerobot_format(version)
    if fmt.split(".")[0] != reads.split(".")[0]:
        need = "lerobot==0.3.3" if fmt.startswith("v2") else "lerobot[dataset]>=0.4"
        raise FormatError(
            f"{leaf}: leaf is LeRobot {fmt} but the installed lerobot {version} reads only "
            f"{reads}; use a venv with {need} ({LEROBOT_INSTALL_HINT})"
        )
    selected: Sequence[int] | None = episodes
    missing = lerobot_missing_files(reader, episodes)
    if missing and skip_missing_videos and episodes is None and -1 not in missing:
        selected = [m.episode_index for m in reader.episodes if m.episode_index not in missing]
        if not selected:
            raise DatasetNotFoundError(f"{leaf}: no episode has all its data and video files")
        missing = {}
    if missing:
        shown = "; ".join(
            f"{'leaf' if e < 0 else f'episode {e}'}: {', '.join(v)}"
            for e, v in sorted(missing.items())[:8]
        )
        raise DatasetNotFoundError(
            f"{leaf}: lerobot would fall back to the Hugging Face Hub because these are missing: "
            f"{shown}{' ...' if len(missing) > 8 else ''}; pass episodes=[...] or "
            "skip_missing_videos=True to load the complete episodes only"
        )
    clock = lerobot_clock_problems(reader, selected, tolerance_s=tolerance_s)
    if clock:
        shown = "; ".join(f"episode {e}: {why}" for e, why in sorted(clock.items())[:5])
        more = f" (and {len(clock) - 5} more)" if len(clock) > 5 else ""
        head = (
            f"{leaf}: {len(clock)} of the selected episodes have timestamp gaps that lerobot "
            f"cannot serve: {shown}{more}. LeRobot uses `timestamp` as the video clock, so "
            "lerobot 0.3.3 refuses the leaf (check_timestamps_sync) and lerobot >= 0.4 returns "
            "the frame of a later row after each gap; openh-kin's LeafReader reads these "
            "episodes correctly"
        )
        if not allow_timestamp_gaps:
            raise FormatError(
                f"{head}. For synthetic data meant for lerobot generate it with "
                "`openh-kin synth --gap-share 0` (make_cohort(gap_share=0.0)); otherwise load "
                "the gap-free episodes with episodes=[...], or pass allow_timestamp_gaps=True "
                "to load anyway"
            )
        warnings.warn(f"{head} (loaded anyway: allow_timestamp_gaps=True)", stacklevel=2)
    name = re.sub(r"[^A-Za-z0-9._-]", "_", leaf.resolve().name) or "leaf"
    return cls(
        repo_id or f"local/{name}",
        root=leaf,
        episodes=None if selected is None else [int(e) for e in selected],
        video_backend=video_backend,
        tolerance_s=tolerance_s,
        **kwargs,
    )


def _episode_rows(dataset: Any, episode_index: int) -> tuple[int, int]:
    """``(start, stop)`` positions of one episode's rows in ``dataset.hf_dataset``."""
    col = dataset.hf_dataset.with_format("arrow")["episode_index"]
    ep = to_numpy(col, "episode_index", scalar=True, where="lerobot hf_dataset")[0]
    ep = np.asarray(ep).reshape(len(ep), -1)[:, 0]
    rows = np.flatnonzero(ep == int(episode_index))
    if rows.size == 0:
        shown = sorted({int(x) for x in np.unique(ep)[:10]})
        raise DatasetNotFoundError(
            f"lerobot dataset at {dataset.root} has no rows of episode {episode_index} "
            f"(episodes loaded: {shown}...)"
        )
    start, stop = int(rows[0]), int(rows[-1]) + 1
    if stop - start != rows.size:
        raise FormatError(
            f"lerobot dataset at {dataset.root}: rows of episode {episode_index} are not "
            f"contiguous ({rows.size} rows spread over {start}:{stop})"
        )
    return start, stop


def episode_from_lerobot(
    dataset: Any,
    episode_index: int,
    *,
    reader: LeafReader | None = None,
    **reader_kwargs: Any,
) -> Episode:
    """Convert one episode of a ``LeRobotDataset`` into an :class:`~openh_kin.episode.Episode`.

    The values come from lerobot's own table (``dataset.hf_dataset``: the rows lerobot loaded);
    they are turned into an episode by :meth:`LeafReader.episode_from_table`, the code path of
    :meth:`LeafReader.read_episode` (arm map, clock repair and gaps, quaternion order,
    renormalisation and validity, repairs, task and tools). For a leaf that both read, the
    result equals ``LeafReader(dataset.root).read_episode(episode_index)`` (tested) except for
    ``provenance``: ``provenance["source"]`` is ``"lerobot"`` and ``"hf_rows"`` gives the rows'
    ``(start, stop)`` in ``hf_dataset``.

    Args:
        dataset: A ``LeRobotDataset`` (lerobot 0.3.3 or >= 0.4).
        episode_index: The episode to convert.
        reader: A reader over ``dataset.root`` to take the arm mapping from; built when omitted.
        **reader_kwargs: For the reader built here (``arm_map=``, ``quat_order=``, ``root=``,
            ``cohort=``, ``gap_factor=``).

    Returns:
        The episode, in SI units with ``xyzw`` quaternions.

    Raises:
        DatasetNotFoundError: the dataset holds no rows of that episode.
        FormatError: arms cannot be located (the message says how to pass an override), or
            the rows cannot be converted (see :meth:`LeafReader.episode_from_table`).
        RepairError: the reader is ``strict`` and the rows needed a repair.
    """
    rd = reader if reader is not None else LeafReader(Path(dataset.root), **reader_kwargs)
    start, stop = _episode_rows(dataset, episode_index)
    table: pa.Table = dataset.hf_dataset.with_format("arrow")[start:stop]
    return rd.episode_from_table(
        table,
        int(episode_index),
        where=f"lerobot dataset {dataset.root} (episode {episode_index})",
        provenance={"source": "lerobot", "hf_rows": (start, stop)},
    )


def frames_from_lerobot(
    dataset: Any, episode_index: int, key: str, indices: Sequence[int] | None = None
) -> NDArray[np.uint8]:
    """Decode frames of one episode and camera through lerobot (``dataset[row][key]``).

    Args:
        dataset: A ``LeRobotDataset`` with the camera ``key``.
        episode_index: The episode.
        key: Video feature name, e.g. ``"observation.images.endoscope.left"``.
        indices: Frame indices within the episode (default: all).

    Returns:
        ``(N, H, W, 3)`` uint8 RGB (lerobot's ``[0, 1]`` floats times 255, rounded: exact for
        ``uint8 / 255``).

    Raises:
        DatasetNotFoundError: no such episode or camera.
    """
    if key not in dataset.meta.video_keys:
        raise DatasetNotFoundError(
            f"lerobot dataset at {dataset.root} has no camera {key!r}; "
            f"cameras are {list(dataset.meta.video_keys)}"
        )
    start, stop = _episode_rows(dataset, episode_index)
    idx = range(stop - start) if indices is None else [int(i) for i in indices]
    out = []
    for i in idx:
        if not 0 <= i < stop - start:
            raise DatasetNotFoundError(
                f"episode {episode_index} has {stop - start} frames, index {i} is out of range"
            )
        x = dataset[start + i][key]
        a = np.asarray(x.numpy() if hasattr(x, "numpy") else x, dtype=np.float32)
        out.append(np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8).transpose(1, 2, 0))
    if not out:
        return np.zeros((0, 0, 0, 3), dtype=np.uint8)
    return np.stack(out)
