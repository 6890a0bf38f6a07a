import numpy as np
import pytest

from openh_kin.episode import Intervals, episode_key, find_runs
from openh_kin.errors import FormatError
from openh_kin.trajectory import Trajectory


def _traj(t: int = 5) -> Trajectory:
    q = np.zeros((2, t, 4))
    q[..., 3] = 1.0
    return Trajectory(
        key="leaf/episode_000000",
        timestamp_s=np.arange(t) / 30.0,
        position_m=np.zeros((2, t, 3)),
        quat_xyzw=q,
        jaw_rad=np.zeros((2, t)),
        interval_id=np.array([0, 0, 1, 1, 1])[:t],
    )


def test_arrays_are_read_only_copies() -> None:
    pos = np.zeros((2, 5, 3))
    q = np.zeros((2, 5, 4))
    tr = Trajectory("k", np.arange(5.0), pos, q, np.zeros((2, 5)), np.zeros(5, np.int64))
    pos[0, 0, 0] = 1.0
    assert tr.position_m[0, 0, 0] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        tr.position_m[0, 0, 0] = 2.0
    assert tr.valid.shape == (2, 5) and tr.valid.all()


def test_shape_errors_name_the_key() -> None:
    with pytest.raises(FormatError, match="leafx/episode_000001"):
        Trajectory(
            "leafx/episode_000001",
            np.arange(4.0),
            np.zeros((2, 5, 3)),
            np.zeros((2, 4, 4)),
            np.zeros((2, 4)),
            np.zeros(4, np.int64),
        )
    with pytest.raises(FormatError, match="integers"):
        Trajectory(
            "k",
            np.arange(2.0),
            np.zeros((2, 2, 3)),
            np.zeros((2, 2, 4)),
            np.zeros((2, 2)),
            np.array([0.5, 1.0]),
        )


def test_intervals_and_invalid_as_nan() -> None:
    tr = _traj()
    assert tr.intervals == Intervals.from_runs([(0, 2), (2, 5)], 5)
    v = np.ones((2, 5), bool)
    v[1, 3] = False
    tr2 = Trajectory(
        tr.key, tr.timestamp_s, tr.position_m, tr.quat_xyzw, tr.jaw_rad, tr.interval_id, v
    )
    nan = tr2.with_invalid_as_nan()
    assert np.isnan(nan.position_m[1, 3]).all() and np.isnan(nan.jaw_rad[1, 3])
    assert nan.valid.all() and not nan.frame_ok()[1, 3] and nan.frame_ok().sum() == 9


def test_find_runs_against_a_loop() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(0, 12))
        lab = rng.integers(0, 3, n)
        keep = rng.random(n) > 0.3
        expect = []
        start = None
        for i in range(n + 1):
            cont = i < n and keep[i] and start is not None and lab[i] == lab[i - 1]
            if start is not None and not cont:
                expect.append([start, i])
                start = None
            if i < n and keep[i] and start is None:
                start = i
        assert find_runs(lab, keep).tolist() == expect


def test_episode_key() -> None:
    assert episode_key("Surgical/a/b", 7) == "Surgical/a/b/episode_000007"
