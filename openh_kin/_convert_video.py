"""Stream-copy helpers of :mod:`openh_kin.convert`: cut a window out of a video, place a file.

:func:`cut_video` copies the packets of ``n_frames`` frames (no re-encoding) into a file of
its own, the layout of a v2.1 episode video; :func:`place_file` hard-links or copies a whole
video where the writer expects it. Import :func:`cut_video` from :mod:`openh_kin.convert`.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from fractions import Fraction
from pathlib import Path

from openh_kin.errors import VideoError

__all__ = ["cut_video", "place_file"]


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


def place_file(src: Path, dst: Path, *, link: bool) -> None:
    """Hard-link ``src`` to ``dst`` (with ``link``, where the file system allows), else copy it."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if link:
        with contextlib.suppress(OSError):
            os.link(src, dst)
            return
    shutil.copyfile(src, dst)
