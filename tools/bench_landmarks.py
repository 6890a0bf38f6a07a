"""Benchmark instrument perception at 320x180: frames/s of each stage, in one run.

Prints, on the same synthetic episodes and in the same process:

- decode: ``VideoReader.__iter__`` over each episode's video (frames/s);
- geometry + assignment + descriptors: ``EpisodeAccumulator.add`` (principal axis, entry,
  six landmarks, tracking, 46-value mask and 41-value depth descriptors) on instances and
  depth maps already in memory (the segmenter and file reading are excluded);
- the same without depth (mask descriptor only);
- the classical segmenter alone (``ClassicalSegmenter.segment`` on decoded frames);
- ``gt`` segmenter + gt depth reading from the sidecar (the HDF5 side of a gt run).

Wall and CPU (process) seconds are both printed, and frames/s from each: on a shared machine
the CPU-time figure is the load-independent one (the process is single-threaded; BLAS and
OpenCV threads are not used by these stages). The load average is printed at the start and
the end. The cohort is generated into a temporary folder unless ``--root``
points at one (``--cohort`` names it).

Usage: python tools/bench_landmarks.py [--episodes 6] [--root DIR --cohort main] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# Measure this checkout's package, not whichever openh_kin the environment has installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from openh_kin.io.lerobot import LeafReader
from openh_kin.perception.depth import GroundTruthDepth
from openh_kin.perception.pipeline import EpisodeAccumulator, cohort_episodes
from openh_kin.perception.segmenters import (
    ClassicalSegmenter,
    EpisodeRef,
    GroundTruthSegmenter,
)
from openh_kin.perception.tracking import TrackerConfig, entry_side


def timed(fn):  # type: ignore[no-untyped-def]
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def line(name: str, frames: int, wall: float, cpu: float) -> None:
    print(
        f"{name:44s} {frames:7d} frames {wall:8.2f} s wall {cpu:8.2f} s cpu "
        f"{frames / wall:9.1f} frames/s wall {frames / max(cpu, 1e-9):9.1f} frames/s cpu"
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--root", type=Path)
    ap.add_argument("--cohort", default="main")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--max-episodes", type=int, default=6, help="episodes used from --root")
    ap.add_argument(
        "--repeat", type=int, default=3, help="repeats of the geometry stage (best kept)"
    )
    args = ap.parse_args()
    tmp = None
    root = args.root
    if root is None:
        from openh_kin.synth import make_cohort

        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name)
        make_cohort(root, args.cohort, episodes=args.episodes, seed=0)
    eps = cohort_episodes(root, args.cohort)[0][: args.max_episodes]
    print(f"{len(eps)} episodes of cohort {args.cohort!r}; load average {os.getloadavg()[0]:.2f}")

    # decode
    frames: list[list[np.ndarray]] = []

    def decode() -> int:
        n = 0
        frames.clear()
        for e in eps:
            with LeafReader(e.leaf_dir).open_video(e.episode_index, e.camera_key) as v:
                fr = list(v)
            frames.append(fr)
            n += len(fr)
        return n

    n, wall, cpu = timed(decode)
    line("decode (VideoReader.__iter__)", n, wall, cpu)

    # instances and depth from the sidecar (gt), kept in memory
    seg, dep = GroundTruthSegmenter(), GroundTruthDepth()
    inputs = []

    def read_gt() -> int:
        total = 0
        for e, fr in zip(eps, frames, strict=True):
            h, w = fr[0].shape[:2]
            ref = EpisodeRef(e.key, e.leaf, e.leaf_dir, e.episode_index, len(fr), (w, h))
            seg.begin_episode(ref)
            dep.begin_episode(ref)
            idx = list(range(len(fr)))
            inputs.append(
                (seg.segment_batch([None] * len(idx), idx), dep.depth_batch([None] * len(idx), idx))
            )
            total += len(fr)
        return total

    n, wall, cpu = timed(read_gt)
    line("gt instances + gt depth read (HDF5)", n, wall, cpu)
    cfg = TrackerConfig(sides=entry_side(args.cohort))

    def geometry(with_depth: bool) -> int:
        total = 0
        for insts, depth in inputs:
            acc = EpisodeAccumulator(len(insts), cfg)
            for t, frame_insts in enumerate(insts):
                acc.add(t, frame_insts, depth[t] if with_depth else None)
            total += len(insts)
        return total

    for with_depth in (True, False):
        best = None
        for _ in range(max(args.repeat, 1)):
            r = timed(lambda wd=with_depth: geometry(wd))
            if best is None or r[1] < best[1]:
                best = r
        assert best is not None
        name = "geometry + assignment + descriptors" + ("" if with_depth else " (no depth)")
        line(name, *best)

    cl = ClassicalSegmenter()

    def classical() -> int:
        total = 0
        for fr in frames:
            for f in fr:
                cl.segment(f)
            total += len(fr)
        return total

    n, wall, cpu = timed(classical)
    line("classical segmenter", n, wall, cpu)
    print(f"load average {os.getloadavg()[0]:.2f}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
