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

Frames: lerobot returns video frames as ``(3, H, W)`` float32 in ``[0, 1]`` (``uint8 / 255``);
:func:`frames_from_lerobot` turns them back into ``(N, H, W, 3)`` uint8 RGB, the layout of
:class:`openh_kin.io.video.VideoReader`.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from openh_kin.episode import ARMS, ArmStates, Episode, Intervals, Repair, repair_timestamps
from openh_kin.errors import DatasetNotFoundError, FormatError, OpenHError

from ._columns import to_numpy
from .lerobot import QUAT_ZERO_EPS, TASK_COLUMN, TOOL_COLUMNS, LeafReader

__all__ = [
    "LEROBOT_INSTALL_HINT",
    "LeRobotUnavailableError",
    "episode_from_lerobot",
    "frames_from_lerobot",
    "installed_lerobot_version",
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


class LeRobotUnavailableError(OpenHError, ImportError):
    """The ``lerobot`` package (or the part of it needed) cannot be imported."""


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
        ValueError: ``version`` has no numeric release part.
    """
    parts = _version_tuple(version)
    if not parts:
        raise ValueError(f"cannot parse lerobot version {version!r}")
    return "v2.1" if parts[:2] < (0, 4) else "v3.0"


def _lerobot_dataset_class() -> Any:
    """``lerobot.datasets.lerobot_dataset.LeRobotDataset``, or a clear error."""
    try:
        module = importlib.import_module("lerobot.datasets.lerobot_dataset")
    except ImportError as exc:
        raise LeRobotUnavailableError(
            f"lerobot is not importable in this environment ({exc}); {LEROBOT_INSTALL_HINT}"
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
    where each arm's fields are is decided exactly as :class:`LeafReader` decides it (its
    :attr:`~LeafReader.arm_map`: feature names, then ``meta/modality.json``, then an explicit
    override), and clocks are repaired and gaps found with the same functions. For a leaf that
    both read, the result equals ``LeafReader(dataset.root).read_episode(episode_index)``
    (tested); ``provenance["source"]`` is ``"lerobot"``.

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
        FormatError: arms cannot be located (the message says how to pass an override).
    """
    rd = reader if reader is not None else LeafReader(Path(dataset.root), **reader_kwargs)
    amap = rd.arm_map
    start, stop = _episode_rows(dataset, episode_index)
    table: pa.Table = dataset.hf_dataset.with_format("arrow")[start:stop]
    n = table.num_rows
    where = f"lerobot dataset {dataset.root} (episode {episode_index})"
    cols: dict[str, NDArray[Any]] = {}
    repairs: list[Repair] = []
    for name in table.column_names:
        spec = rd.info.features.get(name)
        if spec is not None and spec.dtype in ("video", "image"):
            continue
        scalar = spec is None or spec.shape in ((1,), ())
        arr, rep = to_numpy(table.column(name), name, scalar=scalar, where=where)
        cols[name] = arr
        if rep is not None:
            repairs.append(rep)
    fi = np.asarray(cols["frame_index"]).reshape(n, -1)[:, 0].astype(np.int64)
    fps = rd.info.fps
    ts, rep_ts = repair_timestamps(np.asarray(cols["timestamp"]).reshape(n, -1)[:, 0], fi, fps)
    if rep_ts is not None:
        repairs.append(Repair(rep_ts.kind, f"{where}: {rep_ts.detail}", rep_ts.count))
    intervals = Intervals.from_timestamps(ts, fps, frame_index=fi, gap_factor=rd.gap_factor)
    arms: dict[str, ArmStates] = {}
    for arm, src in amap.arms.items():
        pos = src.position.gather(cols)
        q = src.quaternion.gather(cols)[:, list(src.to_xyzw)]
        jaw = src.jaw.gather(cols)[:, 0]
        norm = np.sqrt(np.sum(q * q, axis=1))
        bad_q = ~np.all(np.isfinite(q), axis=1) | ~(norm >= QUAT_ZERO_EPS)
        off = ~bad_q & (np.abs(norm - 1.0) > rd.quat_norm_tol)
        if np.any(off):
            q[off] /= norm[off, None]
            repairs.append(
                Repair(
                    "quaternion_renormalized",
                    f"{where}: {arm}: {int(off.sum())} quaternions renormalised",
                    int(off.sum()),
                )
            )
        bad = bad_q | ~np.all(np.isfinite(pos), axis=1) | ~np.isfinite(jaw)
        arms[arm] = ArmStates(pos, q, jaw, ~bad)
    task = ""
    ti = cols.get("task_index")
    if ti is not None and ti.size:
        task = rd.tasks.get(int(np.asarray(ti).reshape(n, -1)[0, 0]), "")
    if not task and TASK_COLUMN in cols and n:
        task = str(cols[TASK_COLUMN][0])
    tools = {a: str(cols[c][0]) if c in cols and n else "" for a, c in TOOL_COLUMNS.items()}
    provenance: Mapping[str, Any] = MappingProxyType(
        {
            "source": "lerobot",
            "leaf_path": str(rd.path),
            "hf_rows": (start, stop),
            "format_version": rd.info.codebase_version,
            "arm_map": MappingProxyType(amap.to_dict()),
            "quat_order": amap.quat_order,
        }
    )
    flags: tuple[str, ...] = ()
    try:
        flags = rd.meta(episode_index).flags
    except DatasetNotFoundError:
        flags = ()
    return Episode(
        key=rd.episode_key(int(episode_index)),
        leaf=rd.leaf,
        episode_index=int(episode_index),
        fps=fps,
        timestamp_s=ts,
        frame_index=fi,
        arms={a: arms[a] for a in ARMS},
        intervals=intervals,
        task=task,
        tools=tools,
        cohort=rd.cohort,
        repairs=tuple(repairs),
        flags=flags,
        provenance=provenance,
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
