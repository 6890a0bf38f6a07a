"""Convert Open-H leaves between LeRobot v2.1 and v3.0 with the reader's repairs applied.

lerobot 0.4 and later read only LeRobot v3.0, and Open-H is released as v2.1 with defects that
lerobot's own converter copies as they are (float32 epoch timestamps, one-element list columns,
missing videos, stale ``splits``, a missing ``episodes.jsonl``). :func:`convert_leaf` reads a
leaf through :class:`~openh_kin.io.lerobot.LeafReader` (every repair applied and recorded) and
writes it again through :class:`~openh_kin.io.lerobot.LeafWriter`: video is never re-encoded
(v2.1 episode files are joined into the v3.0 file by stream copy, the writer's
:func:`~openh_kin.io.video.concat_videos`; v3.0 files are cut per episode by stream copy).
:func:`convert` does the same for every leaf under a root.

Conventions (stated once here, tested in ``tests/test_convert.py``):

* Episodes are renumbered ``0..N-1`` in source order (v3.0 requires it); the conversion record
  maps each output episode to its source ``episode_index``. Episodes the reader rejects, and
  (for v3.0, where every episode needs every camera) episodes without a video of a kept camera
  or whose video does not hold one frame per row, are left out and listed with the reason.
* ``timestamp`` is written as the video clock, ``row / fps`` (float32): lerobot serves row
  ``r`` the frame shown at ``from_timestamp + timestamp[r]``, and the video holds one frame per
  row. A recording gap is kept in ``frame_index``, which steps by one inside a gap-free
  interval and jumps at a gap (by the source's jump, at least ``round(dt * fps)`` and 2), so the
  reader finds the same intervals in the output. Where this changes a value the record says so
  (``timestamp_on_video_clock``, ``frame_index_marks_gaps``).
* States are the reader's repaired states (SI, quaternions in the source's stored order),
  written as float32; ``action``, tool, task and other columns are copied.
* The record, ``meta/openh_kin_conversion.json`` (schema :data:`CONVERSION_RECORD`), lists the
  source, every leaf-level and episode-level repair, the rejected episodes and the mapping.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import (
    ArgumentError,
    DatasetNotFoundError,
    FormatError,
    OutputExistsError,
    VideoError,
)
from openh_kin.files import Schema, hash_file

# Re-exported: the names this module held before its helpers moved.
from ._convert_layout import DEFAULT_COLUMNS as DEFAULT_COLUMNS
from ._convert_layout import HAMLYN_LEFT as HAMLYN_LEFT
from ._convert_layout import HAMLYN_RIGHT as HAMLYN_RIGHT
from ._convert_layout import TASK_COLUMN as TASK_COLUMN
from ._convert_layout import TOOL_COLUMNS as TOOL_COLUMNS
from ._convert_layout import (
    arm_layout,
    extra_features,
    gap_frame_index,
    repair_dict,
    video_clock_episode,
    writer_for,
)
from ._convert_video import cut_video, place_file

if TYPE_CHECKING:
    from openh_kin.episode import Episode
    from openh_kin.io.lerobot import EncodedVideo, LeafReader

__all__ = [
    "CONVERSION_RECORD",
    "RECORD_PATH",
    "VERSIONS",
    "ConversionReport",
    "LeafConversion",
    "convert",
    "convert_leaf",
    "cut_video",
    "gap_frame_index",
    "read_record",
]

VERSIONS: tuple[str, ...] = ("v2.1", "v3.0")
CONVERSION_RECORD = Schema("openh_kin.conversion", 1)
"""Schema of the record each converted leaf carries in ``meta/``."""
RECORD_PATH = "meta/openh_kin_conversion.json"


@dataclass(frozen=True)
class LeafConversion:
    """What :func:`convert_leaf` wrote.

    Attributes:
        source: The source leaf folder.
        target: The leaf written.
        from_version: Source ``codebase_version``.
        to_version: Written ``codebase_version``.
        episodes: Episodes written.
        frames: Rows written.
        rejected: ``{source episode_index: reason}`` of the episodes left out.
        repair_counts: ``{repair kind: number of repairs}`` (leaf and episodes).
        record: The conversion record's path.
        seconds: Wall time of the conversion.
    """

    source: Path
    target: Path
    from_version: str
    to_version: str
    episodes: int
    frames: int
    rejected: Mapping[int, str]
    repair_counts: Mapping[str, int]
    record: Path
    seconds: float

    @property
    def episodes_per_s(self) -> float:
        """Written episodes per second of wall time."""
        return self.episodes / self.seconds if self.seconds > 0 else float("inf")


def read_record(leaf: str | os.PathLike[str]) -> dict[str, Any]:
    """The conversion record of a converted leaf.

    Raises:
        DatasetNotFoundError: the leaf has no record (it was not written by :func:`convert`).
        FormatError: the record is of another schema or a newer version.
    """
    return CONVERSION_RECORD.read_json(Path(leaf) / RECORD_PATH)


# --------------------------------------------------------------------------------- episodes


@dataclass
class _Prepared:
    """One source episode, ready for ``LeafWriter.add_episode`` (or rejected)."""

    source_index: int
    episode: Episode | None = None
    action: NDArray[Any] | None = None
    extra: dict[str, NDArray[Any]] = field(default_factory=dict)
    videos: dict[str, EncodedVideo] = field(default_factory=dict)
    missing_videos: list[str] = field(default_factory=list)
    notes: list[dict[str, Any]] = field(default_factory=list)
    reason: str | None = None


@dataclass(frozen=True)
class _Job:
    """Everything a worker needs to prepare one episode (picklable)."""

    leaf: Path
    root: Path | None
    source_index: int
    layout: str
    extras: tuple[str, ...]
    cameras: tuple[str, ...]
    specs: Mapping[str, Any]
    parts: Mapping[str, Path]
    to_version: str
    image_sources: Mapping[str, _ImageSource] = field(default_factory=dict)


@dataclass(frozen=True)
class _ImageSource:
    """How to encode one camera's episodes that the source keeps as PNG files (picklable).

    Attributes:
        codec: Encoder family (``"av1"``, ``"h264"``, ``"mpeg4"``, or the default AV1), the
            codec of the camera's other videos in the source.
        reference: One of the camera's other videos (``None`` when none exists); with v3.0
            output the encoded video must share its codec header (stream copy joins them).
        header: That reference's codec header (``extradata``).
    """

    codec: str
    reference: Path | None
    header: bytes


_READERS: dict[Path, LeafReader] = {}


def _reader(leaf: Path, root: Path | None) -> LeafReader:
    from openh_kin.io.lerobot import LeafReader

    r = _READERS.get(leaf)
    if r is None:
        if len(_READERS) > 4:
            for old in _READERS.values():
                old.close()
            _READERS.clear()
        r = LeafReader(leaf, root=root)
        _READERS[leaf] = r
    return r


def _prepare(job: _Job) -> _Prepared:
    """Read, repair and check one episode; put its videos where the writer expects them."""
    from openh_kin.io.lerobot import EncodedVideo, ImageStats
    from openh_kin.io.video import VideoReader, probe_video

    reader = _reader(job.leaf, job.root)
    meta = reader.meta(job.source_index)
    out = _Prepared(job.source_index)
    try:
        ep = reader.read_episode(job.source_index)
    except FormatError as exc:
        out.reason = str(exc)
        return out
    t = ep.n_frames
    v3_out = job.to_version == "v3.0"
    for key in job.cameras:
        ref = meta.videos.get(key)
        if ref is not None and ref.images:
            encoded = _encode_images(reader, job, key, t, out)
            if encoded is None:
                return out
            out.videos[key] = encoded
            continue
        if ref is None:
            if v3_out:
                out.reason = (
                    f"no video of camera {key} (missing_video); v3.0 needs every camera for "
                    "every episode (convert with --cameras to keep other cameras only)"
                )
                return out
            out.missing_videos.append(key)
            continue
        try:
            with VideoReader(
                ref.path,
                fps=reader.info.fps,
                from_timestamp_s=ref.from_timestamp_s,
                to_timestamp_s=ref.to_timestamp_s,
            ) as vr:
                if len(vr) != t or vr.n_found != t or vr.missing:
                    out.reason = (
                        f"video of {key} ({ref.path.name}) holds {vr.n_found} frames on the "
                        f"1/fps grid for {t} rows"
                    )
                    return out
                img = ImageStats(t)
                for frame in vr:
                    img.add(frame)
            part = job.parts[key]
            whole = ref.to_timestamp_s is None and ref.from_timestamp_s == 0.0
            if whole:
                place_file(ref.path, part, link=v3_out)
            else:
                cut_video(
                    ref.path,
                    part,
                    fps=reader.info.fps,
                    from_timestamp_s=ref.from_timestamp_s,
                    n_frames=t,
                    force=True,
                )
            out.videos[key] = EncodedVideo(
                spec=job.specs[key], path=part, n_frames=t, info=probe_video(part), stats=img
            )
        except (VideoError, DatasetNotFoundError) as exc:
            out.reason = f"video of {key}: {exc}"
            return out
    cols = ["action", *job.extras] if "action" in reader.info.features else list(job.extras)
    try:
        values = reader.read_columns(job.source_index, cols) if cols else {}
    except (FormatError, DatasetNotFoundError) as exc:
        out.reason = f"columns {cols}: {exc}"
        return out
    action = values.pop("action", None)
    if action is not None:
        action = np.asarray(action)
        if action.shape != (t, 16):
            out.notes.append(
                {"kind": "action_dropped", "count": 1,
                 "detail": f"action of shape {action.shape} is not ({t}, 16); not copied"}
            )  # fmt: skip
            action = None
    out.action = action
    out.extra = {k: np.asarray(v) for k, v in values.items()}
    ep2, notes = video_clock_episode(ep)
    out.episode = ep2
    out.notes.extend(notes)
    return out


def _codec_header(path: Path) -> tuple[str, bytes]:
    """``(codec name, extradata)`` of the first video stream of ``path``."""
    from openh_kin.io.video.probe import open_input, video_stream

    src = open_input(path)
    try:
        ctx = video_stream(src, path).codec_context
        return str(ctx.codec.canonical_name), bytes(ctx.extradata or b"")
    finally:
        src.close()


def _image_sources(reader: LeafReader, keys: Sequence[str]) -> dict[str, _ImageSource]:
    """Per camera with PNG-served episodes, the codec and reference video to encode them with."""
    from openh_kin.io.video.codecs import DEFAULT_CODEC

    out: dict[str, _ImageSource] = {}
    for key in keys:
        refs = [m.videos.get(key) for m in reader.episodes]
        if not any(r is not None and r.images for r in refs):
            continue
        reference = next((r.path for r in refs if r is not None and not r.images), None)
        codec, header = DEFAULT_CODEC, b""
        if reference is not None:
            try:
                name, header = _codec_header(reference)
            except (VideoError, DatasetNotFoundError):
                reference = None
            else:
                codec = name if name in ("av1", "h264", "mpeg4") else DEFAULT_CODEC
        out[key] = _ImageSource(codec=codec, reference=reference, header=header)
    return out


def _encode_images(
    reader: LeafReader, job: _Job, key: str, t: int, out: _Prepared
) -> EncodedVideo | None:
    """Encode an episode's PNG frames (``missing_video_batch``) into the writer's video part.

    Open-H's dVRK converter leaves the last partial batch of 12 episodes without an mp4 (their
    frames stay as PNG files); lerobot's v3.0 layout needs a video for every episode, so the
    frames are encoded here, with the codec of the camera's other videos (lossy, once). With
    v3.0 output the result must share the other videos' codec header, since the camera's
    videos are joined by stream copy; otherwise the episode is rejected with the reason.
    Returns ``None`` with ``out.reason`` set when the episode cannot be kept.
    """
    src = job.image_sources.get(key)
    codec = src.codec if src is not None else "av1"
    spec = job.specs[key]
    part = job.parts[key]
    reference = src.reference if src is not None and job.to_version == "v3.0" else None
    want = src.header if src is not None and reference is not None else None
    try:
        # One encoder thread first (what a writer's worker processes use: some encoders, such
        # as mpeg4, write another codec header with more threads), then the encoder's choice.
        for threads in (1, None):
            with reader.open_video(job.source_index, key) as vr:
                folder = vr.path
                if len(vr) != t or vr.missing:
                    out.reason = (
                        f"images of {key} ({folder}) hold {len(vr) - len(vr.missing)} frames "
                        f"numbered 0..{len(vr) - 1} for {t} rows; one PNG per row is needed"
                    )
                    return None
                encoded: EncodedVideo = replace(spec, codec=codec).encode(
                    part, iter(vr), n_frames=t, threads=threads, force=True
                )
            name, header = _codec_header(part)
            if want is None or header == want:
                break
        else:
            part.unlink(missing_ok=True)
            out.reason = (
                f"the PNG frames of {key} ({folder}) were encoded with {codec} ({name}), "
                "but the codec header differs from the camera's other videos "
                f"({reference.name if reference else '?'}); v3.0 joins them by stream copy. "
                "Convert to v2.1, or re-encode the leaf's videos with one encoder first"
            )
            return None
    except (VideoError, DatasetNotFoundError, FormatError) as exc:
        part.unlink(missing_ok=True)
        out.reason = f"images of {key}: {exc}"
        return None
    out.notes.append(
        {"kind": "video_encoded_from_images", "count": 1,
         "detail": f"{key}: {t} PNG frames of {folder.name} encoded with {encoded.info.codec} "
                   "(the source has no mp4 for this episode; missing_video_batch)"}
    )  # fmt: skip
    return replace(encoded, spec=spec)


# --------------------------------------------------------------------------------- a leaf


def convert_leaf(
    source: str | os.PathLike[str],
    target: str | os.PathLike[str],
    *,
    to: str = "v3.0",
    cameras: Sequence[str] | None = None,
    jobs: int = 1,
    force: bool = False,
    root: str | os.PathLike[str] | None = None,
    progress: Callable[[int], None] | None = None,
) -> LeafConversion:
    """Convert one leaf to LeRobot ``to`` (``"v3.0"`` or ``"v2.1"``) with repairs applied.

    Args:
        source: The source leaf (v2.1 or v3.0).
        target: The leaf folder to write.
        to: The version to write.
        cameras: Cameras to keep (default: every video feature of the source).
        jobs: Processes preparing episodes (reading, checking and collecting image statistics
            of the videos); the writer runs in this process.
        force: Replace an existing ``target``.
        root: Open-H root of ``source`` (names the leaf in messages and the record).
        progress: Called with 1 after each source episode.

    Returns:
        A :class:`LeafConversion`.

    Raises:
        ArgumentError: bad ``to``, ``jobs`` or an unknown camera.
        OutputExistsError: ``target`` exists and ``force`` is false.
        FormatError: the leaf cannot be read, its layout is not JHU or Hamlyn, no episode is
            left, or a joined video fails its check.
    """
    from openh_kin.io.lerobot import LeafReader

    t0 = time.perf_counter()
    if to not in VERSIONS:
        raise ArgumentError(f"to={to!r}: the converter writes {' or '.join(VERSIONS)}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ArgumentError(f"jobs={jobs!r} must be a positive integer")
    src = Path(source).expanduser()
    dst = Path(target).expanduser()
    if dst.exists() and not force:
        raise OutputExistsError(f"{dst} already exists; pass --force (force=True) to replace it")
    if dst.resolve() == src.resolve():
        raise ArgumentError(f"{dst}: the output must not be the source leaf")
    base = Path(root).expanduser() if root is not None else None
    reader = LeafReader(src, root=base)
    layout = arm_layout(reader)
    keys = tuple(reader.info.video_keys) if cameras is None else tuple(cameras)
    unknown = [k for k in keys if k not in reader.info.video_keys]
    if unknown:
        raise ArgumentError(
            f"{src}: cameras {unknown} are not video features of the leaf; it has "
            f"{list(reader.info.video_keys)}"
        )
    extras, dropped = extra_features(reader, layout)
    writer = writer_for(reader, dst, to=to, layout=layout, cameras=keys, force=force)
    rejected: dict[int, str] = {}
    image_sources: dict[str, _ImageSource] = {}
    episode_map: list[dict[str, Any]] = []
    counts: Counter[str] = Counter()
    try:
        specs = {k: writer.video_spec(k) for k in keys}
        image_sources = _image_sources(reader, keys)
        job_list = [
            _Job(
                leaf=src,
                root=base,
                source_index=m.episode_index,
                layout=layout,
                extras=tuple(extras),
                cameras=keys,
                specs=specs,
                parts={k: writer.incoming_path(k, m.episode_index) for k in keys},
                to_version=to,
                image_sources=image_sources,
            )
            for m in reader.episodes
        ]
        frames = 0
        for prep in _prepared(job_list, jobs):
            if progress is not None:
                progress(1)
            if prep.reason is not None or prep.episode is None:
                rejected[prep.source_index] = prep.reason or "not readable"
                for p in prep.videos.values():
                    p.path.unlink(missing_ok=True)
                continue
            ep = prep.episode
            idx = writer.add_episode(
                ep,
                videos=prep.videos,
                action=prep.action,
                extra_columns=prep.extra or None,
            )
            frames += ep.n_frames
            reps = [repair_dict(r) for r in ep.repairs] + prep.notes
            if prep.missing_videos:
                reps.append(
                    {"kind": "missing_video", "count": len(prep.missing_videos),
                     "detail": f"no video of {prep.missing_videos} in the source; left out"}
                )  # fmt: skip
            for r in reps:
                counts[r["kind"]] += 1
            episode_map.append(
                {
                    "episode_index": idx,
                    "source_episode_index": prep.source_index,
                    "source_key": reader.episode_key(prep.source_index),
                    "frames": ep.n_frames,
                    "recording_gaps": ep.intervals.n_gaps,
                    "repairs": reps,
                }
            )
        rejected.update(
            {int(k): str(v) for k, v in reader.rejected.items() if int(k) not in rejected}
        )
        if not episode_map:
            raise FormatError(
                f"{src}: no episode can be converted ({len(rejected)} rejected, e.g. "
                f"{next(iter(rejected.values()), 'none')})"
            )
        writer.close()
    except BaseException:
        writer.abort()
        raise
    for leaf_rep in reader.repairs:
        counts[leaf_rep.kind] += 1
    info_hash = hash_file(src / "meta" / "info.json")
    payload = {
        "source": {
            "path": str(src),
            "leaf": reader.leaf,
            "codebase_version": reader.info.codebase_version,
            "episodes": len(reader.episodes),
            "episode_table": reader.episode_table_source,
        },
        "target": {"codebase_version": to, "episodes": len(episode_map), "frames": frames},
        "cameras": list(keys),
        "layout": layout,
        "leaf_repairs": [repair_dict(r) for r in reader.repairs],
        "leaf_notes": list(reader.notes),
        "dropped_features": dropped,
        "repair_counts": dict(sorted(counts.items())),
        "rejected": [
            {"source_episode_index": k, "source_key": reader.episode_key(k), "reason": v}
            for k, v in sorted(rejected.items())
        ],
        "episodes": episode_map,
    }
    video = "stream copy"
    if image_sources:
        video += "; episodes kept as PNG encoded with " + ", ".join(
            f"{k}: {v.codec}" for k, v in sorted(image_sources.items())
        )
    params = {"to": to, "cameras": list(keys), "video": video}
    record = CONVERSION_RECORD.write_json(
        dst / RECORD_PATH, payload, parameters=params, inputs={"meta/info.json": info_hash}
    )
    reader.close()
    return LeafConversion(
        source=src,
        target=dst,
        from_version=reader.info.codebase_version,
        to_version=to,
        episodes=len(episode_map),
        frames=frames,
        rejected=dict(sorted(rejected.items())),
        repair_counts=dict(sorted(counts.items())),
        record=record,
        seconds=time.perf_counter() - t0,
    )


def _prepared(jobs_list: Sequence[_Job], jobs: int) -> Iterator[_Prepared]:
    """Prepared episodes in source order, ``jobs`` processes at a time."""
    if jobs <= 1 or len(jobs_list) <= 1:
        for j in jobs_list:
            yield _prepare(j)
        return
    import multiprocessing as mp

    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context(method)) as pool:
        yield from pool.map(_prepare, jobs_list, chunksize=1)


# --------------------------------------------------------------------------------- a root


@dataclass(frozen=True)
class ConversionReport:
    """What :func:`convert` did for a leaf or a root.

    Attributes:
        leaves: The leaves converted, in path order.
        failed: ``{source leaf: reason}`` of leaves that could not be converted (no episode
            left, a layout the writer does not write, an unreadable ``info.json``).
    """

    leaves: tuple[LeafConversion, ...]
    failed: Mapping[Path, str]

    @property
    def episodes(self) -> int:
        """Episodes written over all leaves."""
        return sum(r.episodes for r in self.leaves)

    @property
    def seconds(self) -> float:
        """Wall time summed over the leaves."""
        return sum(r.seconds for r in self.leaves)


def convert(
    source: str | os.PathLike[str],
    target: str | os.PathLike[str],
    *,
    to: str = "v3.0",
    cameras: Sequence[str] | None = None,
    jobs: int = 1,
    force: bool = False,
    on_leaf: Callable[[LeafConversion], None] | None = None,
    progress: Callable[[int], None] | None = None,
) -> ConversionReport:
    """Convert a leaf, or every leaf under a root, into ``target``.

    A single leaf (``source/meta/info.json`` exists) is written to ``target``; a root's leaves
    to ``target / <path relative to source>`` (``target/Surgical/...``), so ``target`` is an
    Open-H root of the converted leaves. Leaves are converted one after the other, each with
    ``jobs`` processes; every output is checked for existence before anything is written. A
    leaf that cannot be converted (:class:`~openh_kin.errors.FormatError`: no episode left,
    unsupported layout) is reported in :attr:`ConversionReport.failed` and the others go on;
    for a single leaf the error is raised.

    Raises:
        DatasetNotFoundError: ``source`` does not exist or holds no leaf.
        OutputExistsError: an output leaf exists and ``force`` is false.
        See :func:`convert_leaf` for the rest.
    """
    from openh_kin.io.lerobot import find_leaves

    src = Path(source).expanduser()
    dst = Path(target).expanduser()
    leaves = find_leaves(src)
    if not leaves:
        raise DatasetNotFoundError(f"{src}: no leaf (folder with meta/info.json) found")
    single = leaves == [src]
    pairs = [(leaf, dst if single else dst / leaf.relative_to(src)) for leaf in leaves]
    if not force:
        clash = [t for _, t in pairs if t.exists()]
        if clash:
            raise OutputExistsError(
                f"{clash[0]} already exists ({len(clash)} of {len(pairs)} outputs); pass "
                "--force (force=True) to replace"
            )
    out: list[LeafConversion] = []
    failed: dict[Path, str] = {}
    for leaf, tgt in pairs:
        try:
            res = convert_leaf(
                leaf,
                tgt,
                to=to,
                cameras=cameras,
                jobs=jobs,
                force=force,
                root=None if single else src,
                progress=progress,
            )
        except FormatError as exc:
            if single:
                raise
            failed[leaf] = str(exc)
            continue
        out.append(res)
        if on_leaf is not None:
            on_leaf(res)
    return ConversionReport(leaves=tuple(out), failed=failed)
