"""Probing video files: codec, size, rate and frame count without decoding a frame."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import av

from openh_kin.errors import DatasetNotFoundError, VideoError

if TYPE_CHECKING:
    from av.container import InputContainer
    from av.video.stream import VideoStream

__all__ = ["VideoInfo", "count_packets", "open_input", "probe_video", "video_stream"]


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


def open_input(path: Path) -> InputContainer:
    """Open ``path`` for reading; a missing file or a non-video is one clear error.

    Raises:
        DatasetNotFoundError: ``path`` does not exist.
        VideoError: FFmpeg cannot open it (truncated, not a video).
    """
    if not path.is_file():
        raise DatasetNotFoundError(f"video {path} does not exist")
    try:
        return av.open(str(path), mode="r")
    except av.FFmpegError as exc:
        raise VideoError(
            f"cannot open {path} as a video ({exc}); the file is truncated or not a video: "
            "re-encode or re-download it"
        ) from exc


def video_stream(container: InputContainer, path: Path) -> VideoStream:
    """The first video stream of ``container`` (closing it and raising when there is none)."""
    if not container.streams.video:
        container.close()
        raise VideoError(f"{path} has no video stream")
    return container.streams.video[0]


def count_packets(container: InputContainer, stream: VideoStream) -> int:
    """Packets with a pts and a payload in ``stream``: its frame count, without decoding."""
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
    container = open_input(p)
    try:
        stream = video_stream(container, p)
        ctx = stream.codec_context
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        if rate is None or rate <= 0:
            raise VideoError(f"{p}: the video stream records no frame rate")
        n_frames = int(stream.frames or 0)
        if n_frames <= 0:
            n_frames = count_packets(container, stream)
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
