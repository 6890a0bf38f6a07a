"""PNG plots of offsets: score curves, and landmark versus predicted traces.

Drawn on :class:`matplotlib.figure.Figure` objects directly (no pyplot state, no backend
switching), so plotting is safe in any process. matplotlib is an optional dependency
(``openh-kin[vision]``).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from openh_kin.errors import ArgumentError, MissingDependencyError
from openh_kin.sync.records import OffsetRecord

__all__ = ["plot_curve", "plot_episodes", "plot_traces"]


def _figure(w: float, h: float) -> Any:
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise MissingDependencyError.for_extra(
            "matplotlib", "vision", "openh-sync show --plot"
        ) from exc
    return Figure(figsize=(w, h), dpi=100)


def _safe(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", key).strip("_")


def plot_curve(key: str, rec: OffsetRecord, path: str | os.PathLike[str]) -> Path:
    """Write the score curve of one episode (CV error against candidate offset) as a PNG."""
    fig = _figure(6.0, 3.2)
    ax = fig.add_subplot(1, 1, 1)
    if rec.curve_offsets:
        x = np.asarray(rec.curve_offsets)
        y = np.asarray(rec.curve_cv_error, dtype=np.float64)
        ax.plot(x, y, "-o", ms=2.5, lw=1.0, color="#1f77b4")
        ax.axvline(0.0, color="#999999", lw=0.8, ls=":")
        if rec.status == "estimated":
            ax.axvline(
                rec.offset_subframe, color="#d62728", lw=1.0, label=f"{rec.offset_subframe:+.2f}"
            )
            ax.legend(loc="upper right", fontsize=8, frameon=False)
        ax.set_yscale("log")
    ax.set_xlabel("candidate offset (frames)")
    ax.set_ylabel("held-out CV error")
    ax.set_title(f"{key}\n{rec.status}: {rec.reason}", fontsize=8)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    return out


def plot_traces(
    key: str,
    rows: np.ndarray,
    predicted: np.ndarray,
    observed: np.ndarray,
    path: str | os.PathLike[str],
    *,
    landmark: int = 3,
) -> Path:
    """Write observed against held-out predicted image coordinates of one landmark per arm.

    Args:
        key: Episode key (the title).
        rows: ``(N,)`` video-frame rows.
        predicted: ``(N, 24)`` held-out predictions
            (:func:`openh_kin.sync.estimate.predictions_at`).
        observed: ``(N, 24)`` landmark coordinates (NaN where unavailable).
        path: The PNG to write.
        landmark: Landmark index (default 3, the wrist).
    """
    fig = _figure(7.0, 4.2)
    for a in range(2):
        for c, name in enumerate(("x", "y")):
            ax = fig.add_subplot(2, 2, 2 * a + c + 1)
            col = (a * 6 + landmark) * 2 + c
            ax.plot(rows, observed[:, col], ".", ms=2, color="#444444", label="landmark")
            ax.plot(rows, predicted[:, col], "-", lw=1.0, color="#d62728", label="predicted")
            ax.set_title(f"psm{a + 1} {name}", fontsize=8)
            ax.tick_params(labelsize=7)
            if a == 1:
                ax.set_xlabel("video frame", fontsize=8)
    fig.axes[0].legend(fontsize=7, frameon=False)
    fig.suptitle(key, fontsize=8)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    return out


def plot_episodes(
    records: Mapping[str, OffsetRecord],
    keys: Sequence[str],
    folder: Path,
    *,
    root: str | os.PathLike[str] | None = None,
    landmarks: str | os.PathLike[str] | None = None,
    force: bool = False,
) -> list[Path]:
    """Curves (and, with ``root`` and ``landmarks``, traces) of ``keys`` into ``folder``.

    Raises:
        ArgumentError: A key is not in the offsets file.
        OutputExistsError: A PNG exists and ``force`` is false.
    """
    from openh_kin.manifests import parse_episode_key
    from openh_kin.files import check_output

    missing = [k for k in keys if k not in records]
    if missing:
        raise ArgumentError(f"episodes {missing[:3]} are not in the offsets file")
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for key in keys:
        target = check_output(folder / f"{_safe(key)}.curve.png", force)
        written.append(plot_curve(key, records[key], target))
    if root is not None and landmarks is not None:
        from openh_kin.io.lerobot import LeafReader
        from openh_kin.io.stores import LandmarkStore
        from openh_kin.sync.estimate import predictions_at

        with LandmarkStore(landmarks) as store:
            for key in keys:
                leaf, idx = parse_episode_key(key)
                ep = LeafReader(Path(root) / leaf, root=root).read_episode(idx)
                if key not in store:
                    continue
                rows, pred, obs, _ = predictions_at(
                    ep, store.episode(key), records[key].applied_offset
                )
                target = check_output(folder / f"{_safe(key)}.traces.png", force)
                written.append(plot_traces(key, rows, pred, obs, target))
    return written
