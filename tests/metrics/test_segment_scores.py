"""Tests of openh_kin.metrics.segment_scores: segments, temporal mAP, F1@k, edit, accuracy."""

from __future__ import annotations

import numpy as np
import pytest

from openh_kin import metrics as S
from openh_kin.errors import FormatError


# ------------------------------------------------------------------------------ segments
def test_segments_hand_examples() -> None:
    assert S.segments([0, 0, 1, 1, 1, 0]) == [(0, 0, 2), (1, 2, 5), (0, 5, 6)]
    assert S.segments([]) == []
    assert S.segments([2, 2, -1, 2, 2]) == [(2, 0, 2), (2, 3, 5)]
    assert S.segments([2, 2, 2, 2], interval_id=[0, 0, 1, 1]) == [(2, 0, 2), (2, 2, 4)]
    with pytest.raises(FormatError):
        S.segments(np.zeros((2, 2)))


# ------------------------------------------------------------------------------ mAP, F1, edit
def _probs(labels: list[int], scores: list[float], c: int = 5) -> np.ndarray:
    p = np.zeros((len(labels), c))
    for t, (lb, s) in enumerate(zip(labels, scores, strict=True)):
        p[t] = (1 - s) / (c - 1)
        p[t, lb] = s
    return p


HAND_REF = [[0, 0, 0, 0, 1, 1, 1, 1, 1, 1], [2] * 10]
HAND_PRED = [[0, 0, 0, 1, 1, 1, 1, 1, 0, 0], [2, 2, 2, 2, 0, 0, 0, 0, 0, 0]]
HAND_SCORE = [[0.9] * 3 + [0.8] * 5 + [0.6] * 2, [0.7] * 4 + [0.95] * 6]


def hand_predictions() -> list[tuple[np.ndarray, np.ndarray]]:
    return [(np.array(p), _probs(p, s)) for p, s in zip(HAND_PRED, HAND_SCORE, strict=True)]


def test_temporal_map_hand_worked_example() -> None:
    det = S.temporal_map(hand_predictions(), [np.array(r) for r in HAND_REF])
    # class 0: ranked FP (0.95, other sequence), TP (IoU 3/4), FP -> AP 0.5 at every threshold
    # class 1: one TP with IoU 4/7 -> AP 1; class 2: IoU 0.4 -> AP 1 up to 0.4, then 0
    np.testing.assert_allclose(det.ap[:, 0], 0.5)
    np.testing.assert_allclose(det.ap[:, 1], 1.0)
    np.testing.assert_allclose(det.ap[:, 2], [1, 1, 1, 1, 0])
    assert np.isnan(det.ap[:, 3:]).all()
    np.testing.assert_allclose(det.map_per_threshold, [2.5 / 3] * 4 + [0.5])
    assert det.mean == pytest.approx((4 * 2.5 / 3 + 0.5) / 5)
    assert det.n_reference.tolist() == [1, 1, 1, 0, 0]
    assert det.n_predicted.tolist() == [3, 1, 1, 0, 0]


def activitynet_oracle(
    preds: list[tuple[np.ndarray, np.ndarray]], refs: list[np.ndarray], thresholds: list[float]
) -> float:
    """Independent re-implementation of ActivityNet's compute_average_precision_detection."""

    def runs(lab: np.ndarray) -> list[tuple[int, int, int]]:
        out, s = [], 0
        for t in range(1, len(lab) + 1):
            if t == len(lab) or lab[t] != lab[s]:
                out.append((int(lab[s]), s, t))
                s = t
        return out

    def voc_ap(prec: np.ndarray, rec: np.ndarray) -> float:
        mprec = np.hstack([[0], prec, [0]])
        mrec = np.hstack([[0], rec, [1]])
        for i in range(len(mprec) - 1)[::-1]:
            mprec[i] = max(mprec[i], mprec[i + 1])
        idx = np.where(mrec[1::] != mrec[0:-1])[0] + 1
        return float(np.sum((mrec[idx] - mrec[idx - 1]) * mprec[idx]))

    gts = [(v, lb, s, e) for v, r in enumerate(refs) for lb, s, e in runs(r)]
    dets = [
        (v, lb, s, e, float(p[1][s:e, lb].mean()))
        for v, p in enumerate(preds)
        for lb, s, e in runs(p[0])
    ]
    classes = sorted({g[1] for g in gts})
    ap = np.zeros((len(thresholds), len(classes)))
    for ci, c in enumerate(classes):
        gt = [g for g in gts if g[1] == c]
        dt = [d for d in dets if d[1] == c]
        dt = [dt[i] for i in np.argsort([-d[4] for d in dt], kind="stable")]
        lock = -np.ones((len(thresholds), len(gt)))
        tp = np.zeros((len(thresholds), len(dt)))
        fp = np.zeros((len(thresholds), len(dt)))
        for idx, d in enumerate(dt):
            cand = [k for k, g in enumerate(gt) if g[0] == d[0]]
            if not cand:
                fp[:, idx] = 1
                continue
            seg = np.array([[gt[k][2], gt[k][3]] for k in cand], dtype=float)
            inter = (np.minimum(d[3], seg[:, 1]) - np.maximum(d[2], seg[:, 0])).clip(0)
            union = (seg[:, 1] - seg[:, 0]) + (d[3] - d[2]) - inter
            tiou = inter / union
            order = np.argsort(-tiou, kind="stable")
            for tidx, thr in enumerate(thresholds):
                for jdx in order:
                    if tiou[jdx] < thr:
                        fp[tidx, idx] = 1
                        break
                    if lock[tidx, cand[jdx]] >= 0:
                        continue
                    tp[tidx, idx] = 1
                    lock[tidx, cand[jdx]] = idx
                    break
                if fp[tidx, idx] == 0 and tp[tidx, idx] == 0:
                    fp[tidx, idx] = 1
        for tidx in range(len(thresholds)):
            ctp, cfp = np.cumsum(tp[tidx]), np.cumsum(fp[tidx])
            if len(dt) == 0:
                continue
            ap[tidx, ci] = voc_ap(ctp / (ctp + cfp), ctp / len(gt))
    return float(ap.mean(axis=1).mean())


def random_labels(g: np.random.Generator, n: int, classes: int = 5) -> np.ndarray:
    out = np.empty(n, dtype=np.int64)
    k = 0
    while k < n:
        m = int(g.integers(2, 25))
        out[k : k + m] = g.integers(classes)
        k += m
    return out


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_temporal_map_equals_an_independent_activitynet_implementation(seed: int) -> None:
    g = np.random.default_rng(seed)
    refs, preds = [], []
    for _ in range(12):
        r = random_labels(g, int(g.integers(40, 160)))
        p = r.copy()
        for _ in range(6):  # boundary shifts and spurious segments
            s = int(g.integers(0, len(p) - 5))
            p[s : s + int(g.integers(1, 6))] = g.integers(5)
        prob = g.dirichlet(np.ones(5), size=len(p))
        refs.append(r)
        preds.append((p, prob))
    thr = [0.1, 0.2, 0.3, 0.4, 0.5]
    got = S.temporal_map(preds, refs, thr).mean
    assert got == pytest.approx(activitynet_oracle(preds, refs, thr), abs=1e-12)
    assert 0.05 < got < 1.0


def test_temporal_map_perfect_and_empty_predictions() -> None:
    g = np.random.default_rng(5)
    refs = [random_labels(g, 80) for _ in range(4)]
    perfect = [(r, np.eye(5)[r]) for r in refs]
    assert S.temporal_map(perfect, refs).mean == pytest.approx(1.0)
    none = [(np.full(80, S.IGNORE), np.full((80, 5), np.nan)) for _ in refs]
    det = S.temporal_map(none, refs)
    assert det.mean == 0.0 and det.n_predicted.sum() == 0
    with pytest.raises(FormatError, match="expected"):
        S.temporal_map([(refs[0], np.zeros((80, 3)))], [refs[0]])
    with pytest.raises(FormatError, match="references"):
        S.temporal_map(perfect[:1], refs)


def test_f1_edit_accuracy_ms_tcn_hand_examples() -> None:
    preds = [np.array(p) for p in HAND_PRED]
    refs = [np.array(r) for r in HAND_REF]
    f1 = S.f1_at_overlaps(preds, refs)
    assert f1[0.10] == pytest.approx(75.0)
    assert f1[0.25] == pytest.approx(75.0)
    assert f1[0.50] == pytest.approx(50.0)
    assert S.edit_score(preds, refs) == pytest.approx((200 / 3 + 50) / 2)
    assert S.frame_accuracy(preds, refs) == pytest.approx(55.0)
    # MS-TCN: a second prediction of an already-hit segment is a false positive
    r = [np.array([1] * 10)]
    p = [np.array([1] * 5 + [0] + [1] * 4)]
    f = S.f1_at_overlaps(p, r, (0.1,))[0.1]
    assert f == pytest.approx(100 * 2 * (1 / 3) * 1 / (1 / 3 + 1))
    assert S.edit_score([np.array([0, 1, 2])], [np.array([0, 1, 2])]) == 100.0


def test_scores_identical_for_nan_frames_and_interval_boundaries() -> None:
    g = np.random.default_rng(6)
    ref = random_labels(g, 60)
    pred = ref.copy()
    pred[10:14] = (pred[10:14] + 1) % 5
    prob = g.dirichlet(np.ones(5), size=60)
    ids = np.repeat([0, 1], [30, 30])
    # representation B: 5 ignored frames inserted at the boundary
    ins = lambda a, fill: np.concatenate([a[:30], fill, a[30:]])  # noqa: E731
    ref_b = ins(ref, np.full(5, S.IGNORE))
    pred_b = ins(pred, np.full(5, S.IGNORE))
    prob_b = ins(prob, np.full((5, 5), np.nan))
    a = S.segmentation_scores([(pred, prob)], [ref], interval_ids=[ids])
    b = S.segmentation_scores([(pred_b, prob_b)], [ref_b])
    assert a.map == pytest.approx(b.map)
    assert a.f1 == pytest.approx(b.f1)
    assert a.edit == pytest.approx(b.edit)
    assert a.accuracy == pytest.approx(b.accuracy)


# ------------------------------------------------------------------------------ review fixes
def test_temporal_map_matches_the_unmatched_reference_of_highest_iou() -> None:
    # reference class 0: A = [0, 4) and B = [5, 10); class 1: [4, 5)
    ref = np.array([0, 0, 0, 0, 1, 0, 0, 0, 0, 0])
    # predictions of class 0: P1 = [2, 10) (score 0.9) overlaps both, IoU(A) = 2/10,
    # IoU(B) = 5/8; P2 = [0, 1) (score 0.6), IoU(A) = 1/4, IoU(B) = 0
    pred = [0, 1, 0, 0, 0, 0, 0, 0, 0, 0]
    det = S.temporal_map([(np.array(pred), _probs(pred, [0.6] + [0.9] * 9))], [ref])
    # highest IoU: P1 takes B at every threshold, so P2 can still take A where 1/4 >= thr:
    # TP, TP (AP 1) at 0.1 and 0.2; TP, FP (AP 1/2) from 0.3 on. A "first reference above the
    # threshold" rule would give P1 the segment A at 0.1 and 0.2 and AP 1/2 there.
    np.testing.assert_allclose(det.ap[:, 0], [1.0, 1.0, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(det.ap[:, 1], 0.0)  # the class-1 prediction [1, 2) misses
