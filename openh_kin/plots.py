"""Plots of an evaluation (the paper's Fig. 4): paired per-episode errors and state traces.

Needs the optional matplotlib (``pip install 'openh-kin[vision]'``); without it every function
raises :class:`~openh_kin.errors.MissingDependencyError`. Figures are drawn on a
:class:`matplotlib.figure.Figure` directly and saved as PNG (atomically, never replacing a file
unless ``force``): nothing here calls ``matplotlib.use`` or touches pyplot's global state, so the
caller's plotting backend and open figures are left alone.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.episode import ARMS
from openh_kin.errors import ArgumentError, MissingDependencyError
from openh_kin.files import atomic_path
from openh_kin.metrics import CALIBRATION_S, calibration_masks, orientation_error_deg
from openh_kin.trajectory import Trajectory

if TYPE_CHECKING:
    from openh_kin.evaluate import EvaluationReport

__all__ = ["plot_fold", "plot_paired_errors", "plot_trajectory"]

FloatArray = NDArray[np.float64]


def _figure(width_in: float, height_in: float) -> Any:
    """A new :class:`matplotlib.figure.Figure` (no pyplot, no backend switch)."""
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise MissingDependencyError.for_extra("matplotlib", "vision", "plotting") from exc
    return Figure(figsize=(width_in, height_in))


def _save(fig: Any, path: str | os.PathLike[str], force: bool) -> Path:
    fig.tight_layout()
    with atomic_path(path, force=force) as tmp:
        fig.savefig(tmp, format="png", dpi=150)
    return Path(path)


def plot_paired_errors(
    report: EvaluationReport,
    metric: str,
    baseline: str,
    method: str,
    path: str | os.PathLike[str],
    *,
    linthresh: float | None = None,
    force: bool = False,
) -> Path:
    """Paired per-episode errors (Fig. 4 d-f): ``baseline`` on x, ``method`` on y, PNG.

    Points are episodes coloured by group; diamonds mark group means; the diagonal is equal
    error (points below it favour ``method``). Axes are linear up to ``linthresh`` (default 1
    for degrees, 0.01 for cm, else 0.1) and logarithmic above it (matplotlib ``symlog``).

    Raises:
        ArgumentError: ``baseline`` or ``method`` is not a method of the report.
        MissingDependencyError: matplotlib is not installed.
        OutputExistsError: ``path`` exists and ``force`` is false.
    """
    for name in (baseline, method):
        if name not in report.methods:
            raise ArgumentError(
                f"method {name!r} is not in the report; its methods are {list(report.methods)}"
            )
    x = report.methods[baseline].episode_values(metric)
    y = report.methods[method].episode_values(metric)
    if linthresh is None:
        linthresh = 1.0 if metric.endswith("_deg") else 0.01 if "_cm" in metric else 0.1
    fig = _figure(4.0, 4.0)
    ax = fig.subplots()
    g = np.array(report.groups)
    ok = np.isfinite(x) & np.isfinite(y)
    for k, grp in enumerate(sorted(set(report.groups))):
        sel = ok & (g == grp)
        colour = f"C{k % 10}"
        ax.scatter(x[sel], y[sel], s=8, alpha=0.5, color=colour, label=f"{grp} (n={sel.sum()})")
        if sel.any():
            ax.scatter(
                [x[sel].mean()],
                [y[sel].mean()],
                marker="D",
                s=60,
                color=colour,
                edgecolor="black",
                zorder=3,
            )
    hi = float(max(np.nanmax(x[ok]) if ok.any() else 1.0, np.nanmax(y[ok]) if ok.any() else 1.0))
    ax.plot([0, hi], [0, hi], "k--", lw=0.8)
    ax.set_xscale("symlog", linthresh=linthresh)
    ax.set_yscale("symlog", linthresh=linthresh)
    ax.set_xlim(0, hi * 1.1)
    ax.set_ylim(0, hi * 1.1)
    ax.set_xlabel(f"{baseline}: {metric}")
    ax.set_ylabel(f"{method}: {metric}")
    ax.legend(fontsize=6, loc="upper left")
    return _save(fig, path, force)


def plot_trajectory(
    reference: Trajectory,
    predictions: Mapping[str, Trajectory],
    path: str | os.PathLike[str],
    *,
    arm: int = 0,
    calibration_s: float = CALIBRATION_S,
    force: bool = False,
) -> Path:
    """State traces of one arm (Fig. 4 a-c): distance, rotation and jaw over time, PNG.

    Distance (cm) and rotation (deg) are displacements from the recorded initial state;
    predicted positions get the first-second translation calibration first.

    Raises:
        ArgumentError: ``arm`` is not 0 or 1.
        MissingDependencyError: matplotlib is not installed.
        OutputExistsError: ``path`` exists and ``force`` is false.
    """
    if arm not in range(len(ARMS)):
        raise ArgumentError(f"arm={arm!r} must be 0 ({ARMS[0]}) or 1 ({ARMS[1]})")
    t = reference.timestamp_s
    c, _ = calibration_masks(t, calibration_s)
    ok = reference.frame_ok()[arm]
    p0 = reference.position_m[arm][ok][0] if ok.any() else np.zeros(3)
    q0 = reference.quat_xyzw[arm][ok][0] if ok.any() else np.array([0, 0, 0, 1.0])
    fig = _figure(6.0, 5.0)
    axes = fig.subplots(3, 1, sharex=True)

    def traces(tr: Trajectory, calibrate: bool) -> tuple[FloatArray, FloatArray, FloatArray]:
        pos = np.where(ok[:, None], tr.position_m[arm], np.nan)
        if calibrate:
            cm = c & ok & np.all(np.isfinite(pos), axis=1)
            if cm.any():
                pos = pos - (pos[cm] - reference.position_m[arm][cm]).mean(axis=0)
        dist = 100.0 * np.linalg.norm(pos - p0, axis=1)
        rot = orientation_error_deg(tr.quat_xyzw[arm], np.tile(q0, (tr.n_frames, 1)))
        jaw = np.degrees(np.where(ok, tr.jaw_rad[arm], np.nan))
        return dist, rot, jaw

    series = [("recorded", reference, False)] + [(n, p, True) for n, p in predictions.items()]
    for k, (name, tr, cal) in enumerate(series):
        d, r, j = traces(tr, cal)
        style: dict[str, Any] = (
            {"color": "black", "lw": 1.5} if k == 0 else {"color": f"C{k - 1}", "lw": 1.0}
        )
        axes[0].plot(t, d, label=name, **style)
        axes[1].plot(t, r, **style)
        axes[2].plot(t, j, **style)
    axes[0].set_ylabel("distance (cm)")
    axes[1].set_ylabel("rotation (deg)")
    axes[2].set_ylabel("jaw (deg)")
    axes[2].set_xlabel("time (s)")
    axes[0].legend(fontsize=7)
    axes[0].set_title(f"{reference.key} {ARMS[arm]}", fontsize=8)
    return _save(fig, path, force)


def plot_fold(
    report: EvaluationReport,
    references: Sequence[Trajectory],
    methods: Mapping[str, Sequence[Trajectory]],
    folder: str | os.PathLike[str],
    *,
    baseline: str | None = None,
    force: bool = False,
) -> list[Path]:
    """The plots ``openh-kin evaluate --plots`` writes into ``folder`` (created).

    With two or more methods, ``paired_<metric>.png`` for the calibrated, orientation and path
    errors (``baseline``, default the second method, on x; the first other method on y); always
    ``trajectory.png``, the traces of the test episode with the longest recorded path.

    Raises:
        ArgumentError: ``baseline`` is not a method.
        MissingDependencyError: matplotlib is not installed.
        OutputExistsError: A plot exists and ``force`` is false.
    """
    names = list(methods)
    if baseline is not None and baseline not in methods:
        raise ArgumentError(f"baseline {baseline!r} is not one of the methods {names}")
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if len(names) >= 2:
        base = baseline or names[1]
        ours = next(n for n in names if n != base)
        for metric in ("calibrated_cm", "orientation_deg", "path_cm"):
            path = out / f"paired_{metric}.png"
            written.append(plot_paired_errors(report, metric, base, ours, path, force=force))
    if references and names:
        ref_path = report.methods[names[0]].motion.reference.path_m
        i = int(np.argmax([np.nansum(r) for r in ref_path])) if len(ref_path) else 0
        traces = {n: methods[n][i] for n in names}
        written.append(plot_trajectory(references[i], traces, out / "trajectory.png", force=force))
    return written
