"""Tracking review on closed-form clips: idle and hidden stretches are dropped, with reasons."""

from __future__ import annotations

import numpy as np
import pytest
from sync_factories import make_clip

from openh_kin.errors import ArgumentError
from openh_kin.sync import ReviewParams, review_episode


def test_idle_and_hidden_stretches_are_dropped() -> None:
    k = 4
    n = 200
    ep, lm = make_clip(n=n, offset=k, seed=1, idle={0: (30, 90)}, hidden={1: (110, 160)})
    res = review_episode(ep, lm, k)
    kept = res.kept
    t = np.arange(n)
    idle = (t + k >= 30) & (t + k < 90)
    hidden = (t >= 110) & (t < 160)
    half = 15  # the default 1 s window reaches 15 frames into a stretch
    core_idle = (t + k >= 30 + half) & (t + k < 90 - half)
    assert not kept[core_idle].any()
    assert not kept[(t >= 110 + half // 2) & (t < 160 - half // 2)].any()
    assert set(res.reason[core_idle]) == {"idle"}
    assert set(res.reason[(t >= 110 + half) & (t < 160 - half)]) == {"low_coverage"}
    # the end frames have no partner state (offset 4: the last 4 frames)
    assert set(res.reason[-k:]) == {"no_partner_state"}
    # moving, visible frames are mostly kept
    good = ~idle & ~hidden & (t < n - k)
    assert kept[good].mean() > 0.7
    # ranges: disjoint, sorted, cover the kept rows; dropped ranges carry reasons
    cover = np.zeros(n, dtype=bool)
    for a, b in res.retained:
        assert 0 <= a < b <= n
        assert not cover[a:b].any()
        cover[a:b] = True
    np.testing.assert_array_equal(cover, kept)
    assert {d.reason for d in res.dropped} <= {
        "idle",
        "low_coverage",
        "no_partner_state",
        "short_interval",
        "disagreement",
    }


def test_wrong_offset_disagrees() -> None:
    ep, lm = make_clip(n=150, offset=0, seed=2)
    good = review_episode(ep, lm, 0).kept.mean()
    bad = review_episode(ep, lm, 12, ReviewParams(max_residual=0.01)).reason
    assert good > 0.7
    assert np.mean(bad == "disagreement") > 0.3


def test_no_landmarks_and_gaps() -> None:
    ep, lm = make_clip(n=120, offset=2, gaps=[(60, 5)])
    res = review_episode(ep, None, 2)
    assert res.retained == ()
    assert set(res.reason) <= {"low_coverage", "no_partner_state"}
    full = review_episode(ep, lm, 2)
    # no retained range spans the recording gap after row 60
    for a, b in full.retained:
        assert not (a <= 60 < b - 1)
    # frames whose partner falls in the dropped clock run have none
    assert full.reason[59] == "no_partner_state"


def test_thresholds_are_checked() -> None:
    with pytest.raises(ArgumentError, match="min_coverage"):
        ReviewParams(min_coverage=2.0)
    with pytest.raises(ArgumentError, match="window_s"):
        ReviewParams(window_s=-1.0)


def test_noise_scale_and_motion_statistic_oracles() -> None:
    from openh_kin.sync.review import motion_statistic, noise_scale, predicted_motion

    rng = np.random.default_rng(0)
    n, d, sigma = 4000, 6, 0.01
    ids = np.zeros(n, dtype=np.int64)
    m = np.ones((n, d), dtype=bool)
    t = np.arange(n, dtype=np.float64)
    smooth = np.stack([0.2 * np.sin(t / 40.0 + j) for j in range(d)], axis=1)
    noisy = smooth + rng.normal(0.0, sigma, (n, d))
    # the second-difference scale sees the noise, not the smooth motion
    assert noise_scale(noisy, m, ids) == pytest.approx(sigma, rel=0.05)
    # a still instrument: the statistic is a standard normal whatever the states predict
    still = rng.normal(0.0, sigma, (n, d))
    z = motion_statistic(still, smooth, m, ids, 10, sigma)[::21]  # about independent windows
    assert abs(z.mean()) < 0.15
    assert z.std() == pytest.approx(1.0, abs=0.15)
    # moving as the states say: about the predicted displacement over the noise
    z2 = motion_statistic(noisy, smooth, m, ids, 10, sigma)
    w = np.lib.stride_tricks.sliding_window_view(smooth, 21, axis=0)
    expect = np.sqrt(((w - w.mean(axis=2, keepdims=True)) ** 2).sum(axis=(1, 2))) / sigma
    np.testing.assert_allclose(z2[10 : n - 10][::50], expect[::50], rtol=0.1, atol=2.0)
    assert np.all(motion_statistic(noisy, np.zeros((n, d)), m, ids, 10, sigma) == 0.0)
    # predicted motion: the displacement over +-half rows, clamped to the run
    f = np.zeros((6, 2))
    f[:, 0] = np.arange(6.0)
    np.testing.assert_allclose(
        predicted_motion(f, np.zeros(6, dtype=np.int64), 1), [1, 2, 2, 2, 2, 1]
    )


def test_idle_needs_both_tests() -> None:
    # an arm whose states hold still is idle even though its landmarks carry noise
    ep, lm = make_clip(n=200, offset=0, seed=3, idle={1: (60, 140)}, noise_px=2.0)
    res = review_episode(ep, lm, 0)
    t = np.arange(200)
    assert np.mean(res.reason[(t >= 75) & (t < 125)] == "idle") > 0.9
    assert res.kept[(t < 40) | (t > 160)].mean() > 0.6


def test_state_motion_oracle() -> None:
    from dataclasses import replace

    from openh_kin.episode import ARMS, ArmStates, Intervals
    from openh_kin.sync.review import state_motion

    ep, _ = make_clip(n=8, offset=0, seed=0)
    n = 8
    pos = np.zeros((n, 3))
    pos[:, 0] = 0.001 * np.arange(n)  # 1 mm per row
    ang = 0.02 * np.arange(n)  # about z, 0.02 rad per row
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(ang / 2), np.cos(ang / 2)], axis=1)
    quat[1::2] *= -1.0  # the sign of a quaternion is no rotation
    jaw = 0.1 * np.arange(n) ** 2
    arms = {a: ArmStates(pos, quat, jaw, np.ones(n, dtype=bool)) for a in ARMS}
    gap = Intervals.from_pair_mask(np.arange(n - 1) != 3)  # rows 0-3 and 4-7
    ep = replace(ep, arms=arms, intervals=gap)
    tip, rot, dj = state_motion(ep, ARMS[0], 1)
    lo = np.array([0, 0, 1, 2, 4, 4, 5, 6])
    hi = np.array([1, 2, 3, 3, 5, 6, 7, 7])
    np.testing.assert_allclose(tip, 0.001 * (hi - lo), atol=1e-15)
    np.testing.assert_allclose(rot, 0.02 * (hi - lo), atol=1e-7)
    np.testing.assert_allclose(dj, 0.1 * (hi**2 - lo**2), atol=1e-12)


def test_held_states_are_idle_though_landmark_tests_pass() -> None:
    ep, lm = make_clip(n=200, offset=0, seed=3, idle={1: (60, 140)})
    t = np.arange(200)
    core = (t >= 70) & (t < 130)
    landmark_tests_off = dict(min_motion_significance=0.0, min_predicted_motion=0.0)
    off = review_episode(ep, lm, 0, ReviewParams(min_tip_motion_m=0.0, **landmark_tests_off))
    on = review_episode(ep, lm, 0, ReviewParams(**landmark_tests_off))
    assert off.kept[core].mean() > 0.9  # nothing else calls the held arm idle
    assert set(on.reason[core]) == {"idle"}
    assert on.kept[(t < 50) | (t > 150)].mean() > 0.6
