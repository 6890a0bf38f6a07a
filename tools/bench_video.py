"""Benchmark openh_kin.io.video at 320x180: encode and decode frames/s per codec.

Each line prints openh-kin's figure next to a plain-PyAV baseline doing the same work, and
their ratio:

- encode: VideoWriter vs a bare PyAV loop with the same encoder options (wrapper overhead);
  also the gop=30 and threads=1 variants.
- sequential decode: VideoReader.__iter__ vs ``container.decode`` + ``to_ndarray``.
- random batches: VideoReader.read(batch of 16 random indices) vs one seek per requested
  frame (what a per-query decoder does), frames/s.
- windows of 16 consecutive frames at random starts: one read() vs one seek per frame.
- random single frames: VideoReader.read([i]) for random i, frames/s.
- memory: resident set size before and after iterating the video 5 times.

Usage: python tools/bench_video.py [--frames 600] [--width 320] [--height 180]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

# Measure this checkout's package, not whichever openh_kin the environment has installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from openh_kin.io.video import VideoReader, VideoWriter, resolve_encoder

CODECS = ("libsvtav1", "h264", "mpeg4")


def make_frames(n: int, h: int, w: int) -> list[np.ndarray]:
    """Endoscope-like test video: smooth shading, a fixed texture, two moving shapes."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    tex = np.random.default_rng(0).normal(0, 6, (h, w, 3)).astype(np.float32)
    frames = []
    for i in range(n):
        cx, cy = w / 2 + w / 4 * np.sin(i / 20), h / 2 + h / 4 * np.cos(i / 15)
        d = np.hypot(xx - cx, yy - cy)
        f = np.stack([120 + 60 * np.exp(-d / 60), 60 + 40 * xx / w, 50 + 30 * yy / h], -1) + tex
        f[(np.abs(xx - (w / 3 + i % (w // 3))) < 6) & (yy > h / 4)] = 200
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
    return frames


def rss_mib() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def bare_encode(path: Path, frames: list[np.ndarray], writer: VideoWriter) -> None:
    """Plain PyAV with the options VideoWriter chose (for the overhead ratio)."""
    h, w = frames[0].shape[:2]
    with av.open(str(path), "w") as c:
        s = c.add_stream(writer.encoder, rate=30, options=writer._options())
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.codec_context.gop_size = writer.gop  # the options carry crf / the mpeg4 quantiser
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts, vf.time_base = i, Fraction(1, 30)
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)


def timed_encode(path: Path, frames: list[np.ndarray], **kw: object) -> tuple[float, VideoWriter]:
    h, w = frames[0].shape[:2]
    t = time.perf_counter()
    writer = VideoWriter(path, fps=30, width=w, height=h, force=True, **kw)  # type: ignore[arg-type]
    for f in frames:
        writer.write(f)
    writer.close()
    return len(frames) / (time.perf_counter() - t), writer


def ours_vs_seek(r: VideoReader, queries: list[np.ndarray]) -> tuple[float, float]:
    """Frames/s reading each query as one batch, then with one seek per frame (same frames)."""
    total = sum(len(q) for q in queries)
    t = time.perf_counter()
    for q in queries:
        r.read(q)
    ours = total / (time.perf_counter() - t)
    t = time.perf_counter()
    for q in queries:
        for i in q:
            r.read([int(i)])
            r._cursor = None  # force the per-frame seek of a per-query decoder
    return ours, total / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    args = ap.parse_args()
    n, h, w = args.frames, args.height, args.width
    frames = make_frames(n, h, w)
    rng = np.random.default_rng(0)
    print(f"av {av.__version__}, {os.cpu_count()} CPUs, {n} frames of {w}x{h}")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for codec in CODECS:
            enc = resolve_encoder(codec)
            path = d / f"{codec}.mp4"
            fps_ours, writer = timed_encode(path, frames, codec=codec)
            t = time.perf_counter()
            bare_encode(d / "bare.mp4", frames, writer)
            fps_bare = n / (time.perf_counter() - t)
            size_kib = path.stat().st_size / n / 1024
            print(
                f"\n[{codec} -> {enc}] crf={writer.crf} preset={writer.preset} gop={writer.gop}"
                f"  {size_kib:.2f} KiB/frame"
            )
            print(
                f"  encode            ours {fps_ours:8.0f} fr/s  bare PyAV {fps_bare:8.0f} fr/s"
                f"  ratio {fps_ours / fps_bare:5.2f}"
            )
            f30, _ = timed_encode(d / "g30.mp4", frames, codec=codec, gop=30)
            f1, _ = timed_encode(d / "t1.mp4", frames, codec=codec, threads=1)
            print(
                f"  encode gop=30     ours {f30:8.0f} fr/s  (x{f30 / fps_ours:.2f} vs gop=2);"
                f"  threads=1 {f1:8.0f} fr/s (x{f1 / fps_ours:.2f})"
            )

            # sequential decode
            r = VideoReader(path, fps=30)
            t = time.perf_counter()
            k = sum(1 for _ in r)
            seq = k / (time.perf_counter() - t)
            t = time.perf_counter()
            with av.open(str(path)) as c:
                s = c.streams.video[0]
                s.codec_context.thread_type = "AUTO"
                k2 = sum(1 for fr in c.decode(s) if fr.to_ndarray(format="rgb24") is not None)
            base = k2 / (time.perf_counter() - t)
            print(
                f"  decode sequential ours {seq:8.0f} fr/s  bare PyAV {base:8.0f} fr/s"
                f"  ratio {seq / base:5.2f}"
            )

            # random batches of 16 vs one seek per frame
            batches = [rng.integers(0, n, 16) for _ in range(20)]
            ours_b, per_frame = ours_vs_seek(r, batches)
            print(
                f"  random batch 16   ours {ours_b:8.0f} fr/s  seek/frame {per_frame:8.0f} fr/s"
                f"  ratio {ours_b / per_frame:5.2f}"
            )
            starts = rng.integers(0, n - 16, 20)
            ours_w, per_frame_w = ours_vs_seek(r, [np.arange(a, a + 16) for a in starts])
            print(
                f"  window of 16      ours {ours_w:8.0f} fr/s  seek/frame {per_frame_w:8.0f} fr/s"
                f"  ratio {ours_w / per_frame_w:5.2f}"
            )
            t = time.perf_counter()
            r1 = VideoReader(path, fps=30, threads=1)
            for i in rng.integers(0, n, 100):
                r1.read([int(i)])
            single1 = 100 / (time.perf_counter() - t)
            print(f"  random single, 1 decoder thread:  {single1:8.0f} fr/s")

            m0 = rss_mib()
            for _ in range(5):
                for _f in r:
                    pass
            print(
                f"  memory: RSS {m0:.0f} MiB -> {rss_mib():.0f} MiB after 5 passes ({5 * n} frames)"
            )
            r.close()


if __name__ == "__main__":
    main()
