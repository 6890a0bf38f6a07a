"""Tests of openh_kin.evaluate (library) and the ``openh-kin evaluate`` command."""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from openh_kin import evaluate as ev
from openh_kin.episode import Intervals
from openh_kin.errors import DatasetNotFoundError, FormatError, OutputExistsError, SplitError
from openh_kin.metrics import Trajectory, motion_errors, state_errors
from openh_kin.segmentation import MotionThresholds, MSTCNConfig, train_segmenter


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """Tiny models run fastest on one thread (and do not stall on a loaded machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def trajectory(g: np.random.Generator, key: str, n: int = 90, gap: int | None = None) -> Trajectory:
    t = np.arange(n) / 30.0
    if gap is not None:
        t[gap:] += 0.3
    pos = np.cumsum(0.001 * g.normal(size=(2, n, 3)), axis=1) + np.array([0.0, 0.0, 0.1])
    q = Rotation.from_rotvec(np.cumsum(0.02 * g.normal(size=(2 * n, 3)), 0)).as_quat()
    jaw = 0.5 + 0.5 * np.sin(np.arange(n) / 6.0 + g.uniform(0, 6, (2, 1)))
    return Trajectory(
        key, t, pos, q.reshape(2, n, 4), jaw, Intervals.from_timestamps(t, 30.0).interval_id
    )


def noisy(g: np.random.Generator, tr: Trajectory, scale: float) -> Trajectory:
    n = tr.n_frames
    q = Rotation.from_quat(tr.quat_xyzw.reshape(-1, 4)) * Rotation.from_rotvec(
        scale * g.normal(size=(2 * n, 3))
    )
    return Trajectory(
        tr.key,
        tr.timestamp_s,
        tr.position_m + 0.01 * scale * g.normal(size=tr.position_m.shape),
        q.as_quat().reshape(2, n, 4),
        tr.jaw_rad + scale * g.normal(size=tr.jaw_rad.shape),
        tr.interval_id,
    )


# ------------------------------------------------------------------------------ predictions files
def test_predictions_round_trip_and_errors(tmp_path: Path) -> None:
    g = np.random.default_rng(0)
    trs = [trajectory(g, f"leaf/episode_{i:06d}", 30 + i) for i in range(3)]
    preds = [ev.Prediction.from_trajectory(t) for t in trs]
    path = ev.write_predictions(tmp_path / "p.h5", preds, method="Ours")
    method, back = ev.read_predictions(path)
    assert method == "Ours" and sorted(back) == [t.key for t in trs]
    for t in trs:
        np.testing.assert_array_equal(back[t.key].position_m, t.position_m)
        np.testing.assert_array_equal(back[t.key].quat_xyzw, t.quat_xyzw)
        np.testing.assert_array_equal(back[t.key].jaw_rad, t.jaw_rad)
        np.testing.assert_array_equal(back[t.key].timestamp_s, t.timestamp_s)
    with pytest.raises(OutputExistsError):
        ev.write_predictions(path, preds, method="Ours")
    with pytest.raises(FormatError, match="duplicate"):
        ev.write_predictions(tmp_path / "d.h5", preds + preds[:1], method="x")
    with pytest.raises(DatasetNotFoundError):
        ev.read_predictions(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(FormatError, match="HDF5"):
        ev.read_predictions(tmp_path / "junk.h5")
    import h5py

    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 7
    with pytest.raises(FormatError, match="schema_version"):
        ev.read_predictions(path)
    with pytest.raises(FormatError, match="expected"):
        ev.Prediction("k", np.zeros(3), np.zeros((2, 4, 3)), np.zeros((2, 3, 4)), np.zeros((2, 3)))


def test_align_predictions_checks_keys_frames_and_timestamps() -> None:
    g = np.random.default_rng(1)
    refs = [trajectory(g, "a", 40), trajectory(g, "b", 40, gap=20)]
    preds = {r.key: ev.Prediction.from_trajectory(noisy(g, r, 0.01)) for r in refs}
    out = ev.align_predictions(preds, refs)
    assert [o.key for o in out] == ["a", "b"]
    np.testing.assert_array_equal(out[1].interval_id, refs[1].interval_id)
    with pytest.raises(FormatError, match="no prediction"):
        ev.align_predictions({"a": preds["a"]}, refs)
    shifted = dict(preds)
    p = preds["a"]
    shifted["a"] = ev.Prediction("a", p.timestamp_s + 0.01, p.position_m, p.quat_xyzw, p.jaw_rad)
    with pytest.raises(FormatError, match="timestamp"):
        ev.align_predictions(shifted, refs)
    short = dict(preds)
    short["a"] = ev.Prediction(
        "a", p.timestamp_s[:30], p.position_m[:, :30], p.quat_xyzw[:, :30], p.jaw_rad[:, :30]
    )
    with pytest.raises(FormatError, match="frames"):
        ev.align_predictions(short, refs)
    # references restricted to retained frames accept full-length predictions
    keep = np.ones(40, dtype=bool)
    keep[10:15] = False
    r0 = ev.restrict_trajectory(refs[0], keep)
    assert r0.n_frames == 35 and Intervals(r0.interval_id).n_intervals == 2
    got = ev.align_predictions({"a": preds["a"]}, [r0], full_frames={"a": keep})[0]
    np.testing.assert_array_equal(got.position_m, preds["a"].position_m[:, keep])


# ------------------------------------------------------------------------------ evaluate
def test_evaluate_perfect_prediction_scores_zero_and_full_map() -> None:
    g = np.random.default_rng(2)
    refs = [trajectory(g, f"e{i}", 90, gap=50 if i == 1 else None) for i in range(4)]
    train = [trajectory(g, f"t{i}", 90) for i in range(6)]
    th = MotionThresholds.from_training(train)
    seg = train_segmenter(train, th, MSTCNConfig(n_layers=2, n_channels=8, epochs=1))
    rep = ev.evaluate(refs, {"recorded": refs}, th.jaw_rad, segmenter=seg)
    s = rep.methods["recorded"].summary()
    for m in (
        "rigid_cm",
        "calibrated_cm",
        "orientation_deg",
        "jaw_deg",
        "path_cm",
        "speed_cm_s",
        "ldj",
        "closures",
    ):
        assert s[m] == pytest.approx(0.0, abs=1e-9), m
    # the same classifier on the same kinematics: the classifier ceiling
    assert s["map"] == pytest.approx(rep.classifier_ceiling.map)


def test_evaluate_matches_the_metrics_layer_and_renders_tables(tmp_path: Path) -> None:
    g = np.random.default_rng(3)
    refs = [trajectory(g, f"e{i}", 90) for i in range(6)] + [trajectory(g, "short", 20)]
    good = [noisy(g, r, 0.01) for r in refs]
    bad = [noisy(g, r, 0.05) for r in refs]
    groups = ["A", "A", "A", "B", "B", "B", "B"]
    rep = ev.evaluate(refs, {"Ours": good, "Baseline": bad}, 0.5, groups=groups)
    st = state_errors(good, refs)
    mo = motion_errors(good, refs, 0.5)
    s = rep.methods["Ours"].summary()
    assert s["rigid_cm"] == pytest.approx(st.mean("rigid_cm"))
    assert s["ldj"] == pytest.approx(mo.mean("ldj"))
    assert math.isnan(s["map"])
    assert rep.methods["Ours"].state.n_excluded == 1
    assert s["calibrated_cm"] < rep.methods["Baseline"].summary()["calibrated_cm"]
    # groups: values, n and worst group
    table = rep.group_table("Ours")
    ep = st.episode("calibrated_cm")
    assert table["A"]["calibrated_cm"] == (pytest.approx(np.mean(ep[:3])), 3)
    assert table["B"]["calibrated_cm"][1] == 3  # the short episode is excluded
    worst = rep.worst_group("Ours")["calibrated_cm"]
    assert worst[0] == ("A" if np.mean(ep[:3]) > np.nanmean(ep[3:]) else "B")
    md = ev.render_markdown(rep, title="test")
    assert "| Method | Rigid ↓ | Calibrated ↓ | Orientation ↓ | Jaw ↓ | Path ↓ |" in md
    assert "| Reconstruction | Mean speed ↓ | LDJ ↓ | Closures ↓ |" in md
    assert f"**{s['calibrated_cm']:.4f}**" in md
    assert "worst group" in md and "1 of 7 episodes excluded" in md
    # tidy CSV
    path = ev.write_tidy_csv(rep, tmp_path / "episodes.csv")
    rows = list(csv.DictReader(path.open()))
    n_metrics = 8
    assert len(rows) == 2 * 7 * n_metrics * 3
    r = next(
        x
        for x in rows
        if x["method"] == "Ours"
        and x["episode"] == "e0"
        and x["arm"] == "psm2"
        and x["metric"] == "rigid_cm"
    )
    assert float(r["value"]) == pytest.approx(st.rigid_cm[0, 1])
    short = [x for x in rows if x["episode"] == "short" and x["metric"] == "rigid_cm"]
    assert all(x["value"] == "" for x in short)
    ev.write_summary_csv(rep, tmp_path / "summary.csv")
    assert "Baseline" in (tmp_path / "summary.csv").read_text()
    json.dumps(rep.to_dict(), allow_nan=False)


def test_plots_are_written(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    g = np.random.default_rng(4)
    refs = [trajectory(g, f"e{i}", 60) for i in range(5)]
    rep = ev.evaluate(
        refs,
        {"Ours": [noisy(g, r, 0.01) for r in refs], "Base": [noisy(g, r, 0.05) for r in refs]},
        0.5,
        groups=["A", "B", "A", "B", "A"],
    )
    p1 = ev.plot_paired_errors(rep, "orientation_deg", "Base", "Ours", tmp_path / "pair.png")
    p2 = ev.plot_trajectory(refs[0], {"Ours": noisy(g, refs[0], 0.01)}, tmp_path / "traj.png")
    for p in (p1, p2):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(OutputExistsError):
        ev.plot_trajectory(refs[0], {}, p2)


def test_missing_predictions_are_an_error_or_counted_and_never_win_a_column(
    tmp_path: Path,
) -> None:
    g = np.random.default_rng(40)
    refs = [trajectory(g, "a", 90), trajectory(g, "b", 40)]
    a = [noisy(g, r, 0.01) for r in refs]
    b = [noisy(g, r, 0.01) for r in refs]
    for tr in b:  # method B does not predict the first 35 frames (e.g. a warm-up window)
        tr.position_m[:, :35] = np.nan
    with pytest.raises(FormatError, match=r"B \(b\.h5\): episode a arm psm1: 35 of 90 .*--allow"):
        ev.evaluate(refs, {"A": a, "B": b}, 0.5, sources={"B": "b.h5"})
    rep = ev.evaluate(refs, {"A": a, "B": b}, 0.5, allow_missing=True)
    ma, mb = rep.methods["A"], rep.methods["B"]
    # the reference and its defined episodes are the same for both methods
    for attr in ("path_m", "speed_m_s", "ldj", "closures"):
        np.testing.assert_array_equal(
            getattr(ma.motion.reference, attr), getattr(mb.motion.reference, attr)
        )
    for k in ("path_cm", "ldj", "rigid_cm", "calibrated_cm"):
        assert ma.coverage(k)["n_reference_defined"] == mb.coverage(k)["n_reference_defined"]
        assert not ma.incomplete(k) and mb.incomplete(k)
    assert mb.coverage("path_cm")["frames_missing"] == 4 * 35
    assert mb.coverage("calibrated_cm")["n_prediction_undefined"] == 2  # no C frame predicted
    assert not mb.incomplete("orientation_deg") and not mb.incomplete("jaw_deg")
    md = ev.render_markdown(rep)
    row_b = next(line for line in md.splitlines() if line.startswith("| B |"))
    cells_b = [c.strip() for c in row_b.strip("|").split("|")]
    assert cells_b[1].endswith("†") and cells_b[2].endswith("†") and cells_b[5].endswith("†")
    assert "**" not in cells_b[1] + cells_b[2] + cells_b[5]  # partial cells are never bold
    row_a = next(line for line in md.splitlines() if line.startswith("| A |"))
    assert [c.strip() for c in row_a.strip("|").split("|")][1].startswith("**")
    assert "† B, Rigid: scored on 2 of 2 reference-defined episodes" in md
    assert "† B, Calibrated: scored on 0 of 2" in md
    d = rep.to_dict()
    assert d["methods"]["B"]["coverage"]["path_cm"]["frames_missing"] == 140
    assert d["methods"]["A"]["coverage"]["path_cm"]["frames_missing"] == 0
    rows = list(csv.DictReader(ev.write_summary_csv(rep, tmp_path / "s.csv").open()))
    assert rows[1]["frames_missing_rigid_cm"] == str(2 * 2 * (35 - 30))  # S frames only
    assert rows[1]["n_scored_calibrated_cm"] == "0"


# ------------------------------------------------------------------------------ the CLI
def _parser() -> argparse.ArgumentParser:
    from openh_kin.cli import evaluate as cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    p.set_defaults(func=cli.run)
    return p


def test_cli_end_to_end_on_a_written_leaf(
    make_leaf: Callable[..., Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from openh_kin.cohorts import register_cohort, unregister_cohort
    from openh_kin.splits import make_splits

    built = make_leaf(name="leafA", n_episodes=9, n_frames=60, gaps={2: (30,)})
    root = built.path.parent
    cohort = {
        "name": "evaltest",
        "description": "test",
        "policy": "kfold",
        "n_folds": 3,
        "val_every": 5,
        "grouping": "episode",
        "balance": "none",
        "camera_key": None,
        "leaves": [{"path": "leafA", "stratum": "s1"}],
        "episode_manifest": None,
        "paper": {},
    }
    register_cohort(cohort, replace=True)
    try:
        splits = make_splits(root, "evaltest", n_folds=3, seed=0)
        splits.save(tmp_path / "splits.json")
        test_keys = splits.keys(1, "test")
        g = np.random.default_rng(5)
        preds = []
        for ep in built.episodes:
            key = f"leafA/episode_{ep.episode_index:06d}"
            if key in test_keys:
                tr = Trajectory.from_episode(ep)
                preds.append(
                    ev.Prediction.from_trajectory(
                        noisy(
                            g,
                            Trajectory(
                                key,
                                tr.timestamp_s,
                                tr.position_m,
                                tr.quat_xyzw,
                                tr.jaw_rad,
                                tr.interval_id,
                            ),
                            0.01,
                        )
                    )
                )
        ev.write_predictions(tmp_path / "ours.h5", preds, method="Ours")
        out = tmp_path / "out"
        argv = [
            "--pred",
            str(tmp_path / "ours.h5"),
            "--root",
            str(root),
            "--cohort",
            "evaltest",
            "--splits",
            str(tmp_path / "splits.json"),
            "--fold",
            "1",
            "--out",
            str(out),
            "--epochs",
            "1",
        ]
        args = _parser().parse_args(argv)
        assert args.func(args) == 0
        md = (out / "tables.md").read_text()
        assert "evaltest, fold 1" in md and "| Ours |" in md and "mAP" in md
        summary = json.loads((out / "summary.json").read_text())
        assert summary["schema"] == ev.EVALUATION_SCHEMA
        assert summary["episodes"] == list(test_keys)
        assert summary["methods"]["Ours"]["summary"]["rigid_cm"] > 0
        assert "Ours" in capsys.readouterr().out
        with pytest.raises(OutputExistsError):
            args.func(_parser().parse_args(argv))
        # a predictions file missing a test episode is an error naming the count
        ev.write_predictions(tmp_path / "partial.h5", preds[1:], method="Partial")
        argv2 = [*argv, "--force", "--no-segmentation"]
        argv2[1] = str(tmp_path / "partial.h5")
        with pytest.raises(FormatError, match="no prediction"):
            args.func(_parser().parse_args(argv2))
        # a NaN frame is an error naming the file, unless --allow-missing
        holes = [
            ev.Prediction(
                p.key,
                p.timestamp_s,
                np.where(np.arange(p.timestamp_s.shape[0])[:, None] < 3, np.nan, p.position_m),
                p.quat_xyzw,
                p.jaw_rad,
            )
            for p in preds
        ]
        ev.write_predictions(tmp_path / "holes.h5", holes, method="Holes")
        argv3 = [*argv, "--force", "--no-segmentation"]
        argv3[1] = str(tmp_path / "holes.h5")
        with pytest.raises(FormatError, match=r"holes\.h5.*arm psm1: 3 of .*--allow-missing"):
            args.func(_parser().parse_args(argv3))
        assert args.func(_parser().parse_args([*argv3, "--allow-missing"])) == 0
        assert "Holes, Calibrated: scored on" in (out / "tables.md").read_text()
        # a saved classifier records its fold; loading it for another fold is refused
        seg_path = tmp_path / "seg.pt"
        argv4 = [*argv, "--force", "--save-segmenter", str(seg_path)]
        assert args.func(_parser().parse_args(argv4)) == 0
        thr_seg = json.loads((out / "summary.json").read_text())["parameters"]
        assert args.func(_parser().parse_args([*argv, "--force", "--no-segmentation"])) == 0
        thr_none = json.loads((out / "summary.json").read_text())["parameters"]
        assert thr_seg["jaw_threshold_rad"] == thr_none["jaw_threshold_rad"]
        load = [*argv, "--force", "--segmenter", str(seg_path)]
        assert args.func(_parser().parse_args(load)) == 0
        from openh_kin.segmentation import MotionSegmenter

        foreign = MotionSegmenter.load(seg_path)
        assert foreign.provenance["fold"] == 1 and foreign.provenance["cohort"] == "evaltest"
        foreign.provenance["fold"] = 2  # as if trained for fold 2 (may have seen fold 1's tests)
        foreign.save(tmp_path / "seg2.pt")
        other = [*argv, "--force", "--segmenter", str(tmp_path / "seg2.pt")]
        with pytest.raises(SplitError, match="fold 2 .this evaluation: 1"):
            args.func(_parser().parse_args(other))
        assert args.func(_parser().parse_args([*other, "--allow-foreign-segmenter"])) == 0
    finally:
        unregister_cohort("evaltest")
