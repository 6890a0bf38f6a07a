"""Stage 1 on a synthetic main cohort against a training-mean predictor and ridge baselines.

Generates a synthetic main cohort (or reuses ``--work``), writes its ground-truth-mask landmark
store (``run_landmarks(segmenter="gt", depth="gt")``) and a ``pixels`` feature store, runs
stage 1 on one fold (duration on validation, refit on train+val), then scores the test fold
with ``openh_kin.evaluate`` for

* the stage-1 visual regressors;
* a per-arm training-mean predictor (training mean position, mean rotation, mean jaw);
* two ridge regressions per arm on the landmark store's features of each frame (the dataset's
  ``features`` block, imputed and standardised with training statistics): ``ridge
  (landmarks)`` on the 12 image-centred landmark coordinates and 6 availability bits (what
  the network gets next to the pixels), ``ridge (landmarks + mask + depth)`` on all 105
  (coordinates, availability, ``x^mask``, ``x^depth``). Position: fit on features and targets
  centred within each training episode (the linear counterpart of the centred stage-1 loss);
  orientation: the nine rotation-matrix entries, projected to the nearest rotation (SVD);
  jaw: the standardised angle. The penalty of each target is chosen on the fold's
  validation episodes from 10^-1..10^4, then refitted on train+val (stage 1's protocol).

    python tools/stage1_synthetic.py --work stage1-work --episodes 120 --frames 60,134 --seed 2

Stage-1 options left out take the library's defaults (``Stage1Config``, ``VisualConfig``).

Prints a Markdown table (calibrated position MAE in cm, orientation error in degrees, jaw
error in degrees), the stage-1 curves and each phase's wall and CPU time.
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


LAMBDAS = (0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0)


def _ridge(x: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    """``argmin ||x w - y||^2 + lam ||w||^2``, ``x (N, F)``, ``y (N, K)`` -> ``(F, K)``."""
    return np.linalg.solve(x.T @ x + lam * np.eye(x.shape[1]), x.T @ y)


def _demean(x: np.ndarray, episode: np.ndarray) -> np.ndarray:
    out = x.copy()
    for e in np.unique(episode):
        m = episode == e
        out[m] -= x[m].mean(0)
    return out


def _rows(ds: Any, cols: np.ndarray) -> dict[str, Any]:
    """Per arm: valid frames' features, centred position, rotation matrix, jaw, episode."""
    from scipy.spatial.transform import Rotation

    out: dict[str, Any] = {"x": [], "pos": [], "rot": [], "jaw": [], "ep": []}
    for a in range(2):
        xs, ps, rs, js, es = [], [], [], [], []
        for i in range(len(ds)):
            s = ds[i]
            v = s["state_valid"][a].numpy()
            xs.append(s["features"][a].numpy()[v][:, cols].astype(np.float64))
            ps.append(s["position_norm"][a].numpy()[v].astype(np.float64))
            rs.append(Rotation.from_quat(s["quat_xyzw"][a].numpy()[v]).as_matrix().reshape(-1, 9))
            js.append(s["jaw_norm"][a].numpy()[v].astype(np.float64))
            es.append(np.full(int(v.sum()), i))
        for k, part in zip(("x", "pos", "rot", "jaw", "ep"), (xs, ps, rs, js, es), strict=True):
            out[k].append(np.concatenate(part))
    return out


class RidgeBaseline:
    """Per-arm ridge regressions from per-frame store features (module docstring)."""

    def __init__(self, cols: np.ndarray, lams: dict[str, float]) -> None:
        self.cols, self.lams = cols, lams
        self.w: list[dict[str, np.ndarray]] = []

    def fit(self, data: dict[str, Any]) -> RidgeBaseline:
        """Fit both arms on :func:`_rows` output."""
        self.w = []
        for a in range(2):
            x, ep = data["x"][a], data["ep"][a]
            x1 = np.concatenate([x, np.ones((len(x), 1))], 1)
            self.w.append(
                {
                    "pos": _ridge(_demean(x, ep), data["pos"][a], self.lams["pos"]),
                    "rot": _ridge(x1, data["rot"][a], self.lams["rot"]),
                    "jaw": _ridge(x1, data["jaw"][a][:, None], self.lams["jaw"]),
                }
            )
        return self

    def predict(self, x: np.ndarray, a: int) -> dict[str, np.ndarray]:
        """``x (T, F)`` one arm's features -> position_norm, rotation (T, 3, 3), jaw_norm."""
        x1 = np.concatenate([x, np.ones((len(x), 1))], 1)
        w = self.w[a]
        m = (x1 @ w["rot"]).reshape(-1, 3, 3)
        u, _, vt = np.linalg.svd(m)
        d = np.ones((len(m), 3))
        d[:, 2] = np.sign(np.linalg.det(u @ vt))
        return {
            "pos": x @ w["pos"],
            "rot": u @ (d[:, :, None] * vt),
            "jaw": (x1 @ w["jaw"])[:, 0],
        }


def _select_ridge(cols: np.ndarray, train: dict[str, Any], val: dict[str, Any]) -> dict[str, float]:
    """Penalty per target (position, rotation, jaw) of least validation squared error."""
    best: dict[str, tuple[float, float]] = {}
    for lam in LAMBDAS:
        model = RidgeBaseline(cols, {"pos": lam, "rot": lam, "jaw": lam}).fit(train)
        err = {"pos": 0.0, "rot": 0.0, "jaw": 0.0}
        for a in range(2):
            p = model.predict(val["x"][a], a)
            ep = val["ep"][a]
            err["pos"] += float(((_demean(p["pos"], ep) - val["pos"][a]) ** 2).sum())
            err["rot"] += float(((p["rot"].reshape(-1, 9) - val["rot"][a]) ** 2).sum())
            err["jaw"] += float(((p["jaw"] - val["jaw"][a]) ** 2).sum())
        for k, e in err.items():
            if k not in best or e < best[k][1]:
                best[k] = (lam, e)
    return {k: v[0] for k, v in best.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--work", required=True, help="working folder (cohort, stores, results)")
    ap.add_argument("--episodes", type=int, default=120)
    ap.add_argument("--frames", default="60,134", help="episode length range, frames")
    ap.add_argument("--resolution", default="96x54", help="synthetic video WxH")
    ap.add_argument("--image-size", default="48x80", help="pixels backbone HxW")
    ap.add_argument("--patch-size", type=int, default=8)
    ap.add_argument("--fold", type=int, default=1)
    # stage-1 options: None = the library's default (Stage1Config / VisualConfig)
    ap.add_argument("--epochs", type=int, default=None, help="max_epochs")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--sigma", type=float, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--weight-decay", type=float, default=None)
    ap.add_argument("--coord-scale", type=float, default=None)
    ap.add_argument("--input-dropout", type=float, default=None)
    ap.add_argument("--appearance-dropout", type=float, default=None)
    ap.add_argument("--orientation-head", default=None, choices=("6d", "quaternion"))
    ap.add_argument("--orientation-weight", type=float, default=None)
    ap.add_argument("--scene-swap", type=float, default=None, help="probability per group")
    ap.add_argument("--lr-schedule", default=None, choices=("constant", "cosine"))
    ap.add_argument(
        "--frames-per-episode", type=int, default=None, help="per epoch (stage 1); 0 = all"
    )
    ap.add_argument("--group-frames", type=int, default=None)
    ap.add_argument("--per-frame-loss", action="store_true", help="the uncentred loss (ablation)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--seed", type=int, default=0, help="cohort and stage-1 seed")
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

    torch.set_num_threads(max(1, args.threads))
    work = Path(args.work)
    root = work / "root"
    times: dict[str, float] = {}
    cpu: dict[str, float] = {}
    w, h = (int(v) for v in args.resolution.split("x"))
    f0, f1 = (int(v) for v in args.frames.split(","))
    t0, c0 = time.perf_counter(), time.process_time()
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
    cpu["synth_s"] = time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    lm = work / "landmarks.h5"
    if not lm.exists():  # an existing store is reused as it is
        run_landmarks(root, "main", lm, segmenter="gt", depth="gt")
    times["landmarks_s"] = time.perf_counter() - t0
    cpu["landmarks_s"] = time.process_time() - c0
    ih, iw = (int(v) for v in args.image_size.split("x"))
    t0, c0 = time.perf_counter(), time.process_time()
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
    cpu["features_s"] = time.process_time() - c0

    def given(**kw: Any) -> dict[str, Any]:
        return {k: v for k, v in kw.items() if v is not None}

    net_cfg = VisualConfig(
        **given(
            sigma=args.sigma,
            coord_scale=args.coord_scale,
            input_dropout=args.input_dropout,
            appearance_dropout=args.appearance_dropout,
            orientation_head=args.orientation_head,
        )
    )
    cfg = Stage1Config(
        **given(
            max_epochs=args.epochs,
            lr=args.lr,
            weight_decay=args.weight_decay,
            batch_size=args.batch_size,
            orientation_weight=args.orientation_weight,
            scene_swap=args.scene_swap,
            lr_schedule=args.lr_schedule,
            group_frames=args.group_frames,
        ),
        seed=args.seed,
        network=net_cfg,
        center_loss=not args.per_frame_loss,
    )
    if args.frames_per_episode is not None:
        cfg = Stage1Config(
            **{**cfg.__dict__, "frames_per_episode": args.frames_per_episode or None}
        )
    t0, c0 = time.perf_counter(), time.process_time()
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
    cpu["stage1_s"] = time.process_time() - c0

    from openh_kin.io.stores import LandmarkStore

    common: dict[str, Any] = {
        "stores": [LandmarkStore(lm)],
        "stats_cache": False,
        "progress": False,
    }
    tv = OpenHKinematics(root, "main", args.fold, "trainval", **common)
    test = OpenHKinematics(root, "main", args.fold, "test", stats=tv.stats, **common)
    t0, c0 = time.perf_counter(), time.process_time()
    tr_ds = OpenHKinematics(root, "main", args.fold, "train", **common)
    va_ds = OpenHKinematics(root, "main", args.fold, "val", stats=tr_ds.stats, **common)
    names = list(tv.feature_names)
    col_sets = {
        "ridge (landmarks)": np.array(
            [i for i, n in enumerate(names) if n.startswith(("landmark.", "available."))]
        ),
        "ridge (landmarks + mask + depth)": np.array(
            [
                i
                for i, n in enumerate(names)
                if n.startswith(("landmark.", "available.", "mask.", "depth."))
            ]
        ),
    }
    ridges: dict[str, RidgeBaseline] = {}
    ridge_lams: dict[str, dict[str, float]] = {}
    tv_rows_all = {k: _rows(tv, c) for k, c in col_sets.items()}
    for name, cols in col_sets.items():
        lams = _select_ridge(cols, _rows(tr_ds, cols), _rows(va_ds, cols))
        ridge_lams[name] = lams
        ridges[name] = RidgeBaseline(cols, lams).fit(tv_rows_all[name])
    times["ridge_s"] = time.perf_counter() - t0
    cpu["ridge_s"] = time.process_time() - c0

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
    from scipy.spatial.transform import Rotation

    assert tv.stats is not None
    std = np.asarray(tv.stats.position_std_m, np.float64)
    refs, vis_pred, mean_pred, groups = [], [], [], []
    ridge_pred: dict[str, list[Trajectory]] = {k: [] for k in ridges}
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
        for name, model in ridges.items():
            feats = s["features"].numpy().astype(np.float64)
            parts = [model.predict(feats[a][:, model.cols], a) for a in range(2)]
            ridge_pred[name].append(
                Trajectory(
                    key=ref.key,
                    timestamp_s=ref.timestamp_s,
                    position_m=np.stack([p["pos"] * std for p in parts]),
                    quat_xyzw=np.stack([Rotation.from_matrix(p["rot"]).as_quat() for p in parts]),
                    jaw_rad=np.stack(
                        [np.asarray(tv.stats.denormalize_jaw(p["jaw"])) for p in parts]
                    ),
                    interval_id=ref.interval_id,
                    valid=np.ones_like(ref.valid),
                )
            )
    thr = jaw_threshold_from_trajectories(train_tr)
    report = evaluate(
        refs, {"stage-1 visual": vis_pred, "training mean": mean_pred, **ridge_pred}, thr
    )
    out = {
        "episodes": args.episodes,
        "test_episodes": len(refs),
        "fold": args.fold,
        "resolution": args.resolution,
        "image_size": args.image_size,
        "patch_size": args.patch_size,
        "grid": [ih // args.patch_size, iw // args.patch_size],
        "seed": args.seed,
        "frames": args.frames,
        "stage1_config": cfg.to_dict(),
        "stage1_cpu_s": {k: round(v, 1) for k, v in res.cpu_s.items()},
        "threads": args.threads,
        "ridge_lambdas": ridge_lams,
        "selected_epochs": res.selected_epochs,
        "train_curve": [round(v, 4) for v in res.train_curve],
        "val_curve": [round(v, 4) for v in res.val_curve],
        "times_s": {k: round(v, 1) for k, v in times.items()},
        "cpu_s": {k: round(v, 1) for k, v in cpu.items()},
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
