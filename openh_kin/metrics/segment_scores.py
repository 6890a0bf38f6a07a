"""Segment scores of motion segmentation: temporal mAP, F1@k, edit score and frame accuracy.

The paper ("Motion segmentation") reports temporal mAP over IoU thresholds {0.1, ..., 0.5};
MS-TCN's segmental F1@{10,25,50} and edit score and the frame accuracy are reported beside it.
docs/metrics.md states every choice made here. Numpy only: the classifier that produces the
predicted labels lives in :mod:`openh_kin.models.mstcn`, the reference labels in
:mod:`openh_kin.metrics.classes`.

Conventions:

* Labels are ``int64`` class indices into :data:`~openh_kin.episode.MOTION_CLASSES`;
  :data:`IGNORE` (``-1``) marks frames without a label (non-finite or invalid states). A label
  sequence is one arm of one episode.
* A segment is a maximal run of equal labels, half-open ``(label, start, stop)`` in frame
  indices (:func:`~openh_kin.episode.find_runs`); segments never contain :data:`IGNORE` frames
  and never cross an interval boundary (pass ``interval_id``), so a gap represented as NaN
  frames or as an interval boundary gives the same segments.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from openh_kin.episode import MOTION_CLASSES, Intervals, find_runs
from openh_kin.errors import FormatError
from openh_kin.metrics._common import FloatArray, IntArray, change_labels, interval_array

__all__ = [
    "IGNORE",
    "MAP_THRESHOLDS",
    "DetectionAP",
    "SegmentationScores",
    "edit_score",
    "f1_at_overlaps",
    "frame_accuracy",
    "segmentation_scores",
    "segments",
    "temporal_map",
]

IGNORE = -1
"""Label of a frame without a class (non-finite or invalid state)."""

MAP_THRESHOLDS: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5)
"""Temporal IoU thresholds averaged by the paper's temporal mAP."""


def segments(
    labels: ArrayLike,
    *,
    interval_id: ArrayLike | Intervals | None = None,
    ignore_label: int = IGNORE,
) -> list[tuple[int, int, int]]:
    """Maximal runs of equal labels as half-open ``(label, start, stop)`` frame ranges.

    Frames labelled ``ignore_label`` belong to no segment; a change of ``interval_id`` ends a
    segment even when the label continues.

    Example:
        ``segments([0, 0, 1, 1, 1, 0])`` is ``[(0, 0, 2), (1, 2, 5), (0, 5, 6)]``.
    """
    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise FormatError(f"labels must be 1-D, got shape {lab.shape}")
    n = lab.shape[0]
    if n == 0:
        return []
    ids = interval_array(interval_id, n)
    runs = find_runs(change_labels(lab, ids), lab != ignore_label)
    return [(int(lab[s]), int(s), int(e)) for s, e in runs.tolist()]


def _check_sequences(
    preds: Sequence[Any], refs: Sequence[ArrayLike], interval_ids: Sequence[Any] | None
) -> list[Any]:
    if len(preds) != len(refs):
        raise FormatError(f"{len(preds)} predicted sequences for {len(refs)} references")
    if interval_ids is None:
        return [None] * len(refs)
    if len(interval_ids) != len(refs):
        raise FormatError(f"{len(interval_ids)} interval arrays for {len(refs)} references")
    return list(interval_ids)


@dataclass(frozen=True)
class DetectionAP:
    """Temporal detection AP (ActivityNet procedure) of a set of labelled sequences.

    Attributes:
        thresholds: ``(K,)`` temporal IoU thresholds.
        ap: ``(K, C)`` AP per threshold and class in ``[0, 1]``; ``nan`` for a class with no
            reference segment (excluded from the mean, as ActivityNet builds its classes from
            the ground truth).
        n_reference: ``(C,)`` reference segments per class.
        n_predicted: ``(C,)`` predicted segments per class.
    """

    thresholds: tuple[float, ...]
    ap: FloatArray
    n_reference: IntArray
    n_predicted: IntArray

    @property
    def map_per_threshold(self) -> FloatArray:
        """``(K,)`` mean AP over the classes that have reference segments."""
        has = self.n_reference > 0
        if not has.any():
            return np.full(len(self.thresholds), np.nan)
        return np.asarray(self.ap[:, has].mean(axis=1), dtype=np.float64)

    @property
    def mean(self) -> float:
        """Temporal mAP: the mean over thresholds of the class-mean AP, in ``[0, 1]``."""
        m = self.map_per_threshold
        return float(m.mean()) if np.all(np.isfinite(m)) else math.nan


def _segment_iou(start: int, stop: int, starts: IntArray, stops: IntArray) -> FloatArray:
    inter = np.clip(np.minimum(stop, stops) - np.maximum(start, starts), 0, None)
    union = (stop - start) + (stops - starts) - inter
    return np.asarray(inter / union, dtype=np.float64)


def _interpolated_ap(tp: FloatArray, fp: FloatArray, npos: int) -> float:
    """All-point interpolated AP (VOC 2011 / ActivityNet) of ranked tp/fp flags."""
    if tp.size == 0 or npos == 0:
        return 0.0
    ctp = np.cumsum(tp)
    cfp = np.cumsum(fp)
    rec = ctp / npos
    prec = ctp / (ctp + cfp)
    mprec = np.concatenate([[0.0], prec, [0.0]])
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mprec = np.maximum.accumulate(mprec[::-1])[::-1]
    idx = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[idx] - mrec[idx - 1]) * mprec[idx]))


def temporal_map(
    predictions: Sequence[tuple[ArrayLike, ArrayLike]],
    references: Sequence[ArrayLike],
    thresholds: Sequence[float] = MAP_THRESHOLDS,
    *,
    interval_ids: Sequence[ArrayLike | Intervals | None] | None = None,
    n_classes: int = len(MOTION_CLASSES),
) -> DetectionAP:
    """Temporal mAP of predicted segments against reference segments over many sequences.

    Each predicted segment (:func:`segments` of the predicted labels) is scored by the mean
    predicted probability of its class over its frames. Per class, predictions of all sequences
    are ranked by decreasing score (ties keep input order: sequence, then time); each is a true
    positive when, among the reference segments of its sequence and class not yet matched at
    this threshold, the one with the highest IoU (the earliest on a tie) has IoU >= threshold;
    otherwise a false positive. AP is the all-point interpolated area under precision-recall;
    classes without reference segments are excluded; mAP averages classes, then thresholds.

    Args:
        predictions: Per sequence ``(labels (T,), probabilities (T, C))``.
        references: Per sequence reference labels ``(T,)``.
        thresholds: Temporal IoU thresholds.
        interval_ids: Optional per-sequence interval ids; segments end at gaps.
        n_classes: Number of classes ``C``.

    Returns:
        :class:`DetectionAP`.
    """
    ivs = _check_sequences(predictions, references, interval_ids)
    thr = tuple(float(x) for x in thresholds)
    # reference segments, grouped by (class, sequence)
    ref_by: dict[tuple[int, int], tuple[IntArray, IntArray]] = {}
    n_ref = np.zeros(n_classes, dtype=np.int64)
    preds_by_class: list[list[tuple[float, int, int, int]]] = [[] for _ in range(n_classes)]
    for i, ((plab, prob), rlab, iv) in enumerate(zip(predictions, references, ivs, strict=True)):
        pl = np.asarray(plab)
        pr = np.asarray(prob, dtype=np.float64)
        rl = np.asarray(rlab)
        if pl.shape != rl.shape or pr.shape != (*pl.shape, n_classes):
            raise FormatError(
                f"sequence {i}: labels {pl.shape}, probabilities {pr.shape}, reference "
                f"{rl.shape}; expected (T,), (T, {n_classes}), (T,)"
            )
        bucket: dict[int, list[tuple[int, int]]] = {}
        for lb, s, e in segments(rl, interval_id=iv):
            _check_label(lb, n_classes, i)
            bucket.setdefault(lb, []).append((s, e))
        for lb, se in bucket.items():
            arr = np.asarray(se, dtype=np.int64)
            ref_by[(lb, i)] = (arr[:, 0], arr[:, 1])
            n_ref[lb] += len(se)
        for lb, s, e in segments(pl, interval_id=iv):
            _check_label(lb, n_classes, i)
            preds_by_class[lb].append((float(pr[s:e, lb].mean()), i, s, e))
    ap = np.full((len(thr), n_classes), np.nan)
    n_pred = np.array([len(p) for p in preds_by_class], dtype=np.int64)
    for c in range(n_classes):
        if n_ref[c] == 0:
            continue
        plist = preds_by_class[c]
        order = sorted(range(len(plist)), key=lambda k: -plist[k][0])  # stable
        tp = np.zeros((len(thr), len(plist)))
        fp = np.zeros((len(thr), len(plist)))
        locked: dict[int, NDArray[np.bool_]] = {}
        for rank, k in enumerate(order):
            _, i, s, e = plist[k]
            gt = ref_by.get((c, i))
            if gt is None:
                fp[:, rank] = 1
                continue
            iou = _segment_iou(s, e, gt[0], gt[1])
            lk = locked.setdefault(i, np.zeros((len(thr), iou.size), dtype=bool))
            for ti, th in enumerate(thr):
                cand = np.where(~lk[ti] & (iou >= th), iou, -1.0)
                j = int(np.argmax(cand))
                if cand[j] >= 0:
                    tp[ti, rank] = 1
                    lk[ti, j] = True
                else:
                    fp[ti, rank] = 1
        for ti in range(len(thr)):
            ap[ti, c] = _interpolated_ap(tp[ti], fp[ti], int(n_ref[c]))
    return DetectionAP(thresholds=thr, ap=ap, n_reference=n_ref, n_predicted=n_pred)


def _check_label(label: int, n_classes: int, seq: int) -> None:
    if not 0 <= label < n_classes:
        raise FormatError(f"sequence {seq}: label {label} outside 0..{n_classes - 1}")


def f1_at_overlaps(
    predictions: Sequence[ArrayLike],
    references: Sequence[ArrayLike],
    overlaps: Sequence[float] = (0.10, 0.25, 0.50),
    *,
    interval_ids: Sequence[ArrayLike | Intervals | None] | None = None,
) -> dict[float, float]:
    """MS-TCN segmental F1@k in percent, micro-averaged over sequences.

    For each predicted segment, the reference segment with the highest IoU (0 for a different
    label; the earliest on a tie) is found; a hit when that IoU ``>= k`` and that reference
    segment is not yet hit, else a false positive; unmatched reference segments are false
    negatives. TP, FP and FN are summed over sequences; ``F1 = 2PR/(P+R)`` (0 when undefined).
    There is no background class: all motion classes count.
    """
    ivs = _check_sequences(predictions, references, interval_ids)
    tot = {float(k): np.zeros(3) for k in overlaps}
    for p, r, iv in zip(predictions, references, ivs, strict=True):
        ps = segments(p, interval_id=iv)
        rs = segments(r, interval_id=iv)
        rl = np.array([x[0] for x in rs], dtype=np.int64)
        rst = np.array([x[1] for x in rs], dtype=np.int64)
        ren = np.array([x[2] for x in rs], dtype=np.int64)
        for k, acc in tot.items():
            hits = np.zeros(len(rs), dtype=bool)
            tp = fp = 0
            for lb, s, e in ps:
                if not rs:
                    fp += 1
                    continue
                iou = _segment_iou(s, e, rst, ren) * (rl == lb)
                j = int(np.argmax(iou))
                if iou[j] >= k and not hits[j]:
                    tp += 1
                    hits[j] = True
                else:
                    fp += 1
            acc += (tp, fp, len(rs) - int(hits.sum()))
    out: dict[float, float] = {}
    for k, (n_tp, n_fp, n_fn) in tot.items():
        prec = n_tp / (n_tp + n_fp) if n_tp + n_fp > 0 else 0.0
        rec = n_tp / (n_tp + n_fn) if n_tp + n_fn > 0 else 0.0
        out[k] = 100.0 * 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return out


def _levenshtein(a: Sequence[int], b: Sequence[int]) -> int:
    prev = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        cur = [i] + [0] * len(b)
        for j, y in enumerate(b, 1):
            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (x != y))
        prev = cur
    return prev[-1]


def edit_score(
    predictions: Sequence[ArrayLike],
    references: Sequence[ArrayLike],
    *,
    interval_ids: Sequence[ArrayLike | Intervals | None] | None = None,
) -> float:
    """MS-TCN segmental edit score in percent, averaged over sequences.

    Per sequence ``(1 - lev(P, Y) / max(|P|, |Y|)) * 100`` of the segment label sequences
    ``P`` (predicted) and ``Y`` (reference); sequences without a reference segment are skipped.
    Returns ``nan`` when none remains.
    """
    ivs = _check_sequences(predictions, references, interval_ids)
    scores = []
    for p, r, iv in zip(predictions, references, ivs, strict=True):
        ps = [x[0] for x in segments(p, interval_id=iv)]
        rs = [x[0] for x in segments(r, interval_id=iv)]
        if not rs:
            continue
        scores.append((1.0 - _levenshtein(ps, rs) / max(len(ps), len(rs))) * 100.0)
    return float(np.mean(scores)) if scores else math.nan


def frame_accuracy(predictions: Sequence[ArrayLike], references: Sequence[ArrayLike]) -> float:
    """Percentage of labelled reference frames whose predicted label is equal (micro)."""
    _check_sequences(predictions, references, None)
    correct = total = 0
    for p, r in zip(predictions, references, strict=True):
        pa, ra = np.asarray(p), np.asarray(r)
        if pa.shape != ra.shape:
            raise FormatError(f"prediction {pa.shape} and reference {ra.shape} differ")
        m = ra != IGNORE
        correct += int(np.sum(pa[m] == ra[m]))
        total += int(m.sum())
    return 100.0 * correct / total if total else math.nan


@dataclass(frozen=True)
class SegmentationScores:
    """All segmentation scores of one method (percentages)."""

    map: float
    map_per_threshold: dict[float, float]
    ap_per_class: dict[str, float]
    f1: dict[float, float]
    edit: float
    accuracy: float
    n_sequences: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def segmentation_scores(
    predictions: Sequence[tuple[ArrayLike, ArrayLike]],
    references: Sequence[ArrayLike],
    *,
    interval_ids: Sequence[ArrayLike | Intervals | None] | None = None,
    thresholds: Sequence[float] = MAP_THRESHOLDS,
) -> SegmentationScores:
    """Temporal mAP, F1@{10,25,50}, edit and frame accuracy, all in percent."""
    det = temporal_map(predictions, references, thresholds, interval_ids=interval_ids)
    labels = [p[0] for p in predictions]
    per_class = {
        MOTION_CLASSES[c]: float(100.0 * np.mean(det.ap[:, c]))
        for c in range(len(MOTION_CLASSES))
        if det.n_reference[c] > 0
    }
    return SegmentationScores(
        map=100.0 * det.mean,
        map_per_threshold={
            t: 100.0 * float(m) for t, m in zip(det.thresholds, det.map_per_threshold, strict=True)
        },
        ap_per_class=per_class,
        f1=f1_at_overlaps(labels, references, interval_ids=interval_ids),
        edit=edit_score(labels, references, interval_ids=interval_ids),
        accuracy=frame_accuracy(labels, references),
        n_sequences=len(references),
    )
