"""Encoding: constant-frame-rate videos written atomically, and joining them without re-encoding.

See :mod:`openh_kin.io.video` for the time conventions: frame ``i`` gets ``pts = i`` in the exact
time base ``1 / fps``, so it is shown at exactly ``i / fps`` seconds. Defaults follow lerobot
0.3.3's encoder (``libsvtav1``, ``yuv420p``, ``g=2``, ``crf=30``) but with the fastest SVT-AV1
preset, because the synthetic generator encodes ~10^5 frames.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from contextlib import AbstractContextManager, ExitStack, suppress
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import av
import numpy as np

from openh_kin.errors import VideoError
from openh_kin.files import atomic_path
from openh_kin.io._errors import VideoArgumentError
from openh_kin.io._text import index_runs
from openh_kin.io.video.codecs import (
    DEFAULT_CODEC,
    DEFAULT_GOP,
    DEFAULT_PRESET,
    DEFAULT_QUALITY,
    FF_QP2LAMBDA,
    container_format,
    exact_rate,
    positive_int,
    resolve_encoder,
)
from openh_kin.io.video.probe import VideoInfo, open_input, probe_video, video_stream
from openh_kin.io.video.reader import VideoReader

if TYPE_CHECKING:
    from av.container import OutputContainer
    from av.video.stream import VideoStream

__all__ = ["VideoWriter", "concat_videos", "encode_video"]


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
        ArgumentError: Bad fps, size, codec, pixel format, gop, threads or container suffix
            (also a ``VideoError``, as before).
        VideoError: The encoder cannot be set up, or fails (raised by :meth:`write` /
            :meth:`close`).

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
        self.rate = exact_rate(fps, where)
        self.fps = float(self.rate)
        self.width = positive_int(width, "width", where)
        self.height = positive_int(height, "height", where)
        fmt_name = container_format(self.path, where)
        self.encoder = resolve_encoder(codec)
        try:
            vfmt = av.VideoFormat(pix_fmt)
        except (ValueError, av.FFmpegError) as exc:
            raise VideoArgumentError(f"{where}: unknown pixel format {pix_fmt!r}") from exc
        self.pix_fmt = pix_fmt
        even_w = vfmt.chroma_width(64) < 64
        even_h = vfmt.chroma_height(64) < 64
        if (even_w and self.width % 2) or (even_h and self.height % 2):
            fix_w = self.width - self.width % 2 if even_w else self.width
            fix_h = self.height - self.height % 2 if even_h else self.height
            raise VideoArgumentError(
                f"{where}: frame size {self.width}x{self.height} (width x height) is odd, but "
                f"{pix_fmt} subsamples chroma and needs even sizes; crop the frames to "
                f"{fix_w}x{fix_h} (or pad them by one pixel)"
            )
        if gop is not None and (isinstance(gop, bool) or not isinstance(gop, int) or gop < 1):
            raise VideoArgumentError(f"{where}: gop must be a positive integer, got {gop!r}")
        if threads is not None and (
            isinstance(threads, bool) or not isinstance(threads, int) or threads < 1
        ):
            raise VideoArgumentError(
                f"{where}: threads must be a positive integer or None, got {threads!r}"
            )
        self.gop = DEFAULT_GOP if gop is None else gop
        self.crf = DEFAULT_QUALITY.get(self.encoder) if crf is None else crf
        self.preset = DEFAULT_PRESET.get(self.encoder) if preset is None else preset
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
            opts["global_quality"] = str(int(self.crf) * FF_QP2LAMBDA)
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
            ArgumentError: Wrong shape or dtype, naming the frame number (also a
                ``VideoError``, as before).
            VideoError: The writer is closed, or the encoder fails.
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
            raise VideoArgumentError(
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
        ArgumentError: ``frames`` is empty, or a frame's shape or dtype differs from the first
            one's (also a ``VideoError``, as before).
        VideoError: Anything else :class:`VideoWriter` raises.
        OutputExistsError: ``path`` exists and ``force`` is false.
    """
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise VideoArgumentError(f"encode_video({path}): no frames given, so no video was created")
    if not isinstance(first, np.ndarray) or first.ndim != 3:
        shape = getattr(first, "shape", None)
        raise VideoArgumentError(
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
        ArgumentError: No inputs, a bad fps or output suffix (also a ``VideoError``).
        VideoError: An input is not on the ``1 / fps`` grid from 0, lacks frames,
            does not start with a keyframe, or differs from the first input in codec, size,
            pixel format or codec header; or its time base cannot represent the shift exactly.
        DatasetNotFoundError: An input does not exist.
        OutputExistsError: ``path`` exists and ``force`` is false.
    """
    out_path = Path(path)
    where = f"concat_videos({out_path})"
    rate = exact_rate(fps, where)
    inputs = [Path(p) for p in paths]
    if not inputs:
        raise VideoArgumentError(f"{where}: no input videos given")
    fmt_name = container_format(out_path, where)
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
                    f"{where}: input {p} lacks frames {index_runs(r.missing)} of its 1/fps grid; "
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
                src = open_input(p)
                try:
                    stream = video_stream(src, p)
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
