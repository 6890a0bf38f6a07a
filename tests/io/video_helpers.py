"""Shared helpers of the video tests: tiny frames whose index can be read back, raw writers."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from openh_kin.io.video import VideoReader

H, W = 48, 64
CODECS = ["libsvtav1", "h264", "mpeg4"]
EXPECTED_CODEC_NAME = {"libsvtav1": "av1", "h264": "h264", "mpeg4": "mpeg4"}
# Per-frame mean absolute error on the smooth pattern, measured at 64x48 / 30 frames with the
# default settings: AV1 max 3.17, H.264 max 3.21, MPEG-4 max 2.76 (grey levels 0-255).
MAE_BOUND = 5.0


def smooth(i: int, h: int = H, w: int = W) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 128 + 80 * np.sin(2 * np.pi * (xx / w + i / 40))
    g = 128 + 80 * np.cos(2 * np.pi * (yy / h - i / 40))
    b = 96 + 64 * np.sin(2 * np.pi * (xx + yy) / (w + h))
    return np.clip(np.stack([r, g, b], -1), 0, 255).round().astype(np.uint8)


def id_frame(i: int, h: int = H, w: int = W) -> np.ndarray:
    """Grey blocks in a 2x4 grid; block b is white when bit b of ``i`` is set."""
    f = np.zeros((h, w, 3), np.uint8)
    bh, bw = h // 2, w // 4
    for b in range(8):
        if (i >> b) & 1:
            r, c = divmod(b, 4)
            f[r * bh : (r + 1) * bh, c * bw : (c + 1) * bw] = 255
    return f


def frame_id(f: np.ndarray) -> int:
    h, w = f.shape[:2]
    bh, bw = h // 2, w // 4
    i = 0
    for b in range(8):
        r, c = divmod(b, 4)
        block = f[r * bh + 3 : (r + 1) * bh - 3, c * bw + 3 : (c + 1) * bw - 3]
        if block.mean() > 128:
            i |= 1 << b
    return i


def write_raw(path: Path, pts_list: list[int], *, rate: int = 30, tick: Fraction | None = None):
    """Write frames with explicit pts via PyAV directly (no VideoWriter), mpeg4."""
    tb = tick or Fraction(1, rate)
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=rate)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.time_base = tb
        for k, p in enumerate(pts_list):
            fr = av.VideoFrame.from_ndarray(id_frame(k), format="rgb24")
            fr.pts, fr.time_base = p, tb
            for pkt in s.encode(fr):
                c.mux(pkt)
        for pkt in s.encode(None):
            c.mux(pkt)


class SeekSpy:
    """Stands in for a reader's container and records every seek offset."""

    def __init__(self, reader: VideoReader) -> None:
        self.container, _ = reader._ensure_open()
        self.seeks: list[int] = []

    def __getattr__(self, name: str):
        return getattr(self.container, name)

    def seek(self, offset: int, **kw):
        self.seeks.append(offset)
        return self.container.seek(offset, **kw)


def spy_on(reader: VideoReader, monkeypatch: pytest.MonkeyPatch) -> SeekSpy:
    spy = SeekSpy(reader)
    monkeypatch.setattr(reader, "_container", spy)
    return spy
