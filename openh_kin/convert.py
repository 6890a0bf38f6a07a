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

import contextlib
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from fractions import Fraction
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

if TYPE_CHECKING:
    from openh_kin.episode import Episode, Repair
    from openh_kin.io.lerobot import EncodedVideo, LeafReader, LeafWriter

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
HAMLYN_LEFT = "observation.state.left_arm_cartesian"
HAMLYN_RIGHT = "observation.state.right_arm_cartesian"
TOOL_COLUMNS = ("observation.meta.tool.psm1", "observation.meta.tool.psm2")
TASK_COLUMN = "instruction.text"
DEFAULT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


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


# --------------------------------------------------------------------------------- video


def cut_video(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    fps: float,
    from_timestamp_s: float,
    n_frames: int,
    force: bool = False,
) -> Path:
    """Copy ``n_frames`` frames starting at ``from_timestamp_s`` of ``path`` into ``out``.

    Stream copy, no re-encoding: the packets of the window are copied with their times shifted
    so the first frame is at 0, the layout of a v2.1 episode file. The window must start with a
    keyframe (true of every v3.0 file joined from episode files, such as :class:`LeafWriter`'s).

    Raises:
        VideoError: the window does not start with a keyframe, or holds another number of
            frames than ``n_frames`` on the ``1 / fps`` grid.
        OutputExistsError: ``out`` exists and ``force`` is false.
    """
    import av

    from openh_kin.files import atomic_path
    from openh_kin.io.video import VideoReader

    src_path, out_path = Path(path), Path(out)
    where = f"cut_video({src_path} @ {from_timestamp_s:.6f} s, {n_frames} frames)"
    rate = Fraction(fps).limit_denominator(1_000_000)
    with VideoReader(
        src_path,
        fps=fps,
        from_timestamp_s=from_timestamp_s,
        to_timestamp_s=from_timestamp_s + n_frames / fps,
    ) as r:
        if len(r) != n_frames or r.n_found != n_frames or r.missing:
            raise VideoError(
                f"{where}: the window holds {r.n_found} of {n_frames} frames on the 1/fps grid"
            )
    container = av.open(str(src_path))
    try:
        stream = container.streams.video[0]
        tb = stream.time_base
        if tb is None:
            raise VideoError(f"{where}: the stream has no time base")
        start = Fraction(from_timestamp_s).limit_denominator(1_000_000)
        start_pts = round(start / Fraction(tb))
        end_pts = round((start + Fraction(n_frames) / rate) / Fraction(tb))
        half = max(1, round(Fraction(1, 2) / rate / Fraction(tb)))
        container.seek(max(start_pts - half, 0), stream=stream, backward=True, any_frame=False)
        with atomic_path(out_path, force=force) as tmp:
            dst = av.open(str(tmp), mode="w", format="mp4")
            try:
                ostream = dst.add_stream_from_template(stream, opaque=True)
                ostream.time_base = tb
                first: int | None = None
                n = 0
                for packet in container.demux(stream):
                    if packet.dts is None or packet.pts is None:
                        continue
                    if packet.pts < start_pts - half:
                        continue
                    if packet.dts >= end_pts - half and packet.pts >= end_pts - half:
                        break
                    if first is None:
                        if not packet.is_keyframe or abs(packet.pts - start_pts) > half:
                            raise VideoError(
                                f"{where}: the episode does not start with a keyframe (first "
                                f"packet at pts {packet.pts}, keyframe={packet.is_keyframe}); "
                                "stream copy cannot cut it (re-encode the source)"
                            )
                        first = int(packet.pts)
                    packet.pts -= first
                    packet.dts -= first
                    packet.stream = ostream
                    dst.mux(packet)
                    n += 1
                dst.close()
            except BaseException:
                with contextlib.suppress(Exception):
                    dst.close()
                raise
            if n != n_frames:
                raise VideoError(f"{where}: copied {n} packets for {n_frames} frames")
    finally:
        container.close()
    return out_path


def _place(src: Path, dst: Path, *, link: bool) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if link:
        with contextlib.suppress(OSError):
            os.link(src, dst)
            return
    shutil.copyfile(src, dst)


# --------------------------------------------------------------------------------- episodes


def _layout(reader: LeafReader) -> str:
    cols = set(reader.arm_map.columns)
    if cols == {"observation.state"}:
        return "jhu"
    if cols == {HAMLYN_LEFT, HAMLYN_RIGHT}:
        return "hamlyn"
    raise FormatError(
        f"{reader.path}: arms are read from {sorted(cols)}; the converter writes the JHU layout "
        "(observation.state) and the Hamlyn layout (left/right_arm_cartesian) only"
    )


def _quat_order(reader: LeafReader) -> str:
    orders = set(reader.arm_map.quat_order.values())
    return orders.pop() if len(orders) == 1 else "xyzw"


def _own_columns(layout: str) -> set[str]:
    if layout == "jhu":
        return {"observation.state", "action", *TOOL_COLUMNS, TASK_COLUMN}
    return {HAMLYN_LEFT, HAMLYN_RIGHT, "action", TASK_COLUMN}


def _extra_features(reader: LeafReader, layout: str) -> tuple[list[str], list[str]]:
    """``(copied extra columns, dropped features with a reason)``."""
    own = _own_columns(layout) | set(DEFAULT_COLUMNS)
    keep, dropped = [], []
    for name, spec in reader.info.features.items():
        if name in own or spec.is_video:
            continue
        if spec.dtype in ("image", "video") or len(spec.shape) > 1:
            dropped.append(f"{name} ({spec.dtype} {list(spec.shape)}): not copied")
            continue
        keep.append(name)
    return keep, dropped


def gap_frame_index(episode: Episode) -> NDArray[np.int64]:
    """``(T,)`` frame indices that step by one inside intervals and jump at every gap.

    At a gap between rows ``t`` and ``t + 1`` the step is the largest of 2, the source's step
    and ``round((timestamp[t+1] - timestamp[t]) * fps)``; equal to the source's frame indices
    whenever those already mark every gap with such a jump.
    """
    fi: NDArray[np.int64] = np.array(episode.frame_index, dtype=np.int64)
    if fi.size < 2:
        return fi
    joined = episode.intervals.pair_mask
    src = np.diff(fi)
    clock = np.rint(np.diff(episode.timestamp_s) * episode.fps).astype(np.int64)
    step = np.where(joined, 1, np.maximum(2, np.maximum(src, clock)))
    out: NDArray[np.int64] = np.concatenate([fi[:1], fi[0] + np.cumsum(step)]).astype(np.int64)
    return out


def _video_clock_episode(episode: Episode) -> tuple[Episode, list[dict[str, Any]]]:
    """The episode with ``timestamp = row / fps`` and gap-marking frame indices; notes."""
    t = episode.n_frames
    ts = np.arange(t, dtype=np.float64) / float(episode.fps)
    fi = gap_frame_index(episode)
    notes: list[dict[str, Any]] = []
    dev = float(np.max(np.abs(episode.timestamp_s - ts))) if t else 0.0
    if dev > 0.5e-4:
        notes.append(
            {
                "kind": "timestamp_on_video_clock",
                "detail": (
                    f"timestamp written as row/fps (the video clock lerobot serves frames by); "
                    f"the repaired recording clock differed by up to {dev:.6g} s "
                    f"({episode.intervals.n_gaps} recording gaps)"
                ),
                "count": int(np.count_nonzero(np.abs(episode.timestamp_s - ts) > 0.5e-4)),
            }
        )
    changed = int(np.count_nonzero(fi != episode.frame_index))
    if changed:
        notes.append(
            {
                "kind": "frame_index_marks_gaps",
                "detail": (
                    f"frame_index rewritten so that each of the {episode.intervals.n_gaps} "
                    "recording gaps shows as a jump (the source marked them only in timestamps)"
                ),
                "count": changed,
            }
        )
    out = replace(episode, timestamp_s=ts, frame_index=fi)
    return out, notes


def _repair_dict(r: Repair) -> dict[str, Any]:
    return {"kind": r.kind, "detail": r.detail, "count": int(r.count)}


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
                _place(ref.path, part, link=v3_out)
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
    ep2, notes = _video_clock_episode(ep)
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
    from dataclasses import replace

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


def _writer_for(
    reader: LeafReader,
    target: Path,
    *,
    to: str,
    layout: str,
    cameras: Sequence[str],
    force: bool,
) -> LeafWriter:
    from openh_kin.io.lerobot import LeafWriter

    cams = {}
    for key in cameras:
        shape = reader.info.features[key].shape
        cams[key] = (int(shape[0]), int(shape[1]))
    info = reader.info
    kwargs: dict[str, Any] = {}
    if to == "v2.1" and not info.is_v3:
        kwargs["chunks_size"] = info.chunks_size
    return LeafWriter(
        target,
        fps=info.fps,
        version=to,
        robot_type=info.robot_type or "dvrk",
        layout=layout,
        cameras=cams or None,
        codec="copy",
        force=force,
        with_modality=reader.modality is not None,
        quat_order=_quat_order(reader),
        **kwargs,
    )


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
    layout = _layout(reader)
    keys = tuple(reader.info.video_keys) if cameras is None else tuple(cameras)
    unknown = [k for k in keys if k not in reader.info.video_keys]
    if unknown:
        raise ArgumentError(
            f"{src}: cameras {unknown} are not video features of the leaf; it has "
            f"{list(reader.info.video_keys)}"
        )
    extras, dropped = _extra_features(reader, layout)
    writer = _writer_for(reader, dst, to=to, layout=layout, cameras=keys, force=force)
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
            reps = [_repair_dict(r) for r in ep.repairs] + prep.notes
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
        "leaf_repairs": [_repair_dict(r) for r in reader.repairs],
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
