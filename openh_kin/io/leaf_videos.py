"""Pre-encoded episode videos: worker processes encode, the leaf writer checks and places them.

:meth:`LeafWriter.video_spec <openh_kin.io.leaf_writer.LeafWriter.video_spec>` gives a picklable
:class:`VideoSpec`; in a worker, :meth:`VideoSpec.encode` writes one episode's video and its
image statistics (:class:`~openh_kin.io.leaf_stats.ImageStats`) and returns an
:class:`EncodedVideo`, which the main process hands to ``LeafWriter.add_episode(videos=...)``.
Encoding thus runs in parallel while the writer stays the only code that knows the leaf layout.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import FormatError, OpenHError
from openh_kin.io._errors import LeafArgumentError
from openh_kin.io.leaf_stats import ImageStats

if TYPE_CHECKING:
    from openh_kin.io.video import VideoInfo

__all__ = ["EncodedVideo", "VideoSpec", "check_encoded"]


@dataclass(frozen=True)
class VideoSpec:
    """How a :class:`LeafWriter` encodes one camera's per-episode videos (picklable).

    Get it from :meth:`LeafWriter.video_spec` and send it to worker processes: there
    :meth:`encode` writes an episode's video and image statistics, and the main process hands
    the result to :meth:`LeafWriter.add_episode` (``videos=``), which checks and moves it into
    the leaf. Encoding thus runs in parallel while the writer stays the only code that knows
    the leaf layout.

    Attributes:
        key: Camera (video feature) name.
        fps: Leaf frame rate, frames per second.
        height: Frame height in pixels.
        width: Frame width in pixels.
        codec: Encoder name given to the writer (see :func:`openh_kin.io.video.resolve_encoder`).
    """

    key: str
    fps: float
    height: int
    width: int
    codec: str

    def encode(
        self,
        path: str | os.PathLike[str],
        frames: Iterable[NDArray[np.uint8]],
        *,
        n_frames: int,
        threads: int | None = None,
        force: bool = False,
    ) -> EncodedVideo:
        """Encode one episode's frames into ``path`` and collect its image statistics.

        Args:
            path: The mp4 to write (anywhere; ``add_episode`` moves it into the leaf).
            frames: ``(height, width, 3)`` uint8 RGB frames, exactly ``n_frames`` of them.
            n_frames: The episode's row count.
            threads: Encoder threads (``None``: the encoder's choice; 1 in worker processes).
            force: Replace an existing ``path``.

        Returns:
            The :class:`EncodedVideo` to pass to :meth:`LeafWriter.add_episode`.

        Raises:
            ArgumentError: a frame has the wrong shape or dtype, or the count is not
                ``n_frames``; nothing is left at ``path`` (also a ``FormatError``).
            VideoError: the encoder fails.
        """
        from openh_kin.io.video import encode_video

        img = ImageStats(n_frames)
        where = f"camera {self.key}"
        counted = _checked_frames(frames, (self.height, self.width), img, where)
        info = encode_video(
            path, counted, fps=self.fps, codec=self.codec, threads=threads, force=force
        )
        if counted.count != n_frames:
            Path(path).unlink(missing_ok=True)
            raise LeafArgumentError(f"{where}: {counted.count} frames given for {n_frames} rows")
        return EncodedVideo(spec=self, path=Path(path), n_frames=n_frames, info=info, stats=img)


@dataclass(frozen=True)
class EncodedVideo:
    """One episode's video of one camera, encoded by :meth:`VideoSpec.encode`.

    Attributes:
        spec: The settings it was encoded with (must equal the writer's).
        path: The mp4 file (moved into the leaf by :meth:`LeafWriter.add_episode`).
        n_frames: Frames it holds (the episode's rows).
        info: Its :class:`~openh_kin.io.video.VideoInfo` right after encoding.
        stats: Its :class:`ImageStats`.
    """

    spec: VideoSpec
    path: Path
    n_frames: int
    info: VideoInfo
    stats: ImageStats


class _CheckedFrames:
    """Iterate frames, checking shape and dtype, feeding image stats and counting."""

    def __init__(
        self,
        frames: Iterable[NDArray[np.uint8]],
        hw: tuple[int, int],
        img: ImageStats,
        where: str,
    ) -> None:
        self._it = iter(frames)
        self._shape = (*hw, 3)
        self._img = img
        self._where = where
        self.count = 0

    def __iter__(self) -> _CheckedFrames:
        return self

    def __next__(self) -> NDArray[np.uint8]:
        a = np.asarray(next(self._it))
        if a.shape != self._shape or a.dtype != np.uint8:
            raise LeafArgumentError(
                f"{self._where}: frame {self.count} has shape {a.shape} dtype {a.dtype}, "
                f"expected {self._shape} uint8"
            )
        self._img.add(a)
        self.count += 1
        return a


def _checked_frames(
    frames: Iterable[NDArray[np.uint8]], hw: tuple[int, int], img: ImageStats, where: str
) -> _CheckedFrames:
    return _CheckedFrames(frames, hw, img, where)


def check_encoded(
    ev: object, spec: VideoSpec, n_rows: int, *, codec: str | None, who: str
) -> EncodedVideo:
    """Check a pre-encoded episode video against the writer's settings before it is placed.

    Args:
        ev: What the caller passed as the episode's video of ``spec.key``.
        spec: The writer's settings for that camera (:meth:`LeafWriter.video_spec`).
        n_rows: The episode's rows: the video must hold exactly one frame per row, on the
            ``1 / fps`` grid from 0.
        codec: The codec of the camera's videos so far (``None`` for its first video).
        who: Names the episode and camera in messages.

    Returns:
        ``ev``, checked.

    Raises:
        ArgumentError: ``ev`` is not an :class:`EncodedVideo`, was encoded with other settings
            or for another frame count (also a ``FormatError``, as before).
        FormatError: its file is gone, cannot be decoded, or holds other frames, another size
            or another codec than the camera's.
    """
    from openh_kin.io.video import VideoReader

    if not isinstance(ev, EncodedVideo):
        raise LeafArgumentError(
            f"{who}: expected an EncodedVideo from LeafWriter.video_spec(key).encode(...), "
            f"got {type(ev).__name__}"
        )
    if ev.spec != spec:
        raise LeafArgumentError(
            f"{who}: encoded with {ev.spec}, but this writer encodes {spec}; encode it "
            "with writer.video_spec(key)"
        )
    if ev.n_frames != n_rows or ev.stats.n_frames != n_rows:
        raise LeafArgumentError(
            f"{who}: {ev.n_frames} frames for an episode of {n_rows} rows; "
            "one frame per row is needed"
        )
    if not ev.path.is_file():
        raise FormatError(f"{who}: {ev.path} does not exist (moved or deleted?)")
    try:
        with VideoReader(ev.path, fps=spec.fps) as r:
            n_window, n_found, missing = len(r), r.n_found, r.missing
            found_codec, size = r.codec, (r.height, r.width)
    except OpenHError as exc:
        raise FormatError(f"{who}: {ev.path} cannot be read: {exc}") from exc
    if n_window != n_rows or n_found != n_rows or missing:
        raise FormatError(
            f"{who}: {ev.path} holds {n_found} frames on the 1/fps grid (window "
            f"{n_window}, missing {list(missing)[:5]}) for {n_rows} rows"
        )
    want_codec = codec if codec is not None else ev.info.codec
    if size != (spec.height, spec.width) or found_codec != want_codec:
        raise FormatError(
            f"{who}: {ev.path} is {found_codec} {size[1]}x{size[0]}, expected {want_codec} "
            f"{spec.width}x{spec.height}"
        )
    return ev
