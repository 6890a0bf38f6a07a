"""Video decode and encode with PyAV: frames of an episode by index; AV1, H.264 and MPEG-4.

This module is the only place openh-kin touches video files. It reads the mp4 files of Open-H
leaves (LeRobot v2.1 and v3.0) and writes the videos of synthetic leaves so that lerobot loads
them.

Conventions
-----------
- **Frames** are numpy arrays of shape ``(H, W, 3)``, dtype ``uint8``, channels RGB (PyAV's
  ``rgb24``); batches are ``(N, H, W, 3)``. The RGB <-> YUV conversion is swscale's default
  (BT.601, limited range, for streams that declare no colour space) both ways, the same as
  PyAV's ``to_ndarray(format="rgb24")``.
- **Time.** A frame's time is its presentation timestamp ``pts * stream.time_base`` in seconds,
  measured from the start of the mp4 (the container's ``start_time`` is not subtracted, as in
  lerobot). Frame ``i`` of an episode is at ``from_timestamp_s + i / fps``. A decoded frame with
  time ``t`` is episode frame ``i = round((t - from_timestamp_s) * fps)`` when
  ``|t - from_timestamp_s - i / fps| <= tolerance_s`` (default: half a frame period, so every
  frame of a constant-rate stream maps to exactly one index).
- **v2.1 vs v3.0.** LeRobot v2.1 stores one mp4 per episode and camera, time starting at 0: read
  it with ``from_timestamp_s=0`` and no ``to_timestamp_s``. v3.0 concatenates episodes in one
  mp4; ``meta/episodes`` gives each episode's ``[from_timestamp, to_timestamp)`` window, and the
  frame of parquet row ``r`` of the episode is at ``from_timestamp + timestamp[r]``.
- **Writing.** :class:`VideoWriter` writes constant-frame-rate video, ``yuv420p`` by default,
  with the codec time base ``1 / fps`` as an exact :class:`~fractions.Fraction` and frame ``i``
  at ``pts = i`` (first frame at 0), so frame ``i`` is at exactly ``i / fps`` seconds, which is
  what lerobot's ``tolerance_s = 1e-4`` check needs. The mp4 muxer rescales to its own time
  scale (a multiple of the rate's numerator, e.g. 1/15360 for 30 fps), which keeps the times
  exact.
- **Frame-count mismatches are reported, never hidden**: a reader's ``len`` is the number of
  frames its window should hold; frames absent from the stream are listed in
  :attr:`VideoReader.missing`; reading one raises :class:`~openh_kin.errors.VideoError`.
  :func:`check_frame_count` compares a video with the episode's parquet row count.

Defaults follow lerobot 0.3.3's encoder (``libsvtav1``, ``yuv420p``, ``g=2``, ``crf=30``) but
with the fastest SVT-AV1 preset, because the synthetic generator encodes ~10^5 frames.
"""

from __future__ import annotations

import functools
import math
import os
import weakref
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import AbstractContextManager, ExitStack, suppress
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import av
import numpy as np
from av.codec import Codec
from av.video.reformatter import VideoReformatter

from openh_kin.errors import DatasetNotFoundError, VideoError
from openh_kin.files import atomic_path

if TYPE_CHECKING:
    from av.container import InputContainer, OutputContainer
    from av.video.stream import VideoStream

__all__ = [
    "DEFAULT_CODEC",
    "FrameCountCheck",
    "VideoInfo",
    "VideoReader",
    "VideoWriter",
    "check_frame_count",
    "concat_videos",
    "encode_video",
    "probe_video",
    "resolve_encoder",
]

DEFAULT_CODEC = "libsvtav1"
"""What lerobot 0.3.3 writes (AV1 via SVT-AV1); Open-H leaves are AV1 unless stated otherwise."""

_AV1_ENCODERS = ("libsvtav1", "libaom-av1")
_H264_ENCODERS = ("libx264", "libopenh264", "h264")
_FAMILIES: Mapping[str, tuple[str, ...]] = {
    "libsvtav1": _AV1_ENCODERS,
    "av1": _AV1_ENCODERS,
    "libaom-av1": ("libaom-av1", "libsvtav1"),
    "h264": _H264_ENCODERS,
    "libx264": _H264_ENCODERS,
    "libopenh264": ("libopenh264", "libx264", "h264"),
    "mpeg4": ("mpeg4",),
}
_CONTAINER_FORMATS: Mapping[str, str] = {".mp4": "mp4", ".mov": "mov", ".mkv": "matroska"}

#: Default quality per encoder: CRF for SVT-AV1 / libaom / x264, qscale (2 best .. 31) for mpeg4.
_DEFAULT_QUALITY: Mapping[str, int] = {
    "libsvtav1": 30,
    "libaom-av1": 30,
    "libx264": 23,
    "libopenh264": 23,
    "h264": 23,
    "mpeg4": 5,
}
#: Default speed preset per encoder (SVT-AV1 preset, libaom ``cpu-used``, x264 preset).
_DEFAULT_PRESET: Mapping[str, int | str] = {
    "libsvtav1": 12,
    "libaom-av1": 8,
    "libx264": "ultrafast",
    "h264": "ultrafast",
}
_FF_QP2LAMBDA = 118
"""FFmpeg's ``FF_QP2LAMBDA``: ``global_quality`` is the quantiser times this."""
DEFAULT_GOP = 2
"""Keyframe interval lerobot 0.3.3 uses: random access never decodes more than 2 frames."""


def _encoder_exists(name: str) -> bool:
    try:
        Codec(name, "w")
    except Exception:  # PyAV raises UnknownCodecError (a ValueError) or FFmpegError
        return False
    return True


def resolve_encoder(codec: str) -> str:
    """The encoder this PyAV build will use for ``codec``.

    ``"libsvtav1"`` and ``"av1"`` give ``libsvtav1`` (SVT-AV1, what lerobot writes), falling
    back to ``libaom-av1`` when the wheel has no SVT-AV1 (``libdav1d`` only decodes AV1, so it
    cannot stand in). ``"h264"`` gives ``libx264``, else ``libopenh264``, else whatever FFmpeg
    registers as the h264 encoder. ``"mpeg4"`` is FFmpeg's native MPEG-4 part 2 encoder (no
    external library; the cheapest option).

    Raises:
        VideoError: ``codec`` is not one of those names, or no encoder of its family exists in
            this PyAV build (the message lists what is available).
    """
    family = _FAMILIES.get(codec)
    if family is None:
        raise VideoError(
            f"unsupported video codec {codec!r}; use one of {sorted(_FAMILIES)} "
            "(AV1: 'libsvtav1', H.264: 'h264', MPEG-4 part 2: 'mpeg4')"
        )
    for name in family:
        if _encoder_exists(name):
            return Codec(name, "w").name if name == "h264" else name
    have = sorted(n for n in _FAMILIES if _encoder_exists(n))
    raise VideoError(
        f"this PyAV build (av {av.__version__}) has no encoder for {codec!r} (tried "
        f"{', '.join(family)}); encoders available here: {have}. Install a PyAV wheel built "
        "with SVT-AV1 / x264 (the PyPI wheels are), or pick another codec"
    )


def _fps_fraction(fps: float | Fraction, where: str) -> Fraction:
    """``fps`` as an exact small Fraction (30.0 -> 30, 29.97002997 -> 30000/1001)."""
    if isinstance(fps, bool) or not isinstance(fps, (int, float, Fraction)):
        raise VideoError(f"{where}: fps must be a number, got {fps!r}")
    if not math.isfinite(float(fps)) or fps <= 0:
        raise VideoError(f"{where}: fps must be a positive finite number, got {fps!r}")
    if isinstance(fps, Fraction):
        return fps
    # Small denominators keep the mp4 time scale small; 1e-10 relative error keeps frame
    # 10^6 within 1e-4 s / 300 of i / fps.
    for limit in (100_000, 10_000_000):
        rate = Fraction(fps).limit_denominator(limit)
        if abs(float(rate) - float(fps)) <= 1e-10 * float(fps):
            return rate
    raise VideoError(
        f"{where}: fps={fps!r} has no exact rational form with a denominator up to 10^7; "
        "round it (e.g. 30.0, 29.97 as 30000/1001)"
    )


def _check_fps(fps: float, where: str) -> float:
    if isinstance(fps, bool) or not isinstance(fps, (int, float, Fraction)):
        raise VideoError(f"{where}: fps must be a number, got {fps!r}")
    value = float(fps)
    if not math.isfinite(value) or value <= 0:
        raise VideoError(f"{where}: fps must be a positive finite number, got {fps!r}")
    return value


# --------------------------------------------------------------------------------------------
# probing


@dataclass(frozen=True)
class VideoInfo:
    """What a video file holds (first video stream).

    Attributes:
        path: The file.
        codec: Codec name as FFmpeg/ffprobe spells it (``"av1"``, ``"h264"``, ``"mpeg4"``), the
            value lerobot records in ``info.json`` ``video.codec``.
        width: Frame width in pixels.
        height: Frame height in pixels.
        fps: The stream's average frame rate (``avg_frame_rate``), frames per second.
        n_frames: Number of frames: the container's count (mp4 sample table) when present,
            else counted by demuxing packets (no decoding).
        pix_fmt: Pixel format of the coded frames, e.g. ``"yuv420p"``.
        duration_s: Stream duration in seconds when the container records it, else ``None``.
    """

    path: Path
    codec: str
    width: int
    height: int
    fps: float
    n_frames: int
    pix_fmt: str
    duration_s: float | None = None


def _open_input(path: Path) -> InputContainer:
    if not path.is_file():
        raise DatasetNotFoundError(f"video {path} does not exist")
    try:
        return av.open(str(path), mode="r")
    except av.FFmpegError as exc:
        raise VideoError(
            f"cannot open {path} as a video ({exc}); the file is truncated or not a video: "
            "re-encode or re-download it"
        ) from exc


def _video_stream(container: InputContainer, path: Path) -> VideoStream:
    if not container.streams.video:
        container.close()
        raise VideoError(f"{path} has no video stream")
    return container.streams.video[0]


def _count_packets(container: InputContainer, stream: VideoStream) -> int:
    n = 0
    for packet in container.demux(stream):
        if packet.pts is not None and packet.size > 0:
            n += 1
    return n


def probe_video(path: str | os.PathLike[str]) -> VideoInfo:
    """Read a video's codec, size, rate and frame count without decoding any frame.

    Args:
        path: An mp4 (or any container FFmpeg reads).

    Returns:
        The :class:`VideoInfo` of its first video stream.

    Raises:
        DatasetNotFoundError: ``path`` does not exist.
        VideoError: The file cannot be opened as a video or has no video stream.
    """
    p = Path(path)
    container = _open_input(p)
    try:
        stream = _video_stream(container, p)
        ctx = stream.codec_context
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        if rate is None or rate <= 0:
            raise VideoError(f"{p}: the video stream records no frame rate")
        n_frames = int(stream.frames or 0)
        if n_frames <= 0:
            n_frames = _count_packets(container, stream)
        duration = None
        if stream.duration is not None and stream.time_base is not None:
            duration = float(stream.duration * stream.time_base)
        return VideoInfo(
            path=p,
            codec=ctx.codec.canonical_name,
            width=int(ctx.width),
            height=int(ctx.height),
            fps=float(rate),
            n_frames=n_frames,
            pix_fmt=str(ctx.pix_fmt),
            duration_s=duration,
        )
    finally:
        container.close()


# --------------------------------------------------------------------------------------------
# writing


class VideoWriter(AbstractContextManager["VideoWriter"]):
    """Encode RGB frames into a constant-frame-rate video file, atomically.

    The file is written to a temporary name next to ``path`` and renamed onto ``path`` by
    :meth:`close`; on an exception inside the ``with`` block (or :meth:`abort`) the temporary
    file is removed and ``path`` is untouched. Frame ``i`` gets ``pts = i`` in time base
    ``1 / fps`` (exact Fraction), so it is shown at ``i / fps`` seconds.

    To build a LeRobot v3.0 concatenated file, keep one writer open and write the episodes one
    after another: an episode's ``from_timestamp`` is :attr:`next_timestamp_s` before its first
    frame, and its ``to_timestamp`` is :attr:`next_timestamp_s` after its last.

    Args:
        path: Output file; the container follows the suffix (``.mp4``, ``.mov``, ``.mkv``).
        fps: Frame rate, frames per second (30, 30.0, 15, 29.97...); turned into an exact
            Fraction with a denominator up to 100000.
        width: Frame width in pixels (even for ``yuv420p``).
        height: Frame height in pixels (even for ``yuv420p``).
        codec: ``"libsvtav1"`` (AV1, default; what lerobot 0.3.3 writes; falls back to
            ``"libaom-av1"`` when the PyAV wheel lacks SVT-AV1), ``"h264"`` (``libx264``, else
            ``libopenh264``) or ``"mpeg4"`` (FFmpeg's own MPEG-4 part 2; cheapest). See
            :func:`resolve_encoder`.
        pix_fmt: Coded pixel format (default ``"yuv420p"``, which players and lerobot expect).
        crf: Quality: CRF for AV1 and x264 (lower is better; defaults 30 for AV1 as lerobot,
            23 for x264); for ``mpeg4`` the fixed quantiser ``qscale`` 2 (best) to 31
            (default 5); ``libopenh264`` ignores it (it is rate-controlled by bit rate).
        gop: Keyframe interval in frames (default 2, lerobot's ``g=2``: a random read decodes
            at most 2 frames). Larger values encode faster and smaller (SVT-AV1 at 320x180
            runs ~2x faster with ``gop=30``) but make random access slower.
        preset: Encoder speed preset. SVT-AV1: 0 (slowest) to 13; default 12, the fastest
            (SVT-AV1 4.x maps 12 and 13 to its fastest preset, 11; older builds have 12/13
            faster still). libaom-av1: ``cpu-used`` (default 8). x264: a preset name (default
            ``"ultrafast"``). Ignored by ``mpeg4``.
        threads: Encoder threads (``None``: the encoder decides, usually all cores; use 1 when
            several writers run in parallel processes). For SVT-AV1 it sets the level of
            parallelism ``lp``.
        force: Replace an existing ``path``.

    Raises:
        OutputExistsError: ``path`` exists and ``force`` is false.
        VideoError: Bad fps, size, codec or container suffix (raised here), or an encoder
            failure (raised by :meth:`write` / :meth:`close`).

    SVT-AV1 prints a banner per file on stderr; unless ``SVT_LOG`` is already set in the
    environment this writer sets ``SVT_LOG=1`` (errors only) before opening it.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        fps: float,
        width: int,
        height: int,
        codec: str = DEFAULT_CODEC,
        pix_fmt: str = "yuv420p",
        crf: int | None = None,
        gop: int | None = None,
        preset: int | str | None = None,
        threads: int | None = None,
        force: bool = False,
    ) -> None:
        self.path = Path(path)
        where = f"VideoWriter({self.path})"
        self.rate = _fps_fraction(fps, where)
        self.fps = float(self.rate)
        self.width = _positive_int(width, "width", where)
        self.height = _positive_int(height, "height", where)
        fmt_name = _CONTAINER_FORMATS.get(self.path.suffix.lower())
        if fmt_name is None:
            raise VideoError(
                f"{where}: unsupported file suffix {self.path.suffix!r}; use one of "
                f"{sorted(_CONTAINER_FORMATS)} (LeRobot uses .mp4)"
            )
        self.encoder = resolve_encoder(codec)
        try:
            vfmt = av.VideoFormat(pix_fmt)
        except (ValueError, av.FFmpegError) as exc:
            raise VideoError(f"{where}: unknown pixel format {pix_fmt!r}") from exc
        self.pix_fmt = pix_fmt
        even_w = vfmt.chroma_width(64) < 64
        even_h = vfmt.chroma_height(64) < 64
        if (even_w and self.width % 2) or (even_h and self.height % 2):
            fix_w = self.width - self.width % 2 if even_w else self.width
            fix_h = self.height - self.height % 2 if even_h else self.height
            raise VideoError(
                f"{where}: frame size {self.width}x{self.height} (width x height) is odd, but "
                f"{pix_fmt} subsamples chroma and needs even sizes; crop the frames to "
                f"{fix_w}x{fix_h} (or pad them by one pixel)"
            )
        if gop is not None and (isinstance(gop, bool) or not isinstance(gop, int) or gop < 1):
            raise VideoError(f"{where}: gop must be a positive integer, got {gop!r}")
        if threads is not None and (
            isinstance(threads, bool) or not isinstance(threads, int) or threads < 1
        ):
            raise VideoError(
                f"{where}: threads must be a positive integer or None, got {threads!r}"
            )
        self.gop = DEFAULT_GOP if gop is None else gop
        self.crf = _DEFAULT_QUALITY.get(self.encoder) if crf is None else crf
        self.preset = _DEFAULT_PRESET.get(self.encoder) if preset is None else preset
        self.threads = threads
        self.n_frames = 0
        self._info: VideoInfo | None = None
        self._closed = False
        if self.encoder == "libsvtav1":
            os.environ.setdefault("SVT_LOG", "1")

        self._stack = ExitStack()
        tmp = self._stack.enter_context(atomic_path(self.path, force=force))
        try:
            self._container: OutputContainer = av.open(str(tmp), mode="w", format=fmt_name)
            stream = self._container.add_stream(
                self.encoder, rate=self.rate, options=self._options()
            )
            if not isinstance(stream, av.video.stream.VideoStream):  # pragma: no cover
                raise VideoError(f"{where}: {self.encoder} is not a video encoder")
            self._stream: VideoStream = stream
            self._stream.width = self.width
            self._stream.height = self.height
            self._stream.pix_fmt = pix_fmt
            ctx = self._stream.codec_context
            ctx.time_base = 1 / self.rate
            ctx.framerate = self.rate
            ctx.gop_size = self.gop
            if self.encoder == "libopenh264":
                # ~0.15 bit per pixel: libopenh264 has no CRF mode.
                ctx.bit_rate = int(0.15 * self.width * self.height * self.fps)
            if threads is not None and self.encoder != "libsvtav1":
                ctx.thread_count = threads
        except BaseException as exc:
            self._abort_quietly()
            if isinstance(exc, av.FFmpegError):
                raise VideoError(f"{where}: cannot set up {self.encoder}: {exc}") from exc
            raise

    def _options(self) -> dict[str, str]:
        opts: dict[str, str] = {}
        enc = self.encoder
        if enc == "libsvtav1":
            opts["preset"] = str(self.preset)
            opts["crf"] = str(self.crf)
            if self.threads is not None:
                opts["svtav1-params"] = f"lp={self.threads}"
        elif enc == "libaom-av1":
            opts["cpu-used"] = str(self.preset)
            opts["crf"] = str(self.crf)
            opts["row-mt"] = "1"
        elif enc in ("libx264", "h264"):
            opts["preset"] = str(self.preset)
            opts["crf"] = str(self.crf)
        elif enc == "mpeg4" and self.crf is not None:
            # Fixed quantiser: FFmpeg's AVOptions behind ``-q:v``. PyAV 18 also exposes
            # ``ctx.global_quality``, PyAV 15 does not; the options work in both and give the
            # same bitstream as the attributes.
            opts["flags"] = "+qscale"
            opts["global_quality"] = str(int(self.crf) * _FF_QP2LAMBDA)
        return opts

    @property
    def next_timestamp_s(self) -> float:
        """Time in seconds at which the next written frame will be shown (``n_frames / fps``)."""
        return float(self.n_frames / self.rate)

    def write(self, frame_rgb: np.ndarray) -> None:
        """Encode one frame.

        Args:
            frame_rgb: ``(height, width, 3)`` uint8 RGB.

        Raises:
            VideoError: Wrong shape or dtype (naming the frame number), the writer is closed,
                or the encoder fails.
        """
        if self._closed:
            raise VideoError(f"VideoWriter({self.path}) is closed; open a new writer")
        expected = (self.height, self.width, 3)
        if (
            not isinstance(frame_rgb, np.ndarray)
            or frame_rgb.dtype != np.uint8
            or frame_rgb.shape != expected
        ):
            shape = getattr(frame_rgb, "shape", None)
            dtype = getattr(frame_rgb, "dtype", type(frame_rgb).__name__)
            self._abort_quietly()
            raise VideoError(
                f"VideoWriter({self.path}): frame {self.n_frames} has shape {shape} and dtype "
                f"{dtype}; expected shape {expected} (height, width, RGB) and dtype uint8; "
                "convert with np.clip(x, 0, 255).astype(np.uint8)"
            )
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame_rgb), format="rgb24")
        frame.pts = self.n_frames
        frame.time_base = 1 / self.rate
        try:
            for packet in self._stream.encode(frame):
                self._container.mux(packet)
        except av.FFmpegError as exc:
            self._abort_quietly()
            opts = ", ".join(f"{k}={v}" for k, v in self._options().items()) or "none"
            raise VideoError(
                f"VideoWriter({self.path}): {self.encoder} failed on frame {self.n_frames} "
                f"({self.width}x{self.height}, {self.pix_fmt}; options {opts}): {exc}"
            ) from exc
        self.n_frames += 1

    def close(self) -> VideoInfo:
        """Flush the encoder, move the file into place and return its :class:`VideoInfo`.

        Calling it again returns the same info.

        Raises:
            VideoError: No frame was written (the file is not created), or the encoder fails.
        """
        if self._info is not None:
            return self._info
        if self._closed:
            raise VideoError(f"VideoWriter({self.path}) was aborted; nothing was written")
        if self.n_frames == 0:
            self._abort_quietly()
            raise VideoError(
                f"VideoWriter({self.path}): no frames were written, so no video was created"
            )
        try:
            for packet in self._stream.encode(None):
                self._container.mux(packet)
            self._container.close()
        except av.FFmpegError as exc:
            self._abort_quietly()
            raise VideoError(f"VideoWriter({self.path}): finishing the file failed: {exc}") from exc
        self._closed = True
        self._stack.close()  # renames the temporary file onto self.path
        self._info = probe_video(self.path)
        return self._info

    def abort(self) -> None:
        """Stop writing and delete the temporary file; ``path`` is left as it was."""
        self._abort_quietly()

    def _abort_quietly(self) -> None:
        if self._closed:
            return
        self._closed = True
        container = getattr(self, "_container", None)
        if container is not None:
            with suppress(av.FFmpegError):
                container.close()
        err = VideoError("aborted")
        self._stack.__exit__(type(err), err, None)  # removes the temporary file

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self._abort_quietly()


def _positive_int(value: Any, name: str, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise VideoError(f"{where}: {name} must be a positive integer, got {value!r}")
    return int(value)


def encode_video(
    path: str | os.PathLike[str],
    frames: Iterable[np.ndarray],
    *,
    fps: float,
    codec: str = DEFAULT_CODEC,
    force: bool = False,
    crf: int | None = None,
    gop: int | None = None,
    preset: int | str | None = None,
    threads: int | None = None,
) -> VideoInfo:
    """Encode ``frames`` (each ``(H, W, 3)`` uint8 RGB) into ``path``; size from the first frame.

    See :class:`VideoWriter` for the parameters, timing and atomicity.

    Raises:
        VideoError: ``frames`` is empty, a frame's shape or dtype differs from the first one's,
            or anything :class:`VideoWriter` raises.
        OutputExistsError: ``path`` exists and ``force`` is false.
    """
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise VideoError(f"encode_video({path}): no frames given, so no video was created")
    if not isinstance(first, np.ndarray) or first.ndim != 3:
        shape = getattr(first, "shape", None)
        raise VideoError(
            f"encode_video({path}): frame 0 has shape {shape}; expected (H, W, 3) uint8 RGB"
        )
    h, w = int(first.shape[0]), int(first.shape[1])
    with VideoWriter(
        path,
        fps=fps,
        width=w,
        height=h,
        codec=codec,
        crf=crf,
        gop=gop,
        preset=preset,
        threads=threads,
        force=force,
    ) as writer:
        writer.write(first)
        for frame in it:
            writer.write(frame)
    return writer.close()


def concat_videos(
    paths: Sequence[str | os.PathLike[str]],
    path: str | os.PathLike[str],
    *,
    fps: float,
    force: bool = False,
) -> VideoInfo:
    """Join constant-rate videos end to end into one file without re-encoding.

    The packets of each input are copied (stream copy) with their presentation and decode
    times shifted by the frames before it, so frame ``i`` of input ``k`` is shown at
    ``(n_0 + ... + n_{k-1} + i) / fps``: the layout of a LeRobot v3.0 mp4, where an episode's
    ``from_timestamp`` is the frames before it over ``fps``. Every input must start with a
    keyframe at time 0 (what :class:`VideoWriter` writes), hold one frame per ``1 / fps``
    from there, and be coded with the same codec, size, pixel format and codec header
    (``extradata``: the same encoder settings) as the first. Decoding the output gives,
    frame for frame, the pixels of decoding each input alone.

    Args:
        paths: The inputs, in order (at least one).
        path: Output file (``.mp4``, ``.mov`` or ``.mkv``), written atomically.
        fps: The inputs' frame rate, frames per second.
        force: Replace an existing ``path``.

    Returns:
        The output's :class:`VideoInfo`.

    Raises:
        VideoError: No inputs; an input is not on the ``1 / fps`` grid from 0, lacks frames,
            does not start with a keyframe, or differs from the first input in codec, size,
            pixel format or codec header; or its time base cannot represent the shift exactly.
        DatasetNotFoundError: An input does not exist.
        OutputExistsError: ``path`` exists and ``force`` is false.
    """
    out_path = Path(path)
    where = f"concat_videos({out_path})"
    rate = _fps_fraction(fps, where)
    inputs = [Path(p) for p in paths]
    if not inputs:
        raise VideoError(f"{where}: no input videos given")
    fmt_name = _CONTAINER_FORMATS.get(out_path.suffix.lower())
    if fmt_name is None:
        raise VideoError(
            f"{where}: unsupported file suffix {out_path.suffix!r}; use one of "
            f"{sorted(_CONTAINER_FORMATS)}"
        )
    counts: list[int] = []
    for p in inputs:  # validate every input before writing anything
        with VideoReader(p, fps=float(rate)) as r:
            if r._first_pts != 0 or not r._key_pts.size or r._key_pts[0] != 0:
                raise VideoError(
                    f"{where}: input {p} does not start with a keyframe at time 0; inputs must "
                    "be whole files written from their first frame (VideoWriter output)"
                )
            if r.missing or r.n_found != len(r):
                raise VideoError(
                    f"{where}: input {p} lacks frames {_ranges(r.missing)} of its 1/fps grid; "
                    "re-encode it"
                )
            counts.append(len(r))
    with atomic_path(out_path, force=force) as tmp:
        out = av.open(str(tmp), mode="w", format=fmt_name)
        try:
            ostream: Any = None
            ref: tuple[str, int, int, str, bytes] | None = None
            before = 0
            for p, n in zip(inputs, counts, strict=True):
                src = _open_input(p)
                try:
                    stream = _video_stream(src, p)
                    ctx = stream.codec_context
                    sig = (
                        ctx.codec.canonical_name,
                        int(ctx.width),
                        int(ctx.height),
                        str(ctx.pix_fmt),
                        bytes(ctx.extradata or b""),
                    )
                    if ref is None:
                        ref = sig
                        ostream = out.add_stream_from_template(stream, opaque=True)
                        ostream.time_base = stream.time_base
                    elif sig != ref:
                        names = ("codec", "width", "height", "pixel format", "codec header")
                        diff = [k for k, a, b in zip(names, sig, ref, strict=True) if a != b]
                        raise VideoError(
                            f"{where}: input {p} differs from {inputs[0]} in {', '.join(diff)}; "
                            "stream copy needs identically encoded inputs (re-encode them with "
                            "the same settings)"
                        )
                    tb = stream.time_base
                    if tb is None:
                        raise VideoError(f"{where}: input {p} has no time base")
                    shift = Fraction(before) / rate / Fraction(tb)
                    if shift.denominator != 1:
                        raise VideoError(
                            f"{where}: input {p}: time base {tb} cannot place a frame at "
                            f"{before}/{rate} s exactly"
                        )
                    for packet in src.demux(stream):
                        if packet.dts is None:
                            continue  # the demuxer's flush packet
                        if packet.pts is not None:
                            packet.pts += int(shift)
                        packet.dts += int(shift)
                        packet.stream = ostream
                        out.mux(packet)
                finally:
                    src.close()
                before += n
            out.close()
        except BaseException as exc:
            with suppress(av.FFmpegError):
                out.close()
            if isinstance(exc, av.FFmpegError):
                raise VideoError(f"{where}: copying packets failed: {exc}") from exc
            raise
    return probe_video(out_path)


# --------------------------------------------------------------------------------------------
# reading

_SCAN_MARGIN_S = 1.0
"""Seconds before a window's start from which its packets are scanned (> any B-frame delay)."""

_INHERITED: list[Any] = []
"""Decoder state a forked child inherited from its parent: kept, never used or freed."""

_OPEN_READERS: weakref.WeakSet[VideoReader] = weakref.WeakSet()
"""Readers holding an open decoder in this process (for the fork hook below)."""


def _detach_readers_after_fork() -> None:
    """In a forked child, park every inherited decoder in :data:`_INHERITED`.

    A decoder's frame threads do not exist in the child, so freeing it there (when a reader the
    child never uses is garbage-collected) joins threads that are not there and hangs or
    crashes. Parked decoders are never touched; a reader used in the child reopens its file.
    """
    for reader in list(_OPEN_READERS):
        reader._park_inherited()
    _OPEN_READERS.clear()


def _collect_before_fork() -> None:
    """In the parent, free unreachable PyAV objects before a fork (``os.fork``, fork workers).

    A decoder left to the cyclic collector (ours or any other PyAV user's) would otherwise be
    freed in the child, where its frame threads do not exist, and hang there. Collecting in the
    parent first costs one ``gc.collect()`` per fork; live readers are parked in the child.
    """
    import gc

    gc.collect()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(before=_collect_before_fork, after_in_child=_detach_readers_after_fork)


@functools.cache
def _reformat_takes_threads() -> bool:
    """Whether ``VideoReformatter.reformat`` takes ``threads=`` (PyAV >= 16), checked once.

    PyAV >= 16 converts with ``sws_scale_frame`` and a slice-thread pool unless told
    ``threads=1``; a forked child inheriting that pool hangs in it. PyAV 15 converts with
    ``sws_getCachedContext`` + ``sws_scale``, which never starts threads, and has no such
    argument. Either way the reader's converter is single-threaded.
    """
    probe = av.VideoFrame(16, 16, "yuv420p")
    try:
        VideoReformatter().reformat(probe, format="rgb24", threads=1)
    except TypeError:
        return False
    return True


class VideoReader:
    """Frames of one episode: a whole v2.1 mp4, or the ``[from, to)`` window of a v3.0 mp4.

    Frame ``i`` of the episode is the frame shown at ``from_timestamp_s + i / fps`` (matched by
    pts within ``tolerance_s``). Opening demuxes the window's packets once (no decoding, ~4e5
    packets/s) to learn each frame's pts and the keyframes, so ``len`` and :attr:`missing` are
    known before any frame is decoded.

    Args:
        path: The mp4.
        fps: The leaf's frame rate (``info.json`` ``fps``), frames per second.
        from_timestamp_s: Start of the episode within the file, seconds (0 for v2.1).
        to_timestamp_s: End of the episode (exclusive), seconds; ``None``: to the end of the
            file. With it, ``len`` is ``round((to - from) * fps)`` whether or not the stream
            holds that many frames; without it, ``len`` is one past the last frame found, or
            for a whole file (``from_timestamp_s == 0``) the container's frame count if that
            is larger (a file cut short after its index).
        tolerance_s: Largest allowed ``|t - (from + i / fps)|`` for a frame to be episode frame
            ``i``; default half a frame period. Frames further off the grid raise.
        threads: Decoder threads (``None``: FFmpeg's automatic count; 1 in DataLoader workers
            keeps cores for the other workers). Frame and slice threading (``AUTO``) is on.

    Raises:
        DatasetNotFoundError: ``path`` does not exist.
        VideoError: The file cannot be opened, bad fps or window, no frame lies in the window,
            or frames sit off the ``1 / fps`` grid or two frames map to one index (the video's
            rate is not ``fps``).

    The reader can be pickled (for DataLoader workers) and reopens its file after a fork, so a
    decoder is never shared between processes. Decoded frames are not cached: memory stays flat
    over any length of iteration.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        fps: float,
        from_timestamp_s: float = 0.0,
        to_timestamp_s: float | None = None,
        tolerance_s: float | None = None,
        threads: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.fps = _check_fps(fps, f"VideoReader({self.path})")
        self.from_timestamp_s = float(from_timestamp_s)
        self.to_timestamp_s = None if to_timestamp_s is None else float(to_timestamp_s)
        if not math.isfinite(self.from_timestamp_s) or self.from_timestamp_s < 0:
            raise VideoError(
                f"VideoReader({self.path}): from_timestamp_s must be >= 0, got {from_timestamp_s!r}"
            )
        if self.to_timestamp_s is not None and not (
            math.isfinite(self.to_timestamp_s) and self.to_timestamp_s > self.from_timestamp_s
        ):
            raise VideoError(
                f"VideoReader({self.path}): to_timestamp_s={to_timestamp_s!r} must be greater "
                f"than from_timestamp_s={from_timestamp_s!r}"
            )
        self.tolerance_s = 0.5 / self.fps if tolerance_s is None else float(tolerance_s)
        if not 0 < self.tolerance_s <= 0.5 / self.fps:
            raise VideoError(
                f"VideoReader({self.path}): tolerance_s={tolerance_s!r} must be in "
                f"(0, {0.5 / self.fps:.6g}] (half a frame period at fps={self.fps:g})"
            )
        if threads is not None and (
            isinstance(threads, bool) or not isinstance(threads, int) or threads < 1
        ):
            raise VideoError(
                f"VideoReader({self.path}): threads must be a positive integer or None, "
                f"got {threads!r}"
            )
        self.threads = threads
        self._container: InputContainer | None = None
        self._stream: VideoStream | None = None
        self._pid = -1
        self._rgb: VideoReformatter | None = None
        self._epoch = 0  # counts seeks; a decode cursor is valid only within one epoch
        self._cursor: Iterator[tuple[int, av.VideoFrame]] | None = None
        self._cursor_pts = -1
        self._cursor_epoch = -1
        try:
            self._scan()
        except BaseException:
            self.close()
            raise

    # -- opening and indexing ---------------------------------------------------------------

    def _ensure_open(self) -> tuple[InputContainer, VideoStream]:
        if self._container is None or self._stream is None or self._pid != os.getpid():
            if self._container is not None and self._pid != os.getpid():
                # Forked: the parent's decoder (and its threads) must not be used here, nor
                # freed, which would join threads that do not exist in this process. (The
                # fork hook has normally parked it already.)
                self._park_inherited()
            self._container = None
            # Our own single-threaded YUV -> RGB converter. PyAV's to_ndarray(format=...)
            # uses one per-thread swscale context with a slice-thread pool; a forked child
            # (DataLoader worker) inherits it without its threads and hangs in it.
            self._rgb = VideoReformatter()
            container = _open_input(self.path)
            stream = _video_stream(container, self.path)
            ctx = stream.codec_context
            ctx.thread_type = "AUTO"
            if self.threads is not None:
                ctx.thread_count = self.threads
            self._container, self._stream, self._pid = container, stream, os.getpid()
            _OPEN_READERS.add(self)
            self._cursor = None
            self._epoch += 1
        return self._container, self._stream

    def _scan(self) -> None:
        """Demux the window once: pts of every frame, keyframes, missing indices."""
        container, stream = self._ensure_open()
        tb = stream.time_base
        if tb is None:
            raise VideoError(f"{self.path}: the video stream has no time base")
        self._tb = tb
        ctx = stream.codec_context
        self.width = int(ctx.width)
        self.height = int(ctx.height)
        self.codec = ctx.codec.canonical_name
        rate = stream.average_rate or stream.guessed_rate
        stream_fps = f"{float(rate):g} fps" if rate else "no rate"
        lo = self.from_timestamp_s - self.tolerance_s
        hi = math.inf if self.to_timestamp_s is None else self.to_timestamp_s - self.tolerance_s
        hi_pts = math.inf if math.isinf(hi) else math.ceil(hi / tb)
        try:
            if self.from_timestamp_s > 0:
                # Seek indexes go by decode time in some containers: start a margin early so
                # that reordered frames shown at the window start are not skipped.
                target = max(0, math.floor((lo - _SCAN_MARGIN_S) / tb))
                container.seek(target, stream=stream, backward=True, any_frame=False)
            all_pts: list[int] = []
            key_pts: list[int] = []
            for packet in container.demux(stream):
                if packet.pts is None or packet.size == 0:
                    continue
                all_pts.append(int(packet.pts))
                if packet.is_keyframe:
                    key_pts.append(int(packet.pts))
                # dts is monotonic and pts >= dts: no later packet can fall in the window.
                if packet.dts is not None and packet.dts >= hi_pts:
                    break
        except av.FFmpegError as exc:
            raise VideoError(f"{self.path}: reading packets failed: {exc}") from exc
        self._key_pts = np.array(sorted(set(key_pts)), dtype=np.int64)
        self._first_pts = min(all_pts) if all_pts else 0
        in_window: list[tuple[int, int]] = []  # (index, pts)
        for p in sorted(all_pts):
            t = float(p * tb)
            if lo <= t < hi:
                i = round((t - self.from_timestamp_s) * self.fps)
                off = t - (self.from_timestamp_s + i / self.fps)
                if abs(off) > self.tolerance_s + 1e-9:  # 1 ns: float noise at exact ties
                    raise VideoError(
                        f"{self.path}: the frame at t={t:.6f} s is {off:+.6f} s off the "
                        f"1/fps grid of the episode starting at {self.from_timestamp_s:.6f} s "
                        f"(fps={self.fps:g}, tolerance_s={self.tolerance_s:.6g}); the video is "
                        f"not constant-rate at this fps (its stream says {stream_fps})"
                    )
                in_window.append((i, p))
        if not in_window:
            span = (
                f"its frames span {float(min(all_pts) * tb):.4f}-{float(max(all_pts) * tb):.4f} s"
                if all_pts
                else "it holds no frames"
            )
            end = "end" if self.to_timestamp_s is None else f"{self.to_timestamp_s:.4f} s"
            raise VideoError(
                f"{self.path}: no frame in the window [{self.from_timestamp_s:.4f} s, {end}); "
                f"{span}. Check the episode's from/to timestamps and fps"
            )
        if self.to_timestamp_s is not None:
            n = round((self.to_timestamp_s - self.from_timestamp_s) * self.fps)
        else:
            n = max(i for i, _ in in_window) + 1
            if self.from_timestamp_s == 0 and int(stream.frames or 0) > n:
                # The container's sample table promises more frames than can be read (a
                # file cut short after its index): the missing tail is reported.
                n = int(stream.frames)
        in_window = [(i, p) for i, p in in_window if 0 <= i < n]  # drop float-noise edge ties
        pts_of = np.full(n, -1, dtype=np.int64)
        for i, p in in_window:
            if pts_of[i] >= 0:
                raise VideoError(
                    f"{self.path}: two frames (t={float(pts_of[i] * tb):.6f} s and "
                    f"t={float(p * tb):.6f} s) both map to episode frame {i} at fps={self.fps:g}; "
                    f"the video's frame rate is higher than the fps given (its stream says "
                    f"{stream_fps})"
                )
            pts_of[i] = p
        self._pts_of = pts_of
        self._pts_to_index = {int(p): i for i, p in enumerate(pts_of) if p >= 0}

    # -- public properties ------------------------------------------------------------------

    def __len__(self) -> int:
        """Frames the episode window should hold (see ``to_timestamp_s``)."""
        return int(self._pts_of.shape[0])

    @property
    def n_found(self) -> int:
        """Frames of the window actually present in the stream."""
        return int(np.count_nonzero(self._pts_of >= 0))

    @property
    def missing(self) -> tuple[int, ...]:
        """Episode frame indices the window should hold but the stream lacks (sorted)."""
        return tuple(int(i) for i in np.flatnonzero(self._pts_of < 0))

    @property
    def timestamps_s(self) -> np.ndarray:
        """``(len,)`` float64 presentation time of each episode frame in the file, NaN if absent."""
        out = self._pts_of.astype(np.float64) * float(self._tb)
        out[self._pts_of < 0] = np.nan
        return out

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(H, W, 3)`` of each frame."""
        return (self.height, self.width, 3)

    def __repr__(self) -> str:
        return (
            f"VideoReader({str(self.path)!r}, fps={self.fps:g}, "
            f"from_timestamp_s={self.from_timestamp_s:g}, to_timestamp_s={self.to_timestamp_s}, "
            f"len={len(self)}, codec={self.codec!r}, size={self.width}x{self.height})"
        )

    # -- decoding ---------------------------------------------------------------------------

    def _missing_error(self, index: int, reason: str) -> VideoError:
        return VideoError(
            f"{self.path}: episode frame {index} (t={self.from_timestamp_s + index / self.fps:.4f} "
            f"s) {reason}; the window expects {len(self)} frames and the stream has "
            f"{self.n_found} (missing indices: {_ranges(self.missing) or 'none'}). Re-encode "
            "the video or drop the episode; frames are not silently truncated"
        )

    def _to_rgb(self, frame: av.VideoFrame, index: int) -> np.ndarray:
        if self._rgb is None:  # pragma: no cover - set by _ensure_open before any decode
            self._rgb = VideoReformatter()
        if _reformat_takes_threads():
            arr = self._rgb.reformat(frame, format="rgb24", threads=1).to_ndarray()
        else:  # PyAV < 16: sws_scale on a context without slice threads (single-threaded)
            arr = self._rgb.reformat(frame, format="rgb24").to_ndarray()
        if arr.shape != self.shape:
            raise VideoError(
                f"{self.path}: episode frame {index} decodes to shape {arr.shape}, but the "
                f"stream declares {self.shape}; the video changes size mid-stream"
            )
        return arr

    def _frames_from(
        self, container: InputContainer, stream: VideoStream, first_pts: int
    ) -> Iterator[tuple[int, av.VideoFrame]]:
        """Yield ``(pts, frame)`` in presentation order, starting at or before ``first_pts``.

        Seeks to the keyframe at or before ``first_pts`` (one seek) and decodes forward. Seeking
        goes by the container's index, which is by decode time; should that land after
        ``first_pts`` (possible with reordered frames), it seeks once more to the file start.
        """
        targets = [self._keyframe_at_or_before(first_pts)]
        if targets[0] > 0:
            targets.append(0)
        for k, target in enumerate(targets):
            self._epoch += 1
            container.seek(target, stream=stream, backward=True, any_frame=False)
            started = False
            for frame in container.decode(stream):
                pts = frame.pts if frame.pts is not None else frame.best_effort_timestamp
                if pts is None:
                    continue
                if not started:
                    started = True
                    if pts > first_pts and k + 1 < len(targets):
                        break  # overshot: retry from further back
                yield int(pts), frame
            else:
                return  # end of stream

    def read(self, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        """Frames by episode frame index, in the order asked (repeats allowed).

        Requests are sorted and served front to back by forward decoding; the reader seeks (to
        the keyframe at or before the next wanted frame) only where that skips more than
        ``SEEK_COST_FRAMES`` frames of decoding, so a batch of nearby frames costs one seek, and
        a request that continues where the previous one stopped costs none.

        Args:
            indices: Episode frame indices, each in ``[0, len)``.

        Returns:
            ``(N, H, W, 3)`` uint8 RGB, ``N = len(indices)``.

        Raises:
            VideoError: An index is out of range or not an integer, a frame is missing from the
                stream, or decoding fails.
        """
        idx = np.asarray(indices)
        if idx.size == 0:
            return np.empty((0, *self.shape), dtype=np.uint8)
        if idx.ndim != 1 or idx.dtype.kind not in "iu":
            raise VideoError(
                f"{self.path}: indices must be a 1-D sequence of integers, got {idx.dtype} "
                f"array of shape {idx.shape}"
            )
        n = len(self)
        bad = idx[(idx < 0) | (idx >= n)]
        if bad.size:
            raise VideoError(
                f"{self.path}: episode frame index {int(bad[0])} is out of range; valid "
                f"indices are 0..{n - 1} ({n} frames in the window starting at "
                f"{self.from_timestamp_s:.4f} s)"
            )
        wanted = np.unique(idx)
        for i in wanted:
            if self._pts_of[i] < 0:
                raise self._missing_error(int(i), "is not in the stream")
        decoded = self._decode_indices([int(i) for i in wanted])
        out = np.empty((idx.size, *self.shape), dtype=np.uint8)
        for k, i in enumerate(idx):
            out[k] = decoded[int(i)]
        return out

    SEEK_COST_FRAMES = 2
    """What a seek (with its decoder flush) costs, in frames of forward decoding. From
    tools/bench_video.py at 320x180 on 2 cores (random single reads vs sequential decode) a
    seek cost about 1.3 frames for AV1 (dav1d) and 3.5 for H.264; 2 sits between."""

    def _position(self, pts: int) -> float:
        """Frame position of ``pts`` on the episode grid (negative before the window)."""
        return (float(pts * self._tb) - self.from_timestamp_s) * self.fps

    def _should_seek(self, at_pts: int, next_pts: int) -> bool:
        """Whether to seek rather than decode on from the frame at ``at_pts`` to ``next_pts``."""
        if next_pts <= at_pts:
            return True
        key = self._keyframe_at_or_before(next_pts)
        if key <= at_pts:
            return False  # no keyframe to jump to
        through = self._position(next_pts) - self._position(at_pts) - 1
        from_key = self._position(next_pts) - self._position(key)
        return through > self.SEEK_COST_FRAMES + from_key

    def _groups(self, wanted: list[int]) -> list[list[int]]:
        """Split sorted indices into runs that are each served by one seek."""
        groups: list[list[int]] = [[wanted[0]]]
        for i in wanted[1:]:
            if self._should_seek(int(self._pts_of[groups[-1][-1]]), int(self._pts_of[i])):
                groups.append([i])
            else:
                groups[-1].append(i)
        return groups

    def _keyframe_at_or_before(self, pts: int) -> int:
        k = int(np.searchsorted(self._key_pts, pts, side="right")) - 1
        return int(self._key_pts[k]) if k >= 0 else self._first_pts

    def _decode_indices(self, wanted: list[int]) -> dict[int, np.ndarray]:
        container, stream = self._ensure_open()
        decoded: dict[int, np.ndarray] = {}
        try:
            for group in self._groups(wanted):
                need = {int(self._pts_of[i]): i for i in group}
                first, last = min(need), max(need)
                cursor = self._cursor
                if (
                    cursor is None
                    or self._cursor_epoch != self._epoch
                    or self._should_seek(self._cursor_pts, first)
                ):
                    cursor = self._frames_from(container, stream, first)
                self._cursor = None  # set again below only if it stays usable
                for pts, frame in cursor:
                    i = need.pop(pts, None)
                    if i is not None:
                        decoded[i] = self._to_rgb(frame, i)
                    if pts >= last or not need:
                        self._cursor, self._cursor_pts = cursor, pts
                        self._cursor_epoch = self._epoch
                        break
                if need:
                    i = min(need.values())
                    raise self._missing_error(i, "could not be decoded (the stream ends early)")
        except av.FFmpegError as exc:
            raise VideoError(f"{self.path}: decoding failed: {exc}") from exc
        return decoded

    def __iter__(self) -> Iterator[np.ndarray]:
        """Decode the window front to back (one seek at the start, none per frame).

        Calling :meth:`read` while iterating is allowed: the iteration then seeks once to
        where it left off.

        Yields:
            ``(H, W, 3)`` uint8 RGB for episode frames 0, 1, ..., ``len - 1``.

        Raises:
            VideoError: A frame is missing from the stream or decoding fails (after yielding
                the frames before it).
        """
        n = len(self)
        if self._pts_of[0] < 0:
            raise self._missing_error(0, "is not in the stream")
        last_pts = int(self._pts_of[self._pts_of >= 0].max())
        nxt = 0
        try:
            while nxt < n:
                if self._pts_of[nxt] < 0:
                    raise self._missing_error(nxt, "is not in the stream")
                container, stream = self._ensure_open()
                frames = self._frames_from(container, stream, int(self._pts_of[nxt]))
                epoch = -1
                for pts, frame in frames:
                    epoch = self._epoch if epoch < 0 else epoch
                    i = self._pts_to_index.get(pts)
                    if i is None or i < nxt:
                        if pts > last_pts:
                            break
                        continue  # before the window (decoded from its keyframe)
                    if i > nxt:
                        raise self._missing_error(nxt, "is not in the stream")
                    arr = self._to_rgb(frame, i)
                    nxt += 1
                    yield arr
                    if nxt == n or pts >= last_pts:
                        break
                    if self._epoch != epoch or self._pid != os.getpid():
                        break  # someone seeked (read() during iteration): resume by seeking
                else:
                    break  # end of stream
                if pts >= last_pts:
                    break
        except av.FFmpegError as exc:
            raise VideoError(f"{self.path}: decoding failed at episode frame {nxt}: {exc}") from exc
        if nxt < n:
            reason = (
                "is not in the stream"
                if self._pts_of[nxt] < 0
                else "could not be decoded (the stream ends early)"
            )
            raise self._missing_error(nxt, reason)

    # -- lifecycle --------------------------------------------------------------------------

    def _park_inherited(self) -> None:
        """Forget a decoder opened by another process without using or freeing it."""
        if self._container is not None:
            _INHERITED.append((self._container, self._stream, self._rgb, self._cursor))
        self._container = None
        self._stream = None
        self._rgb = None
        self._cursor = None
        self._pid = -1

    def close(self) -> None:
        """Release the decoder and file (the reader reopens on next use)."""
        if self._container is not None and self._pid != os.getpid():
            self._park_inherited()
            return
        if self._container is not None:
            self._cursor = None  # finish the suspended decode before closing its container
            self._container.close()
        _OPEN_READERS.discard(self)
        self._container = None
        self._stream = None
        self._rgb = None
        self._cursor = None

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_container"] = None
        state["_stream"] = None
        state["_pid"] = -1
        state["_cursor"] = None
        state["_rgb"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)


def _ranges(indices: Sequence[int], limit: int = 8) -> str:
    """``[3, 4, 5, 9]`` -> ``"3-5, 9"`` (at most ``limit`` runs, then ``...``)."""
    runs: list[tuple[int, int]] = []
    for i in indices:
        if runs and i == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], i)
        else:
            runs.append((i, i))
    text = [f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:limit]]
    return ", ".join(text) + (", ..." if len(runs) > limit else "")


# --------------------------------------------------------------------------------------------
# frame count versus parquet rows


@dataclass(frozen=True)
class FrameCountCheck:
    """Result of :func:`check_frame_count`.

    Attributes:
        path: The video.
        episode_index: The episode, when given.
        key: The camera key, when given.
        expected_rows: Parquet rows of the episode.
        n_window: Frames the video window should hold (``len(reader)``; 0 if unreadable).
        n_frames: Frames present in the window.
        missing: Episode frame indices absent from the stream.
        error: Why the video could not be read at all, else ``None``.
    """

    path: Path
    episode_index: int | None
    key: str | None
    expected_rows: int
    n_window: int
    n_frames: int
    missing: tuple[int, ...]
    error: str | None = None

    @property
    def ok(self) -> bool:
        """True when the video holds exactly one frame per parquet row."""
        return (
            self.error is None
            and not self.missing
            and self.n_frames == self.expected_rows
            and self.n_window == self.expected_rows
        )

    @property
    def flag(self) -> str | None:
        """A short tag for provenance (``"frames_mismatch:<key>"``), ``None`` when ok."""
        if self.ok:
            return None
        kind = "unreadable_video" if self.error is not None else "frames_mismatch"
        return f"{kind}:{self.key}" if self.key else kind

    @property
    def message(self) -> str:
        """One line explaining the result."""
        who = (f"episode {self.episode_index}" if self.episode_index is not None else "episode") + (
            f", {self.key}" if self.key else ""
        )
        if self.error is not None:
            return f"{who}: video {self.path} cannot be read: {self.error}"
        if self.ok:
            return f"{who}: {self.n_frames} frames match {self.expected_rows} parquet rows"
        diff = self.n_frames - self.expected_rows
        if diff:
            more = "more" if diff > 0 else "fewer"
            noun = "frame" if abs(diff) == 1 else "frames"
            head = (
                f"{who}: video {self.path} has {self.n_frames} frames but the parquet has "
                f"{self.expected_rows} rows ({abs(diff)} {noun} {more})"
            )
        else:
            head = (
                f"{who}: video {self.path} has {self.n_frames} frames for {self.expected_rows} rows"
            )
        parts = [head]
        if self.n_window != self.n_frames:
            parts.append(f"its window spans {self.n_window} frame periods")
        if self.missing:
            parts.append(f"missing episode frames {_ranges(self.missing)}")
        return "; ".join(parts) + "; reported, not truncated: fix or drop the episode"


def check_frame_count(
    source: VideoReader | str | os.PathLike[str],
    expected_rows: int,
    *,
    fps: float | None = None,
    from_timestamp_s: float = 0.0,
    to_timestamp_s: float | None = None,
    episode_index: int | None = None,
    key: str | None = None,
    strict: bool = False,
) -> FrameCountCheck:
    """Compare an episode's video frames with its parquet row count.

    Args:
        source: An open :class:`VideoReader`, or a video path (then ``fps`` and the window
            arguments open one; ``fps=None`` uses the stream's own average rate).
        expected_rows: Rows of the episode in its parquet file.
        fps: Leaf frame rate, for a path ``source``.
        from_timestamp_s: Window start, for a path ``source`` (v3.0).
        to_timestamp_s: Window end, for a path ``source`` (v3.0).
        episode_index: Named in the report.
        key: Camera key, named in the report and in :attr:`FrameCountCheck.flag`.
        strict: Raise instead of returning a mismatch.

    Returns:
        A :class:`FrameCountCheck`; ``.ok`` false on a mismatch or an unreadable video.

    Raises:
        VideoError: ``strict`` and the counts differ or the video is unreadable (the message is
            :attr:`FrameCountCheck.message`).
        DatasetNotFoundError: ``source`` is a path that does not exist.
    """
    if isinstance(source, VideoReader):
        reader: VideoReader | None = source
        path = source.path
        error = None
    else:
        path = Path(source)
        reader = None
        error = None
        try:
            rate = fps if fps is not None else probe_video(path).fps
            reader = VideoReader(
                path, fps=rate, from_timestamp_s=from_timestamp_s, to_timestamp_s=to_timestamp_s
            )
        except VideoError as exc:
            error = str(exc)
    if reader is not None:
        result = FrameCountCheck(
            path=path,
            episode_index=episode_index,
            key=key,
            expected_rows=int(expected_rows),
            n_window=len(reader),
            n_frames=reader.n_found,
            missing=reader.missing,
        )
        if reader is not source:
            reader.close()
    else:
        result = FrameCountCheck(
            path=path,
            episode_index=episode_index,
            key=key,
            expected_rows=int(expected_rows),
            n_window=0,
            n_frames=0,
            missing=(),
            error=error,
        )
    if strict and not result.ok:
        raise VideoError(result.message)
    return result
