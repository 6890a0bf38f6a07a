"""Tests of openh_kin.predictions: the HDF5 predictions file and aligning it on references."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from evaluation_cases import noisy, trajectory

from openh_kin import evaluate as ev
from openh_kin import predictions as P
from openh_kin.episode import Intervals
from openh_kin.errors import DatasetNotFoundError, FormatError, OutputExistsError
from openh_kin.trajectory import Trajectory


# ------------------------------------------------------------------------------ predictions files
def test_predictions_round_trip_and_errors(tmp_path: Path) -> None:
    g = np.random.default_rng(0)
    trs = [trajectory(g, f"leaf/episode_{i:06d}", 30 + i) for i in range(3)]
    preds = [P.Prediction.from_trajectory(t) for t in trs]
    path = P.write_predictions(tmp_path / "p.h5", preds, method="Ours")
    method, back = P.read_predictions(path)
    assert method == "Ours" and sorted(back) == [t.key for t in trs]
    for t in trs:
        np.testing.assert_array_equal(back[t.key].position_m, t.position_m)
        np.testing.assert_array_equal(back[t.key].quat_xyzw, t.quat_xyzw)
        np.testing.assert_array_equal(back[t.key].jaw_rad, t.jaw_rad)
        np.testing.assert_array_equal(back[t.key].timestamp_s, t.timestamp_s)
    with pytest.raises(OutputExistsError):
        P.write_predictions(path, preds, method="Ours")
    with pytest.raises(FormatError, match="duplicate"):
        P.write_predictions(tmp_path / "d.h5", preds + preds[:1], method="x")
    with pytest.raises(DatasetNotFoundError):
        P.read_predictions(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(FormatError, match="HDF5"):
        P.read_predictions(tmp_path / "junk.h5")
    import h5py

    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 7
    with pytest.raises(FormatError, match="schema_version"):
        P.read_predictions(path)
    with pytest.raises(FormatError, match="expected"):
        P.Prediction("k", np.zeros(3), np.zeros((2, 4, 3)), np.zeros((2, 3, 4)), np.zeros((2, 3)))


def test_align_predictions_checks_keys_frames_and_timestamps() -> None:
    g = np.random.default_rng(1)
    refs = [trajectory(g, "a", 40), trajectory(g, "b", 40, gap=20)]
    preds = {r.key: P.Prediction.from_trajectory(noisy(g, r, 0.01)) for r in refs}
    out = P.align_predictions(preds, refs)
    assert [o.key for o in out] == ["a", "b"]
    np.testing.assert_array_equal(out[1].interval_id, refs[1].interval_id)
    with pytest.raises(FormatError, match="no prediction"):
        P.align_predictions({"a": preds["a"]}, refs)
    shifted = dict(preds)
    p = preds["a"]
    shifted["a"] = P.Prediction("a", p.timestamp_s + 0.01, p.position_m, p.quat_xyzw, p.jaw_rad)
    with pytest.raises(FormatError, match="timestamp"):
        P.align_predictions(shifted, refs)
    short = dict(preds)
    short["a"] = P.Prediction(
        "a", p.timestamp_s[:30], p.position_m[:, :30], p.quat_xyzw[:, :30], p.jaw_rad[:, :30]
    )
    with pytest.raises(FormatError, match="frames"):
        P.align_predictions(short, refs)
    # references restricted to retained frames accept full-length predictions
    keep = np.ones(40, dtype=bool)
    keep[10:15] = False
    r0 = ev.restrict_trajectory(refs[0], keep)
    assert r0.n_frames == 35 and Intervals(r0.interval_id).n_intervals == 2


# ------------------------------------------------------------------------------ one type, one check
def test_a_prediction_is_a_trajectory_with_one_interval_and_one_shape_check() -> None:
    g = np.random.default_rng(20)
    tr = trajectory(g, "leaf/episode_000000", 30, gap=12)
    p = P.Prediction("k", tr.timestamp_s, tr.position_m, tr.quat_xyzw, tr.jaw_rad)
    assert isinstance(p, Trajectory)
    assert p.interval_id.tolist() == [0] * 30 and p.valid.all()
    assert not p.position_m.flags.writeable  # frozen like every Trajectory
    with pytest.raises(FormatError, match="expected position"):  # Trajectory's message
        P.Prediction("k", tr.timestamp_s, tr.position_m[:, :3], tr.quat_xyzw, tr.jaw_rad)
    # invalid frames of a trajectory are not predicted: NaN in the prediction and in the file
    valid = np.ones((2, 30), dtype=bool)
    valid[1, 5:8] = False
    part = Trajectory(tr.key, tr.timestamp_s, tr.position_m, tr.quat_xyzw, tr.jaw_rad,
                      tr.interval_id, valid)  # fmt: skip
    q = P.Prediction.from_trajectory(part)
    assert np.isnan(q.position_m[1, 5:8]).all() and np.isfinite(q.position_m[0]).all()
    np.testing.assert_array_equal(q.interval_id, tr.interval_id)


def _write_raw(path: Path, **episode: object) -> Path:
    """A predictions file with one episode whose datasets are given as is."""
    with h5py.File(path, "w") as f:
        for k, v in P.PREDICTIONS.h5_attrs().items():
            f.attrs[k] = v
        f.attrs["method"] = "Raw"
        g = f.create_group("episodes").create_group("000000")
        g.attrs["key"] = "leaf/episode_000003"
        for name, value in episode.items():
            g.create_dataset(name, data=value)
    return path


def test_malformed_episodes_are_one_line_format_errors_naming_file_and_episode(
    tmp_path: Path,
) -> None:
    good = {
        "timestamp_s": np.arange(4) / 30.0,
        "position_m": np.zeros((2, 4, 3)),
        "quat_xyzw": np.tile([0.0, 0, 0, 1], (2, 4, 1)),
        "jaw_rad": np.zeros((2, 4)),
    }
    _, back = P.read_predictions(_write_raw(tmp_path / "ok.h5", **good))
    assert back["leaf/episode_000003"].n_frames == 4
    cases = {
        "strings.h5": (
            {**good, "timestamp_s": np.array([b"0.0", b"x", b"y", b"z"])},
            "not numbers",
        ),
        "missing.h5": (
            {k: v for k, v in good.items() if k != "jaw_rad"},
            "lacks dataset 'jaw_rad'",
        ),
        "shape.h5": ({**good, "position_m": np.zeros((2, 3, 3))}, "expected position"),
    }
    for name, (datasets, words) in cases.items():
        path = _write_raw(tmp_path / name, **datasets)
        with pytest.raises(FormatError) as info:
            P.read_predictions(path)
        msg = str(info.value)
        assert "\n" not in msg and name in msg and "leaf/episode_000003" in msg and words in msg
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["schema"] = "openh_kin.splits"
        f.attrs["schema_version"] = 1
    with pytest.raises(FormatError, match="expected 'openh_kin.predictions'"):
        P.read_predictions(tmp_path / "other.h5")


def test_write_records_the_provenance_header(tmp_path: Path) -> None:
    g = np.random.default_rng(21)
    tr = trajectory(g, "leaf/episode_000001", 20)
    path = P.write_predictions(
        tmp_path / "p.h5", [P.Prediction.from_trajectory(tr)], method="Ours",
        parameters={"lam": 2.0}, inputs={"checkpoint": "sha256:ab"},
    )  # fmt: skip
    with h5py.File(path) as f:
        assert P.PREDICTIONS.check_h5(f.attrs, where=str(path)) == 1
        assert f.attrs["parameters"] == '{\n  "lam": 2.0\n}'
        assert "sha256:ab" in f.attrs["inputs"]
        assert f.attrs["arms"] == "psm1,psm2" and f.attrs["quaternion_order"] == "xyzw"
