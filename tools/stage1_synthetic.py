"""Stage 1 on a synthetic main cohort against a per-arm training-mean predictor.

Generates a synthetic main cohort (or reuses ``--work``), writes its ground-truth-mask landmark
store (``run_landmarks(segmenter="gt")``) and a ``pixels`` feature store, runs stage 1 on one
fold (duration on validation, refit on train+val), then scores the test fold with
``openh_kin.evaluate`` for the visual regressors and for a predictor that outputs, per arm, the
training mean position, the training mean rotation (``q_anchor``) and the training mean jaw.

    python tools/stage1_synthetic.py --work stage1-work --episodes 120 --fold 1

Prints a Markdown table (calibrated position MAE in cm, orientation error in degrees, jaw
error in degrees) and each phase's wall time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _mean_quat(q: np.ndarray) -> np.ndarray:
    m = q.T @ q
    _, v = np.linalg.eigh(m)
    out = v[:, -1]
    return out if out[3] >= 0 else -out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--work", required=True, help="working folder (cohort, stores, results)")
    ap.add_argument("--episodes", type=int, default=120)
    ap.add_argument("--frames", default="30,50", help="episode length range, frames")
    ap.add_argument("--resolution", default="96x54", help="synthetic video WxH")
    ap.add_argument("--image-size", default="48x80", help="pixels backbone HxW")
    ap.add_argument("--patch-size", type=int, default=8)
    ap.add_argument("--fold", type=int, default=1)
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--sigma", type=float, default=0.05)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the figures here too")
    args = ap.parse_args()

    import torch

    from openh_kin.dataset import OpenHKinematics
    from openh_kin.evaluate import evaluate
    from openh_kin.features import extract_features
    from openh_kin.io.array_stores import VisualStore
    from openh_kin.metrics import Trajectory, jaw_threshold_from_trajectories
    from openh_kin.models.visual import VisualConfig
    from openh_kin.perception import run_landmarks
    from openh_kin.splits import make_splits
    from openh_kin.synth import make_cohort
    from openh_kin.train.stage1 import Stage1Config, train_stage1

    torch.set_num_threads(max(1, torch.get_num_threads()))
    work = Path(args.work)
    root = work / "root"
    times: dict[str, float] = {}
    w, h = (int(v) for v in args.resolution.split("x"))
    f0, f1 = (int(v) for v in args.frames.split(","))
    t0 = time.perf_counter()
    if not (root / "splits" / "main.json").exists():
        make_cohort(
            root,
            "main",
            episodes=args.episodes,
            seed=args.seed,
            resolution=(w, h),
            codec="libx264",
            episode_frames=(f0, f1),
            gap_share=0.2,
        )
        make_splits(root, "main").save(root / "splits" / "main.json")
    times["synth_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    lm = work / "landmarks.h5"
    if not lm.exists():  # an existing store is reused as it is
        run_landmarks(root, "main", lm, segmenter="gt", depth="gt")
    times["landmarks_s"] = time.perf_counter() - t0
    ih, iw = (int(v) for v in args.image_size.split("x"))
    t0 = time.perf_counter()
    ft = work / "features.h5"
    if not ft.exists():
        extract_features(
            root,
            "main",
            ft,
            backbone="pixels",
            image_size=(ih, iw),
            patch_size=args.patch_size,
        )
    times["features_s"] = time.perf_counter() - t0
    cfg = Stage1Config(
        max_epochs=args.epochs,
        lr=args.lr,
        weight_decay=args.weight_decay,
        batch_size=args.batch_size,
        seed=args.seed,
        network=VisualConfig(sigma=args.sigma),
    )
    t0 = time.perf_counter()
    res = train_stage1(
        root,
        "main",
        args.fold,
        features=ft,
        landmarks=lm,
        out_dir=work / f"fold{args.fold}",
        config=cfg,
        force=True,
    )
    times["stage1_s"] = time.perf_counter() - t0

    common: dict[str, Any] = {"stores": [], "stats_cache": False, "progress": False}
    tv = OpenHKinematics(root, "main", args.fold, "trainval", **common)
    test = OpenHKinematics(root, "main", args.fold, "test", stats=tv.stats, **common)

    def as_metrics(t: Any) -> Trajectory:
        # the dataset returns openh_kin.trajectory.Trajectory; evaluate takes metrics.Trajectory
        return Trajectory(
            key=t.key,
            timestamp_s=t.timestamp_s,
            position_m=t.position_m,
            quat_xyzw=t.quat_xyzw,
            jaw_rad=t.jaw_rad,
            interval_id=t.interval_id,
            valid=t.valid,
        )

    train_tr = [as_metrics(tv.trajectory(i)) for i in range(len(tv))]
    pos_mean = np.stack(
        [np.concatenate([t.position_m[a][t.valid[a]] for t in train_tr]).mean(0) for a in range(2)]
    )
    jaw_mean = np.array(
        [np.concatenate([t.jaw_rad[a][t.valid[a]] for t in train_tr]).mean() for a in range(2)]
    )
    q_mean = np.stack(
        [
            _mean_quat(np.concatenate([t.quat_xyzw[a][t.valid[a]] for t in train_tr]))
            for a in range(2)
        ]
    )
    vs = VisualStore(res.store)
    refs, vis_pred, mean_pred, groups = [], [], [], []
    for i in range(len(test)):
        s = test[i]
        ref = as_metrics(test.trajectory(i))
        rows = s["video_frame"].numpy()
        ep = vs.episode(ref.key)
        n = ref.timestamp_s.shape[0]
        refs.append(ref)
        groups.append(str(s["stratum"]))
        vis_pred.append(
            Trajectory(
                key=ref.key,
                timestamp_s=ref.timestamp_s,
                position_m=np.moveaxis(ep["position_centered_m"][rows], 1, 0).astype(np.float64),
                quat_xyzw=np.moveaxis(ep["quat_xyzw"][rows], 1, 0).astype(np.float64),
                jaw_rad=np.moveaxis(ep["jaw_rad"][rows], 1, 0).astype(np.float64),
                interval_id=ref.interval_id,
                valid=np.ones_like(ref.valid),
            )
        )
        mean_pred.append(
            Trajectory(
                key=ref.key,
                timestamp_s=ref.timestamp_s,
                position_m=np.repeat(pos_mean[:, None, :], n, axis=1),
                quat_xyzw=np.repeat(q_mean[:, None, :], n, axis=1),
                jaw_rad=np.repeat(jaw_mean[:, None], n, axis=1),
                interval_id=ref.interval_id,
                valid=np.ones_like(ref.valid),
            )
        )
    thr = jaw_threshold_from_trajectories(train_tr)
    report = evaluate(refs, {"stage-1 visual": vis_pred, "training mean": mean_pred}, thr)
    out = {
        "episodes": args.episodes,
        "test_episodes": len(refs),
        "fold": args.fold,
        "resolution": args.resolution,
        "image_size": args.image_size,
        "patch_size": args.patch_size,
        "grid": [ih // args.patch_size, iw // args.patch_size],
        "lr": args.lr,
        "weight_decay": args.weight_decay,
        "selected_epochs": res.selected_epochs,
        "train_curve": [round(v, 4) for v in res.train_curve],
        "val_curve": [round(v, 4) for v in res.val_curve],
        "times_s": {k: round(v, 1) for k, v in times.items()},
        "methods": {
            name: {
                m: float(r.summary()[m]) for m in ("calibrated_cm", "orientation_deg", "jaw_deg")
            }
            for name, r in report.methods.items()
        },
    }
    print("| method | calibrated position MAE (cm) | orientation (deg) | jaw (deg) |")
    print("|---|---|---|---|")
    for name, m in out["methods"].items():
        print(
            f"| {name} | {m['calibrated_cm']:.3f} | {m['orientation_deg']:.2f} | {m['jaw_deg']:.2f} |"
        )
    print(json.dumps({k: v for k, v in out.items() if k != "methods"}))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
