"""Evaluation reports as files: the paper's Tables 2 and 5 in Markdown, CSV and summary JSON.

Renders an :class:`~openh_kin.evaluate.EvaluationReport`: :func:`render_markdown` gives Table 2
(``tab:main``, state reconstruction) and Table 5 (``tab:downstream``) layouts with the best value
of each column in bold (complete methods only; a value computed with excluded frames is marked
``†`` and never ranked), segmentation details, per-group tables with ``n`` and the worst group;
:func:`write_tidy_csv` one row per method, episode, arm and metric; :func:`write_summary_csv` one
row per method; :func:`summary_dict` is the body of ``summary.json`` (schema :data:`EVALUATION`,
read back and validated with :func:`read_summary`). Every file is written atomically
(:mod:`openh_kin.files`).
"""

from __future__ import annotations

import csv
import functools
import io
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.episode import ARMS
from openh_kin.files import Schema, atomic_write_text, validate_model
from openh_kin.metrics import MotionErrors, StateErrors

if TYPE_CHECKING:
    from openh_kin.evaluate import EvaluationReport

__all__ = [
    "DOWNSTREAM_COLUMNS",
    "EVALUATION",
    "EVALUATION_SCHEMA",
    "STATE_COLUMNS",
    "read_summary",
    "render_markdown",
    "summary_dict",
    "tidy_rows",
    "write_summary_csv",
    "write_tidy_csv",
]

EVALUATION = Schema("openh_kin.evaluation", 1)
"""Schema of ``summary.json`` (:meth:`openh_kin.evaluate.FoldEvaluation.write`)."""
EVALUATION_SCHEMA = EVALUATION.id
EVALUATION_SCHEMA_VERSION = EVALUATION.version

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
        ceil = report.classifier_ceiling
        notes.append(
            f"The MS-TCN classifier on the recorded test kinematics: mAP {ceil.map:.2f}%, "
            f"accuracy {ceil.accuracy:.2f}%, F1@25 {ceil.f1[0.25]:.2f}%, edit {ceil.edit:.2f}."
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
# tidy rows and the summary JSON
# ---------------------------------------------------------------------------------------------
def tidy_rows(report: EvaluationReport) -> list[dict[str, Any]]:
    """One row per (method, episode, arm, metric): the tidy table :func:`write_tidy_csv` writes.

    ``arm`` is ``psm1``, ``psm2`` or ``episode`` (the paper's episode value: state errors
    averaged over arms, motion indicators averaged over arms before the absolute error).
    """
    rows: list[dict[str, Any]] = []
    for m in report.methods.values():
        per_arm: dict[str, FloatArray] = {k: getattr(m.state, k) for k in StateErrors.METRICS}
        ri, pi = m.motion.reference, m.motion.prediction
        for name, attr, scale in (
            ("path_cm", "path_m", 100.0),
            ("speed_cm_s", "speed_m_s", 100.0),
            ("ldj", "ldj", 1.0),
            ("closures", "closures", 1.0),
        ):
            per_arm[name] = scale * np.abs(getattr(pi, attr) - getattr(ri, attr))
        for i, key in enumerate(report.keys):
            for metric, arr in per_arm.items():
                for a, arm in enumerate(ARMS):
                    rows.append(_row(m.name, key, report.groups[i], arm, metric, arr[i, a]))
                rows.append(
                    _row(
                        m.name,
                        key,
                        report.groups[i],
                        "episode",
                        metric,
                        m.episode_values(metric)[i],
                    )
                )
            if m.episode_f1_25 is not None:
                rows.append(
                    _row(m.name, key, report.groups[i], "episode", "f1_25", m.episode_f1_25[i])
                )
    return rows


def summary_dict(report: EvaluationReport) -> dict[str, Any]:
    """JSON-ready summary of a report, no per-episode rows: the body of ``summary.json``."""
    methods: dict[str, Any] = {}
    for name, m in report.methods.items():
        methods[name] = {
            "summary": _clean(m.summary()),
            "n_episodes": len(report.keys),
            "n_excluded_state": m.state.n_excluded,
            "n_reference_defined": {k: int(v.sum()) for k, v in m.motion.reference_defined.items()},
            "n_prediction_undefined": {
                k: int(v.sum()) for k, v in m.motion.prediction_undefined.items()
            },
            "coverage": {k: m.coverage(k) for k in (*StateErrors.METRICS, *MotionErrors.METRICS)},
            "segmentation": (
                _clean(m.segmentation.to_dict()) if m.segmentation is not None else None
            ),
            "groups": {
                g: {k: {"value": _num(v[0]), "n": v[1]} for k, v in d.items()}
                for g, d in report.group_table(name).items()
            },
            "worst_group": {
                k: {"group": g, "value": _num(v)} for k, (g, v) in report.worst_group(name).items()
            },
        }
    return {
        "episodes": list(report.keys),
        "methods": methods,
        "classifier_on_recorded": (
            _clean(report.classifier_ceiling.to_dict())
            if report.classifier_ceiling is not None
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


def read_summary(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a ``summary.json`` written by :meth:`~openh_kin.evaluate.FoldEvaluation.write`.

    Returns:
        The whole object: the provenance header (``parameters``, ``inputs``), ``episodes`` and
        per method ``summary`` (table values, ``null`` where undefined), ``coverage``,
        ``groups``, ``worst_group`` and ``segmentation``.

    Raises:
        DatasetNotFoundError: No such file.
        FormatError: Not an evaluation summary, a newer version, or a malformed field (named
            by its location, e.g. ``methods.Ours.coverage.ldj.n_scored``).
    """
    obj = EVALUATION.read_json(path)
    validate_model(_summary_model(), obj, where=str(path))
    return obj


@functools.cache
def _summary_model() -> Any:
    """The pydantic model of ``summary.json`` (built on first use, so pydantic loads lazily)."""
    from pydantic import BaseModel, ConfigDict

    class Coverage(BaseModel):
        n_reference_defined: int
        n_scored: int
        n_prediction_undefined: int
        frames_missing: int

    class GroupValue(BaseModel):
        value: float | None
        n: int

    class WorstGroup(BaseModel):
        group: str
        value: float | None

    class MethodSummary(BaseModel):
        model_config = ConfigDict(extra="allow")
        summary: dict[str, float | None]
        n_episodes: int
        n_excluded_state: int
        coverage: dict[str, Coverage]
        groups: dict[str, dict[str, GroupValue]]
        worst_group: dict[str, WorstGroup]
        segmentation: dict[str, Any] | None

    class Summary(BaseModel):
        model_config = ConfigDict(extra="allow")
        parameters: dict[str, Any]
        inputs: dict[str, Any]
        episodes: list[str]
        methods: dict[str, MethodSummary]
        classifier_on_recorded: dict[str, Any] | None

    return Summary
