"""Evaluate reconstructions against recorded states: the paper's Tables 2 and 5, tidy results.

This is the library behind ``openh-kin evaluate``. :func:`evaluate` takes reference
trajectories (recorded states, :meth:`~openh_kin.trajectory.Trajectory.from_episode`) and, per
method, predicted states on the same frames; it computes every state metric and motion
indicator of :mod:`openh_kin.metrics` and, given a trained
:class:`~openh_kin.models.mstcn.MotionSegmenter`, the motion-segmentation scores, into an
:class:`EvaluationReport` (per method, per episode, per group with ``n=`` and the worst group).
:func:`evaluate_fold` does the whole ``openh-kin evaluate`` job for one fold of a splits file:
episode selection, manifest restriction, reading references and predictions files, thresholds
and classifier from the fold's training episodes.

Related modules: :mod:`openh_kin.predictions` (the HDF5 predictions file),
:mod:`openh_kin.report` (Markdown and CSV), :mod:`openh_kin.plots` (Fig. 4). Their public names
are re-exported here. Importing this module does not import torch (only training or loading a
classifier does).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.episode import ARMS, Episode, Intervals
from openh_kin.errors import ArgumentError, FormatError, SplitError
from openh_kin.files import check_output, hash_file
from openh_kin.metrics import (
    CALIBRATION_S,
    DEFAULT_HYSTERESIS_RAD,
    IGNORE,
    LDJ_MIN_FRAMES,
    MotionErrors,
    SegmentationScores,
    StateErrors,
    check_no_missing_predictions,
    f1_at_overlaps,
    jaw_threshold_from_trajectories,
    motion_errors,
    segmentation_scores,
    state_errors,
    temporal_map,
    trajectory_classes,
)
from openh_kin.plots import plot_fold, plot_paired_errors, plot_trajectory
from openh_kin.predictions import (
    PREDICTIONS,
    PREDICTIONS_SCHEMA,
    PREDICTIONS_SCHEMA_VERSION,
    Prediction,
    align_predictions,
    read_predictions,
    write_predictions,
)
from openh_kin.report import (
    DOWNSTREAM_COLUMNS,
    EVALUATION,
    EVALUATION_SCHEMA,
    EVALUATION_SCHEMA_VERSION,
    STATE_COLUMNS,
    read_summary,
    render_markdown,
    summary_dict,
    tidy_rows,
    write_summary_csv,
    write_tidy_csv,
)
from openh_kin.trajectory import Trajectory

if TYPE_CHECKING:
    from openh_kin.cohorts import Cohort
    from openh_kin.manifests import EpisodeManifest
    from openh_kin.models.mstcn import MotionSegmenter, MSTCNConfig
    from openh_kin.splits import Splits

__all__ = [
    "DOWNSTREAM_COLUMNS",
    "EVALUATION",
    "EVALUATION_SCHEMA",
    "EVALUATION_SCHEMA_VERSION",
    "OUTPUT_FILES",
    "PREDICTIONS",
    "PREDICTIONS_SCHEMA",
    "PREDICTIONS_SCHEMA_VERSION",
    "STATE_COLUMNS",
    "EvaluationReport",
    "FoldEvaluation",
    "MethodResult",
    "Prediction",
    "align_predictions",
    "evaluate",
    "evaluate_fold",
    "plot_fold",
    "plot_paired_errors",
    "plot_trajectory",
    "read_predictions",
    "read_summary",
    "render_markdown",
    "restrict_trajectory",
    "retained_rows",
    "summary_dict",
    "tidy_rows",
    "write_predictions",
    "write_summary_csv",
    "write_tidy_csv",
]

OUTPUT_FILES: tuple[str, ...] = ("tables.md", "episodes.csv", "summary.csv", "summary.json")
"""What :meth:`FoldEvaluation.write` puts in its output folder."""

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


# ---------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------
@dataclass
class MethodResult:
    """Everything computed for one method."""

    name: str
    state: StateErrors
    motion: MotionErrors
    segmentation: SegmentationScores | None = None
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
    classifier_ceiling: SegmentationScores | None = None  # on the recorded test kinematics

    def tidy_rows(self) -> list[dict[str, Any]]:
        """One row per (method, episode, arm, metric) (:func:`openh_kin.report.tidy_rows`)."""
        return tidy_rows(self)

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
        """JSON-ready summary, no per-episode rows (:func:`openh_kin.report.summary_dict`)."""
        return summary_dict(self)


def evaluate(
    references: Sequence[Trajectory],
    methods: Mapping[str, Sequence[Trajectory]],
    jaw_threshold_rad: float,
    *,
    segmenter: MotionSegmenter | None = None,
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
        segmenter: Optional trained :class:`~openh_kin.models.mstcn.MotionSegmenter`; without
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
    if not allow_missing:
        for name, preds in methods.items():
            src = (sources or {}).get(name)
            check_no_missing_predictions(
                preds, references, method=f"{name} ({src})" if src else name
            )
    keys = tuple(r.key for r in references)
    grp = tuple(groups) if groups is not None else tuple("all" for _ in keys)
    if len(grp) != len(keys):
        raise ArgumentError(f"{len(grp)} groups for {len(keys)} episodes")
    hyst = hysteresis_rad
    if hyst is None:
        hyst = (
            segmenter.thresholds.hysteresis_rad if segmenter is not None else DEFAULT_HYSTERESIS_RAD
        )
    ref_labels = None
    ceiling = None
    if segmenter is not None:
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
                if any(np.any(x != IGNORE) for x in r[sl]):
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
# references restricted to retained frames
# ---------------------------------------------------------------------------------------------
def restrict_trajectory(tr: Trajectory, keep: NDArray[np.bool_]) -> Trajectory:
    """The frames of ``tr`` where ``keep (T,)`` is true; dropped frames open gaps.

    Raises:
        ArgumentError: ``keep`` is not a ``(T,)`` mask of ``tr``'s frames.
    """
    k = np.asarray(keep, dtype=bool)
    if k.shape != (tr.n_frames,):
        raise ArgumentError(f"{tr.key}: keep mask {k.shape}, expected ({tr.n_frames},)")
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


def retained_rows(episode: Episode, intervals: Sequence[tuple[int, int]]) -> BoolArray:
    """``(T,)`` rows of ``episode`` whose frame index lies in a retained interval.

    An interval manifest (:func:`openh_kin.manifests.load_manifest`) gives half-open
    ``[start, stop)`` intervals in **frame indices** (``episode.frame_index``), not row
    positions: after a recording gap the two differ (the frame index jumps over the dropped
    frames, the rows do not).
    """
    fi = episode.frame_index
    keep = np.zeros(fi.shape[0], dtype=bool)
    for start, stop in intervals:
        keep |= (fi >= start) & (fi < stop)
    return keep


# ---------------------------------------------------------------------------------------------
# one fold of a splits file: what ``openh-kin evaluate`` runs
# ---------------------------------------------------------------------------------------------
@dataclass
class FoldEvaluation:
    """Everything :func:`evaluate_fold` computed for one fold, ready to be written.

    Attributes:
        report: The per-method results.
        cohort: Cohort name.
        fold: The test fold.
        references: Recorded test trajectories (restricted to retained frames).
        methods: ``{method: trajectories aligned with references}``.
        segmenter: The motion classifier used (trained or loaded), or ``None``.
        trained_segmenter: Whether ``segmenter`` was trained here (else loaded or absent).
        parameters: What ``summary.json`` records as parameters.
        inputs: What ``summary.json`` records as inputs (paths and hashes).
    """

    report: EvaluationReport
    cohort: str
    fold: int
    references: list[Trajectory]
    methods: dict[str, list[Trajectory]]
    segmenter: MotionSegmenter | None
    trained_segmenter: bool
    parameters: dict[str, Any]
    inputs: dict[str, Any]

    @property
    def title(self) -> str:
        """``"<cohort>, fold <k>"``, the title of the tables."""
        return f"{self.cohort}, fold {self.fold}"

    def markdown(self) -> str:
        """The tables (:func:`~openh_kin.report.render_markdown`) under :attr:`title`."""
        return render_markdown(self.report, title=self.title)

    def write(self, out: str | os.PathLike[str], *, force: bool = False) -> dict[str, Path]:
        """Write :data:`OUTPUT_FILES` into folder ``out`` (created); each file atomically.

        ``tables.md`` (Markdown), ``episodes.csv`` (tidy), ``summary.csv`` (one row per method)
        and ``summary.json`` (schema :data:`EVALUATION`, with :attr:`parameters` and
        :attr:`inputs`). Nothing is written when one of them exists and ``force`` is false.

        Raises:
            OutputExistsError: An output exists and ``force`` is false.
        """
        from openh_kin.files import atomic_write_text

        folder = Path(out)
        paths = {name: check_output(folder / name, force) for name in OUTPUT_FILES}
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(paths["tables.md"], self.markdown() + "\n", force=force)
        write_tidy_csv(self.report, paths["episodes.csv"], force=force)
        write_summary_csv(self.report, paths["summary.csv"], force=force)
        EVALUATION.write_json(
            paths["summary.json"],
            self.report.to_dict(),
            parameters=self.parameters,
            inputs=self.inputs,
            force=force,
        )
        return paths

    def write_plots(
        self,
        folder: str | os.PathLike[str],
        *,
        baseline: str | None = None,
        force: bool = False,
    ) -> list[Path]:
        """PNG plots of the fold (needs matplotlib): :func:`openh_kin.plots.plot_fold`."""
        return plot_fold(
            self.report, self.references, self.methods, folder, baseline=baseline, force=force
        )


def _resolve_fold_cohort(
    cohort: str | os.PathLike[str] | Cohort | None, splits: Splits, where: str
) -> Cohort:
    """The cohort to evaluate: the given one (checked against the splits), else the splits'."""
    from openh_kin.cohorts import Cohort, resolve_cohort

    if cohort is None:
        if splits.cohort_definition:
            return Cohort.from_dict(
                splits.cohort_definition, source=f"{where} (its cohort_definition)"
            )
        return resolve_cohort(splits.cohort)
    c = resolve_cohort(cohort)
    if splits.cohort != c.name:
        raise SplitError(
            f"{where}: splits of cohort {splits.cohort!r}, not {c.name!r}; pass the splits file "
            "made for this cohort (or leave the cohort out to use the splits file's)"
        )
    return c


def _read_episodes(
    root: Path,
    cohort: Cohort,
    manifest: EpisodeManifest | None,
    keys: set[str],
    progress: bool,
) -> dict[str, Episode]:
    """The usable episodes with these keys, read from the cohort's leaves (``LeafReader``)."""
    from tqdm import tqdm

    from openh_kin.inventory import open_leaf, resolve_leaves

    found: dict[str, Episode] = {}
    leaves = resolve_leaves(root, cohort, manifest)
    for _, path in tqdm(leaves, desc="leaves", disable=None if progress else True, leave=False):
        reader = open_leaf(path, root=root, cohort=cohort.name)
        for meta in reader.episodes:
            key = reader.episode_key(meta.episode_index)
            if key in keys and meta.episode_index not in reader.rejected:
                found[key] = reader.read_episode(meta.episode_index)
    return found


def evaluate_fold(
    root: str | os.PathLike[str],
    predictions: str
    | os.PathLike[str]
    | Sequence[str | os.PathLike[str]]
    | Mapping[str, Mapping[str, Trajectory]],
    *,
    splits: str | os.PathLike[str] | Splits,
    fold: int,
    cohort: str | os.PathLike[str] | Cohort | None = None,
    segmenter: str | os.PathLike[str] | MotionSegmenter | None = None,
    segmentation: bool = True,
    config: MSTCNConfig | None = None,
    allow_foreign_segmenter: bool = False,
    allow_missing: bool = False,
    time_tol_s: float = 1e-4,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> FoldEvaluation:
    """Evaluate methods on one fold's test episodes, as ``openh-kin evaluate`` does.

    1. The fold's test keys (``splits.keys(fold, "test")``) and training keys
       (``"trainval"``: every training episode of the fold) come from the splits file; the
       cohort from ``cohort`` or, when it is ``None``, from the splits file itself.
    2. Those episodes are read from the cohort's leaves under ``root`` (``LeafReader``). With an
       interval manifest, only frames whose **frame index** lies in a retained interval are
       kept (:func:`retained_rows`); dropped frames open gaps.
    3. Each method's predictions (a file, or an in-memory mapping) are put on the references'
       frames (:func:`~openh_kin.predictions.align_predictions`; a prediction may cover the
       retained or all frames).
    4. The jaw and motion thresholds and the MS-TCN classifier come from the training
       episodes: the classifier is trained (``config``) unless ``segmenter`` is given, which
       must record this cohort, fold, splits checksum and training set
       (:meth:`~openh_kin.models.mstcn.MotionSegmenter.check_provenance`) unless
       ``allow_foreign_segmenter``. ``segmentation=False`` skips the classifier and mAP.
    5. :func:`evaluate` scores every method; groups are the splits' strata.

    Args:
        root: Open-H root (the folder that holds ``Surgical/``).
        predictions: A predictions file or several (one method each; written by
            :func:`~openh_kin.predictions.write_predictions`), or ``{method: {key: Prediction}}``.
        splits: A splits file (``openh-split make``) or a loaded :class:`~openh_kin.splits.Splits`.
        fold: The test fold, ``1..K``.
        cohort: Cohort name or definition file; default the splits file's cohort.
        segmenter: A classifier file or object to use instead of training one.
        segmentation: Compute motion-segmentation scores.
        config: MS-TCN settings for training (default :class:`~openh_kin.models.mstcn.MSTCNConfig`).
        allow_foreign_segmenter: Use ``segmenter`` without checking its provenance.
        allow_missing: Score predictions with missing frames on their predicted frames.
        time_tol_s: Timestamp tolerance between predictions and references, seconds.
        progress: Show progress bars (leaves, training epochs) when stderr is a terminal.
        log: Called with one line of text per notable step (training, a foreign classifier).

    Returns:
        :class:`FoldEvaluation` (write it with :meth:`FoldEvaluation.write`).

    Raises:
        SplitError: The splits file is for another cohort, the fold is not one of its folds, it
            has no test episode, no training episode is readable, or a loaded classifier was
            trained for another fold.
        FormatError: A test episode cannot be read, or a prediction is missing, misaligned or
            (without ``allow_missing``) lacks frames.
        DatasetNotFoundError: The root, a leaf or an input file does not exist.
    """
    from openh_kin.manifests import load_manifest
    from openh_kin.splits import Splits, load_splits

    say = log or (lambda _msg: None)
    sp = splits if isinstance(splits, Splits) else load_splits(splits)
    where = str(sp.path if sp.path is not None else splits)
    c = _resolve_fold_cohort(cohort, sp, where)
    test_keys = sp.keys(fold, "test")
    train_keys = sp.keys(fold, "trainval")
    if not test_keys:
        raise SplitError(f"fold {fold} of {where} has no test episodes")
    manifest = load_manifest(c.episode_manifest) if c.episode_manifest else None
    base = Path(root).expanduser()
    episodes = _read_episodes(base, c, manifest, set(test_keys) | set(train_keys), progress)
    missing = [k for k in test_keys if k not in episodes]
    if missing:
        raise FormatError(
            f"{len(missing)} test episodes of fold {fold} cannot be read under {base}, e.g. "
            f"{missing[:3]}; check the root and the splits file"
        )
    retained = manifest.intervals if manifest is not None else None

    def reference(key: str) -> tuple[Trajectory, BoolArray | None]:
        ep = episodes[key]
        tr = Trajectory.from_episode(ep)
        if retained is None or key not in retained:
            return tr, None
        keep = retained_rows(ep, retained[key])
        return restrict_trajectory(tr, keep), keep

    refs: list[Trajectory] = []
    keeps: dict[str, BoolArray] = {}
    for k in test_keys:
        tr, keep = reference(k)
        refs.append(tr)
        if keep is not None:
            keeps[k] = keep
    used_train_keys = [k for k in train_keys if k in episodes]
    train = [reference(k)[0] for k in used_train_keys]
    if not train:
        raise SplitError(f"fold {fold} of {where}: no readable training episode for the thresholds")
    groups = [sp.episodes[k].stratum for k in test_keys]

    methods: dict[str, list[Trajectory]] = {}
    sources: dict[str, str] = {}
    pred_inputs: dict[str, Any] = {}
    items: list[tuple[str, Mapping[str, Trajectory], str | None]] = []
    if isinstance(predictions, Mapping):
        items = [(str(n), p, None) for n, p in predictions.items()]
    else:
        files = [predictions] if isinstance(predictions, (str, os.PathLike)) else predictions
        for file in files:
            method_name, from_file = read_predictions(file)
            items.append((method_name, from_file, os.fspath(file)))
    if not items:
        raise ArgumentError("no predictions to evaluate: pass at least one predictions file")
    for name, preds, src in items:
        if name in methods:
            name = f"{name} ({Path(src).name})" if src else f"{name} ({len(methods) + 1})"
        if src is not None:
            sources[name] = src
            pred_inputs[src] = hash_file(src)
        else:
            pred_inputs[name] = "in memory"
        methods[name] = align_predictions(
            preds, refs, time_tol_s=time_tol_s, full_frames=keeps or None
        )

    seg: MotionSegmenter | None = None
    trained = False
    seg_file: str | None = None
    if segmentation:
        from openh_kin.metrics import MotionThresholds
        from openh_kin.models.mstcn import MotionSegmenter, train_segmenter, training_keys_hash

        if segmenter is not None:
            if isinstance(segmenter, MotionSegmenter):
                seg = segmenter
            else:
                seg_file = os.fspath(segmenter)
                seg = MotionSegmenter.load(seg_file)
            seg_source = seg_file or "the given motion segmenter"
            if allow_foreign_segmenter:
                say(
                    f"warning: {seg_source} is not checked against fold {fold} "
                    f"(recorded: {seg.provenance or 'nothing'})"
                )
            else:
                seg.check_provenance(
                    cohort=c.name,
                    fold=fold,
                    splits_checksum=sp.checksum,
                    training_keys=used_train_keys,
                    source=seg_source,
                )
        else:
            provenance = {
                "cohort": c.name,
                "fold": int(fold),
                "splits_checksum": sp.checksum,
                "training_keys_sha256": training_keys_hash(used_train_keys),
            }
            th = MotionThresholds.from_training(train)
            say(f"training the motion classifier on {len(train)} episodes")
            seg = train_segmenter(train, th, config, provenance=provenance, progress=progress)
            trained = True
        jaw_thr = seg.thresholds.jaw_rad
    else:
        # the frames MotionThresholds.from_training uses for its jaw threshold (same value)
        jaw_thr = jaw_threshold_from_trajectories(train)

    report = evaluate(
        refs,
        methods,
        jaw_thr,
        segmenter=seg,
        groups=groups,
        allow_missing=allow_missing,
        sources=sources,
    )
    return FoldEvaluation(
        report=report,
        cohort=c.name,
        fold=int(fold),
        references=refs,
        methods=methods,
        segmenter=seg,
        trained_segmenter=trained,
        parameters={
            **report.parameters,
            "cohort": c.name,
            "fold": int(fold),
            "allow_foreign_segmenter": bool(allow_foreign_segmenter),
        },
        inputs={
            "splits": {"path": where, "checksum": sp.checksum},
            "predictions": pred_inputs,
            "segmenter": hash_file(seg_file) if seg_file is not None else None,
            "segmenter_provenance": seg.provenance if seg is not None else None,
        },
    )
