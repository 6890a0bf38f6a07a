"""Benchmark: train the paper's two-stage MS-TCN motion segmenter on a 300-episode fold (CPU).

Generates two-arm kinematics with :func:`openh_kin.synth.kinematics.simulate_arm` (the phase
generator behind the synthetic leaves: idle, minimum-jerk moves, jaw closing and opening, smooth
tremor; a recording gap in one episode out of ten), derives motion thresholds and classes from
the training episodes, trains :func:`openh_kin.models.mstcn.train_segmenter` and reports the
training time, frame accuracy, temporal mAP, F1@{10,25,50} and edit on held-out episodes, for
the recorded kinematics and for noisy "reconstructions" of them (the same classifier, as in the
paper's Table 5).

    python tools/bench_segmentation.py                   # 300 train / 100 test episodes
    python tools/bench_segmentation.py --episodes 60 --epochs 3    # quick look
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

# Measure this checkout's package, not whichever openh_kin the environment has installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from openh_kin.metrics import (
    MOTION_CLASSES,
    MotionThresholds,
    Trajectory,
    segmentation_scores,
    trajectory_classes,
)
from openh_kin.models.mstcn import MSTCNConfig, train_segmenter
from openh_kin.synth.camera import PinholeCamera
from openh_kin.synth.kinematics import simulate_trajectory

CAMERA = PinholeCamera.from_fov(320, 180, 60.0)


def phase_episode(g: np.random.Generator, key: str, n: int = 150, fps: float = 30.0) -> Trajectory:
    """Two arms of synthetic phase kinematics; a 0.5 s recording gap in one episode of ten."""
    gap_at = int(g.integers(30, n - 30)) if g.random() < 0.1 else None
    return simulate_trajectory(g, key, n, fps, gap_at=gap_at, gap_s=0.5, camera=CAMERA)


def reconstruction(
    g: np.random.Generator, tr: Trajectory, pos_sd: float, jaw_sd: float
) -> Trajectory:
    """A noisy 'reconstruction': white noise smoothed over 5 frames on position and jaw."""
    k = np.ones(5) / 5

    def smooth(x: np.ndarray) -> np.ndarray:
        return np.apply_along_axis(
            lambda v: np.convolve(v, k, mode="same"), -2 if x.ndim == 3 else -1, x
        )

    p = tr.position_m + smooth(pos_sd * g.normal(size=tr.position_m.shape))
    j = tr.jaw_rad + smooth(jaw_sd * g.normal(size=tr.jaw_rad.shape))
    return Trajectory(tr.key, tr.timestamp_s, p, tr.quat_xyzw, j, tr.interval_id)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--episodes", type=int, default=300, help="training episodes")
    ap.add_argument("--test", type=int, default=100, help="held-out episodes")
    ap.add_argument("--epochs", type=int, default=None, help="default: MSTCNConfig().epochs")
    ap.add_argument("--batch-size", type=int, default=None, help="default: MSTCNConfig()")
    ap.add_argument("--lr", type=float, default=None, help="default: MSTCNConfig()")
    ap.add_argument("--channels", type=int, default=None, help="default: MSTCNConfig()")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    g = np.random.default_rng(args.seed)
    train = [phase_episode(g, f"train/{i}") for i in range(args.episodes)]
    test = [phase_episode(g, f"test/{i}") for i in range(args.test)]
    th = MotionThresholds.from_training(train)
    overrides = {
        k: v
        for k, v in (
            ("epochs", args.epochs),
            ("batch_size", args.batch_size),
            ("learning_rate", args.lr),
            ("n_channels", args.channels),
        )
        if v is not None
    }
    cfg = MSTCNConfig(seed=args.seed, **overrides)
    n_frames = sum(tr.n_frames for tr in train) * 2
    load = os.getloadavg()[0]
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, load average {load:.2f}")
    print(f"fold: {args.episodes} training episodes ({n_frames} arm-frames), {args.test} held out")
    print(f"config: {cfg}")
    print(
        f"thresholds: jaw {th.jaw_rad:.3f} rad, idle speed {100 * th.speed_idle_m_s:.3f} cm/s, "
        f"jaw velocity {th.jaw_velocity_rad_s:.3f} rad/s"
    )
    t0, c0 = time.perf_counter(), time.process_time()
    seg = train_segmenter(train, th, cfg)
    t_train = time.perf_counter() - t0
    c_train = time.process_time() - c0
    print(
        f"training: {t_train:.1f} s wall, {c_train:.1f} s CPU over all threads "
        f"({t_train / cfg.epochs:.2f} s/epoch), load average now {os.getloadavg()[0]:.2f}, loss "
        f"{seg.history[0]:.3f} -> {seg.history[-1]:.3f}"
    )
    refs = [trajectory_classes(tr, th) for tr in test]
    ref_seqs = [refs[i][a] for i in range(len(test)) for a in range(2)]
    ivs = [tr.interval_id for tr in test for _ in range(2)]
    counts = np.bincount(np.concatenate(ref_seqs), minlength=5)
    print(
        "reference class frames: "
        + ", ".join(f"{c} {n}" for c, n in zip(MOTION_CLASSES, counts, strict=True))
    )
    print()
    print(
        f"{'input to the classifier':34s} {'acc %':>7s} {'mAP %':>7s} {'F1@10':>7s} {'F1@25':>7s} "
        f"{'F1@50':>7s} {'edit':>7s}  predict s"
    )
    rows = [("recorded test kinematics", test)]
    for pos_sd, jaw_sd in ((0.0005, 0.02), (0.002, 0.06)):
        rows.append(
            (
                f"noisy: {100 * pos_sd:.2f} cm, {jaw_sd:.2f} rad",
                [reconstruction(g, tr, pos_sd, jaw_sd) for tr in test],
            )
        )
    for name, inputs in rows:
        t1 = time.perf_counter()
        out = seg.predict(inputs)
        t_pred = time.perf_counter() - t1
        preds = [out[i][a] for i in range(len(test)) for a in range(2)]
        s = segmentation_scores(preds, ref_seqs, interval_ids=ivs)
        print(
            f"{name:34s} {s.accuracy:7.2f} {s.map:7.2f} {s.f1[0.1]:7.2f} {s.f1[0.25]:7.2f} "
            f"{s.f1[0.5]:7.2f} {s.edit:7.2f}  {t_pred:.2f}"
        )
    print()
    print(
        f"target: training under 120 s on CPU -> {t_train:.1f} s "
        f"({'met' if t_train < 120 else 'NOT met'}; ratio {t_train / 120:.2f} of the budget)"
    )


if __name__ == "__main__":
    main()
