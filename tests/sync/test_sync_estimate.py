"""Offset estimation: the shared-Gram CV against a naive oracle, the estimate on closed-form
clips (shifts, base frames, gap encodings, sub-frame), and every release reason."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sync_factories import make_clip

from openh_kin.episode import ArmStates, Episode
from openh_kin.errors import ArgumentError, SyncError
from openh_kin.sync import SyncParams, apply_offsets, estimate_offset
from openh_kin.sync.estimate import (
    _competitors,
    _minima_prominence,
    _problem,
    _retest,
    subframe_vertex,
)
from openh_kin.sync.ridge import cv_curve, cv_curve_naive, merge_masks


@pytest.mark.parametrize("select_at", [None, 1])
@pytest.mark.parametrize("score_ends", [True, False])
def test_shared_gram_cv_equals_naive_refits(select_at: int | None, score_ends: bool) -> None:
    rng = np.random.default_rng(3)
    k, n, p, d = 3, 53, 5, 6
    x = rng.normal(size=(k, n, p))
    x[:, :, 0] = 1.0
    y = x[1] @ rng.normal(size=(p, d)) + 0.3 * rng.normal(size=(n, d))
    m = rng.random((n, d)) > 0.25
    m[:, 1] = m[:, 0]
    kw = dict(folds=7, penalties=(1e-4, 1e-2, 1.0), inner=3, select_at=select_at)
    fast = cv_curve(x, y, m, score_ends=score_ends, **kw)  # type: ignore[arg-type]
    slow = cv_curve_naive(x, y, m, score_ends=score_ends, **kw)  # type: ignore[arg-type]
    np.testing.assert_allclose(fast.error, slow.error, rtol=1e-10)
    np.testing.assert_allclose(fast.block_sse, slow.block_sse, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(fast.penalty_index, slow.penalty_index)
    assert fast.n_scored == slow.n_scored
    assert np.argmin(fast.error) == 1  # the design that generated y


def test_merge_masks_keeps_intersections() -> None:
    rng = np.random.default_rng(0)
    base = rng.random(100) > 0.2
    a = base.copy()
    b = base.copy()
    b[np.flatnonzero(b)[:3]] = False  # 3 of ~80 frames differ: merged
    c = rng.random(100) > 0.5  # unrelated: its own group
    out = merge_masks(np.stack([a, b, c], axis=1), 0.9)
    np.testing.assert_array_equal(out[:, 0], a & b)
    np.testing.assert_array_equal(out[:, 1], a & b)
    np.testing.assert_array_equal(out[:, 2], c)
    np.testing.assert_array_equal(merge_masks(np.stack([a, b], 1), 1.0), np.stack([a, b], 1))


def test_parabola_vertex_and_prominence() -> None:
    for true in (-0.4, 0.0, 0.23):
        e = [(x - true) ** 2 + 1.0 for x in (-1, 0, 1)]
        assert subframe_vertex(*e) == pytest.approx(true)
    assert subframe_vertex(1.0, 1.0, 1.0) == 0.0
    e = np.array([5.0, 1.0, 4.0, 2.0, 6.0])
    mins = dict(_minima_prominence(e))
    assert mins[1] == np.inf  # the global minimum: nothing lower on either side
    assert mins[3] == pytest.approx(2.0)  # rises to 4 before the curve drops below 2


@pytest.mark.parametrize(
    ("kw", "truth"),
    [
        ({"offset": 4}, 4),
        ({"offset": -7, "base": True}, -7),  # states in a rotated, translated base frame
        ({"offset": 5, "gaps": [(60, 6)], "encoding": "timestamp"}, 5),  # converter gaps
        ({"offset": 5, "gaps": [(60, 6)], "encoding": "frame_index"}, 5),
        ({"offset": 8, "seed": 5, "noise_px": 2.0}, 8),
    ],
)
def test_estimates_the_true_offset(kw: dict[str, object], truth: int) -> None:
    ep, lm = make_clip(**kw)  # type: ignore[arg-type]
    ce = estimate_offset(ep, lm)
    rec = ce.record
    assert rec.status == "estimated", rec.reason
    assert rec.offset_frames == truth
    assert rec.offset_s == pytest.approx(rec.offset_subframe / 30.0)
    assert rec.frames_used >= 40
    # +-1 s at 30 fps, narrowed when a gap leaves too few frames pairable over all of it
    assert len(rec.curve_offsets) == len(rec.curve_cv_error) == 2 * ce.search_range_frames + 1
    assert ce.search_range_frames == (30 if "gaps" not in kw else ce.search_range_frames)
    assert 12 <= ce.search_range_frames <= 30
    assert rec.cv_error_at_offset is not None and rec.cv_error_at_zero is not None
    assert rec.cv_error_at_offset <= rec.cv_error_at_zero


@pytest.mark.parametrize(("offset", "seed"), [(2.6, 0), (-3.4, 3), (-2.2, 7)])
def test_subframe_refinement(offset: float, seed: int) -> None:
    ep, lm = make_clip(offset=offset, seed=seed)
    rec = estimate_offset(ep, lm).record
    assert rec.status == "estimated"
    assert abs(rec.offset_subframe - offset) < 0.3


@settings(max_examples=6, deadline=None)
@given(j=st.integers(-6, 6))
def test_shifting_kinematics_by_j_rows_moves_the_estimate_by_j(j: int) -> None:
    ep0, lm = make_clip(offset=3, seed=11)
    ep, lm_j = make_clip(offset=3, seed=11, shift_rows=j)
    np.testing.assert_array_equal(lm["landmarks"], lm_j["landmarks"])
    a = estimate_offset(ep0, lm).record
    b = estimate_offset(ep, lm_j).record
    assert a.status == b.status == "estimated"
    assert b.offset_frames == a.offset_frames - j


def test_applying_the_estimate_and_reestimating_gives_zero() -> None:
    ep, lm = make_clip(offset=6, seed=2)
    rec = estimate_offset(ep, lm).record
    assert rec.offset_frames == 6
    al = apply_offsets(ep, rec.offset_frames)
    lm2 = {k: v[al.rows] for k, v in lm.items()}
    again = estimate_offset(al.episode, lm2).record
    assert again.status == "estimated"
    assert again.offset_frames == 0


def _with_arms(ep: Episode, fn) -> Episode:  # type: ignore[no-untyped-def]
    arms = {a: fn(s) for a, s in ep.arms.items()}
    return Episode(
        key=ep.key,
        leaf=ep.leaf,
        episode_index=0,
        fps=ep.fps,
        timestamp_s=ep.timestamp_s,
        frame_index=ep.frame_index,
        arms=arms,
        intervals=ep.intervals,
    )


def test_release_reasons() -> None:
    ep, lm = make_clip(offset=3)
    assert estimate_offset(ep, None).record.reason == "not_in_store"
    none = {
        **lm,
        "available": np.zeros_like(lm["available"]),
        "landmarks": np.full_like(lm["landmarks"], np.nan),
    }
    r = estimate_offset(ep, none).record
    assert (r.status, r.reason) == ("released", "no_landmarks")
    one = {**lm, "available": np.zeros_like(lm["available"])}
    one["available"][70] = lm["available"][70]
    r = estimate_offset(ep, one).record
    assert (r.status, r.reason, r.frames_used) == ("released", "too_few_frames", 1)
    still = _with_arms(
        ep,
        lambda s: ArmStates(
            np.broadcast_to(s.position_m[0], s.position_m.shape),
            np.broadcast_to(s.quat_xyzw[0], s.quat_xyzw.shape),
            np.full_like(s.jaw_rad, s.jaw_rad[0]),
            s.valid,
        ),
    )
    assert estimate_offset(still, lm).record.reason == "constant_kinematics"
    # every frame separated by gaps: no frame has a partner at any offset but 0
    gappy, lm_g = make_clip(n=80, offset=0, gaps=[(t, 2) for t in range(79)])
    assert gappy.intervals.n_intervals == 80
    r = estimate_offset(gappy, lm_g).record
    assert (r.status, r.reason) == ("released", "no_pairable_frames")
    for r in (estimate_offset(ep, none).record, estimate_offset(gappy, lm_g).record):
        assert r.offset_frames == 0 and r.applied_offset == 0.0


def test_flat_and_boundary_curves_are_released() -> None:
    ep, lm = make_clip(offset=3, seed=4)
    rng = np.random.default_rng(0)
    noise = {
        **lm,
        "landmarks": np.where(
            lm["available"][..., None], rng.random(lm["landmarks"].shape), np.nan
        ).astype(np.float32),
    }
    r = estimate_offset(ep, noise).record
    assert r.status == "released"
    assert r.reason in ("poor_fit", "flat_curve")
    # true offset beyond a narrow range: the minimum sits on the edge
    for off in (13, 16):
        far, lm_far = make_clip(offset=off, seed=4)
        r = estimate_offset(far, lm_far, SyncParams(max_offset_s=0.4, min_range_s=0.4)).record
        assert (r.status, r.reason) == ("released", "boundary_minimum")


def test_frame_count_mismatch_and_bad_params() -> None:
    ep, lm = make_clip(offset=3)
    with pytest.raises(SyncError, match="frames"):
        estimate_offset(ep, {k: v[:-1] for k, v in lm.items()})
    with pytest.raises(ArgumentError, match="folds"):
        SyncParams(min_folds=2)
    with pytest.raises(ArgumentError, match="unknown sync parameters"):
        SyncParams.from_kwargs(max_ofset_s=1.0)


def test_penalty_per_candidate_and_cross_arm_agree_on_easy_clips() -> None:
    ep, lm = make_clip(offset=-5, seed=9)
    for p in (
        SyncParams(penalty_per_candidate=True),
        SyncParams(cross_arm=True),
        SyncParams(features="pose"),
        SyncParams(criterion="mse", score_ends=True),
    ):
        assert estimate_offset(ep, lm, p).record.offset_frames == -5


def test_midpoint_gripper_targets_ignore_left_right_swaps() -> None:
    from openh_kin.sync.estimate import landmark_targets, targets_per_arm

    _, lm = make_clip(n=60, offset=2, seed=4)
    swapped = {k: np.array(v, copy=True) for k, v in lm.items()}
    rows = np.arange(0, 60, 2)
    swapped["landmarks"][rows, :, 4], swapped["landmarks"][rows, :, 5] = (
        lm["landmarks"][rows, :, 5],
        lm["landmarks"][rows, :, 4],
    )
    y, m = landmark_targets(lm, "midpoint")
    y2, m2 = landmark_targets(swapped, "midpoint")
    assert y.shape == (60, 2 * targets_per_arm("midpoint")) == (60, 22)
    np.testing.assert_allclose(y2[m2], y[m], rtol=1e-6)
    np.testing.assert_array_equal(m, m2)
    # the values: first four landmarks as is, then the gripper midpoint and distance
    raw = np.asarray(lm["landmarks"], dtype=np.float64)
    ok = m[:, 10]
    np.testing.assert_allclose(y[:, 6:8][m[:, 6]], raw[:, 0, 3][m[:, 6]])
    np.testing.assert_allclose(y[ok, 8:10], 0.5 * (raw[ok, 0, 4] + raw[ok, 0, 5]))
    np.testing.assert_allclose(y[ok, 10], np.hypot(*(raw[ok, 0, 4] - raw[ok, 0, 5]).T))
    ys, _ = landmark_targets(lm)
    assert ys.shape == (60, 24)
    assert not np.allclose(landmark_targets(swapped, "sides")[0], ys)
    # the estimate does not change when the detector swaps the jaws
    ep, lm = make_clip(offset=5, seed=6, noise_px=1.0)
    sw = {k: np.array(v, copy=True) for k, v in lm.items()}
    rows = np.flatnonzero(np.random.default_rng(0).random(ep.n_frames) < 0.5)
    sw["landmarks"][rows, :, 4], sw["landmarks"][rows, :, 5] = (
        lm["landmarks"][rows, :, 5],
        lm["landmarks"][rows, :, 4],
    )
    mid = SyncParams(grippers="midpoint")
    a, b = estimate_offset(ep, lm, mid).record, estimate_offset(ep, sw, mid).record
    assert a.status == b.status == "estimated"
    assert a.offset_frames == b.offset_frames == 5
    with pytest.raises(ArgumentError, match="grippers"):
        landmark_targets(lm, "left")


def test_reliability_weights_follow_split_half_agreement() -> None:
    from openh_kin.sync.estimate import reliability_weights

    rng = np.random.default_rng(1)
    k, b = 21, 12
    shape = (np.arange(k) - 8.0) ** 2 + 5.0
    sse = np.empty((k, 3, b))
    sse[:, 0] = shape[:, None] * rng.uniform(0.9, 1.1, (k, b))  # the same bowl in every block
    sse[:, 1] = rng.uniform(1.0, 50.0, (k, b))  # a shape that does not repeat
    sse[:, 2] = 0.0
    cnt = np.full((3, b), 5)
    cnt[2] = 0  # not scored
    w = reliability_weights(sse, cnt)
    assert w[0] > 0.95
    assert w[1] < 0.5
    assert w[2] == 0.0
    # oracle: the correlation of the two half curves of coordinate 0
    h = [np.log(sse[:, 0, i::2].sum(axis=1) / (5.0 * len(range(i, b, 2))) + 1e-30) for i in (0, 1)]
    assert w[0] == pytest.approx(np.corrcoef(h[0], h[1])[0, 1])
    # nothing reliable: equal weights over the scored coordinates
    flat = reliability_weights(np.ones((k, 3, b)), cnt)
    np.testing.assert_array_equal(flat, [1.0, 1.0, 0.0])


def test_detection_outliers_flag_what_no_candidate_explains() -> None:
    from openh_kin.sync.estimate import detection_outliers

    rng = np.random.default_rng(2)
    n, p = 120, 4
    base = np.cumsum(rng.normal(size=(n + 10, p - 1)), axis=0)
    xk = np.stack([np.concatenate([np.ones((n, 1)), base[j : j + n]], 1) for j in range(7)])
    beta = rng.normal(size=(p, 2))
    y = xk[3] @ beta + 0.05 * rng.normal(size=(n, 2))  # candidate 3 is the truth
    y[40:44, 0] += 100.0  # a detector error over 4 frames of one coordinate
    m = np.ones((n, 2), dtype=bool)
    m[::7, 1] = False
    out = detection_outliers(xk, y, m, z=4.0)
    assert out[40:44, 0].all()
    assert out[:, 0].sum() <= 6
    assert out[:, 1].sum() <= 2  # the clean coordinate: explained at candidate 3
    assert not (out & ~m).any()


def test_curve_vertex_least_squares_parabola() -> None:
    from openh_kin.sync.estimate import curve_vertex

    offs = np.arange(-5, 6)
    for true in (-0.3, 0.0, 0.45, 1.2):
        err = np.exp(0.2 * (offs - true) ** 2 + 1.0)  # a parabola in the log
        i = int(np.argmin(err))
        for half in (1, 2, 3):
            assert curve_vertex(offs, err, i, half) == pytest.approx(true, abs=1e-9)
    # a minimum at the end of the curve stays there
    assert curve_vertex(offs, np.exp(offs.astype(float)), 0, 2) == -5.0


@pytest.mark.parametrize(("offset", "seed"), [(2.6, 0), (-3.4, 3)])
def test_subframe_steps_converge_on_exact_landmarks(offset: float, seed: int) -> None:
    from openh_kin.sync.estimate import subframe_step

    ep, lm = make_clip(offset=offset, seed=seed)
    v = float(round(offset))
    for _ in range(4):
        v += subframe_step(ep, lm, v)
    assert abs(v - offset) < 0.1
    rec = estimate_offset(ep, lm, SyncParams(subframe_steps=0, local_frames=0)).record
    rec3 = estimate_offset(ep, lm).record
    assert abs(rec3.offset_subframe - offset) <= abs(rec.offset_subframe - offset) + 0.05


def test_retest_confirms_the_true_minimum_against_a_rival_and_not_the_reverse() -> None:
    ep, lm = make_clip(n=100, offset=3, seed=16, noise_px=6.0)
    p = SyncParams()
    pr = _problem(ep, lm, p)
    assert not isinstance(pr, str)
    w = np.ones(pr.y.shape[1])
    assert _retest(pr, 3, [14], 30, p, w)  # the truth beats a rival 11 frames away
    assert not _retest(pr, 14, [3], 30, p, w)  # a wrong argmin is not confirmed
    # this clip's coarse curve is ambiguous; the retest on more frames resolves it
    off = estimate_offset(ep, lm, SyncParams(retest_ambiguous=False)).record
    on = estimate_offset(ep, lm, p).record
    assert (off.status, off.reason) == ("released", "ambiguous_minimum")
    assert (on.status, on.offset_frames) == ("estimated", 3)


def test_competitors_are_far_minima_not_clearly_worse() -> None:
    ep, lm = make_clip(n=100, offset=3, seed=16, noise_px=6.0)
    ce = estimate_offset(ep, lm, SyncParams(retest_ambiguous=False))
    assert ce.coarse is not None
    rivals = _competitors(ce.coarse, SyncParams())
    best = int(ce.coarse.offsets[ce.coarse.argmin])
    assert rivals and all(abs(r - best) > 3 for r in rivals)
    z = ce.coarse.z_scores()
    assert all(z[int(np.flatnonzero(ce.coarse.offsets == r)[0])] < 2.0 for r in rivals)


@pytest.mark.parametrize("seed", [6, 19])
def test_rerefine_recentres_a_refined_minimum_on_the_window_edge(seed: int) -> None:
    ep, lm = make_clip(n=100, offset=3, seed=seed, noise_px=6.0)
    kw = {"refine_frames": 1, "max_refine_shift": 0}
    once = estimate_offset(ep, lm, SyncParams(rerefine=0, **kw))  # type: ignore[arg-type]
    again = estimate_offset(ep, lm, SyncParams(rerefine=1, **kw))  # type: ignore[arg-type]
    assert (once.record.status, once.record.reason) == ("released", "unstable_minimum")
    assert (again.record.status, again.record.offset_frames) == ("estimated", 3)
    assert again.refined is not None and again.refined.offsets.size == 3
    with pytest.raises(ArgumentError, match="rerefine"):
        SyncParams(rerefine=-1)
