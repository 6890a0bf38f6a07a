"""Tests of openh_kin.metrics.state against independent oracles (scipy, brute force, closed forms)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from metric_cases import make_trajectory, perturb, random_rigid, rng
from metric_cases import with_nan as _with_nan
from scipy.spatial.transform import Rotation

from openh_kin import metrics as M
from openh_kin.errors import FormatError


# ------------------------------------------------------------------------------ Kabsch
def test_kabsch_matches_scipy_align_vectors_on_centred_points() -> None:
    g = rng(1)
    for _ in range(20):
        x = g.normal(size=(30, 3))
        r_true, t_true = random_rigid(g)
        y = x @ r_true.T + t_true + 0.05 * g.normal(size=(30, 3))
        r, t = M.kabsch(x, y)
        xc, yc = x - x.mean(0), y - y.mean(0)
        # scipy's align_vectors(a, b) finds the rotation mapping b onto a, without centring
        rs, _ = Rotation.align_vectors(yc, xc)
        np.testing.assert_allclose(r, rs.as_matrix(), atol=1e-9)
        np.testing.assert_allclose(t, y.mean(0) - r @ x.mean(0), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_kabsch_recovers_exact_rigid_motion() -> None:
    g = rng(2)
    x = g.normal(size=(10, 3))
    r_true, t_true = random_rigid(g)
    r, t = M.kabsch(x, x @ r_true.T + t_true)
    np.testing.assert_allclose(r, r_true, atol=1e-10)
    np.testing.assert_allclose(t, t_true, atol=1e-10)


def _ssd(x: np.ndarray, y: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Sum of squared distances after rotation r (..., 3, 3) and the optimal translation."""
    xc, yc = x - x.mean(0), y - y.mean(0)
    moved = np.einsum("kij,nj->kni", r, xc)
    return np.asarray(((moved - yc) ** 2).sum(axis=(1, 2)))


def test_kabsch_is_the_minimum_of_a_brute_force_rotation_search() -> None:
    g = rng(3)
    x = g.normal(size=(12, 3))
    r_true, t_true = random_rigid(g)
    y = x @ r_true.T + t_true + 0.3 * g.normal(size=(12, 3))
    r, _ = M.kabsch(x, y)
    samples = Rotation.random(40000, random_state=7).as_matrix()
    ssd = _ssd(x, y, samples)
    best = samples[int(np.argmin(ssd))]
    kab = _ssd(x, y, r[None])[0]
    assert kab <= ssd.min() + 1e-12
    # refine the best sample by a local random search: it must approach Kabsch, not beat it
    cur, cur_ssd = best, ssd.min()
    for scale in (0.05, 0.02, 0.005, 0.001):
        pert = Rotation.from_rotvec(scale * g.normal(size=(4000, 3))).as_matrix() @ cur
        s = _ssd(x, y, pert)
        if s.min() < cur_ssd:
            cur, cur_ssd = pert[int(np.argmin(s))], s.min()
    assert kab <= cur_ssd + 1e-12
    angle = Rotation.from_matrix(cur @ r.T).magnitude()
    assert angle < math.radians(0.5)


def test_kabsch_never_returns_a_reflection() -> None:
    g = rng(4)
    x = g.normal(size=(20, 3))
    y = x * np.array([1.0, 1.0, -1.0])  # mirror image: best orthogonal map is a reflection
    r, _ = M.kabsch(x, y)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    samples = Rotation.random(20000, random_state=1).as_matrix()
    assert _ssd(x, y, r[None])[0] <= _ssd(x, y, samples).min() + 1e-12


def test_kabsch_rejects_bad_input() -> None:
    with pytest.raises(FormatError, match="same shape"):
        M.kabsch(np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(FormatError, match="at least one"):
        M.kabsch(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(FormatError, match="shape"):
        M.kabsch(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(FormatError, match="non-finite"):
        M.kabsch(np.full((3, 3), np.nan), np.zeros((3, 3)))


# ------------------------------------------------------------------------------ state metrics
def _noisy_pair(g: np.random.Generator, n: int = 90) -> tuple[np.ndarray, np.ndarray]:
    ref = np.cumsum(0.002 * g.normal(size=(n, 3)), axis=0) + np.array([0.05, -0.02, 0.1])
    pred = ref + 0.001 * g.normal(size=(n, 3)) + np.array([0.003, 0.0, -0.002])
    return pred, ref


def test_rigid_mae_matches_an_independent_scipy_computation() -> None:
    g = rng(5)
    pred, ref = _noisy_pair(g)
    s = np.arange(90) >= 30
    rs, _ = Rotation.align_vectors(ref[s] - ref[s].mean(0), pred[s] - pred[s].mean(0))
    moved = rs.apply(pred[s] - pred[s].mean(0)) + ref[s].mean(0)
    expected = 100.0 * np.abs(moved - ref[s]).mean()
    assert M.rigid_mae_cm(pred, ref, s) == pytest.approx(expected, rel=1e-10)


def test_rigid_mae_invariant_to_rigid_motion_of_prediction() -> None:
    g = rng(6)
    pred, ref = _noisy_pair(g)
    s = np.arange(90) >= 30
    base = M.rigid_mae_cm(pred, ref, s)
    assert base > 0.01
    for _ in range(10):
        r, t = random_rigid(g)
        assert M.rigid_mae_cm(pred @ r.T + t, ref, s) == pytest.approx(base, rel=1e-9)


def test_rigid_mae_zero_for_rigidly_moved_reference() -> None:
    g = rng(7)
    _, ref = _noisy_pair(g)
    r, t = random_rigid(g)
    s = np.ones(90, dtype=bool)
    assert M.rigid_mae_cm(ref @ r.T + t, ref, s) == pytest.approx(0.0, abs=1e-10)


def test_rigid_mae_fits_on_scoring_frames_only() -> None:
    g = rng(8)
    pred, ref = _noisy_pair(g)
    s = np.arange(90) >= 30
    wild = pred.copy()
    wild[:30] += 10.0  # calibration frames do not enter the rigid fit
    assert M.rigid_mae_cm(wild, ref, s) == pytest.approx(M.rigid_mae_cm(pred, ref, s))


def test_calibrated_mae_zero_for_constant_offset_and_hand_value() -> None:
    g = rng(9)
    _, ref = _noisy_pair(g)
    c = np.arange(90) < 30
    assert M.calibrated_mae_cm(ref + np.array([0.1, -0.2, 0.05]), ref, c, ~c) == pytest.approx(
        0.0, abs=1e-12
    )
    # hand example: residual +1 cm on C in x, +3 cm on S in x -> after calibration 2 cm in x
    pred = ref.copy()
    pred[c, 0] += 0.01
    pred[~c, 0] += 0.03
    assert M.calibrated_mae_cm(pred, ref, c, ~c) == pytest.approx(2.0 / 3.0)


def test_state_metrics_undefined_on_empty_intervals() -> None:
    pred, ref = _noisy_pair(rng(10), 5)
    none = np.zeros(5, dtype=bool)
    assert math.isnan(M.rigid_mae_cm(pred, ref, none))
    assert math.isnan(M.calibrated_mae_cm(pred, ref, none, ~none))
    assert math.isnan(M.calibrated_mae_cm(pred, ref, ~none, none))
    assert math.isnan(M.jaw_mae_deg(pred[:, 0], ref[:, 0], none))


def test_orientation_error_is_exactly_90_degrees_for_a_quarter_turn() -> None:
    q_ref = np.tile([0.0, 0.0, 0.0, 1.0], (4, 1))
    s = math.sqrt(0.5)
    q_pred = np.array([[0, 0, s, s], [s, 0, 0, s], [0, -s, 0, -s], [0, 0, 2 * s, 2 * s]])
    np.testing.assert_allclose(M.orientation_error_deg(q_pred, q_ref), 90.0, atol=1e-12)


def test_orientation_error_matches_the_papers_arccos_form_and_ignores_sign() -> None:
    g = rng(11)
    a = Rotation.random(500, random_state=1).as_quat()
    b = Rotation.random(500, random_state=2).as_quat()
    paper = (360.0 / math.pi) * np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), 0, 1))
    got = M.orientation_error_deg(3.0 * a, -b)
    np.testing.assert_allclose(got, paper, atol=1e-6)
    ang = Rotation.from_quat(a).inv() * Rotation.from_quat(b)
    np.testing.assert_allclose(got, np.degrees(ang.magnitude()), atol=1e-9)
    assert M.orientation_error_deg(a[:1], a[:1])[0] == pytest.approx(0.0, abs=1e-12)
    bad = a[:3].copy()
    bad[0] = 0.0
    bad[1, 2] = np.nan
    e = M.orientation_error_deg(bad, b[:3])
    assert np.isnan(e[:2]).all() and np.isfinite(e[2])
    del g


def test_jaw_mae_in_degrees() -> None:
    ref = np.linspace(0, 1, 10)
    pred = ref + np.where(np.arange(10) % 2 == 0, 0.01, -0.03)
    s = np.arange(10) >= 2
    assert M.jaw_mae_deg(pred, ref, s) == pytest.approx(math.degrees(0.02))


def test_calibration_masks_first_second() -> None:
    t = np.arange(0, 2, 1 / 30) + 5.0
    c, s = M.calibration_masks(t)
    assert c.sum() == 30 and s.sum() == 30 and not (c & s).any()


def test_batched_state_errors_equal_per_arm_functions() -> None:
    g = rng(20)
    refs = [
        make_trajectory(g, f"e{i}", n, gaps)
        for i, (n, gaps) in enumerate([(90, ()), (150, (40,)), (45, (10, 20)), (20, ())])
    ]
    preds = [perturb(g, r) for r in refs]
    res = M.state_errors(preds, refs)
    assert res.included.tolist() == [True, True, True, False]  # 20 frames: no scoring interval
    assert res.n_excluded == 1
    for i, (p, r) in enumerate(zip(preds, refs, strict=True)):
        c, s = M.calibration_masks(r.timestamp_s)
        for a in range(2):
            if not res.included[i]:
                assert math.isnan(res.rigid_cm[i, a])
                continue
            assert res.rigid_cm[i, a] == pytest.approx(
                M.rigid_mae_cm(p.position_m[a], r.position_m[a], s), rel=1e-9
            )
            assert res.calibrated_cm[i, a] == pytest.approx(
                M.calibrated_mae_cm(p.position_m[a], r.position_m[a], c, s), rel=1e-9
            )
            assert res.orientation_deg[i, a] == pytest.approx(
                M.orientation_mae_deg(p.quat_xyzw[a], r.quat_xyzw[a], s), rel=1e-9
            )
            assert res.jaw_deg[i, a] == pytest.approx(
                M.jaw_mae_deg(p.jaw_rad[a], r.jaw_rad[a], s), rel=1e-9
            )
    ep = res.episode("rigid_cm")
    assert ep[0] == pytest.approx(res.rigid_cm[0].mean())
    assert res.mean("rigid_cm") == pytest.approx(np.mean(ep[:3]))


def test_trajectory_checks_shapes_and_pairs() -> None:
    g = rng(25)
    tr = make_trajectory(g, "e", 10)
    with pytest.raises(FormatError, match="expected position"):
        M.Trajectory(
            "x", tr.timestamp_s, tr.position_m[:, :5], tr.quat_xyzw, tr.jaw_rad, tr.interval_id
        )
    other = make_trajectory(g, "e", 11)
    with pytest.raises(FormatError, match="frames"):
        M.state_errors([other], [tr])
    with pytest.raises(FormatError, match="predictions"):
        M.motion_errors([], [tr], 0.5)


# ------------------------------------------------------------------------------ missing predictions
def test_missing_predictions_raise_by_default_naming_episode_arm_and_count() -> None:
    g = rng(30)
    refs = [make_trajectory(g, "a", 90), make_trajectory(g, "b", 60)]
    preds = [perturb(g, r) for r in refs]
    preds[1] = _with_nan(preds[1], "jaw_rad", 1, slice(5, 12))
    for fn in (
        lambda **kw: M.state_errors(preds, refs, **kw),
        lambda **kw: M.motion_errors(preds, refs, 0.6, **kw),
    ):
        with pytest.raises(FormatError, match=r"episode b arm psm2: 7 of 60 .*allow_missing=True"):
            fn()
        fn(allow_missing=True)  # the opt-in scores the predicted frames
    # NaN where the reference itself is unusable is not a missing prediction
    ref_gap = _with_nan(refs[0], "position_m", 0, slice(40, 50))
    pred_gap = _with_nan(preds[0], "position_m", 0, slice(40, 50))
    assert M.missing_prediction_frames([pred_gap], [ref_gap]).tolist() == [[0, 0]]
    M.state_errors([pred_gap], [ref_gap])


def test_state_errors_count_missing_predictions_and_keep_the_reference_episode_set() -> None:
    g = rng(32)
    refs = [make_trajectory(g, f"e{i}", 90) for i in range(3)]
    preds = [perturb(g, r) for r in refs]
    ra = M.state_errors(preds, refs)
    # e0: arm psm1 has no position anywhere in C (first 30 frames); e2: nothing predicted
    p2 = list(preds)
    p2[0] = _with_nan(preds[0], "position_m", 0, slice(0, 30))
    p2[2] = M.Trajectory(
        "e2",
        refs[2].timestamp_s,
        np.full((2, 90, 3), np.nan),
        np.full((2, 90, 4), np.nan),
        np.full((2, 90), np.nan),
        refs[2].interval_id,
    )
    rb = M.state_errors(p2, refs, allow_missing=True)
    np.testing.assert_array_equal(ra.included, rb.included)
    assert rb.n_excluded == 0
    for m in M.StateErrors.METRICS:
        np.testing.assert_array_equal(ra.reference_defined[m], rb.reference_defined[m])
        assert ra.n_frames_missing(m) == 0 and ra.n_scored(m) == 3
    # calibrated: e0 psm1 has no C frame -> the episode is left out (not silently one arm)
    assert math.isnan(rb.calibrated_cm[0, 0]) and np.isfinite(rb.calibrated_cm[0, 1])
    assert rb.prediction_undefined["calibrated_cm"].tolist() == [True, False, True]
    assert math.isnan(rb.episode("calibrated_cm")[0])
    assert rb.mean("calibrated_cm") == pytest.approx(ra.episode("calibrated_cm")[1])
    assert rb.frames_missing["calibrated_cm"][0].tolist() == [30, 0]
    assert rb.frames_missing["calibrated_cm"][2].tolist() == [90, 90]
    # rigid is fitted on S only: e0 is still scored, on all of its S frames
    assert rb.prediction_undefined["rigid_cm"].tolist() == [False, False, True]
    assert rb.frames_missing["rigid_cm"][0].tolist() == [0, 0]
    assert rb.rigid_cm[0, 0] == pytest.approx(ra.rigid_cm[0, 0])
    for m in M.StateErrors.METRICS:
        assert rb.n_reference_defined(m) == 3
        assert rb.n_scored(m) + rb.n_prediction_undefined(m) == 3


def test_rigid_metric_needs_three_scoring_frames() -> None:
    g = rng(33)
    p, r = _noisy_pair(g, 5)
    for n in (1, 2):
        s = np.zeros(5, dtype=bool)
        s[:n] = True
        assert math.isnan(M.rigid_mae_cm(p, r, s))
    s = np.array([True, True, True, False, False])
    assert M.rigid_mae_cm(p, r, s) > 0
    # batched: 32 frames at 30 fps leave 2 scoring frames -> rigid undefined by the reference,
    # the other state metrics still scored
    ref = make_trajectory(g, "short", 32)
    res = M.state_errors([perturb(g, ref)], [ref])
    assert res.included.tolist() == [True]
    assert res.reference_defined["rigid_cm"].tolist() == [[False, False]]
    assert np.isnan(res.rigid_cm).all() and res.n_reference_defined("rigid_cm") == 0
    assert res.prediction_undefined["rigid_cm"].tolist() == [False]  # not the method's fault
    assert np.isfinite(res.calibrated_cm).all()
