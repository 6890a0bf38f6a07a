"""Benchmark ``openh-kin synth``: frames per second of generation, end to end.

Measures, in one run and side by side:

1. rendering only (kinematics, renderer, landmarks, compression of the ground truth) in this
   process, per resolution;
2. ``make_cohort`` end to end (rendering, AV1 encoding and LeRobot writing through
   ``LeafWriter``, HDF5 sidecar, manifest) with 1 worker (the baseline) and with N workers,
   with the main-process seconds spent in ``LeafWriter``'s video encoding and per-episode image
   statistics (timed by wrapping, not changed);
3. with ``--paper``, the paper-scale main cohort (930 episodes, about 125k frames) against the
   10-minute target.

Usage::

    python tools/bench_synth.py                       # 60 episodes, 320x180
    python tools/bench_synth.py --paper --workers 2   # the target run (about 10 minutes)
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _render_only(resolution: tuple[int, int], n_episodes: int) -> tuple[int, float]:
    from openh_kin.synth.camera import PinholeCamera
    from openh_kin.synth.generate import SynthConfig, _LeafContext, plan_leaf, synthesize_episode
    from openh_kin.synth.presets import cohort_preset

    path, key, lp = cohort_preset("main").leaves[0]
    cam = PinholeCamera.from_fov(*resolution, lp.hfov_deg)
    ctx = _LeafContext("main", path, key, lp, cam, lp.fps, 0, 16)
    plans = plan_leaf(SynthConfig(cohort="main", episodes=3), path, lp, n_episodes, lp.fps)
    t0 = time.perf_counter()
    frames = sum(synthesize_episode(ctx, p).frames.shape[0] for p in plans)
    return frames, time.perf_counter() - t0


class _Timer:
    """Accumulate wall time spent in wrapped callables (behaviour unchanged)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def wrap(self, owner: Any, name: str, label: str) -> Callable[[], None]:
        orig = getattr(owner, name)

        @functools.wraps(orig)
        def timed(*args: Any, **kwargs: Any) -> Any:
            t = time.perf_counter()
            try:
                return orig(*args, **kwargs)
            finally:
                self.seconds[label] = self.seconds.get(label, 0.0) + time.perf_counter() - t

        setattr(owner, name, timed)
        return lambda: setattr(owner, name, orig)


def _end_to_end(
    out: Path, *, episodes: int | None, scale: str | None, workers: int, resolution: tuple[int, int]
) -> tuple[dict[str, Any], float, dict[str, float]]:
    from openh_kin.io import _leaf_writer
    from openh_kin.synth import make_cohort

    timer = _Timer()
    undo = [
        timer.wrap(_leaf_writer._ImageStats, "stats", "leafwriter_image_stats"),
        timer.wrap(_leaf_writer.LeafWriter, "_write_video", "leafwriter_video_total"),
    ]
    try:
        t0 = time.perf_counter()
        m = make_cohort(
            out, "main", episodes=episodes, scale=scale, seed=0, resolution=resolution,
            workers=workers, force=True,
        )  # fmt: skip
        dt = time.perf_counter() - t0
    finally:
        for u in undo:
            u()
    return m.data["totals"], dt, timer.seconds


def _size_mb(path: Path, pattern: str) -> float:
    return sum(p.stat().st_size for p in path.rglob(pattern)) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=60, help="episodes of the end-to-end runs")
    ap.add_argument("--workers", type=int, default=2, help="workers of the parallel run")
    ap.add_argument("--paper", action="store_true", help="also run the paper-scale main cohort")
    ap.add_argument("--out", default=None, help="scratch folder (default: a temporary one)")
    args = ap.parse_args()
    scratch = Path(args.out or tempfile.mkdtemp(prefix="bench_synth_"))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs")
    print("\n1. rendering only (one process; kinematics + render + landmarks + GT compression)")
    print(f"{'resolution':>12} {'frames':>8} {'seconds':>8} {'fps':>8}")
    for res, n in (((320, 180), 12), ((960, 540), 3)):
        frames, dt = _render_only(res, n)
        print(f"{res[0]:>7}x{res[1]:<4} {frames:>8} {dt:>8.2f} {frames / dt:>8.1f}")

    print(f"\n2. make_cohort main, {args.episodes} episodes, 320x180, AV1 (libsvtav1), v2.1")
    header = (
        f"{'workers':>8} {'frames':>7} {'seconds':>8} {'fps':>7} {'vs 1 worker':>12} "
        f"{'encode s':>9} {'img stats s':>11}"
    )
    print(header)
    base = None
    for w in sorted({1, args.workers}):
        totals, dt, sec = _end_to_end(
            scratch / f"w{w}", episodes=args.episodes, scale=None, workers=w, resolution=(320, 180)
        )
        fps = totals["frames"] / dt
        base = base or fps
        print(
            f"{w:>8} {totals['frames']:>7} {dt:>8.1f} {fps:>7.1f} {fps / base:>11.2f}x "
            f"{sec.get('leafwriter_video_total', 0):>9.1f} "
            f"{sec.get('leafwriter_image_stats', 0):>11.1f}"
        )
    w_dir = scratch / f"w{args.workers}"
    print(
        f"   output sizes: videos {_size_mb(w_dir, '*.mp4'):.1f} MB, parquet "
        f"{_size_mb(w_dir, '*.parquet'):.1f} MB, ground truth {_size_mb(w_dir, '*.h5'):.1f} MB"
    )
    if args.paper:
        print(f"\n3. paper-scale main cohort (930 episodes), 320x180, {args.workers} workers")
        totals, dt, sec = _end_to_end(
            scratch / "paper", episodes=None, scale="paper", workers=args.workers,
            resolution=(320, 180),
        )  # fmt: skip
        fps = totals["frames"] / dt
        print(
            f"   {totals['episodes']} episodes, {totals['frames']} frames in {dt:.0f} s "
            f"({dt / 60:.1f} min): {fps:.1f} fps; target 10 min -> "
            f"{'met' if dt <= 600 else 'missed'} ({600 / dt:.2f}x of the target rate)"
        )
        print(
            f"   main process: LeafWriter video encoding {sec.get('leafwriter_video_total', 0):.0f} s,"
            f" LeafWriter image statistics {sec.get('leafwriter_image_stats', 0):.0f} s"
        )
        p = scratch / "paper"
        print(
            f"   output sizes: videos {_size_mb(p, '*.mp4'):.0f} MB, parquet "
            f"{_size_mb(p, '*.parquet'):.0f} MB, ground truth {_size_mb(p, '*.h5'):.0f} MB"
        )
    if args.out is None:
        shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
