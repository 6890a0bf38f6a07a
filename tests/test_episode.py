"""Episode model, intervals and broken-clock repair."""

from __future__ import annotations

import numpy as np
import pytest

from openh_kin.episode import (
    ARMS,
    ArmStates,
    Episode,
    Intervals,
    repair_timestamps,
    timestamps_broken,
)
from openh_kin.errors import FormatError


def _arm(t: int, seed: int = 0) -> ArmStates:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(t, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return ArmStates(rng.normal(size=(t, 3)), q, rng.normal(size=t), np.ones(t, bool))


def _episode(t: int = 10, intervals: Intervals | None = None) -> Episode:
    ts = np.arange(t) / 30.0
    return Episode(
        key="leaf/episode_000000",
        leaf="leaf",
        episode_index=0,
        fps=30.0,
        timestamp_s=ts,
        frame_index=np.arange(t),
        arms={"psm1": _arm(t, 1), "psm2": _arm(t, 2)},
        intervals=intervals or Intervals.single(t),
    )


def test_arm_order_and_stacked_shapes() -> None:
    ep = _episode(12)
    assert ARMS == ("psm1", "psm2")
    assert ep.position_m.shape == (2, 12, 3)
    assert ep.quat_xyzw.shape == (2, 12, 4)
    assert ep.jaw_rad.shape == (2, 12)
    assert ep.valid.shape == (2, 12)
    assert ep.state8().shape == (2, 12, 8)
    np.testing.assert_array_equal(ep.position_m[0], ep.arms["psm1"].position_m)
    assert ep.duration_s == pytest.approx(11 / 30)


def test_episode_arrays_are_read_only() -> None:
    ep = _episode()
    with pytest.raises(ValueError, match="read-only"):
        ep.timestamp_s[0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        ep.arms["psm1"].position_m[0, 0] = 1.0


def test_episode_rejects_wrong_arms_and_lengths() -> None:
    t = 5
    with pytest.raises(FormatError, match="arms must be exactly"):
        Episode(
            "k",
            "l",
            0,
            30.0,
            np.zeros(t),
            np.arange(t),
            {"psm2": _arm(t), "psm1": _arm(t)},
            Intervals.single(t),
        )
    with pytest.raises(FormatError, match="arm psm2 has 4 frames"):
        Episode(
            "k",
            "l",
            0,
            30.0,
            np.zeros(t),
            np.arange(t),
            {"psm1": _arm(t), "psm2": _arm(4)},
            Intervals.single(t),
        )
    with pytest.raises(FormatError, match="ArmStates shapes"):
        ArmStates(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3), np.ones(3, bool))


def test_intervals_from_timestamps_gap_factor_boundary() -> None:
    fps = 30.0
    ts = np.array([0, 1, 2, 3.5, 4.5, 6.0 + 1e-9]) / fps  # steps 1,1,1.5,1,1.5+eps
    iv = Intervals.from_timestamps(ts, fps, gap_factor=1.5)
    # a step of exactly 1.5 periods is not a gap; just above it is
    assert iv.interval_id.tolist() == [0, 0, 0, 0, 0, 1]
    assert iv.runs.tolist() == [[0, 5], [5, 6]]
    assert iv.pair_mask.tolist() == [True, True, True, True, False]
    assert iv.gap_after.tolist() == [4]
    assert iv.n_gaps == 1
    with pytest.raises(ValueError, match="gap_factor=1.0"):
        Intervals.from_timestamps(ts, fps, gap_factor=1.0)


def test_intervals_from_frame_index_jumps() -> None:
    fi = np.array([0, 1, 2, 5, 6, 7, 8])
    iv = Intervals.from_timestamps(np.arange(7) / 30.0, 30.0, frame_index=fi)
    assert iv.lengths.tolist() == [3, 4]


def test_intervals_split_iter_select_and_runs_round_trip() -> None:
    iv = Intervals.from_runs([(0, 3), (3, 4), (4, 9)], 9)
    assert iv.n_intervals == 3
    a = np.arange(18).reshape(9, 2)
    parts = iv.split(a)
    assert [p.shape[0] for p in parts] == [3, 1, 5]
    assert [s.stop - s.start for s in iv] == [3, 1, 5]
    assert Intervals.from_runs(iv.runs, 9) == iv
    assert Intervals.from_pair_mask(iv.pair_mask) == iv
    keep = np.ones(9, bool)
    keep[6] = False  # dropping a frame opens a gap
    sel = iv.select(keep)
    assert sel.lengths.tolist() == [3, 1, 2, 2]
    with pytest.raises(FormatError, match="do not tile"):
        Intervals.from_runs([(0, 3), (4, 9)], 9)
    with pytest.raises(FormatError, match="start at 0"):
        Intervals(np.array([0, 2, 2]))


def test_intervals_empty_and_single() -> None:
    assert Intervals.single(0).n_intervals == 0
    assert Intervals.single(0).runs.shape == (0, 2)
    assert Intervals.single(1).pair_mask.shape == (0,)
    assert Intervals.from_timestamps(np.zeros(1), 30.0).n_intervals == 1


@pytest.mark.parametrize(
    ("ts", "reason"),
    [
        (np.full(100, 1.7e9, dtype=np.float32), "epoch"),
        (np.zeros(100), "not strictly increasing"),
        (np.r_[np.arange(50), np.arange(50)] / 30.0, "not strictly increasing"),
        (np.arange(100) / 3000.0, "span"),
        (np.arange(100) * 0.5, "mean timestamp spacing"),
        (np.r_[np.arange(99) / 30.0, np.nan], "non-finite"),
    ],
)
def test_broken_clocks_detected(ts: np.ndarray, reason: str) -> None:
    got = timestamps_broken(ts, 30.0)
    assert got is not None and reason in got


def test_sound_clocks_and_real_gaps_are_not_broken() -> None:
    assert timestamps_broken(np.arange(100) / 30.0, 30.0) is None
    gappy = np.r_[np.arange(40), np.arange(60, 120)] / 30.0  # a 20-frame gap
    assert timestamps_broken(gappy, 30.0) is None
    # float fps mismatch of ~1% is not a broken clock
    assert timestamps_broken(np.arange(130) / 30.3785, 30.0) is None


def test_repair_timestamps_uses_frame_index_so_gaps_survive() -> None:
    fi = np.r_[np.arange(10), np.arange(15, 25)]
    broken = np.full(20, 1.7e9, dtype=np.float32)
    ts, rep = repair_timestamps(broken, fi, 30.0)
    assert rep is not None and rep.kind == "timestamps_broken" and rep.count == 20
    np.testing.assert_allclose(ts, fi / 30.0)
    iv = Intervals.from_timestamps(ts, 30.0, frame_index=fi)
    assert iv.lengths.tolist() == [10, 10]
    ok, none = repair_timestamps(np.arange(5) / 30.0 + 2.0, np.arange(5), 30.0)
    assert none is None
    np.testing.assert_allclose(ok, np.arange(5) / 30.0)


def test_repair_counts() -> None:
    from openh_kin.episode import Repair

    ep = _episode()
    ep2 = Episode(
        **{**ep.__dict__, "repairs": (Repair("a", "x", 2), Repair("a", "y", 3), Repair("b", "z"))}
    )
    assert ep2.repair_counts() == {"a": 5, "b": 1}
