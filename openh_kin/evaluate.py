"""Evaluate reconstructions against recorded states: the paper's Tables 2 and 5, tidy results.

This is the library behind ``openh-kin evaluate``. It takes reference trajectories (recorded
states, e.g. :meth:`~openh_kin.metrics.Trajectory.from_episode`) and, per method, predicted
states on the same frames; it computes every state metric and motion indicator of
:mod:`openh_kin.metrics` and, given a trained :class:`~openh_kin.segmentation.MotionSegmenter`,
the motion-segmentation scores; and it renders them as a tidy per-episode table (CSV) and as
Markdown in the layout of the paper's Tables 2 (``tab:main``) and 5 (``tab:downstream``), with
per-group results (``n=``) and the worst group.

Predictions file (HDF5, schema ``openh_kin.predictions`` version 1), one per method:

* root attributes: ``schema``, ``schema_version``, ``method`` (display name),
  ``openh_kin_version``, ``arms = "psm1,psm2"``, ``quaternion_order = "xyzw"``;
* group ``episodes/<i>`` (``i`` = ``000000``, ``000001``, ... in key order) per episode, with
  attribute ``key`` (the episode key) and datasets ``timestamp_s (T,)`` seconds,
  ``position_m (A, T, 3)`` metres, ``quat_xyzw (A, T, 4)`` and ``jaw_rad (A, T)`` radians,
  arms in ``ARMS`` order. ``NaN`` marks a frame the method did not predict; where the
  reference is usable that is an error unless ``allow_missing`` (see :func:`evaluate`).

Predictions use the reference's frames: the same ``T`` and timestamps (checked, within
``time_tol_s``); the reference's intervals apply to both.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.episode import ARMS
from openh_kin.errors import DatasetNotFoundError, FormatError
from openh_kin.metrics import (
    CALIBRATION_S,
    LDJ_MIN_FRAMES,
    MotionErrors,
    StateErrors,
    Trajectory,
    calibration_masks,
    motion_errors,
    state_errors,
)

__all__ = [
    "PREDICTIONS_SCHEMA",
    "EvaluationReport",
    "MethodResult",
    "Prediction",
    "align_predictions",
    "evaluate",
    "plot_paired_errors",
    "plot_trajectory",
    "read_predictions",
    "render_markdown",
    "restrict_trajectory",
    "write_predictions",
]

PREDICTIONS_SCHEMA = "openh_kin.predictions"
PREDICTIONS_SCHEMA_VERSION = 1
EVALUATION_SCHEMA = "openh_kin.evaluation"
EVALUATION_SCHEMA_VERSION = 1

FloatArray = NDArray[np.float64]

STATE_COLUMNS: tuple[tuple[str, str, str, int], ...] = (
    ("rigid_cm", "Rigid", "cm", 4),
    ("calibrated_cm", "Calibrated", "cm", 4),
    ("orientation_deg", "Orientation", "deg", 2),
    ("jaw_deg", "Jaw", "deg", 2),
    ("path_cm", "Path", "cm", 4),
)
"""Table 2 columns: metric name, header, unit, decimals."""

DOWNSTREAM_COLUMNS: tuple[tuple[str, str, str, int], ...] = (
    ("speed_cm_s", "Mean speed", "cm/s", 4),
    ("ldj", "LDJ", "", 3),
    ("closures", "Closures", "count", 4),
    ("map", "mAP", "%", 2),
)
"""Table 5 columns; ``map`` is higher-is-better, the rest are errors."""


# ---------------------------------------------------------------------------------------------
# predictions files
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Prediction:
    """One method's predicted states of one episode (see the module docstring for shapes)."""

    key: str
    timestamp_s: FloatArray
    position_m: FloatArray
    quat_xyzw: FloatArray
    jaw_rad: FloatArray

    def __post_init__(self) -> None:
        ts = np.asarray(self.timestamp_s, dtype=np.float64)
        t = ts.shape[0]
        a = len(ARMS)
        p = np.asarray(self.position_m, dtype=np.float64)
        q = np.asarray(self.quat_xyzw, dtype=np.float64)
        j = np.asarray(self.jaw_rad, dtype=np.float64)
        if ts.ndim != 1 or p.shape != (a, t, 3) or q.shape != (a, t, 4) or j.shape != (a, t):
            raise FormatError(
                f"prediction {self.key}: expected timestamp (T,), position (2,T,3), quat "
                f"(2,T,4), jaw (2,T); got {ts.shape}, {p.shape}, {q.shape}, {j.shape}"
            )
        for name, v in (("timestamp_s", ts), ("position_m", p), ("quat_xyzw", q), ("jaw_rad", j)):
            object.__setattr__(self, name, v)

    @classmethod
    def from_trajectory(cls, tr: Trajectory) -> Prediction:
        """The states of a :class:`~openh_kin.metrics.Trajectory` (invalid frames as NaN)."""
        v = tr.valid
        return cls(
            tr.key,
            tr.timestamp_s,
            np.where(v[..., None], tr.position_m, np.nan),
            np.where(v[..., None], tr.quat_xyzw, np.nan),
            np.where(v, tr.jaw_rad, np.nan),
        )


def write_predictions(
    path: str | os.PathLike[str],
    predictions: Sequence[Prediction] | Mapping[str, Prediction],
    *,
    method: str,
    force: bool = False,
) -> Path:
    """Write one method's predictions to an HDF5 file (atomic; ``force`` to overwrite).

    Raises:
        OutputExistsError: ``path`` exists and ``force`` is false.
        FormatError: Two predictions share a key.
    """
    import h5py

    from openh_kin.files import atomic_path, package_version

    preds = list(predictions.values()) if isinstance(predictions, Mapping) else list(predictions)
    keys = [p.key for p in preds]
    if len(set(keys)) != len(keys):
        raise FormatError(f"{path}: duplicate episode keys in predictions")
    with atomic_path(path, force=force) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["schema"] = PREDICTIONS_SCHEMA
        f.attrs["schema_version"] = PREDICTIONS_SCHEMA_VERSION
        f.attrs["method"] = method
        f.attrs["openh_kin_version"] = package_version()
        f.attrs["arms"] = ",".join(ARMS)
        f.attrs["quaternion_order"] = "xyzw"
        eps = f.create_group("episodes")
        for i, p in enumerate(sorted(preds, key=lambda x: x.key)):
            g = eps.create_group(f"{i:06d}")
            g.attrs["key"] = p.key
            g.create_dataset("timestamp_s", data=p.timestamp_s)
            g.create_dataset("position_m", data=p.position_m)
            g.create_dataset("quat_xyzw", data=p.quat_xyzw)
            g.create_dataset("jaw_rad", data=p.jaw_rad)
    return Path(path)


def read_predictions(path: str | os.PathLike[str]) -> tuple[str, dict[str, Prediction]]:
    """Read a predictions file: ``(method, {key: Prediction})``.

    Raises:
        DatasetNotFoundError: No such file.
        FormatError: Not a predictions file, a newer schema, or a malformed episode.
    """
    import h5py

    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"predictions file {p} does not exist")
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise FormatError(f"{p} is not an HDF5 predictions file: {exc}") from exc
    with f:
        if f.attrs.get("schema") != PREDICTIONS_SCHEMA:
            raise FormatError(
                f"{p}: schema is {f.attrs.get('schema')!r}, expected {PREDICTIONS_SCHEMA!r}"
            )
        ver = int(f.attrs.get("schema_version", -1))
        if not 1 <= ver <= PREDICTIONS_SCHEMA_VERSION:
            raise FormatError(
                f"{p}: schema_version {ver} is not supported (this openh-kin reads up to "
                f"{PREDICTIONS_SCHEMA_VERSION}); upgrade openh-kin"
            )
        if str(f.attrs.get("quaternion_order", "xyzw")) != "xyzw":
            raise FormatError(f"{p}: quaternion_order must be 'xyzw'")
        method = str(f.attrs.get("method", p.stem))
        out: dict[str, Prediction] = {}
        for name in sorted(f.get("episodes", {})):
            g = f["episodes"][name]
            key = str(g.attrs.get("key", name))
            try:
                out[key] = Prediction(
                    key,
                    g["timestamp_s"][()],
                    g["position_m"][()],
                    g["quat_xyzw"][()],
                    g["jaw_rad"][()],
                )
            except KeyError as exc:
                raise FormatError(f"{p}: episode {key} lacks dataset {exc}") from exc
        return method, out


def restrict_trajectory(tr: Trajectory, keep: NDArray[np.bool_]) -> Trajectory:
    """The frames of ``tr`` where ``keep (T,)`` is true; dropped frames open gaps."""
    from openh_kin.episode import Intervals

    k = np.asarray(keep, dtype=bool)
    if k.shape != (tr.n_frames,):
        raise FormatError(f"{tr.key}: keep mask {k.shape}, expected ({tr.n_frames},)")
    iv = Intervals(tr.interval_id).select(k)
    return Trajectory(
        tr.key,
        tr.timestamp_s[k],
        tr.position_m[:, k],
        tr.quat_xyzw[:, k],
        tr.jaw_rad[:, k],
        iv.interval_id,
        tr.valid[:, k],
    )


def align_predictions(
    predictions: Mapping[str, Prediction],
    references: Sequence[Trajectory],
    *,
    time_tol_s: float = 1e-4,
    full_frames: Mapping[str, NDArray[np.bool_]] | None = None,
) -> list[Trajectory]:
    """Predicted trajectories on the references' frames, in reference order.

    Args:
        predictions: ``{key: Prediction}`` of one method.
        references: Reference trajectories.
        time_tol_s: Largest accepted timestamp difference, seconds.
        full_frames: Optional ``{key: keep (T_full,)}`` when references were restricted with
            :func:`restrict_trajectory`: a prediction over all ``T_full`` frames is restricted
            the same way.

    Raises:
        FormatError: A reference episode has no prediction, or frame counts or timestamps
            differ (the message names the episode and the values).
    """
    missing = [r.key for r in references if r.key not in predictions]
    if missing:
        raise FormatError(
            f"{len(missing)} of {len(references)} episodes have no prediction, e.g. "
            f"{missing[:3]}; predict every test episode of the fold"
        )
    out = []
    for r in references:
        p = predictions[r.key]
        ts, pos, q, j = p.timestamp_s, p.position_m, p.quat_xyzw, p.jaw_rad
        keep = None if full_frames is None else full_frames.get(r.key)
        if keep is not None and ts.shape[0] == keep.shape[0] and ts.shape[0] != r.n_frames:
            ts, pos, q, j = ts[keep], pos[:, keep], q[:, keep], j[:, keep]
        if ts.shape[0] != r.n_frames:
            raise FormatError(
                f"{r.key}: prediction has {ts.shape[0]} frames, the reference {r.n_frames}"
            )
        if r.n_frames:
            dt = float(np.max(np.abs(ts - r.timestamp_s)))
            if not dt <= time_tol_s:
                i = int(np.argmax(np.abs(ts - r.timestamp_s)))
                raise FormatError(
                    f"{r.key}: prediction timestamp {ts[i]:.6f} s differs from the reference's "
                    f"{r.timestamp_s[i]:.6f} s at frame {i} (tolerance {time_tol_s} s); "
                    "predictions must use the reference timestamps"
                )
        out.append(Trajectory(r.key, r.timestamp_s, pos, q, j, r.interval_id))
    return out


# ---------------------------------------------------------------------------------------------
# evaluation
# ---------------------------------------------------------------------------------------------
@dataclass
class MethodResult:
    """Everything computed for one method."""

    name: str
    state: StateErrors
    motion: MotionErrors
    segmentation: Any = None  # SegmentationScores | None
    episode_f1_25: FloatArray | None = None  # (E,) micro F1@25 over both arms, percent
    group_map: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, float]:
        """Table values: state means, motion MAEs and mAP (percent)."""
        out = {m: self.state.mean(m) for m in StateErrors.METRICS}
        out.update({m: self.motion.mean(m) for m in MotionErrors.METRICS})
        out["map"] = self.segmentation.map if self.segmentation is not None else math.nan
        return out

    def coverage(self, metric: str) -> dict[str, int]:
        """How ``metric`` was scored, as counts.

        ``n_reference_defined`` (episodes the reference defines), ``n_scored``,
        ``n_prediction_undefined`` (left out: this method's prediction is undefined there) and
        ``frames_missing`` (reference frames excluded: prediction missing); the last two are 0
        for a complete prediction.
        """
        src: Any
        if metric in StateErrors.METRICS:
            src = self.state
        elif metric in MotionErrors.METRICS:
            src = self.motion
        else:
            raise KeyError(metric)
        return {
            "n_reference_defined": src.n_reference_defined(metric),
            "n_scored": src.n_scored(metric),
            "n_prediction_undefined": src.n_prediction_undefined(metric),
            "frames_missing": src.n_frames_missing(metric),
        }

    def incomplete(self, metric: str) -> bool:
        """Whether this method's ``metric`` covers less than the reference defines."""
        if metric not in (*StateErrors.METRICS, *MotionErrors.METRICS):
            return False
        c = self.coverage(metric)
        return c["n_prediction_undefined"] > 0 or c["frames_missing"] > 0

    def episode_values(self, metric: str) -> FloatArray:
        """``(E,)`` per-episode values of ``metric`` (``nan`` where excluded)."""
        if metric in StateErrors.METRICS:
            return self.state.episode(metric)
        if metric in MotionErrors.METRICS:
            return np.asarray(getattr(self.motion, metric), dtype=np.float64)
        if metric == "f1_25" and self.episode_f1_25 is not None:
            return self.episode_f1_25
        raise KeyError(metric)


@dataclass
class EvaluationReport:
    """Results of :func:`evaluate`: per method, per episode, per group."""

    keys: tuple[str, ...]
    groups: tuple[str, ...]
    methods: dict[str, MethodResult]
    parameters: dict[str, Any]
    classifier_ceiling: Any = None  # SegmentationScores on recorded test kinematics

    def tidy_rows(self) -> list[dict[str, Any]]:
        """One row per (method, episode, arm, metric): the tidy table written as CSV.

        ``arm`` is ``psm1``, ``psm2`` or ``episode`` (the paper's episode value: state errors
        averaged over arms, motion indicators averaged over arms before the absolute error).
        """
        rows: list[dict[str, Any]] = []
        for m in self.methods.values():
            per_arm: dict[str, FloatArray] = {k: getattr(m.state, k) for k in StateErrors.METRICS}
            ri, pi = m.motion.reference, m.motion.prediction
            for name, attr, scale in (
                ("path_cm", "path_m", 100.0),
                ("speed_cm_s", "speed_m_s", 100.0),
                ("ldj", "ldj", 1.0),
                ("closures", "closures", 1.0),
            ):
                per_arm[name] = scale * np.abs(getattr(pi, attr) - getattr(ri, attr))
            for i, key in enumerate(self.keys):
                for metric, arr in per_arm.items():
                    for a, arm in enumerate(ARMS):
                        rows.append(_row(m.name, key, self.groups[i], arm, metric, arr[i, a]))
                    rows.append(
                        _row(
                            m.name,
                            key,
                            self.groups[i],
                            "episode",
                            metric,
                            m.episode_values(metric)[i],
                        )
                    )
                if m.episode_f1_25 is not None:
                    rows.append(
                        _row(m.name, key, self.groups[i], "episode", "f1_25", m.episode_f1_25[i])
                    )
        return rows

    def group_table(self, method: str) -> dict[str, dict[str, tuple[float, int]]]:
        """``{group: {metric: (value, n)}}`` for one method (``map`` per group too)."""
        m = self.methods[method]
        out: dict[str, dict[str, tuple[float, int]]] = {}
        g = np.array(self.groups)
        for grp in sorted(set(self.groups)):
            sel = g == grp
            d: dict[str, tuple[float, int]] = {}
            for metric in (*StateErrors.METRICS, *MotionErrors.METRICS):
                v = m.episode_values(metric)[sel]
                v = v[np.isfinite(v)]
                d[metric] = (float(v.mean()) if v.size else math.nan, int(v.size))
            if grp in m.group_map:
                d["map"] = (m.group_map[grp], int(sel.sum()))
            out[grp] = d
        return out

    def worst_group(self, method: str) -> dict[str, tuple[str, float]]:
        """Per metric, the group with the largest error (smallest mAP)."""
        table = self.group_table(method)
        out: dict[str, tuple[str, float]] = {}
        metrics = {k for d in table.values() for k in d}
        for metric in sorted(metrics):
            vals = [
                (grp, d[metric][0])
                for grp, d in table.items()
                if metric in d and math.isfinite(d[metric][0])
            ]
            if vals:
                pick = min if metric == "map" else max
                out[metric] = pick(vals, key=lambda x: x[1])
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no per-episode rows)."""
        methods: dict[str, Any] = {}
        for name, m in self.methods.items():
            methods[name] = {
                "summary": _clean(m.summary()),
                "n_episodes": len(self.keys),
                "n_excluded_state": m.state.n_excluded,
                "n_reference_defined": {
                    k: int(v.sum()) for k, v in m.motion.reference_defined.items()
                },
                "n_prediction_undefined": {
                    k: int(v.sum()) for k, v in m.motion.prediction_undefined.items()
                },
                "coverage": {
                    k: m.coverage(k) for k in (*StateErrors.METRICS, *MotionErrors.METRICS)
                },
                "segmentation": (
                    _clean(m.segmentation.to_dict()) if m.segmentation is not None else None
                ),
                "groups": {
                    g: {k: {"value": _num(v[0]), "n": v[1]} for k, v in d.items()}
                    for g, d in self.group_table(name).items()
                },
                "worst_group": {
                    k: {"group": g, "value": _num(v)}
                    for k, (g, v) in self.worst_group(name).items()
                },
            }
        return {
            "episodes": list(self.keys),
            "methods": methods,
            "classifier_on_recorded": (
                _clean(self.classifier_ceiling.to_dict())
                if self.classifier_ceiling is not None
                else None
            ),
        }


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _clean(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return _num(float(obj))
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _row(method: str, key: str, group: str, arm: str, metric: str, value: float) -> dict[str, Any]:
    return {
        "method": method,
        "episode": key,
        "group": group,
        "arm": arm,
        "metric": metric,
        "value": float(value) if math.isfinite(value) else math.nan,
    }


def evaluate(
    references: Sequence[Trajectory],
    methods: Mapping[str, Sequence[Trajectory]],
    jaw_threshold_rad: float,
    *,
    segmenter: Any = None,
    groups: Sequence[str] | None = None,
    hysteresis_rad: float | None = None,
    calibration_s: float = CALIBRATION_S,
    min_frames: int = LDJ_MIN_FRAMES,
    ldj_combine: str = "duration_weighted",
    allow_missing: bool = False,
    sources: Mapping[str, str] | None = None,
) -> EvaluationReport:
    """Evaluate each method's reconstructions against the references.

    What is scored (reference indicators, reference-defined episodes and arms, segmentation
    frames) depends on the references only, identically for every method. A prediction with a
    missing frame (NaN position, quaternion or jaw, or a zero quaternion, where the reference
    is valid and finite) is an error unless ``allow_missing``; with it, such frames are left
    out of that method's metrics, counted per method and column (``StateErrors`` /
    ``MotionErrors`` ``frames_missing``, ``prediction_undefined``) and marked ``†`` (and never
    bold) in :func:`render_markdown`.

    Args:
        references: Recorded test trajectories.
        methods: ``{method name: trajectories}``, each aligned with ``references``
            (:func:`align_predictions`).
        jaw_threshold_rad: Training-derived closure threshold (use the segmenter's thresholds
            when there is one, so closures and classes share it).
        segmenter: Optional trained :class:`~openh_kin.segmentation.MotionSegmenter`; without
            it, segmentation scores are not computed.
        groups: Optional ``(E,)`` group (setting, task or leaf) of each episode; default "all".
        hysteresis_rad: Closure hysteresis; default the segmenter's, else the metrics default.
        calibration_s: Calibration interval length.
        min_frames: LDJ minimum interval length.
        ldj_combine: LDJ interval combination (see
            :func:`~openh_kin.metrics.log_dimensionless_jerk`).
        allow_missing: Score predictions with missing frames on their predicted frames.
        sources: Optional ``{method: file}`` named in the missing-frames error.

    Returns:
        :class:`EvaluationReport`.

    Raises:
        FormatError: A method is missing frames and ``allow_missing`` is false (the message
            names the method and file, the episode, the arm and the frame count).
    """
    from openh_kin.metrics import check_no_missing_predictions

    if not allow_missing:
        for name, preds in methods.items():
            src = (sources or {}).get(name)
            check_no_missing_predictions(
                preds, references, method=f"{name} ({src})" if src else name
            )
    keys = tuple(r.key for r in references)
    grp = tuple(groups) if groups is not None else tuple("all" for _ in keys)
    if len(grp) != len(keys):
        raise FormatError(f"{len(grp)} groups for {len(keys)} episodes")
    from openh_kin.metrics import DEFAULT_HYSTERESIS_RAD

    hyst = hysteresis_rad
    if hyst is None:
        hyst = (
            segmenter.thresholds.hysteresis_rad if segmenter is not None else DEFAULT_HYSTERESIS_RAD
        )
    ref_labels = None
    ceiling = None
    if segmenter is not None:
        from openh_kin.segmentation import segmentation_scores, trajectory_classes

        ref_labels = [trajectory_classes(r, segmenter.thresholds) for r in references]
        rec = segmenter.predict(list(references))
        rp, rr, riv = _seq_lists(rec, ref_labels, references)
        ceiling = segmentation_scores(rp, rr, interval_ids=riv)
    results: dict[str, MethodResult] = {}
    for name, preds in methods.items():
        st = state_errors(preds, references, calibration_s=calibration_s, allow_missing=True)
        mo = motion_errors(
            preds,
            references,
            jaw_threshold_rad,
            hysteresis_rad=hyst,
            min_frames=min_frames,
            combine=ldj_combine,
            allow_missing=True,  # checked above, with the method's name
        )
        res = MethodResult(name, st, mo)
        if segmenter is not None and ref_labels is not None:
            from openh_kin.segmentation import f1_at_overlaps, segmentation_scores, temporal_map

            # identical frames for every method: the reference's usable frames
            seg_in = [
                Trajectory(
                    p.key,
                    p.timestamp_s,
                    p.position_m,
                    p.quat_xyzw,
                    p.jaw_rad,
                    r.interval_id,
                    r.frame_ok(),
                )
                for p, r in zip(preds, references, strict=True)
            ]
            out = segmenter.predict(seg_in)
            p, r, iv = _seq_lists(out, ref_labels, references)
            res.segmentation = segmentation_scores(p, r, interval_ids=iv)
            f1 = np.full(len(keys), np.nan)
            for i in range(len(keys)):
                sl = slice(2 * i, 2 * i + 2)
                if any(np.any(x != -1) for x in r[sl]):
                    f1[i] = f1_at_overlaps(
                        [x[0] for x in p[sl]], r[sl], (0.25,), interval_ids=iv[sl]
                    )[0.25]
            res.episode_f1_25 = f1
            g = np.repeat(np.array(grp), 2)
            for gname in sorted(set(grp)):
                idx = np.flatnonzero(g == gname)
                det = temporal_map(
                    [p[k] for k in idx], [r[k] for k in idx], interval_ids=[iv[k] for k in idx]
                )
                res.group_map[gname] = 100.0 * det.mean
        results[name] = res
    params = {
        "jaw_threshold_rad": jaw_threshold_rad,
        "hysteresis_rad": hyst,
        "calibration_s": calibration_s,
        "ldj_min_frames": min_frames,
        "ldj_combine": ldj_combine,
        "allow_missing": allow_missing,
        "motion_thresholds": segmenter.thresholds.to_dict() if segmenter is not None else None,
    }
    return EvaluationReport(keys, grp, results, params, ceiling)


def _seq_lists(
    out: Sequence[Sequence[tuple[Any, Any]]],
    ref_labels: Sequence[NDArray[np.int64]],
    refs: Sequence[Trajectory],
) -> tuple[list[tuple[Any, Any]], list[NDArray[np.int64]], list[NDArray[np.int64]]]:
    p, r, iv = [], [], []
    for i, tr in enumerate(refs):
        for a in range(len(ARMS)):
            p.append(out[i][a])
            r.append(ref_labels[i][a])
            iv.append(tr.interval_id)
    return p, r, iv


# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------
def _fmt(v: float, decimals: int) -> str:
    return f"{v:.{decimals}f}" if math.isfinite(v) else "n/a"


def _table(
    report: EvaluationReport, columns: Sequence[tuple[str, str, str, int]], first: str
) -> list[str]:
    vals = {n: m.summary() for n, m in report.methods.items()}
    # a value that covers less than the reference defines (missing predictions) is marked and
    # never ranked, so a method cannot win a column by skipping frames
    partial = {
        n: {metric for metric, *_ in columns if m.incomplete(metric)}
        for n, m in report.methods.items()
    }
    best: dict[str, float] = {}
    for metric, *_ in columns:
        finite = [
            v[metric]
            for n, v in vals.items()
            if math.isfinite(v[metric]) and metric not in partial[n]
        ]
        if finite:
            best[metric] = max(finite) if metric == "map" else min(finite)
    head = [first] + [f"{h} {'↑' if m == 'map' else '↓'}" for m, h, _, _ in columns]
    units = [""] + [u for _, _, u, _ in columns]
    lines = [
        "| " + " | ".join(head) + " |",
        "| " + " | ".join(units) + " |",
        "|" + "---|" + "---:|" * len(columns),
    ]
    for name, v in vals.items():
        cells = [name]
        for metric, _, _, dec in columns:
            s = _fmt(v[metric], dec)
            if metric in partial[name]:
                s += " †"
            elif (
                metric in best
                and math.isfinite(v[metric])
                and round(v[metric], dec) == round(best[metric], dec)
                and len(vals) > 1
            ):
                s = f"**{s}**"
            cells.append(s)
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def render_markdown(report: EvaluationReport, *, title: str = "") -> str:
    """Markdown: Table 2 (state reconstruction), Table 5 (downstream), groups and counts."""
    n = len(report.keys)
    out: list[str] = []
    if title:
        out += [f"# {title}", ""]
    out += [f"## Instrument-state reconstruction ({n} episodes)", ""]
    out += _table(report, STATE_COLUMNS, "Method")
    out += [""]
    has_seg = any(m.segmentation is not None for m in report.methods.values())
    cols = DOWNSTREAM_COLUMNS if has_seg else DOWNSTREAM_COLUMNS[:3]
    out += ["## Downstream analysis", ""]
    out += _table(report, cols, "Reconstruction")
    out += [""]
    notes = []
    for name, m in report.methods.items():
        if m.state.n_excluded:
            notes.append(
                f"{name}: {m.state.n_excluded} of {n} episodes excluded from the state metrics "
                "(empty calibration or scoring interval)."
            )
        rig = m.state.reference_defined["rigid_cm"]
        short = int((m.state.reference_defined["calibrated_cm"] & ~rig).sum())
        if short:
            notes.append(
                f"{name}: {short} episode arms have fewer than 3 scoring frames and are left out "
                "of the rigid metric (degenerate Kabsch fit)."
            )
        for metric, header, *_ in (*STATE_COLUMNS, *DOWNSTREAM_COLUMNS[:3]):
            if m.incomplete(metric):
                c = m.coverage(metric)
                notes.append(
                    f"† {name}, {header}: scored on {c['n_scored']} of "
                    f"{c['n_reference_defined']} reference-defined episodes "
                    f"({c['n_prediction_undefined']} left out: prediction undefined); "
                    f"{c['frames_missing']} reference frames excluded (prediction missing, "
                    "--allow-missing). Not ranked."
                )
        rd = {k: int(v.sum()) for k, v in m.motion.reference_defined.items()}
        pu = {k: int(v.sum()) for k, v in m.motion.prediction_undefined.items()}
        notes.append(
            f"{name}: LDJ over {rd['ldj']} reference-defined episodes"
            + (f" ({pu['ldj']} undefined for this method, left out)" if pu["ldj"] else "")
            + f"; path over {rd['path_cm']}, speed over {rd['speed_cm_s']}, closures over "
            f"{rd['closures']}."
        )
    if report.classifier_ceiling is not None:
        c = report.classifier_ceiling
        notes.append(
            f"The MS-TCN classifier on the recorded test kinematics: mAP {c.map:.2f}%, "
            f"accuracy {c.accuracy:.2f}%, F1@25 {c.f1[0.25]:.2f}%, edit {c.edit:.2f}."
        )
    out += [f"- {s}" for s in notes] + [""]
    if has_seg:
        out += ["## Motion segmentation details", ""]
        out += [
            "| Reconstruction | mAP % | F1@10 | F1@25 | F1@50 | Edit | Acc. % |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for name, m in report.methods.items():
            s = m.segmentation
            if s is None:
                continue
            out.append(
                f"| {name} | {s.map:.2f} | {s.f1[0.1]:.2f} | {s.f1[0.25]:.2f} | "
                f"{s.f1[0.5]:.2f} | {s.edit:.2f} | {s.accuracy:.2f} |"
            )
        out += [""]
    groups = sorted(set(report.groups))
    if len(groups) > 1:
        out += ["## Per group", ""]
        metrics = [c for c in (*STATE_COLUMNS, *DOWNSTREAM_COLUMNS)]
        for name in report.methods:
            table = report.group_table(name)
            out += [f"### {name}", ""]
            shown = [c for c in metrics if any(c[0] in d for d in table.values())]
            out.append(
                "| Group | n | "
                + " | ".join(f"{h} ({u})" if u else h for _, h, u, _ in shown)
                + " |"
            )
            out.append("|---|---:|" + "---:|" * len(shown))
            for g in groups:
                d = table[g]
                n_g = int(sum(1 for x in report.groups if x == g))
                cells = [_fmt(d[m][0], dec) if m in d else "n/a" for m, _, _, dec in shown]
                out.append(f"| {g} | {n_g} | " + " | ".join(cells) + " |")
            worst = report.worst_group(name)
            out.append(
                "| **worst group** | | "
                + " | ".join(
                    f"{worst[m][0]}: {_fmt(worst[m][1], dec)}" if m in worst else "n/a"
                    for m, _, _, dec in shown
                )
                + " |"
            )
            out.append("")
    return "\n".join(out)


def write_tidy_csv(
    report: EvaluationReport, path: str | os.PathLike[str], *, force: bool = False
) -> Path:
    """Write :meth:`EvaluationReport.tidy_rows` as CSV (atomic)."""
    from openh_kin.files import atomic_write_text

    buf = io.StringIO()
    w = csv.DictWriter(
        buf,
        fieldnames=["method", "episode", "group", "arm", "metric", "value"],
        lineterminator="\n",
    )
    w.writeheader()
    for row in report.tidy_rows():
        row = dict(row)
        row["value"] = "" if not math.isfinite(row["value"]) else repr(row["value"])
        w.writerow(row)
    return atomic_write_text(path, buf.getvalue(), force=force)


def write_summary_csv(
    report: EvaluationReport, path: str | os.PathLike[str], *, force: bool = False
) -> Path:
    """Write one row per method with every table value (atomic).

    After the values: ``n_scored_<metric>`` (episodes scored) and ``frames_missing_<metric>``
    (reference frames excluded for missing predictions) per error column.
    """
    from openh_kin.files import atomic_write_text

    cols = [c[0] for c in (*STATE_COLUMNS, *DOWNSTREAM_COLUMNS)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    counted = [c for c in cols if c != "map"]
    w.writerow(
        [
            "method",
            "n_episodes",
            *cols,
            *(f"n_scored_{c}" for c in counted),
            *(f"frames_missing_{c}" for c in counted),
        ]
    )
    for name, m in report.methods.items():
        s = m.summary()
        w.writerow(
            [
                name,
                len(report.keys),
                *("" if not math.isfinite(s[c]) else repr(s[c]) for c in cols),
                *(m.coverage(c)["n_scored"] for c in counted),
                *(m.coverage(c)["frames_missing"] for c in counted),
            ]
        )
    return atomic_write_text(path, buf.getvalue(), force=force)


# ---------------------------------------------------------------------------------------------
# plots (matplotlib, optional)
# ---------------------------------------------------------------------------------------------
def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise FormatError(
            "plots need matplotlib: pip install 'openh-kin[vision]' (or matplotlib)"
        ) from exc
    return plt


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
    """Paired per-episode errors (Fig. 4 d-f): ``baseline`` on x, ``method`` on y.

    Points are episodes coloured by group; diamonds mark group means; the diagonal is equal
    error (points below it favour ``method``). Axes are linear up to ``linthresh`` (default 1
    for degrees, 0.01 for cm, else 0.1) and logarithmic above it (matplotlib ``symlog``).
    """
    from openh_kin.files import atomic_path

    plt = _pyplot()
    x = report.methods[baseline].episode_values(metric)
    y = report.methods[method].episode_values(metric)
    if linthresh is None:
        linthresh = 1.0 if metric.endswith("_deg") else 0.01 if "_cm" in metric else 0.1
    fig, ax = plt.subplots(figsize=(4.0, 4.0))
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
    fig.tight_layout()
    with atomic_path(path, force=force) as tmp:
        fig.savefig(tmp, format="png", dpi=150)
    plt.close(fig)
    return Path(path)


def plot_trajectory(
    reference: Trajectory,
    predictions: Mapping[str, Trajectory],
    path: str | os.PathLike[str],
    *,
    arm: int = 0,
    calibration_s: float = CALIBRATION_S,
    force: bool = False,
) -> Path:
    """State traces of one arm (Fig. 4 a-c): distance, rotation and jaw over time.

    Distance and rotation are displacements from the recorded initial state; predicted
    positions get the first-second translation calibration first.
    """
    from openh_kin.files import atomic_path
    from openh_kin.metrics import orientation_error_deg

    plt = _pyplot()
    t = reference.timestamp_s
    c, _ = calibration_masks(t, calibration_s)
    ok = reference.frame_ok()[arm]
    p0 = reference.position_m[arm][ok][0] if ok.any() else np.zeros(3)
    q0 = reference.quat_xyzw[arm][ok][0] if ok.any() else np.array([0, 0, 0, 1.0])
    fig, axes = plt.subplots(3, 1, figsize=(6.0, 5.0), sharex=True)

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
        style = {"color": "black", "lw": 1.5} if k == 0 else {"color": f"C{k - 1}", "lw": 1.0}
        axes[0].plot(t, d, label=name, **style)
        axes[1].plot(t, r, **style)
        axes[2].plot(t, j, **style)
    axes[0].set_ylabel("distance (cm)")
    axes[1].set_ylabel("rotation (deg)")
    axes[2].set_ylabel("jaw (deg)")
    axes[2].set_xlabel("time (s)")
    axes[0].legend(fontsize=7)
    axes[0].set_title(f"{reference.key} {ARMS[arm]}", fontsize=8)
    fig.tight_layout()
    with atomic_path(path, force=force) as tmp:
        fig.savefig(tmp, format="png", dpi=150)
    plt.close(fig)
    return Path(path)
