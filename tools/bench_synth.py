"""Benchmark ``openh-kin synth``: frames per second of generation, end to end.

Measures, in one run and side by side:

1. rendering only (kinematics, renderer, landmarks, compression of the ground truth) in this
   process, per resolution; and the camera statistics of one episode: ``ImageStats``
   (lerobot's frame sampling, 256-bin histograms) against plain numpy on the same sampled
   pixels (float64 copies, ``np.quantile``: how the statistics were computed before), which
   also checks that both give the same numbers;
2. ``make_cohort`` end to end (rendering and AV1 encoding in the workers, LeRobot writing
   through ``LeafWriter``, HDF5 sidecar, manifest) with 1 worker (the baseline) and with N
   workers;
3. with ``--paper``, the paper-scale main cohort (930 episodes, about 125k frames) against the
   10-minute target.

For every end-to-end run it prints wall seconds and, because the machine may be shared, the
load-independent CPU seconds: the main process and the workers in total (``getrusage``) and
per stage (``time.process_time`` around the wrapped calls, behaviour unchanged; in workers the
wrappers are inherited through ``fork``), the load average sampled during the run, and the
CPU-bound wall time ``total CPU s / cores`` the run would take on an idle machine with perfect
overlap.

Usage::

    python tools/bench_synth.py                       # 60 episodes, 320x180
    python tools/bench_synth.py --paper --workers 2   # the target run (about 10 minutes)
    python tools/bench_synth.py --skip-small --paper  # only part 3
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import resource
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# Measure this checkout's package, not whichever openh_kin the environment has installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STAGES = (
    ("worker", "render", "synthesize_episode (kinematics, render, landmarks, GT compression)"),
    ("worker", "encode", "VideoSpec.encode (AV1 encoding + image statistics)"),
    ("main", "add_episode", "LeafWriter.add_episode (parquet, stats, video checks and moves)"),
    ("main", "image_stats", "  of which ImageStats.stats (image statistics from histograms)"),
    ("main", "check_video", "  of which the pre-encoded video checks"),
    ("main", "join_v3", "LeafWriter v3.0 stream-copy join of the episode videos"),
    ("main", "ground_truth", "GroundTruthWriter.add_episode (HDF5 sidecar)"),
)


def _render_only(resolution: tuple[int, int], n_episodes: int) -> tuple[int, float]:
    from openh_kin.synth.camera import PinholeCamera
    from openh_kin.synth.generate import SynthConfig, _LeafContext, plan_leaf, synthesize_episode
    from openh_kin.synth.presets import cohort_preset

    path, key, lp = cohort_preset("main").leaves[0]
    cam = PinholeCamera.from_fov(*resolution, lp.hfov_deg)
    ctx = _LeafContext("main", path, key, lp, cam, lp.fps, 0, 16)
    plans = plan_leaf(SynthConfig(cohort="main", episodes=3), path, lp, n_episodes, lp.fps)
    t0 = time.perf_counter()
    frames = 0
    for p in plans:
        res = synthesize_episode(ctx, p)
        assert res.frames is not None
        frames += res.frames.shape[0]
    return frames, time.perf_counter() - t0


def _image_stats_bench(hw: tuple[int, int], n_frames: int, repeat: int = 5) -> tuple[float, float]:
    """Seconds per episode: ImageStats vs a numpy reference on the same sampled pixels."""
    import numpy as np

    from openh_kin.io.leaf_stats import (
        QUANTILE_KEYS,
        QUANTILES,
        ImageStats,
        image_downsample_step,
        image_sample_indices,
    )

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(n_frames, *hw, 3), dtype=np.uint8)

    def ours() -> dict[str, Any]:
        img = ImageStats(n_frames)
        for f in frames:
            img.add(f)
        return img.stats(quantiles=True)

    def reference() -> dict[str, Any]:
        s = image_downsample_step(*hw)
        wanted = set(image_sample_indices(n_frames).tolist())
        px = np.concatenate(
            [
                f[::s, ::s].reshape(-1, 3).astype(np.float64) / 255.0
                for i, f in enumerate(frames)
                if i in wanted
            ]
        )
        out = {"min": px.min(0), "max": px.max(0), "mean": px.mean(0), "std": px.std(0)}
        out.update(zip(QUANTILE_KEYS, np.quantile(px, QUANTILES, axis=0), strict=True))
        return out

    times = []
    for fn in (ours, reference):
        best = float("inf")
        for _ in range(repeat):
            t = time.perf_counter()
            res = fn()
            best = min(best, time.perf_counter() - t)
        times.append(best)
        if fn is ours:
            a = res
        else:
            for k, v in res.items():
                np.testing.assert_allclose(np.asarray(a[k])[:, 0, 0], v, rtol=1e-9, atol=1e-12)
    return times[0], times[1]


class _Timer:
    """Wall and CPU seconds of wrapped callables, in this process and in forked workers.

    Each call appends ``label wall cpu pid`` to a log file (workers inherit the wrappers and
    the file name through fork), read back by :meth:`totals`.
    """

    def __init__(self, log: Path) -> None:
        self.log = log
        self.undo: list[Callable[[], None]] = []

    def wrap(self, owner: Any, name: str, label: str) -> None:
        orig = getattr(owner, name)
        log = str(self.log)

        @functools.wraps(orig)
        def timed(*args: Any, **kwargs: Any) -> Any:
            w, c = time.perf_counter(), time.process_time()
            try:
                return orig(*args, **kwargs)
            finally:
                line = f"{label} {time.perf_counter() - w:.6f} {time.process_time() - c:.6f} {os.getpid()}\n"
                with open(log, "a") as fh:
                    fh.write(line)

        setattr(owner, name, timed)
        self.undo.append(lambda: setattr(owner, name, orig))

    def restore(self) -> None:
        for u in reversed(self.undo):
            u()
        self.undo.clear()

    def totals(self) -> dict[str, tuple[float, float]]:
        out: dict[str, tuple[float, float]] = {}
        if not self.log.exists():
            return out
        for line in self.log.read_text().splitlines():
            label, wall, cpu, _pid = line.split()
            w, c = out.get(label, (0.0, 0.0))
            out[label] = (w + float(wall), c + float(cpu))
        return out


class _LoadSampler(threading.Thread):
    """Sample the 1-minute load average every ``period`` seconds."""

    def __init__(self, period: float = 5.0) -> None:
        super().__init__(daemon=True)
        self.period = period
        self.samples: list[float] = [os.getloadavg()[0]]
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.wait(self.period):
            self.samples.append(os.getloadavg()[0])

    def stop(self) -> list[float]:
        self._stop_event.set()
        self.join()
        self.samples.append(os.getloadavg()[0])
        return self.samples


def _end_to_end(
    out: Path,
    *,
    episodes: int | None,
    scale: str | None,
    workers: int,
    resolution: tuple[int, int],
    version: str = "v2.1",
) -> dict[str, Any]:
    from openh_kin.io import leaf_writer as _leaf_writer
    from openh_kin.synth import generate, ground_truth, make_cohort

    out.mkdir(parents=True, exist_ok=True)
    log = out.parent / f".{out.name}.timing.log"
    log.unlink(missing_ok=True)
    timer = _Timer(log)
    timer.wrap(generate, "synthesize_episode", "render")
    timer.wrap(_leaf_writer.VideoSpec, "encode", "encode")
    timer.wrap(_leaf_writer.LeafWriter, "add_episode", "add_episode")
    timer.wrap(_leaf_writer.ImageStats, "stats", "image_stats")
    timer.wrap(_leaf_writer.LeafWriter, "_check_encoded", "check_video")
    timer.wrap(_leaf_writer.LeafWriter, "_join_v3_videos", "join_v3")
    timer.wrap(ground_truth.GroundTruthWriter, "add_episode", "ground_truth")
    load = _LoadSampler()
    self0 = resource.getrusage(resource.RUSAGE_SELF)
    kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    load.start()
    try:
        t0 = time.perf_counter()
        m = make_cohort(
            out, "main", episodes=episodes, scale=scale, seed=0, resolution=resolution,
            workers=workers, version=version, force=True,
        )  # fmt: skip
        dt = time.perf_counter() - t0
    finally:
        samples = load.stop()
        timer.restore()
    self1 = resource.getrusage(resource.RUSAGE_SELF)
    kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    main_cpu = (self1.ru_utime - self0.ru_utime) + (self1.ru_stime - self0.ru_stime)
    worker_cpu = (kids1.ru_utime - kids0.ru_utime) + (kids1.ru_stime - kids0.ru_stime)
    stages = timer.totals()
    log.unlink(missing_ok=True)
    return {
        "totals": m.data["totals"],
        "wall": dt,
        "main_cpu": main_cpu,
        "worker_cpu": worker_cpu,
        "stages": stages,
        "load": samples,
    }


def _report(r: dict[str, Any], workers: int, indent: str = "   ") -> None:
    cores = os.cpu_count() or 1
    total_cpu = r["main_cpu"] + r["worker_cpu"]
    frames = r["totals"]["frames"]
    load = r["load"]
    print(
        f"{indent}CPU seconds: main process {r['main_cpu']:.1f}, workers {r['worker_cpu']:.1f}, "
        f"total {total_cpu:.1f} ({1e3 * total_cpu / frames:.2f} ms per frame); "
        f"CPU-bound wall on {cores} idle cores: {total_cpu / cores:.0f} s"
    )
    print(
        f"{indent}load average (1 min) during the run: mean {sum(load) / len(load):.2f}, "
        f"max {max(load):.2f}, {len(load)} samples"
    )
    where = "workers" if workers > 1 else "main process"
    print(f"{indent}{'stage':<72} {'where':>12} {'wall s':>8} {'CPU s':>8}")
    for proc, label, text in STAGES:
        if label not in r["stages"]:
            continue
        w, c = r["stages"][label]
        print(f"{indent}{text:<72} {where if proc == 'worker' else 'main':>12} {w:>8.1f} {c:>8.1f}")


def _size_mb(path: Path, pattern: str) -> float:
    return sum(p.stat().st_size for p in path.rglob(pattern)) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=60, help="episodes of the end-to-end runs")
    ap.add_argument("--workers", type=int, default=2, help="workers of the parallel run")
    ap.add_argument("--paper", action="store_true", help="also run the paper-scale main cohort")
    ap.add_argument("--skip-small", action="store_true", help="skip parts 1 and 2")
    ap.add_argument("--version", default="v2.1", choices=("v2.1", "v3.0"), help="leaf format")
    ap.add_argument("--out", default=None, help="scratch folder (default: a temporary one)")
    args = ap.parse_args()
    scratch = Path(args.out or tempfile.mkdtemp(prefix="bench_synth_"))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs")
    print(f"load average at start (1, 5, 15 min): {os.getloadavg()}")
    if not args.skip_small:
        print("\n1. rendering only (one process; kinematics + render + landmarks + GT compression)")
        print(f"{'resolution':>12} {'frames':>8} {'seconds':>8} {'fps':>8}")
        for res, n in (((320, 180), 12), ((960, 540), 3)):
            frames, dt = _render_only(res, n)
            print(f"{res[0]:>7}x{res[1]:<4} {frames:>8} {dt:>8.2f} {frames / dt:>8.1f}")
        print("\n   camera statistics of one episode (v3.0: with quantiles), best of 5")
        print(
            f"   {'frames':>7} {'size':>9} {'ImageStats ms':>14} {'numpy ref. ms':>14} "
            f"{'speed-up':>9} {'ms/frame':>9}"
        )
        for hw, n in (((180, 320), 134), ((180, 320), 1000), ((540, 960), 134)):
            t_new, t_ref = _image_stats_bench(hw, n)
            print(
                f"   {n:>7} {hw[1]:>4}x{hw[0]:<4} {1e3 * t_new:>14.2f} {1e3 * t_ref:>14.2f} "
                f"{t_ref / t_new:>8.1f}x {1e3 * t_new / n:>9.3f}"
            )

        print(
            f"\n2. make_cohort main, {args.episodes} episodes, 320x180, AV1 (libsvtav1), "
            f"{args.version}"
        )
        print(f"{'workers':>8} {'frames':>7} {'seconds':>8} {'fps':>7} {'vs 1 worker':>12}")
        base = None
        runs = {}
        for w in sorted({1, args.workers}):
            r = _end_to_end(
                scratch / f"w{w}", episodes=args.episodes, scale=None, workers=w,
                resolution=(320, 180), version=args.version,
            )  # fmt: skip
            runs[w] = r
            fps = r["totals"]["frames"] / r["wall"]
            base = base or fps
            print(
                f"{w:>8} {r['totals']['frames']:>7} {r['wall']:>8.1f} {fps:>7.1f} "
                f"{fps / base:>11.2f}x"
            )
        for w, r in runs.items():
            print(f"   -- {w} worker{'s' if w > 1 else ''}:")
            _report(r, w, indent="      ")
        w_dir = scratch / f"w{args.workers}"
        print(
            f"   output sizes: videos {_size_mb(w_dir, '*.mp4'):.1f} MB, parquet "
            f"{_size_mb(w_dir, '*.parquet'):.1f} MB, ground truth {_size_mb(w_dir, '*.h5'):.1f} MB"
        )
    if args.paper:
        print(
            f"\n3. paper-scale main cohort (930 episodes), 320x180, AV1, {args.version}, "
            f"{args.workers} workers"
        )
        r = _end_to_end(
            scratch / "paper", episodes=None, scale="paper", workers=args.workers,
            resolution=(320, 180), version=args.version,
        )  # fmt: skip
        dt = r["wall"]
        fps = r["totals"]["frames"] / dt
        print(
            f"   {r['totals']['episodes']} episodes, {r['totals']['frames']} frames in {dt:.0f} s "
            f"({dt / 60:.1f} min): {fps:.1f} fps; target 10 min -> "
            f"{'met' if dt <= 600 else 'missed'} ({600 / dt:.2f}x of the target rate)"
        )
        _report(r, args.workers)
        p = scratch / "paper"
        print(
            f"   output sizes: videos {_size_mb(p, '*.mp4'):.0f} MB, parquet "
            f"{_size_mb(p, '*.parquet'):.0f} MB, ground truth {_size_mb(p, '*.h5'):.0f} MB"
        )
    if args.out is None:
        shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
