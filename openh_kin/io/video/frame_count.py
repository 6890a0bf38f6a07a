"""Frame counts against parquet rows: a mismatch is reported, never hidden or truncated."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from openh_kin.errors import VideoError
from openh_kin.io._errors import VideoArgumentError
from openh_kin.io._text import index_runs
from openh_kin.io.video.probe import probe_video
from openh_kin.io.video.reader import VideoReader

__all__ = ["FrameCountCheck", "check_frame_count"]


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
            parts.append(f"missing episode frames {index_runs(self.missing)}")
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
        ArgumentError: ``expected_rows`` is negative or not an integer (also a ``VideoError``).
        VideoError: ``strict`` and the counts differ or the video is unreadable (the message is
            :attr:`FrameCountCheck.message`).
        DatasetNotFoundError: ``source`` is a path that does not exist.
    """
    if (
        isinstance(expected_rows, bool)
        or not isinstance(expected_rows, (int, np.integer))
        or expected_rows < 0
    ):
        raise VideoArgumentError(
            f"check_frame_count: expected_rows must be an integer >= 0 (the episode's parquet "
            f"rows), got {expected_rows!r}"
        )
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
