"""Tests of openh_kin.metrics.motion against closed forms and the single-arm definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from metric_cases import make_trajectory, perturb, random_rigid, rng
from metric_cases import with_nan as _with_nan
from scipy.integrate import quad

from openh_kin import metrics as M
from openh_kin.episode import Intervals
from openh_kin.errors import FormatError


# ------------------------------------------------------------------------------ path and speed
def test_path_length_hand_example_and_gap() -> None:
    p = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 12], [100, 100, 100], [100, 100, 101.0]])
    pm = np.array([True, True, False, True])
    assert M.path_length_m(p, pm) == pytest.approx(5 + 12 + 1)
    assert M.path_length_m(p[:1], np.zeros(0, dtype=bool)) == 0.0


def test_path_length_invariant_to_rigid_motion() -> None:
    g = rng(12)
    p = np.cumsum(g.normal(size=(100, 3)), axis=0)
    pm = Intervals.from_runs([(0, 40), (40, 100)], 100).pair_mask
    base = M.path_length_m(p, pm)
    for _ in range(5):
        r, t = random_rigid(g)
        assert M.path_length_m(p @ r.T + t, pm) == pytest.approx(base, rel=1e-12)


def test_mean_speed_constant_velocity_and_gaps() -> None:
    t = np.concatenate([np.arange(30) / 30, 5 + np.arange(30) / 30])
    v = np.array([0.01, 0.02, -0.02])
    p = t[:, None] * v + np.where(t[:, None] > 2, 1.0, 0.0)  # a jump across the gap
    pm = Intervals.from_timestamps(t, 30.0).pair_mask
    assert M.mean_speed_m_s(p, t, pm) == pytest.approx(float(np.linalg.norm(v)), rel=1e-12)
    assert math.isnan(M.mean_speed_m_s(p[:1], t[:1], np.zeros(0, dtype=bool)))


# ------------------------------------------------------------------------------ LDJ
def minimum_jerk(t: np.ndarray, d: float, length: float, direction: np.ndarray) -> np.ndarray:
    s = t / d
    x = length * (10 * s**3 - 15 * s**4 + 6 * s**5)
    return x[:, None] * direction[None, :] / np.linalg.norm(direction)


def ldj_closed_form_minimum_jerk(d: float, length: float) -> float:
    # jerk = L/D^3 (60 - 360 s + 360 s^2); J = L^2/D^5 * int_0^1 (60 - 360 s + 360 s^2)^2 ds
    integral, _ = quad(lambda s: (60 - 360 * s + 360 * s * s) ** 2, 0.0, 1.0)
    assert integral == pytest.approx(720.0)
    j = length**2 / d**5 * integral
    return -math.log(d**5 * j / length**2)


def ldj_closed_form_sinusoid(amplitude: float, periods: int, d: float) -> float:
    # x = A sin(w t) over `periods` full periods: J = A^2 w^6 D/2, L = 4 A periods
    w = 2 * math.pi * periods / d
    j = amplitude**2 * w**6 * d / 2
    length = 4 * amplitude * periods
    return -math.log(d**5 * j / length**2)


@pytest.mark.parametrize(("d", "length"), [(1.0, 0.05), (2.5, 0.01), (4.0, 0.2)])
def test_ldj_minimum_jerk_matches_closed_form(d: float, length: float) -> None:
    t = np.linspace(0, d, round(30 * d) + 1)
    p = minimum_jerk(t, d, length, np.array([1.0, -2.0, 0.5])) + 0.1
    got = M.log_dimensionless_jerk(p, t, np.zeros(t.size, np.int64))
    expected = ldj_closed_form_minimum_jerk(d, length)
    assert expected == pytest.approx(-math.log(720.0))
    assert abs(got - expected) <= 0.01 * abs(expected)


@pytest.mark.parametrize(("periods", "d"), [(1, 1.0), (2, 3.0), (3, 6.0)])
def test_ldj_sinusoid_matches_closed_form(periods: int, d: float) -> None:
    t = np.linspace(0, d, round(30 * d) + 1)
    a = 0.02
    w = 2 * math.pi * periods / d
    p = np.stack([a * np.sin(w * t), np.zeros_like(t), np.full_like(t, 0.3)], axis=1)
    got = M.log_dimensionless_jerk(p, t, np.zeros(t.size, np.int64))
    expected = ldj_closed_form_sinusoid(a, periods, d)
    assert abs(got - expected) <= 0.01 * abs(expected)


def test_ldj_nonuniform_timestamps_and_rigid_invariance() -> None:
    g = rng(13)
    d = 2.0
    t = np.linspace(0, d, 61)
    t[1:-1] += g.uniform(-0.3, 0.3, 59) / 30  # jittered clock, still increasing
    p = minimum_jerk(t, d, 0.08, np.array([0.0, 1.0, 1.0]))
    got = M.log_dimensionless_jerk(p, t, np.zeros(61, np.int64))
    expected = ldj_closed_form_minimum_jerk(d, 0.08)
    assert abs(got - expected) <= 0.01 * abs(expected)
    r, tr = random_rigid(g)
    moved = M.log_dimensionless_jerk(p @ r.T + tr, t, np.zeros(61, np.int64))
    assert moved == pytest.approx(got, rel=1e-9)


def test_ldj_intervals_combine_by_duration_and_skip_short_ones() -> None:
    t1 = np.linspace(0, 1.0, 31)
    t2 = 3.0 + np.linspace(0, 2.0, 61)
    t3 = 6.0 + np.arange(7) / 30  # 7 frames: skipped
    p1 = minimum_jerk(t1, 1.0, 0.05, np.array([1.0, 0, 0]))
    p2 = np.stack([0.02 * np.sin(2 * math.pi * (t2 - 3.0) / 2.0), 0 * t2, 0 * t2], 1)
    p3 = np.random.default_rng(0).normal(size=(7, 3))
    t = np.concatenate([t1, t2, t3])
    p = np.concatenate([p1, p2, p3])
    ids = np.repeat([0, 1, 2], [31, 61, 7])
    l1 = M.log_dimensionless_jerk(p1, t1, np.zeros(31, np.int64))
    l2 = M.log_dimensionless_jerk(p2, t2, np.zeros(61, np.int64))
    got = M.log_dimensionless_jerk(p, t, ids)
    assert got == pytest.approx((1.0 * l1 + 2.0 * l2) / 3.0, rel=1e-12)
    pooled = M.log_dimensionless_jerk(p, t, ids, combine="pooled")
    assert np.isfinite(pooled) and pooled != pytest.approx(got)
    # the same episode with a NaN frame instead of each interval boundary
    pn = np.concatenate([p1, [[np.nan] * 3], p2, [[np.nan] * 3], p3])
    tn = np.concatenate([t1, [2.0], t2, [5.5], t3])
    assert M.log_dimensionless_jerk(pn, tn, np.zeros(tn.size, np.int64)) == pytest.approx(got)
    assert math.isnan(M.log_dimensionless_jerk(p3, t3, np.zeros(7, np.int64)))
    assert np.isfinite(M.log_dimensionless_jerk(p3, t3, np.zeros(7, np.int64), min_frames=7))


def test_ldj_undefined_without_motion_or_jerk() -> None:
    t = np.arange(40) / 30
    still = np.zeros((40, 3))
    line = t[:, None] * np.array([0.01, 0.0, 0.0]) + 0.123
    assert math.isnan(M.log_dimensionless_jerk(still, t, np.zeros(40, np.int64)))
    assert math.isnan(M.log_dimensionless_jerk(line, t, np.zeros(40, np.int64)))
    with pytest.raises(ValueError, match="min_frames"):
        M.log_dimensionless_jerk(line, t, np.zeros(40, np.int64), min_frames=4)
    with pytest.raises(FormatError, match="increase"):
        M.log_dimensionless_jerk(line, np.zeros(40), np.zeros(40, np.int64))


# ------------------------------------------------------------------------------ closures
def test_jaw_closures_hand_examples() -> None:
    thr = 0.5
    x = np.array([1.0, 0.9, 0.2, 0.1, 0.8, 0.9, 0.3, 0.2])
    assert M.jaw_closures(x, thr, 0.0) == 2
    assert M.jaw_closures(x[2:], thr, 0.0) == 1  # starts closed: first closure at index 6
    chatter = np.array([1.0, 0.49, 0.51, 0.49, 0.51, 0.49, 0.1, 0.9, 0.1])
    assert M.jaw_closures(chatter, thr, 0.0) == 4
    assert M.jaw_closures(chatter, thr, 0.05) == 2
    # never counted across a gap; NaN frames act as gaps
    g = np.array([1.0, 1.0, 0.0, 0.0])
    assert M.jaw_closures(g, thr, 0.0, interval_id=np.array([0, 0, 1, 1])) == 0
    assert M.jaw_closures(np.array([1.0, np.nan, 0.0]), thr, 0.0) == 0
    assert M.jaw_closures(np.array([1.0, 0.6, 0.4, 0.0]), thr, 0.2) == 1
    with pytest.raises(ValueError, match="hysteresis"):
        M.jaw_closures(g, thr, -1.0)


def test_jaw_threshold_from_training() -> None:
    a = np.concatenate([np.zeros(50), np.ones(50)])
    assert M.jaw_threshold_from_training([a, a[::-1]]) == pytest.approx(0.5)
    assert M.jaw_threshold_from_training(np.linspace(0, 1, 101), low_quantile=0.0) == (
        pytest.approx(0.475)
    )
    with pytest.raises(FormatError):
        M.jaw_threshold_from_training([np.array([np.nan])])


# ------------------------------------------------------------------------------ batched layer
def test_batched_motion_indicators_equal_per_arm_functions() -> None:
    g = rng(21)
    refs = [
        make_trajectory(g, f"e{i}", n, gaps)
        for i, (n, gaps) in enumerate([(90, ()), (150, (40, 44)), (30, (3, 10)), (1, ())])
    ]
    thr = 0.6
    res = M.motion_indicators(refs, thr)
    for i, r in enumerate(refs):
        pm = Intervals(r.interval_id).pair_mask
        for a in range(2):
            assert res.path_m[i, a] == pytest.approx(M.path_length_m(r.position_m[a], pm))
            sp = M.mean_speed_m_s(r.position_m[a], r.timestamp_s, pm)
            assert res.speed_m_s[i, a] == pytest.approx(sp, nan_ok=True)
            ldj = M.log_dimensionless_jerk(r.position_m[a], r.timestamp_s, r.interval_id)
            assert res.ldj[i, a] == pytest.approx(ldj, nan_ok=True)
            assert res.closures[i, a] == M.jaw_closures(
                r.jaw_rad[a], thr, interval_id=r.interval_id
            )
    assert math.isnan(res.ldj[3, 0]) and math.isnan(res.speed_m_s[3, 0])


def with_nan_gap_frames(tr: M.Trajectory, fill: dict[int, int]) -> M.Trajectory:
    """Insert `fill[k]` NaN frames before frame k (a gap boundary), one interval overall."""
    idx: list[int] = []
    for k in range(tr.n_frames):
        idx.extend([-1] * fill.get(k, 0))
        idx.append(k)
    sel = np.array(idx)
    real = sel >= 0
    t = np.empty(sel.size)
    t[real] = tr.timestamp_s[sel[real]]
    for j in np.flatnonzero(~real):  # timestamps of the missing frames: linear fill
        t[j] = np.nan
    good = np.flatnonzero(real)
    t[~real] = np.interp(np.flatnonzero(~real), good, t[real])

    def take(a: np.ndarray) -> np.ndarray:
        out = np.full((a.shape[0], sel.size, *a.shape[2:]), np.nan)
        out[:, real] = a[:, sel[real]]
        return out

    return M.Trajectory(
        tr.key,
        t,
        take(tr.position_m),
        take(tr.quat_xyzw),
        take(tr.jaw_rad),
        np.zeros(sel.size, np.int64),
    )


def test_gaps_as_nan_frames_or_interval_boundaries_give_identical_metrics() -> None:
    g = rng(22)
    ref = make_trajectory(g, "e", 120, gaps=(50, 80))
    pred = perturb(g, ref)
    fill = {50: 15, 80: 15}
    ref_n, pred_n = with_nan_gap_frames(ref, fill), with_nan_gap_frames(pred, fill)
    assert ref_n.n_frames == 150 and Intervals(ref_n.interval_id).n_intervals == 1
    s1 = M.state_errors([pred], [ref])
    s2 = M.state_errors([pred_n], [ref_n])
    for m in M.StateErrors.METRICS:
        np.testing.assert_allclose(getattr(s1, m), getattr(s2, m), rtol=1e-10)
    m1 = M.motion_errors([pred], [ref], 0.6)
    m2 = M.motion_errors([pred_n], [ref_n], 0.6)
    for m in M.MotionErrors.METRICS:
        np.testing.assert_allclose(getattr(m1, m), getattr(m2, m), rtol=1e-10)
    for attr in ("path_m", "speed_m_s", "ldj", "closures"):
        np.testing.assert_allclose(
            getattr(m1.reference, attr), getattr(m2.reference, attr), rtol=1e-10
        )
    assert np.all(np.isfinite(m1.ldj))


def test_motion_errors_average_arms_before_the_absolute_error() -> None:
    g = rng(23)
    ref = make_trajectory(g, "e", 90)
    pred_pos = ref.position_m.copy()
    # arm 0 travels 2x as far, arm 1 half as far (about its start): errors partly cancel
    pred_pos[0] = ref.position_m[0, :1] + 2.0 * (ref.position_m[0] - ref.position_m[0, :1])
    pred_pos[1] = ref.position_m[1, :1] + 0.5 * (ref.position_m[1] - ref.position_m[1, :1])
    pred = M.Trajectory("e", ref.timestamp_s, pred_pos, ref.quat_xyzw, ref.jaw_rad, ref.interval_id)
    res = M.motion_errors([pred], [ref], 0.6)
    lr = res.reference.path_m[0]
    expected = 100.0 * abs((2.0 * lr[0] + 0.5 * lr[1]) / 2.0 - lr.mean())
    assert res.path_cm[0] == pytest.approx(expected)
    assert res.closures[0] == 0.0
    assert res.ldj[0] == pytest.approx(0.0, abs=1e-9)  # LDJ is amplitude-invariant


def test_ldj_errors_use_reference_defined_episodes() -> None:
    g = rng(24)
    defined = make_trajectory(g, "a", 60)
    short = make_trajectory(g, "b", 60, gaps=tuple(range(6, 60, 6)))  # intervals of 6 frames
    still = M.Trajectory(
        "a",
        defined.timestamp_s,
        np.zeros((2, 60, 3)),
        defined.quat_xyzw,
        defined.jaw_rad,
        defined.interval_id,
    )
    res = M.motion_errors([still, perturb(g, short)], [defined, short], 0.6)
    assert res.reference_defined["ldj"].tolist() == [True, False]
    assert res.prediction_undefined["ldj"].tolist() == [True, False]
    assert np.isnan(res.ldj).all() and math.isnan(res.mean("ldj"))
    assert np.isfinite(res.path_cm).all()


def test_reference_indicators_and_defined_episodes_do_not_depend_on_the_prediction() -> None:
    g = rng(31)
    refs = [make_trajectory(g, "a", 90), make_trajectory(g, "b", 40)]
    full = [perturb(g, r) for r in refs]
    # method B predicts nothing in the first 35 frames (a warm-up window): episode b keeps only
    # 5 frames, too short for LDJ, while the reference defines LDJ there
    warm = [_with_nan(p, "position_m", slice(None), slice(0, 35)) for p in full]
    ea = M.motion_errors(full, refs, 0.6)
    eb = M.motion_errors(warm, refs, 0.6, allow_missing=True)
    alone = M.motion_indicators(refs, 0.6, frame_masks=[r.frame_ok() for r in refs])
    for attr in ("path_m", "speed_m_s", "ldj", "closures"):
        np.testing.assert_array_equal(getattr(ea.reference, attr), getattr(alone, attr))
        np.testing.assert_array_equal(getattr(eb.reference, attr), getattr(alone, attr))
    for k in M.MotionErrors.METRICS:
        np.testing.assert_array_equal(ea.reference_defined[k], eb.reference_defined[k])
        assert ea.n_frames_missing(k) == 0
    assert ea.reference_defined["ldj"].tolist() == [True, True]
    # B is compared with the whole reference path, and everything it skipped is counted
    assert eb.prediction.path_m[0, 0] < eb.reference.path_m[0, 0]
    assert eb.frames_missing["path_cm"].tolist() == [[35, 35], [35, 35]]
    assert eb.frames_missing["closures"].tolist() == [[0, 0], [0, 0]]  # jaw was predicted
    assert eb.prediction_undefined["ldj"].tolist() == [False, True]
    assert eb.n_scored("ldj") == 1 and eb.n_reference_defined("ldj") == 2


def test_jaw_closures_initial_state_inside_the_hysteresis_band() -> None:
    thr, h = 0.5, 0.1
    # starts inside the band below the threshold: closed, so dropping below thr - h is no closure
    assert M.jaw_closures(np.array([0.45, 0.45, 0.3, 0.3]), thr, h) == 0
    # starts inside the band above the threshold: open, so the drop is one closure
    assert M.jaw_closures(np.array([0.55, 0.55, 0.3, 0.3]), thr, h) == 1
    # the same through the batched indicators (a run starting after a gap counts alike)
    ref = make_trajectory(rng(34), "e", 8)
    jaw = np.array([[0.45, 0.45, 0.3, 0.3, 0.55, 0.55, 0.3, 0.3]] * 2)
    ids = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    tr = M.Trajectory("e", ref.timestamp_s, ref.position_m, ref.quat_xyzw, jaw, ids)
    assert M.motion_indicators([tr], thr, hysteresis_rad=h).closures.tolist() == [[1.0, 1.0]]
