"""apply_offsets: integer shifts, sub-frame interpolation, gaps in both encodings, retained rows.

The oracle is a recording defined in closed form on the clock: ``state(c)`` for any real clock
value ``c`` (frame periods). An episode keeps rows at some clock values (gaps drop runs); the
expected pairing under an offset is computed here from the set of recorded clock values, with
no code shared with :mod:`openh_kin.sync.align`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import pytest
from factories import rewrite_parquet
from hypothesis import given, settings
from hypothesis import strategies as st

from openh_kin.episode import ARMS, ArmStates, Episode, Intervals
from openh_kin.errors import ArgumentError
from openh_kin.io.lerobot import LeafReader
from openh_kin.quaternion import from_rotvec, geodesic_angle
from openh_kin.sync import apply_offsets, recording_clock, slerp

FPS = 30.0


def state_at(c: np.ndarray, arm: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form recording: position (N,3), quaternion (N,4), jaw (N,) at clock values c."""
    c = np.asarray(c, dtype=np.float64)
    ph = 0.7 * arm
    pos = np.stack(
        [0.03 * np.sin(0.11 * c + ph), 0.02 * np.cos(0.07 * c), 0.1 + 0.01 * np.sin(0.05 * c)],
        axis=-1,
    )
    rv = np.stack(
        [0.4 + 0.3 * np.sin(0.09 * c + ph), -0.2 + 0.25 * np.cos(0.13 * c), 0.1 * c / 50], axis=-1
    )
    q = from_rotvec(rv)
    jaw = 0.5 + 0.6 * np.sin(0.2 * c + ph)
    return pos, q, jaw


def make_episode(
    n: int, gaps: Sequence[tuple[int, int]] = (), *, encoding: str = "frame_index"
) -> tuple[Episode, np.ndarray]:
    """An episode of ``n`` rows; ``gaps`` = (after_row, dropped) runs. Returns (episode, clock).

    ``encoding="frame_index"``: frame_index and timestamp jump (the synthetic generator);
    ``"timestamp"``: frame_index stays 0..n-1, only the timestamp jumps (Open-H converter).
    """
    steps = np.ones(max(n - 1, 0), dtype=np.int64)
    for after, dropped in gaps:
        steps[after] += dropped
    clock = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
    ts = clock / FPS
    fi = clock.copy() if encoding == "frame_index" else np.arange(n, dtype=np.int64)
    arms = {}
    for a, arm in enumerate(ARMS):
        pos, q, jaw = state_at(clock + 1000, a)  # clock 1000 in the underlying recording
        arms[arm] = ArmStates(pos, q, jaw, np.ones(n, dtype=bool))
    ep = Episode(
        key="leaf/episode_000000",
        leaf="leaf",
        episode_index=0,
        fps=FPS,
        timestamp_s=ts,
        frame_index=fi,
        arms=arms,
        intervals=Intervals.from_timestamps(ts, FPS, frame_index=fi),
        provenance={"source": "test"},
    )
    return ep, clock


def split_offset(offset: float) -> tuple[int, float]:
    """(whole frames, fraction in [0, 1)); within 1e-9 of an integer counts as that integer."""
    if abs(offset - round(offset)) <= 1e-9:
        return round(offset), 0.0
    base = int(np.floor(offset))
    return base, offset - base


def expected_pairs(clock: np.ndarray, offset: float, keep: np.ndarray) -> list[tuple[int, int]]:
    """(video row, lower partner row) pairs the convention requires, by set membership."""
    where = {int(c): i for i, c in enumerate(clock)}
    base, frac = split_offset(offset)
    # interval of each row: consecutive clock values belong to one interval
    interval = np.concatenate([[0], np.cumsum(np.diff(clock) != 1)])
    out = []
    for t, c in enumerate(clock):
        if not keep[t]:
            continue
        lo = where.get(int(c) + base)
        if lo is None:
            continue
        if frac > 0:
            hi = where.get(int(c) + base + 1)
            if hi is None or interval[hi] != interval[lo]:
                continue
        out.append((t, lo))
    return out


gap_lists = st.lists(
    st.tuples(st.integers(2, 40), st.integers(1, 9)), max_size=3, unique_by=lambda g: g[0]
)


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(45, 70),
    gaps=gap_lists,
    k=st.integers(-12, 12),
    encoding=st.sampled_from(["frame_index", "timestamp"]),
)
def test_integer_offset_is_a_clock_shift(
    n: int, gaps: list[tuple[int, int]], k: int, encoding: str
) -> None:
    ep, clock = make_episode(n, gaps, encoding=encoding)
    al = apply_offsets(ep, k)
    pairs = expected_pairs(clock, float(k), np.ones(n, dtype=bool))
    assert al.rows.tolist() == [t for t, _ in pairs]
    assert al.partner_rows[:, 0].tolist() == [lo for _, lo in pairs]
    assert np.all(al.partner_weight == 0.0)
    for a, arm in enumerate(ARMS):
        pos, q, jaw = state_at(clock[al.rows] + k + 1000, a)
        st_ = al.episode.arms[arm]
        np.testing.assert_array_equal(
            st_.position_m, ep.arms[arm].position_m[al.partner_rows[:, 0]]
        )
        np.testing.assert_allclose(st_.position_m, pos, atol=1e-12)
        np.testing.assert_allclose(st_.jaw_rad, jaw, atol=1e-12)
        assert np.all(geodesic_angle(st_.quat_xyzw, q) < 1e-9)
    # the video frames' own times and frame indices are kept
    np.testing.assert_array_equal(al.episode.timestamp_s, ep.timestamp_s[al.rows])
    np.testing.assert_array_equal(al.episode.frame_index, ep.frame_index[al.rows])
    assert al.episode.provenance["offset_frames"] == k
    assert al.episode.provenance["source"] == "test"


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(45, 70),
    gaps=gap_lists,
    offset=st.floats(-12.0, 12.0, allow_nan=False),
    encoding=st.sampled_from(["frame_index", "timestamp"]),
)
def test_fractional_offset_interpolates_within_intervals(
    n: int, gaps: list[tuple[int, int]], offset: float, encoding: str
) -> None:
    ep, clock = make_episode(n, gaps, encoding=encoding)
    al = apply_offsets(ep, offset)
    pairs = expected_pairs(clock, offset, np.ones(n, dtype=bool))
    assert al.rows.tolist() == [t for t, _ in pairs]
    base, f = split_offset(offset)
    for a, arm in enumerate(ARMS):
        c = clock[al.rows] + base + 1000
        p0, q0, j0 = state_at(c, a)
        p1, q1, j1 = state_at(c + 1, a)
        st_ = al.episode.arms[arm]
        np.testing.assert_allclose(st_.position_m, (1 - f) * p0 + f * p1, atol=1e-12)
        np.testing.assert_allclose(st_.jaw_rad, (1 - f) * j0 + f * j1, atol=1e-12)
        # direct slerp formula (hemisphere aligned)
        q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
        theta = np.arccos(np.clip(np.sum(q0 * q1, axis=-1), -1, 1))
        s = np.sin(theta)
        small = s < 1e-12
        w0 = np.where(small, 1 - f, np.sin((1 - f) * theta) / np.where(small, 1, s))
        w1 = np.where(small, f, np.sin(f * theta) / np.where(small, 1, s))
        q_ref = w0[:, None] * q0 + w1[:, None] * q1
        assert np.all(geodesic_angle(st_.quat_xyzw, q_ref) < 1e-9)
        np.testing.assert_allclose(np.linalg.norm(st_.quat_xyzw, axis=-1), 1.0, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(45, 70), gaps=gap_lists, offset=st.floats(-12.0, 12.0, allow_nan=False))
def test_no_pair_crosses_a_gap(n: int, gaps: list[tuple[int, int]], offset: float) -> None:
    ep, clock = make_episode(n, gaps)
    al = apply_offsets(ep, offset)
    src = ep.intervals.interval_id
    lo, hi = al.partner_rows[:, 0], al.partner_rows[:, 1]
    # interpolation partners lie in one interval, one period apart
    assert np.all(src[lo] == src[hi])
    if al.partner_weight.size and al.partner_weight[0] > 0:
        assert np.all(clock[hi] - clock[lo] == 1)
    # every motion pair of the aligned episode joins consecutive video frames of one interval
    # whose partners are consecutive states of one interval
    pm = al.episode.intervals.pair_mask
    i = np.flatnonzero(pm)
    assert np.all(al.rows[i + 1] == al.rows[i] + 1)
    assert np.all(src[al.rows[i + 1]] == src[al.rows[i]])
    assert np.all(clock[lo[i + 1]] == clock[lo[i]] + 1)
    assert np.all(src[lo[i + 1]] == src[lo[i]])
    # and every such pair is joined (nothing is split without a reason)
    cand = np.flatnonzero(
        (np.diff(al.rows) == 1)
        & (np.diff(src[al.rows]) == 0)
        & (np.diff(lo) == 1)
        & (np.diff(src[lo]) == 0)
    )
    assert i.tolist() == cand.tolist()


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(45, 70),
    gaps=gap_lists,
    offset=st.floats(-8.0, 8.0, allow_nan=False),
    cuts=st.lists(st.integers(0, 70), min_size=2, max_size=6, unique=True),
)
def test_retained_ranges_are_respected(
    n: int, gaps: list[tuple[int, int]], offset: float, cuts: list[int]
) -> None:
    ep, clock = make_episode(n, gaps)
    edges = sorted(min(c, n) for c in cuts)
    ranges = [(a, b) for a, b in zip(edges[::2], edges[1::2], strict=False) if a < b]
    keep = np.zeros(n, dtype=bool)
    for a, b in ranges:
        keep[a:b] = True
    al = apply_offsets(ep, offset, retained=ranges)
    assert al.rows.tolist() == [t for t, _ in expected_pairs(clock, offset, keep)]
    assert np.all(keep[al.rows])
    # a dropped (not retained) frame between two kept ones opens a gap
    pm = al.episode.intervals.pair_mask
    assert np.all(np.diff(al.rows)[pm] == 1)


@pytest.mark.parametrize("offset", [-7, 0, 3, 2.25, -4.5])
def test_both_gap_encodings_pair_identically(offset: float) -> None:
    a, _ = make_episode(60, [(20, 5), (41, 2)], encoding="frame_index")
    b, _ = make_episode(60, [(20, 5), (41, 2)], encoding="timestamp")
    assert a.intervals == b.intervals
    np.testing.assert_array_equal(recording_clock(a), recording_clock(b))
    al_a, al_b = apply_offsets(a, offset), apply_offsets(b, offset)
    np.testing.assert_array_equal(al_a.rows, al_b.rows)
    np.testing.assert_array_equal(al_a.episode.state8(), al_b.episode.state8())
    assert al_a.episode.intervals == al_b.episode.intervals
    # frame_index arithmetic alone would pair row t with row t + k in the converter encoding:
    # across the gap after row 20 that is wrong, and the clock pairing does not do it
    k = 3
    al = apply_offsets(b, k)
    t = 19  # clock 19 + 3 = 22 lies in the dropped run (clock 21..25)
    assert t not in al.rows.tolist()


def test_converter_style_leaf_read_from_disk(make_leaf) -> None:  # type: ignore[no-untyped-def]
    built = make_leaf(n_episodes=1, n_frames=40, gaps={0: (15,)})
    path = next((built.path / "data").rglob("*.parquet"))

    def flatten(tbl: pa.Table) -> pa.Table:
        i = tbl.column_names.index("frame_index")
        return tbl.set_column(i, "frame_index", pa.array(np.arange(tbl.num_rows), pa.int64()))

    rewrite_parquet(path, flatten)
    ep = LeafReader(built.path).read_episode(0)
    assert ep.frame_index.tolist() == list(range(40))
    assert ep.intervals.n_gaps == 1
    clock = recording_clock(ep)
    assert clock[16] - clock[15] == 4  # the factory's gap jumps 4 frame periods
    al = apply_offsets(ep, 2)
    # frames 14 and 15 would show clock 16..18 + ... : 14 -> 16 and 15 -> 17 lie in the gap
    assert 14 not in al.rows.tolist()
    assert 15 not in al.rows.tolist()
    assert 13 in al.rows.tolist()  # 13 -> 15, the last row before the gap
    i13 = al.rows.tolist().index(13)
    np.testing.assert_array_equal(al.episode.state8()[:, i13], ep.state8()[:, 15])


def test_invalid_partner_marks_frame_invalid() -> None:
    ep, _ = make_episode(30)
    v = np.ones(30, dtype=bool)
    v[10] = False
    arms = dict(ep.arms)
    st0 = arms["psm1"]
    arms["psm1"] = ArmStates(st0.position_m, st0.quat_xyzw, st0.jaw_rad, v)
    ep2 = Episode(
        key=ep.key,
        leaf=ep.leaf,
        episode_index=0,
        fps=FPS,
        timestamp_s=ep.timestamp_s,
        frame_index=ep.frame_index,
        arms=arms,
        intervals=ep.intervals,
    )
    al = apply_offsets(ep2, 0.5)
    bad = al.rows[~al.episode.arms["psm1"].valid].tolist()
    assert bad == [9, 10]  # both interpolate with row 10
    assert al.episode.arms["psm2"].valid.all()


def test_slerp_endpoints_and_hemisphere() -> None:
    q0 = from_rotvec(np.array([[0.1, 0.2, 0.3], [2.0, 0.0, 0.0]]))
    q1 = -from_rotvec(np.array([[0.3, -0.1, 0.0], [-2.0, 0.5, 0.0]]))
    assert np.all(geodesic_angle(slerp(q0, q1, np.zeros(2)), q0) < 1e-12)
    assert np.all(geodesic_angle(slerp(q0, q1, np.ones(2)), q1) < 1e-9)
    half = slerp(q0, q1, np.full(2, 0.5))
    np.testing.assert_allclose(geodesic_angle(half, q0), geodesic_angle(half, q1), atol=1e-12)


def test_bad_arguments() -> None:
    ep, _ = make_episode(30)
    with pytest.raises(ArgumentError, match="finite"):
        apply_offsets(ep, float("nan"))
    with pytest.raises(ArgumentError, match="not within"):
        apply_offsets(ep, 0, retained=[(0, 31)])
    with pytest.raises(ArgumentError, match="overlap"):
        apply_offsets(ep, 0, retained=[(0, 10), (5, 12)])
    assert apply_offsets(ep, 0, retained=[]).n_frames == 0


def test_offset_beyond_the_episode_keeps_nothing() -> None:
    ep, _ = make_episode(30)
    al = apply_offsets(ep, 30)
    assert al.n_frames == 0
    assert al.episode.n_frames == 0
    assert apply_offsets(ep, 29).rows.tolist() == [0]


def test_frame_index_only_gap_is_never_interpolated_across() -> None:
    """A gap seen only in frame_index (clock steps one period) still splits interpolation."""
    ep, _ = make_episode(30)
    fi = np.arange(30)
    fi[15:] += 1  # frame index skips one value, the clock does not
    ep2 = Episode(
        key=ep.key,
        leaf=ep.leaf,
        episode_index=0,
        fps=FPS,
        timestamp_s=ep.timestamp_s,
        frame_index=fi,
        arms=ep.arms,
        intervals=Intervals.from_timestamps(ep.timestamp_s, FPS, frame_index=fi),
    )
    assert ep2.intervals.n_gaps == 1
    assert recording_clock(ep2).tolist() == list(range(30))
    frac = apply_offsets(ep2, 0.5)
    assert 14 not in frac.rows.tolist()  # 14.5 lies between rows 14 and 15, across the gap
    whole = apply_offsets(ep2, 1)
    assert 14 in whole.rows.tolist()  # the clock says row 15 was recorded one period later
    i = whole.rows.tolist().index(14)
    assert not whole.episode.intervals.pair_mask[i - 1]  # 13 -> 14 and 14 -> 15 straddle it
