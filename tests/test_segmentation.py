"""Tests of openh_kin.segmentation: segments, temporal mAP, F1/edit, motion classes, MS-TCN."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from openh_kin import segmentation as S
from openh_kin.episode import Intervals
from openh_kin.errors import DatasetNotFoundError, FormatError, OutputExistsError
from openh_kin.metrics import Trajectory


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """Tiny models run fastest on one thread (and do not stall on a loaded machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ------------------------------------------------------------------------------ a phase generator


def phase_trajectory(
    g: np.random.Generator, key: str, n: int = 150, fps: float = 30.0, gap_at: int | None = None
) -> Trajectory:
    """Two arms alternating idle, minimum-jerk moves and jaw ramps (a small test generator)."""
    t = np.arange(n) / fps
    if gap_at is not None:
        t[gap_at:] += 0.4
    pos = np.zeros((2, n, 3))
    jaw = np.zeros((2, n))
    for a in range(2):
        p = g.uniform(-0.03, 0.03, 3) + np.array([0.0, 0.0, 0.1])
        j = 0.9 if g.random() < 0.5 else 0.0
        k = 0
        while k < n:
            kind = g.choice(["idle", "move", "jaw"], p=[0.3, 0.45, 0.25])
            m = int(g.integers(8, 30)) if kind == "jaw" else int(g.integers(15, 45))
            s = np.arange(1, m + 1) / m
            mj = s**3 * (10 - 15 * s + 6 * s * s)
            sl = slice(k, min(k + m, n))
            ln = sl.stop - sl.start
            if kind == "idle":
                pos[a, sl] = p
                jaw[a, sl] = j
            elif kind == "move":
                d = g.normal(size=3)
                d *= g.uniform(0.01, 0.04) / np.linalg.norm(d)
                pos[a, sl] = p + mj[:ln, None] * d
                jaw[a, sl] = j
                p = p + d
            else:
                nj = 0.0 if j > 0.45 else 0.9
                pos[a, sl] = p
                jaw[a, sl] = j + mj[:ln] * (nj - j)
                j = nj
            k += m
    pos += 2e-5 * g.normal(size=pos.shape)
    jaw += 1e-3 * g.normal(size=jaw.shape)
    q = np.zeros((2, n, 4))
    q[..., 3] = 1.0
    ids = Intervals.from_timestamps(t, fps).interval_id
    return Trajectory(key, t, pos, q, jaw, ids)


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


# ------------------------------------------------------------------------------ motion classes
THR = S.MotionThresholds(
    jaw_rad=0.45, speed_idle_m_s=0.002, jaw_velocity_rad_s=0.5, min_run_frames=1
)


def test_motion_classes_from_kinematics() -> None:
    fps = 30.0
    t = np.arange(60) / fps
    pos = np.zeros((60, 3))
    pos[10:30, 0] = np.linspace(0, 0.02, 20)  # 3 cm/s
    pos[30:, 0] = 0.02
    jaw = np.full(60, 0.9)
    jaw[40:50] = np.linspace(0.9, 0.0, 10)  # 2.7 rad/s closing
    jaw[50:] = 0.0
    lab = S.motion_classes(pos, jaw, t, None, THR)
    assert (lab[:8] == 0).all()  # idle, open
    assert (lab[12:28] == 1).all()  # open-jaw motion
    assert (lab[33:39] == 0).all()
    assert (lab[41:49] == 2).all()  # closing
    assert (lab[52:] == 0).all()
    opening = S.motion_classes(pos[::-1].copy(), jaw[::-1].copy(), t, None, THR)
    assert (opening[11:19] == 4).all()
    moving_closed = S.motion_classes(pos, np.zeros(60), t, None, THR)
    assert (moving_closed[12:28] == 3).all()
    pos_nan = pos.copy()
    pos_nan[20] = np.nan
    assert S.motion_classes(pos_nan, jaw, t, None, THR)[20] == S.IGNORE


def test_frame_derivatives_never_cross_a_gap() -> None:
    t = np.array([0.0, 0.1, 0.2, 1.0, 1.1])
    p = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [100, 0, 0], [101, 0, 0.0]])
    v, _ = S.frame_derivatives(p, np.zeros(5), t, [0, 0, 0, 1, 1])
    np.testing.assert_allclose(v[:, 0], [10, 10, 10, 10, 10])
    single = S.frame_derivatives(p[:1], np.zeros(1), t[:1])[0]
    np.testing.assert_allclose(single, 0.0)
    with pytest.raises(FormatError, match="increase"):
        S.frame_derivatives(p, np.zeros(5), np.zeros(5))


def test_smooth_short_runs() -> None:
    lab = np.array([0, 0, 0, 0, 1, 0, 0, 0, 2, 2, 3, 3, 3, 3])
    out = S.smooth_short_runs(lab, 3)
    # [1] merges into the zeros; then [2, 2] joins the longer neighbour (8 zeros vs 4 threes)
    assert out.tolist() == [0] * 10 + [3] * 4
    # left neighbour wins ties; a short run alone in its interval stays
    assert S.smooth_short_runs([0, 0, 0, 1, 2, 2, 2], 2).tolist() == [0, 0, 0, 0, 2, 2, 2]
    assert S.smooth_short_runs([1, 1, 0, 0, 0], 3, interval_id=[0, 0, 1, 1, 1]).tolist() == [
        1,
        1,
        0,
        0,
        0,
    ]
    assert S.smooth_short_runs([0, -1, 0, 0], 2).tolist() == [0, -1, 0, 0]
    assert S.smooth_short_runs(lab, 1).tolist() == lab.tolist()


def test_thresholds_from_training_and_round_trip() -> None:
    g = np.random.default_rng(7)
    trajs = [phase_trajectory(g, f"e{i}") for i in range(6)]
    th = S.MotionThresholds.from_training(trajs)
    allj = np.concatenate([tr.jaw_rad.ravel() for tr in trajs])
    lo, hi = np.quantile(allj, [0.05, 0.95])
    assert th.jaw_rad == pytest.approx((lo + hi) / 2)
    assert 0 < th.speed_idle_m_s < 0.05 and th.jaw_velocity_rad_s >= 0.05
    assert S.MotionThresholds.from_dict(th.to_dict()) == th
    with pytest.raises(FormatError):
        S.MotionThresholds.from_dict({"jaw_rad": 1.0})
    with pytest.raises(FormatError, match="usable"):
        S.MotionThresholds.from_training([])
    labels = S.trajectory_classes(trajs[0], th)
    assert labels.shape == (2, 150) and set(np.unique(labels)) <= set(range(5))


# ------------------------------------------------------------------------------ MS-TCN
TINY = S.MSTCNConfig(n_layers=2, n_channels=8, epochs=3, batch_size=4, seed=3)


def test_ms_tcn_padding_does_not_change_outputs_and_stages_refine_residually() -> None:
    torch.manual_seed(0)
    model = S.MSTCN(S.MSTCNConfig(n_layers=4, n_channels=8), 6, 5).eval()
    x = torch.randn(1, 6, 20)
    alone = model(x, torch.ones(1, 1, 20))
    xp = torch.zeros(2, 6, 50)
    xp[0, :, :20] = x[0]
    xp[1] = torch.randn(6, 50)
    m = torch.zeros(2, 1, 50)
    m[0, :, :20] = 1
    m[1] = 1
    padded = model(xp, m)
    torch.testing.assert_close(padded[:, :1, :, :20], alone, atol=1e-6, rtol=1e-5)
    assert alone.shape == (2, 1, 5, 20)
    delta = model.stages[0](torch.softmax(alone[0], dim=1), torch.ones(1, 1, 20))
    torch.testing.assert_close(alone[1], alone[0] + delta)
    plain = S.MSTCN(S.MSTCNConfig(n_layers=4, n_channels=8, residual_refinement=False), 6, 5)
    plain.load_state_dict(model.state_dict())
    plain.eval()
    torch.testing.assert_close(plain(x, torch.ones(1, 1, 20))[1], delta)


def test_ms_tcn_loss_matches_a_direct_computation() -> None:
    torch.manual_seed(1)
    z = torch.randn(2, 2, 5, 7)
    y = torch.randint(0, 5, (2, 7))
    y[1, 5:] = -1
    m = torch.ones(2, 1, 7)
    m[1, :, 5:] = 0
    got = S.ms_tcn_loss(z, y, m)
    expected = torch.zeros(())
    for s in range(2):
        ce = []
        sm = []
        for b in range(2):
            n = 7 if b == 0 else 5
            ce.append(
                torch.nn.functional.cross_entropy(z[s, b, :, :n].T, y[b, :n], reduction="sum")
            )
            ls = torch.log_softmax(z[s, b, :, :n], dim=0)
            sm.append(((ls[:, 1:] - ls[:, :-1]) ** 2).clamp(max=16).sum())
        expected = expected + sum(ce) / 12 + 0.15 * sum(sm) / (5 * (6 + 4))
    torch.testing.assert_close(got, expected)


def test_training_reduces_loss_is_deterministic_and_keeps_global_rng() -> None:
    g = np.random.default_rng(8)
    trajs = [phase_trajectory(g, f"e{i}", n=60, gap_at=40 if i == 0 else None) for i in range(6)]
    th = S.MotionThresholds.from_training(trajs)
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a = S.train_segmenter(trajs, th, TINY)
    after = torch.rand(1)
    assert torch.equal(before, after)  # the global generator was not consumed
    b = S.train_segmenter(trajs, th, TINY)
    assert a.history == b.history
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k])
    assert a.history[-1] < a.history[0]
    c = S.train_segmenter(trajs, th, S.MSTCNConfig(**{**TINY.__dict__, "seed": 4}))
    assert c.history != a.history
    out = a.predict(trajs[:2])
    assert len(out) == 2 and len(out[0]) == 2
    lab, prob = out[0][0]
    assert lab.shape == (60,) and prob.shape == (60, 5)
    np.testing.assert_allclose(prob.sum(axis=1), 1.0, rtol=1e-5)
    assert (lab == prob.argmax(axis=1)).all()


def test_segmenter_save_load_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    g = np.random.default_rng(9)
    trajs = [phase_trajectory(g, f"e{i}", n=60) for i in range(4)]
    th = S.MotionThresholds.from_training(trajs)
    seg = S.train_segmenter(trajs, th, S.MSTCNConfig(**{**TINY.__dict__, "epochs": 1}))
    path = seg.save(tmp_path / "seg.pt")
    with pytest.raises(OutputExistsError):
        seg.save(path)
    seg.save(path, force=True)
    back = S.MotionSegmenter.load(path)
    assert back.config == seg.config and back.thresholds == seg.thresholds
    np.testing.assert_array_equal(back.feature_mean, seg.feature_mean)
    p1, p2 = seg.predict(trajs), back.predict(trajs)
    for x, y in zip(p1, p2, strict=True):
        for (la, pa), (lb, pb) in zip(x, y, strict=True):
            np.testing.assert_array_equal(la, lb)
            np.testing.assert_allclose(pa, pb)
    bad = tmp_path / "bad.pt"
    torch.save({"schema": "other"}, bad)
    with pytest.raises(FormatError, match="not a"):
        S.MotionSegmenter.load(bad)
    newer = tmp_path / "newer.pt"
    torch.save({"schema": S.SEGMENTER_SCHEMA, "schema_version": 99}, newer)
    with pytest.raises(FormatError, match="newer"):
        S.MotionSegmenter.load(newer)
    with pytest.raises(DatasetNotFoundError):
        S.MotionSegmenter.load(tmp_path / "missing.pt")


@pytest.mark.slow
def test_segmenter_learns_the_classes_on_held_out_episodes() -> None:
    g = np.random.default_rng(10)
    train = [phase_trajectory(g, f"t{i}") for i in range(120)]
    test = [phase_trajectory(g, f"v{i}") for i in range(40)]
    th = S.MotionThresholds.from_training(train)
    seg = S.train_segmenter(train, th, S.MSTCNConfig(epochs=30))
    out = seg.predict(test)
    refs = [S.trajectory_classes(tr, th) for tr in test]
    preds = [out[i][a] for i in range(len(test)) for a in range(2)]
    ref = [refs[i][a] for i in range(len(test)) for a in range(2)]
    scores = S.segmentation_scores(preds, ref)
    assert scores.accuracy > 85.0
    assert scores.map > 50.0
    assert math.isfinite(scores.edit)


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


def test_ms_tcn_loss_detaches_the_previous_frame_in_the_smoothing_term() -> None:
    torch.manual_seed(4)
    z = torch.randn(2, 1, 5, 6, dtype=torch.float64)
    y = torch.randint(0, 5, (1, 6))
    m = torch.ones(1, 1, 6, dtype=torch.float64)

    def grad(weight: float) -> torch.Tensor:
        zz = z.clone().requires_grad_(True)
        S.ms_tcn_loss(zz, y, m, smooth_weight=weight).backward()  # type: ignore[no-untyped-call]
        assert zz.grad is not None
        return zz.grad

    g_smooth = grad(0.15) - grad(0.0)  # the smoothing term's share of the gradient
    # frame 0 only ever appears as the (detached) previous frame: no smoothing gradient at all
    torch.testing.assert_close(g_smooth[..., 0], torch.zeros_like(g_smooth[..., 0]))
    # every later frame gets exactly the gradient of its own pair with the previous one fixed
    for t in range(1, 6):
        cur = z[:, :, :, t].clone().requires_grad_(True)
        prev = torch.log_softmax(z[:, :, :, t - 1], dim=2)
        d = torch.log_softmax(cur, dim=2) - prev
        (0.15 * (d * d).clamp(max=16.0).sum() / (5 * 5)).backward()  # type: ignore[no-untyped-call]
        assert cur.grad is not None
        torch.testing.assert_close(g_smooth[..., t], cur.grad)


def test_jaw_threshold_uses_the_same_frames_with_and_without_segmentation() -> None:
    from openh_kin.metrics import jaw_threshold_from_training, jaw_threshold_from_trajectories

    g = np.random.default_rng(11)
    trajs = [phase_trajectory(g, f"e{i}", n=90) for i in range(3)]
    # valid frames with a finite jaw but no position (e.g. a dropped pose message): their jaw
    # angles must count in both code paths; make them extreme so a difference would show
    pos = trajs[0].position_m.copy()
    jaw = trajs[0].jaw_rad.copy()
    pos[:, 10:40] = np.nan
    jaw[:, 10:40] = 3.0
    valid = np.ones((2, 90), dtype=bool)
    valid[1, 50:60] = False  # invalid frames count in neither
    jaw[1, 50:60] = -5.0
    trajs[0] = Trajectory(
        "e0", trajs[0].timestamp_s, pos, trajs[0].quat_xyzw, jaw, trajs[0].interval_id, valid
    )
    th = S.MotionThresholds.from_training(trajs)
    no_seg = jaw_threshold_from_trajectories(trajs)
    # the expression ``openh-kin evaluate --no-segmentation`` used before it called the helper
    direct = jaw_threshold_from_training([t.jaw_rad[t.valid] for t in trajs])
    assert th.jaw_rad == no_seg == direct


def test_segmenter_records_and_checks_its_fold(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from openh_kin.errors import SplitError

    g = np.random.default_rng(12)
    trajs = [phase_trajectory(g, f"e{i}", n=60) for i in range(3)]
    th = S.MotionThresholds.from_training(trajs)
    keys = [t.key for t in trajs]
    prov = {
        "cohort": "main",
        "fold": 2,
        "splits_checksum": "sha256:abc",
        "training_keys_sha256": S.training_keys_hash(keys),
    }
    cfg = S.MSTCNConfig(**{**TINY.__dict__, "epochs": 1})
    seg = S.train_segmenter(trajs, th, cfg, provenance=prov)
    back = S.MotionSegmenter.load(seg.save(tmp_path / "seg.pt"))
    assert back.provenance == prov
    ok = {"cohort": "main", "fold": 2, "splits_checksum": "sha256:abc"}
    back.check_provenance(**ok, training_keys=list(reversed(keys)))  # order does not matter
    for change, word in (
        ({"fold": 1}, "fold 2"),
        ({"cohort": "cao"}, "cohort 'main'"),
        ({"splits_checksum": "sha256:def"}, "splits_checksum"),
    ):
        with pytest.raises(SplitError, match=word):
            back.check_provenance(**{**ok, **change}, training_keys=keys)  # type: ignore[arg-type]
    with pytest.raises(SplitError, match="training_keys_sha256"):
        back.check_provenance(**ok, training_keys=keys[:2])
    anonymous = S.train_segmenter(trajs, th, cfg)
    with pytest.raises(SplitError, match="records no cohort"):
        anonymous.check_provenance(**ok, training_keys=keys)
