"""The demo's landmark-to-state ridge baseline, scored with the paper's metrics.

Per-arm ridge regression from a sample's normalised store features to its normalised state:
``λ`` chosen on validation (statistics of train), refitted on train + val, scored on test
through :mod:`openh_kin.evaluate`, beside the training mean state. Used by
:func:`openh_kin.cli.demo.run_demo`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from openh_kin.dataset import OpenHKinematics
    from openh_kin.trajectory import Trajectory

__all__ = ["ridge_baseline"]


def _design(ds: OpenHKinematics, i: int) -> tuple[Any, Any, Any]:
    """``X (2, T, F+1)``, ``Y (2, T, 8)`` and ``valid (2, T)`` of sample ``i`` (float64)."""
    import numpy as np

    s = ds[i]
    x = s["features"].double().numpy()
    ones = np.ones((*x.shape[:2], 1))
    y = np.concatenate(
        [
            s["position_norm"].double().numpy(),
            s["quat_xyzw"].double().numpy(),
            s["jaw_norm"].double().numpy()[..., None],
        ],
        axis=-1,
    )
    return np.concatenate([x, ones], axis=-1), y, s["state_valid"].numpy()


def _designs(ds: OpenHKinematics) -> list[tuple[Any, Any, Any]]:
    """:func:`_design` of every sample (one read of the split)."""
    return [_design(ds, i) for i in range(len(ds))]


def _stacked(designs: list[tuple[Any, Any, Any]], a: int) -> tuple[Any, Any]:
    """Valid rows of arm ``a`` over all samples: ``X (N, F+1)``, ``Y (N, 8)``."""
    import numpy as np

    xs = [x[a][v[a]] for x, _, v in designs]
    ys = [y[a][v[a]] for _, y, v in designs]
    return np.concatenate(xs), np.concatenate(ys)


def _fit_ridge(designs: list[tuple[Any, Any, Any]], lams: tuple[float, ...]) -> list[Any]:
    """Per-arm ridge weights ``(2, F+1, 8)`` for each ``λ``; the intercept is not penalised."""
    import numpy as np

    grams = []
    for a in range(2):
        x, y = _stacked(designs, a)
        grams.append((x.T @ x, x.T @ y))
    f = grams[0][0].shape[0]
    out = []
    for lam in lams:
        pen = lam * np.eye(f)
        pen[-1, -1] = 0.0
        out.append(np.stack([np.linalg.solve(g + pen, b) for g, b in grams]))
    return out


def _predict(design: tuple[Any, Any, Any], w: Any) -> Any:
    import numpy as np

    return np.einsum("atf,afk->atk", design[0], w)


def _val_error(designs: list[tuple[Any, Any, Any]], w: Any) -> float:
    """Mean squared error of the normalised state over valid frames."""
    import numpy as np

    err, n = 0.0, 0
    for a in range(2):
        x, y = _stacked(designs, a)
        err += float(np.sum((x @ w[a] - y) ** 2))
        n += y.shape[0]
    return err / max(n, 1)


def _as_trajectory(ds: OpenHKinematics, i: int, y: Any, ref: Trajectory) -> Trajectory:
    """A prediction ``y (2, T, 8)`` in normalised units as a physical-unit Trajectory."""
    import numpy as np

    from openh_kin.trajectory import Trajectory

    phys = ds.denormalize(
        {"position_norm": y[..., :3], "jaw_norm": y[..., 7], "quat_xyzw": y[..., 3:7]},
        clip_jaw=True,
    )
    return Trajectory(
        key=ref.key,
        timestamp_s=ref.timestamp_s,
        position_m=np.asarray(phys["position_m"], np.float64),
        quat_xyzw=np.asarray(phys["quat_xyzw"], np.float64),
        jaw_rad=np.asarray(phys["jaw_rad"], np.float64),
        interval_id=ref.interval_id,
    )


def ridge_baseline(
    root: Path,
    cohort: str,
    fold: int,
    pairing: Mapping[str, Any],
    store: Path,
    stats_dir: Path,
    work: Path,
    plots: bool,
    progress: bool,
) -> tuple[str, dict[str, Any], list[Path]]:
    """Select λ on val (statistics of train), refit on train + val, score on test."""
    import numpy as np

    from openh_kin.dataset import OpenHKinematics
    from openh_kin.evaluate import evaluate, plot_paired_errors, plot_trajectory, render_markdown

    def ds(split: str, **kw: Any) -> OpenHKinematics:
        return OpenHKinematics(
            root,
            cohort,
            fold,
            split,
            stores=[store],
            stats_cache=stats_dir,
            progress=progress,
            **pairing,
            **kw,
        )

    train = ds("train")
    val = ds("val", stats=train.stats)
    grid = (0.1, 1.0, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6)
    scores: dict[float, float] = {}
    if len(val):
        val_d = _designs(val)
        for lam, w_l in zip(grid, _fit_ridge(_designs(train), grid), strict=True):
            scores[lam] = _val_error(val_d, w_l)
    lam = min(scores, key=lambda k: scores[k]) if scores else 1.0
    trainval = ds("trainval")
    test = ds("test", stats=trainval.stats)
    st = trainval.stats
    assert st is not None
    w = _fit_ridge(_designs(trainval), (lam,))[0]
    test_d = _designs(test)
    refs = [test.trajectory(i) for i in range(len(test))]
    ridge, mean = [], []
    for i, ref in enumerate(refs):
        y = _predict(test_d[i], w)
        ridge.append(_as_trajectory(test, i, y, ref))
        c = np.zeros_like(y)
        c[..., 3:7] = st.q_anchor_xyzw[:, None, :]
        mean.append(_as_trajectory(test, i, c, ref))
    names = ("training mean state", "ridge (landmark features)")
    # openh_kin.trajectory.Trajectory is the one two-arm type the metrics read (Any: the
    # metrics module still annotates its own twin of it)
    methods: dict[str, Any] = {names[0]: mean, names[1]: ridge}
    references: Any = refs
    report = evaluate(
        references,
        methods,
        st.jaw_threshold_rad,
        groups=[test.splits.stratum_of(r.key) for r in refs],
    )
    md = render_markdown(report)
    figures: list[Path] = []
    if plots:
        fig = work / "figures"
        for metric in ("calibrated_cm", "orientation_deg", "jaw_deg"):
            figures.append(
                plot_paired_errors(
                    report, metric, names[0], names[1], fig / f"paired_{metric}.png", force=True
                )
            )
        best = int(np.argmax([r.n_frames for r in refs]))
        figures.append(
            plot_trajectory(
                references[best],
                {names[1]: methods[names[1]][best]},
                fig / "trajectory_psm1.png",
                force=True,
            )
        )
    for d in (train, val, trainval, test):
        d.close()  # no HDF5 handle stays open after the demo (a later run may write the store)
    summary = {
        "lambda": lam,
        "val_mse": {str(k): v for k, v in scores.items()},
        "train_episodes": len(trainval.keys),
        "test_episodes": len(refs),
        "methods": {n: report.methods[n].summary() for n in names},
    }
    return md, summary, figures
