"""Decoding: the frames of one episode by index, from a whole mp4 (v2.1) or a window (v3.0).

See :mod:`openh_kin.io.video` for the time conventions. A reader demuxes its window once at
open (pts of every frame, keyframes, missing indices), then serves sorted requests by forward
decoding with as few seeks as pay off, converts with its own single-threaded swscale context
and is safe across ``fork`` (:mod:`openh_kin.io.video.fork`) and pickling.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import av
import numpy as np
from av.video.reformatter import VideoReformatter

from openh_kin.errors import VideoError
from openh_kin.io._errors import VideoArgumentError
from openh_kin.io._text import index_runs
from openh_kin.io.video import fork
from openh_kin.io.video.codecs import check_fps
from openh_kin.io.video.probe import open_input, video_stream

if TYPE_CHECKING:
    from av.container import InputContainer
    from av.video.stream import VideoStream

__all__ = ["IMAGE_FRAME_PATTERN", "ImageSequenceReader", "VideoReader"]

_SCAN_MARGIN_S = 1.0
"""Seconds before a window's start from which its packets are scanned (> any B-frame delay)."""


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
        ArgumentError: Bad fps, window, tolerance or threads (also a ``VideoError``, as before).
        VideoError: The file cannot be opened, no frame lies in the window, or frames sit off
            the ``1 / fps`` grid or two frames map to one index (the video's rate is not
            ``fps``).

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
        self.fps = check_fps(fps, f"VideoReader({self.path})")
        self.from_timestamp_s = float(from_timestamp_s)
        self.to_timestamp_s = None if to_timestamp_s is None else float(to_timestamp_s)
        if not math.isfinite(self.from_timestamp_s) or self.from_timestamp_s < 0:
            raise VideoArgumentError(
                f"VideoReader({self.path}): from_timestamp_s must be >= 0, got {from_timestamp_s!r}"
            )
        if self.to_timestamp_s is not None and not (
            math.isfinite(self.to_timestamp_s) and self.to_timestamp_s > self.from_timestamp_s
        ):
            raise VideoArgumentError(
                f"VideoReader({self.path}): to_timestamp_s={to_timestamp_s!r} must be greater "
                f"than from_timestamp_s={from_timestamp_s!r}"
            )
        self.tolerance_s = 0.5 / self.fps if tolerance_s is None else float(tolerance_s)
        if not 0 < self.tolerance_s <= 0.5 / self.fps:
            raise VideoArgumentError(
                f"VideoReader({self.path}): tolerance_s={tolerance_s!r} must be in "
                f"(0, {0.5 / self.fps:.6g}] (half a frame period at fps={self.fps:g})"
            )
        if threads is not None and (
            isinstance(threads, bool) or not isinstance(threads, int) or threads < 1
        ):
            raise VideoArgumentError(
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
            container = open_input(self.path)
            stream = video_stream(container, self.path)
            ctx = stream.codec_context
            ctx.thread_type = "AUTO"
            if self.threads is not None:
                ctx.thread_count = self.threads
            self._container, self._stream, self._pid = container, stream, os.getpid()
            fork.track(self)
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
            f"{self.n_found} (missing indices: {index_runs(self.missing) or 'none'}). Re-encode "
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
            ArgumentError: An index is out of range or not an integer (also a ``VideoError``).
            VideoError: A frame is missing from the stream, or decoding fails.
        """
        idx = np.asarray(indices)
        if idx.size == 0:
            return np.empty((0, *self.shape), dtype=np.uint8)
        if idx.ndim != 1 or idx.dtype.kind not in "iu":
            raise VideoArgumentError(
                f"{self.path}: indices must be a 1-D sequence of integers, got {idx.dtype} "
                f"array of shape {idx.shape}"
            )
        n = len(self)
        bad = idx[(idx < 0) | (idx >= n)]
        if bad.size:
            raise VideoArgumentError(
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
            fork.park((self._container, self._stream, self._rgb, self._cursor))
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
        fork.untrack(self)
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


IMAGE_FRAME_PATTERN = "frame_{frame_index:06d}.png"
"""File name of frame ``n`` in an episode's image folder (see :class:`ImageSequenceReader`)."""


class ImageSequenceReader(VideoReader):
    """Frames of one episode stored as PNG files instead of an mp4.

    Open-H's dVRK converter encodes videos in batches of 12 episodes and leaves the last partial
    batch without an mp4: its frames stay as ``images/<video_key>/episode_<index:06d>/
    frame_<n:06d>.png`` (that layout is lerobot's image-writer layout as we assume it; it is not
    documented in the format reference). This reader serves such a folder with the interface of
    :class:`VideoReader`: frame ``n`` is ``frame_<n:06d>.png``, ``len`` is one past the highest
    ``n``, and numbers without a file are :attr:`missing`. PNGs are decoded with PyAV, one file
    per frame, and never cached.

    Args:
        folder: The episode's image folder.
        fps: The leaf's frame rate (frames per second); :attr:`timestamps_s` is ``n / fps``.

    Raises:
        DatasetNotFoundError: ``folder`` is not a folder.
        VideoError: no ``frame_<n>.png`` in it, or the first frame cannot be decoded.
    """

    def __init__(self, folder: str | os.PathLike[str], *, fps: float) -> None:
        from openh_kin.errors import DatasetNotFoundError

        self.path = Path(folder)
        self.fps = check_fps(fps, f"ImageSequenceReader({self.path})")
        self.from_timestamp_s = 0.0
        self.to_timestamp_s = None
        self.tolerance_s = 0.5 / self.fps
        self.threads = 1
        self.codec = "png"
        if not self.path.is_dir():
            raise DatasetNotFoundError(f"{self.path}: no image folder there")
        numbers: dict[int, Path] = {}
        try:
            entries = list(self.path.iterdir())
        except OSError as exc:
            raise VideoError(f"{self.path}: cannot list the image folder ({exc})") from None
        for p in entries:
            stem = p.name
            if stem.startswith("frame_") and stem.endswith(".png") and stem[6:-4].isdigit():
                numbers[int(stem[6:-4])] = p
        if not numbers:
            raise VideoError(
                f"{self.path}: no frame_<n>.png files in the image folder; the episode's video "
                "is missing"
            )
        n = max(numbers) + 1
        self._files: list[Path | None] = [numbers.get(i) for i in range(n)]
        first = self._decode_png(next(p for p in self._files if p is not None), -1)
        self.height, self.width = int(first.shape[0]), int(first.shape[1])

    def _decode_png(self, path: Path, index: int) -> np.ndarray:
        try:
            with av.open(str(path)) as c:
                frame = next(iter(c.decode(video=0)))
                rgb = frame.to_ndarray(format="rgb24")
        except (OSError, av.FFmpegError, StopIteration, ValueError) as exc:
            where = f"episode frame {index} " if index >= 0 else ""
            raise VideoError(f"{path}: {where}cannot be decoded as PNG ({exc})") from None
        return np.ascontiguousarray(rgb, dtype=np.uint8)

    def __len__(self) -> int:
        """One past the highest frame number found."""
        return len(self._files)

    @property
    def n_found(self) -> int:
        """Frame files present."""
        return sum(p is not None for p in self._files)

    @property
    def missing(self) -> tuple[int, ...]:
        """Frame numbers below ``len`` without a file (sorted)."""
        return tuple(i for i, p in enumerate(self._files) if p is None)

    @property
    def timestamps_s(self) -> np.ndarray:
        """``(len,)`` float64 ``n / fps``, NaN where the file is missing."""
        out = np.arange(len(self), dtype=np.float64) / self.fps
        out[list(self.missing)] = np.nan
        return out

    def __repr__(self) -> str:
        return (
            f"ImageSequenceReader({str(self.path)!r}, fps={self.fps:g}, len={len(self)}, "
            f"size={self.width}x{self.height})"
        )

    def read(self, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        """Frames by episode frame index, in the order asked: ``(N, H, W, 3)`` uint8 RGB.

        Raises:
            ArgumentError: an index out of range or not an integer (also a ``VideoError``).
            VideoError: a frame file is missing, cannot be decoded or has another size.
        """
        idx = np.asarray(indices)
        if idx.size == 0:
            return np.empty((0, *self.shape), dtype=np.uint8)
        if idx.ndim != 1 or idx.dtype.kind not in "iu":
            raise VideoArgumentError(
                f"{self.path}: indices must be a 1-D sequence of integers, got {idx.dtype} "
                f"array of shape {idx.shape}"
            )
        bad = idx[(idx < 0) | (idx >= len(self))]
        if bad.size:
            raise VideoArgumentError(
                f"{self.path}: episode frame index {int(bad[0])} is out of range; valid "
                f"indices are 0..{len(self) - 1}"
            )
        out = np.empty((idx.size, *self.shape), dtype=np.uint8)
        for k, i in enumerate(idx):
            out[k] = self._frame(int(i))
        return out

    def _frame(self, i: int) -> np.ndarray:
        p = self._files[i]
        if p is None:
            name = IMAGE_FRAME_PATTERN.format(frame_index=i)
            raise VideoError(
                f"{self.path}: episode frame {i} has no file {name}"
                f" ({self.n_found} of {len(self)} frames present; missing: "
                f"{index_runs(self.missing)}); frames are not silently skipped"
            )
        rgb = self._decode_png(p, i)
        if rgb.shape != self.shape:
            raise VideoError(
                f"{p}: episode frame {i} is {rgb.shape[1]}x{rgb.shape[0]}, the folder's first "
                f"frame {self.width}x{self.height}; all frames must have one size"
            )
        return rgb

    def __iter__(self) -> Iterator[np.ndarray]:
        """Frames 0, 1, ..., ``len - 1`` (raises at the first missing or bad file)."""
        for i in range(len(self)):
            yield self._frame(i)

    def close(self) -> None:
        """Nothing to release (each PNG is opened and closed when read)."""

    def __enter__(self) -> ImageSequenceReader:
        return self

    def __getstate__(self) -> dict[str, Any]:
        return dict(self.__dict__)
