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
