"""Benchmark and accuracy figures of ``openh-sync`` on synthetic cohorts (docs/benchmarks.md, "Sync").

    python tools/bench_sync.py speed --root bench-data [--make] [--jobs 2] [--naive 20]
    python tools/bench_sync.py accuracy --root synth-main --cohort main [--make 80] [--noise-px 2]
    python tools/bench_sync.py review --root synth-main --cohort main

``speed`` times ``estimate_cohort`` on the paper-scale main cohort (930 clips, about 134 frames;
``--make`` generates it at 64x36, since sync reads only states and landmarks) and, in the same
run, the naive baseline (a fresh ridge fit for every candidate, fold, inner fold, penalty and
target, no shared Gram matrices) on the first ``--naive`` clips, checking that both give the same
offsets, and prints the ratio. ``accuracy`` compares estimates with the manifest's true offsets
(ground-truth landmarks plus noise and missed detections). ``review`` reports precision and recall
of the retained frames against the generator's out-of-view and idle marks. Every mode prints wall
and CPU seconds and the load average, because the machine may be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # measure this checkout

import numpy as np

from openh_kin.sync import (
    SyncParams,
    estimate_cohort,
    estimate_offset,
    load_offsets,
    load_retained,
    review_cohort,
)
from openh_kin.sync.synthetic import write_ground_truth_store


def cpu_s() -> float:
    a = resource.getrusage(resource.RUSAGE_SELF)
    b = resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def store_for(root: Path, cohort: str, noise: float, missing: float, seed: int) -> Path:
    path = root / f"landmarks_{cohort}_noise{noise:g}_miss{missing:g}_seed{seed}.h5"
    if not path.exists():
        write_ground_truth_store(
            root,
            cohort,
            path,
            noise_px=noise,
            missing=missing,
            seed=seed,
            noise_resolution=(320, 180),
        )
    return path


def make(root: Path, cohort: str, episodes: int | None, **kw: object) -> None:
    from openh_kin.synth import make_cohort, manifest_path

    if manifest_path(root, cohort).exists():
        return
    t = time.perf_counter()
    make_cohort(
        root,
        cohort,
        episodes=episodes,
        scale=None if episodes else "paper",
        resolution=(64, 36),
        codec="libx264",
        workers=2,
        **kw,  # type: ignore[arg-type]
    )
    print(f"generated {cohort} under {root} in {time.perf_counter() - t:.0f} s", flush=True)


def cmd_speed(a: argparse.Namespace) -> None:
    root = Path(a.root)
    if a.make:
        make(root, "main", None, seed=a.seed)
    store = store_for(root, "main", a.noise_px, a.missing, 1)
    out = root / "bench_offsets.json"
    w0, c0, l0 = time.perf_counter(), cpu_s(), os.getloadavg()[0]
    estimate_cohort(root, "main", store, out, jobs=a.jobs, force=True, progress=False)
    wall, cpu = time.perf_counter() - w0, cpu_s() - c0
    recs = load_offsets(out)
    frames = sum(r.frames_used for r in recs.values())
    print(
        f"shared Gram: {len(recs)} clips in {wall:.1f} s wall, {cpu:.1f} s CPU, jobs={a.jobs}, "
        f"load {l0:.1f} -> {os.getloadavg()[0]:.1f}; {wall / len(recs) * 1000:.1f} ms/clip wall, "
        f"{cpu / len(recs) * 1000:.1f} ms/clip CPU ({frames} scored frames)"
    )
    if a.naive:
        from openh_kin.io.lerobot import LeafReader
        from openh_kin.io.stores import LandmarkStore
        from openh_kin.manifests import parse_episode_key

        keys = sorted(recs)[: a.naive]
        fast_t = naive_t = 0.0
        same = 0
        with LandmarkStore(store) as st:
            for key in keys:
                leaf, idx = parse_episode_key(key)
                ep = LeafReader(root / leaf, root=root).read_episode(idx)
                lm = st.episode(key)
                t = time.process_time()
                f = estimate_offset(ep, lm, SyncParams()).record
                fast_t += time.process_time() - t
                t = time.process_time()
                n = estimate_offset(ep, lm, SyncParams(reference=True)).record
                naive_t += time.process_time() - t
                same += (f.status, f.offset_frames) == (n.status, n.offset_frames) and np.allclose(
                    f.curve_cv_error, n.curve_cv_error, rtol=1e-8
                )
        print(
            f"naive baseline on {len(keys)} clips: {naive_t / len(keys) * 1000:.0f} ms/clip CPU "
            f"vs shared Gram {fast_t / len(keys) * 1000:.1f} ms/clip CPU: ratio "
            f"{naive_t / max(fast_t, 1e-9):.0f}x; identical curves and decisions on {same}/{len(keys)}; "
            f"the naive run would take about {naive_t / len(keys) * len(recs) / a.jobs / 60:.0f} min "
            f"for all {len(recs)} clips with {a.jobs} jobs"
        )


def cmd_accuracy(a: argparse.Namespace) -> None:
    from openh_kin.synth import load_manifest, manifest_path

    root = Path(a.root)
    if a.make:
        kw = {"seed": a.seed, "fractional_offsets": a.fractional}
        if a.episode_frames:
            kw["episode_frames"] = tuple(a.episode_frames)
        make(root, a.cohort, a.make, **kw)
    man = load_manifest(manifest_path(root, a.cohort))
    truth, sub = man.offsets(), man.subframe_offsets()
    store = (
        Path(a.store) if a.store else store_for(root, a.cohort, a.noise_px, a.missing, a.store_seed)
    )
    out = Path(a.out) if a.out else root / f"offsets_{store.stem}.json"
    w0, c0 = time.perf_counter(), cpu_s()
    estimate_cohort(
        root,
        a.cohort,
        store,
        out,
        jobs=a.jobs,
        force=True,
        all_cohorts=True,
        progress=False,
        **json.loads(a.params),
    )
    wall, cpu = time.perf_counter() - w0, cpu_s() - c0
    recs = load_offsets(out)
    n = len(recs)
    est = {k: r for k, r in recs.items() if r.status == "estimated"}
    within = sum(
        abs((r.offset_frames if r.status == "estimated" else 0) - truth[k]) <= 1
        for k, r in recs.items()
    )
    off3 = sum(abs(r.offset_frames - truth[k]) > 3 for k, r in est.items())
    mae_sub = np.mean([abs(r.offset_subframe - sub[k]) for k, r in est.items()]) if est else np.nan
    mae_int = np.mean([abs(r.offset_frames - sub[k]) for k, r in est.items()]) if est else np.nan
    from collections import Counter

    reasons = Counter(r.reason for r in recs.values())
    what = (
        f"store {store.name}"
        if a.store
        else f"noise {a.noise_px:g} px at 320x180, {a.missing:.0%} missed detections"
    )
    print(
        f"{a.cohort} ({n} clips, {what}): within 1 frame {within}/{n} = {within / n:.1%}; estimated {len(est)}; "
        f"estimated off by > 3 frames: {off3}; MAE of estimated vs true (sub-frame) offset "
        f"{mae_sub:.3f} frames (integer estimate {mae_int:.3f}); reasons {dict(reasons)}; "
        f"{wall:.1f} s wall, {cpu:.1f} s CPU"
    )


def cmd_review(a: argparse.Namespace) -> None:
    from openh_kin.synth import GroundTruth, load_manifest, manifest_path

    root = Path(a.root)
    man = load_manifest(manifest_path(root, a.cohort))
    store = store_for(root, a.cohort, a.noise_px, a.missing, a.store_seed)
    offs = root / f"offsets_{store.stem}.json"
    if not offs.exists():
        estimate_cohort(root, a.cohort, store, offs, jobs=a.jobs, all_cohorts=True, progress=False)
    out = root / f"retained_{store.stem}.json"
    th = {
        k: v
        for k, v in (
            ("window_s", a.window_s),
            ("motion_window_s", a.motion_window_s),
            ("min_motion_significance", a.min_motion_significance),
            ("noise_floor", a.noise_floor),
            ("min_interval_s", a.min_interval_s),
            ("predicted_motion_s", a.predicted_motion_s),
            ("min_predicted_motion", a.min_predicted_motion),
        )
        if v is not None
    }
    review_cohort(root, a.cohort, store, offs, out, force=True, progress=False, jobs=a.jobs, **th)
    ret = load_retained(out)
    tp = fp = fn = 0
    tp2 = fp2 = fn2 = 0
    for lf in man.leaves:
        with GroundTruth(root / lf["ground_truth"]) as gt:
            for e in lf["episodes"]:
                g = gt.episode(e["episode_index"])
                t = g.n_frames
                # the generator's marks: an instrument out of view (fewer than half of its
                # landmarks in view) or idle (motion class 0) in what the frame shows
                inview = g.in_view.sum(axis=2) >= 3
                moving = g.video_motion_class != 0
                want = np.all(inview & moving, axis=1)
                kept = np.zeros(t, dtype=bool)
                for s0, s1 in ret.get(e["key"], ()):
                    kept[s0:s1] = True
                tp += int(np.sum(kept & want))
                fp += int(np.sum(kept & ~want))
                fn += int(np.sum(~kept & want))
                # frames whose shown state was recorded (no partner: beyond the ends, in a gap)
                rec = np.isin(g.video_frame_index, g.video_frame_index - g.offset_frames)
                tp2 += int(np.sum(kept & want & rec))
                fp2 += int(np.sum(kept & ~(want & rec)))
                fn2 += int(np.sum(~kept & want & rec))
    prec, rec = tp / max(tp + fp, 1), tp / max(tp + fn, 1)
    print(f"thresholds {th or 'defaults'}")
    print(
        f"review of {a.cohort}: retained {tp + fp} frames; precision {prec:.3f}, recall {rec:.3f} "
        f"against frames with both instruments in view and not idle ({tp + fn} frames); over "
        f"the frames whose shown state was recorded ({tp2 + fn2}): precision "
        f"{tp2 / max(tp2 + fp2, 1):.3f}, recall {tp2 / max(tp2 + fn2, 1):.3f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(required=True)
    for name, fn in (("speed", cmd_speed), ("accuracy", cmd_accuracy), ("review", cmd_review)):
        p = sub.add_parser(name)
        p.set_defaults(func=fn)
        p.add_argument("--root", required=True)
        p.add_argument("--jobs", type=int, default=2)
        p.add_argument("--noise-px", type=float, default=2.0)
        p.add_argument("--missing", type=float, default=0.1)
        p.add_argument("--seed", type=int, default=11)
        p.add_argument("--store-seed", type=int, default=1)
        p.add_argument("--cohort", default="main")
    sub.choices["speed"].add_argument("--make", action="store_true")
    sub.choices["speed"].add_argument("--naive", type=int, default=20)
    for opt in (
        "--window-s",
        "--motion-window-s",
        "--min-motion-significance",
        "--noise-floor",
        "--min-interval-s",
        "--predicted-motion-s",
        "--min-predicted-motion",
    ):
        sub.choices["review"].add_argument(opt, type=float)
    sub.choices["accuracy"].add_argument("--make", type=int, default=0, metavar="EPISODES")
    sub.choices["accuracy"].add_argument("--fractional", action="store_true")
    sub.choices["accuracy"].add_argument(
        "--store", help="an existing landmark store (e.g. of the classical segmenter)"
    )
    sub.choices["accuracy"].add_argument("--episode-frames", type=int, nargs=2)
    sub.choices["accuracy"].add_argument(
        "--params",
        default="{}",
        help='SyncParams fields as JSON, e.g. \'{"pool": "none"}\' (the first pass alone)',
    )
    sub.choices["accuracy"].add_argument(
        "--out", help="the offsets file to write (default: under --root, named after the store)"
    )
    a = ap.parse_args()
    a.func(a)


if __name__ == "__main__":
    sys.exit(main())
