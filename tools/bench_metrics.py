"""Benchmark: all state metrics and motion indicators for 1,000 episodes x 150 frames x 2 arms.

Compares the vectorised batch path (:func:`openh_kin.metrics.state_errors` and
:func:`openh_kin.metrics.motion_errors`, flattened over every episode and arm) with a baseline
loop calling the single-arm public functions per episode and arm, checks that both agree, and
prints the times side by side. Target: the batch path under 5 s.

    python tools/bench_metrics.py [--episodes 1000] [--frames 150] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

# Measure this checkout's package, not whichever openh_kin the environment has installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from openh_kin import metrics as M
from openh_kin.episode import Intervals


def make(
    g: np.random.Generator, n_eps: int, n: int
) -> tuple[list[M.Trajectory], list[M.Trajectory]]:
    refs, preds = [], []
    for i in range(n_eps):
        t = np.arange(n) / 30.0
        if i % 5 == 0:  # one episode in five has a recording gap
            t[n // 2 :] += 0.4
        ids = Intervals.from_timestamps(t, 30.0).interval_id
        pos = np.cumsum(0.001 * g.normal(size=(2, n, 3)), axis=1) + np.array([0, 0, 0.1])
        q = Rotation.from_rotvec(np.cumsum(0.02 * g.normal(size=(2 * n, 3)), 0)).as_quat()
        jaw = 0.5 + 0.5 * np.sin(np.arange(n) / 7.0 + g.uniform(0, 6, (2, 1)))
        ref = M.Trajectory(f"e{i}", t, pos, q.reshape(2, n, 4), jaw, ids)
        qp = Rotation.from_quat(q) * Rotation.from_rotvec(0.03 * g.normal(size=(2 * n, 3)))
        pred = M.Trajectory(
            f"e{i}",
            t,
            pos + 0.0005 * g.normal(size=pos.shape) + 0.002,
            qp.as_quat().reshape(2, n, 4),
            jaw + 0.04 * g.normal(size=jaw.shape),
            ids,
        )
        refs.append(ref)
        preds.append(pred)
    return refs, preds


def batch(refs: list[M.Trajectory], preds: list[M.Trajectory]) -> np.ndarray:
    st = M.state_errors(preds, refs)
    mo = M.motion_errors(preds, refs, 0.5)
    return np.stack(
        [
            st.rigid_cm,
            st.calibrated_cm,
            st.orientation_deg,
            st.jaw_deg,
            mo.prediction.path_m,
            mo.prediction.speed_m_s,
            mo.prediction.ldj,
            mo.prediction.closures,
        ],
        axis=-1,
    )


def loop(refs: list[M.Trajectory], preds: list[M.Trajectory]) -> np.ndarray:
    out = np.full((len(refs), 2, 8), np.nan)
    for i, (r, p) in enumerate(zip(refs, preds, strict=True)):
        c, s = M.calibration_masks(r.timestamp_s)
        pm = Intervals(r.interval_id).pair_mask
        for a in range(2):
            out[i, a] = [
                M.rigid_mae_cm(p.position_m[a], r.position_m[a], s),
                M.calibrated_mae_cm(p.position_m[a], r.position_m[a], c, s),
                M.orientation_mae_deg(p.quat_xyzw[a], r.quat_xyzw[a], s),
                M.jaw_mae_deg(p.jaw_rad[a], r.jaw_rad[a], s),
                M.path_length_m(p.position_m[a], pm),
                M.mean_speed_m_s(p.position_m[a], r.timestamp_s, pm),
                M.log_dimensionless_jerk(p.position_m[a], r.timestamp_s, r.interval_id),
                M.jaw_closures(p.jaw_rad[a], 0.5, interval_id=r.interval_id),
            ]
    return out


def best_of(fn, repeat: int) -> tuple[float, float, np.ndarray]:  # type: ignore[no-untyped-def]
    """Best wall time, best process CPU time and the result of ``repeat`` calls."""
    best, best_cpu, res = float("inf"), float("inf"), None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        res = fn()
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    assert res is not None
    return best, best_cpu, res


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    g = np.random.default_rng(0)
    refs, preds = make(g, args.episodes, args.frames)
    print(
        f"{args.episodes} episodes x {args.frames} frames x 2 arms "
        f"({args.episodes * args.frames * 2} arm-frames), best of {args.repeat}"
    )
    t_batch, c_batch, rb = best_of(lambda: batch(refs, preds), args.repeat)
    t_loop, c_loop, rl = best_of(lambda: loop(refs, preds), max(1, args.repeat - 2))
    np.testing.assert_allclose(rb, rl, rtol=1e-9, atol=1e-12)
    print(f"load average {os.getloadavg()[0]:.2f} (wall time grows with other processes' load)")
    print(f"{'path':44s} {'wall s':>8s} {'cpu s':>8s} {'ratio':>7s}")
    print(
        f"{'baseline: per-episode, per-arm public calls':44s} {t_loop:8.3f} {c_loop:8.3f} "
        f"{1.0:7.2f}"
    )
    print(
        f"{'batched: state_errors + motion_errors':44s} {t_batch:8.3f} {c_batch:8.3f} "
        f"{t_loop / t_batch:7.2f}x"
    )
    print("results agree (rtol 1e-9)")
    print(
        f"target: under 5 s -> {t_batch:.3f} s wall, {c_batch:.3f} s CPU "
        f"({'met' if t_batch < 5 else 'NOT met'})"
    )


if __name__ == "__main__":
    main()
