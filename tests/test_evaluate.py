"""Tests of openh_kin.evaluate: the evaluation of methods and of one fold of a splits file."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from evaluation_cases import gap_fold, noisy, trajectory

from openh_kin import evaluate as ev
from openh_kin.errors import ArgumentError, FormatError, OutputExistsError, SplitError
from openh_kin.files import hash_file
from openh_kin.metrics import MotionThresholds, Trajectory, motion_errors, state_errors
from openh_kin.models.mstcn import MSTCNConfig, train_segmenter


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """Tiny models run fastest on one thread (and do not stall on a loaded machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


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


def test_missing_predictions_are_an_error_or_counted_and_never_win_a_column(
    tmp_path: Path,
) -> None:
    g = np.random.default_rng(40)
    refs = [trajectory(g, "a", 90), trajectory(g, "b", 40)]
    a = [noisy(g, r, 0.01) for r in refs]
    b = [noisy(g, r, 0.01) for r in refs]
    # method B does not predict the first 35 frames (e.g. a warm-up window)
    b = [
        Trajectory(tr.key, tr.timestamp_s,
                   np.where(np.arange(tr.n_frames)[:, None] < 35, np.nan, tr.position_m),
                   tr.quat_xyzw, tr.jaw_rad, tr.interval_id)
        for tr in b
    ]  # fmt: skip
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


# ------------------------------------------------------------------------------ one fold
def _recorded_predictions(built: Any, perturb: dict[str, slice] | None = None) -> dict[str, Any]:
    """The recorded states of every episode as predictions; ``perturb[key]`` rows moved 5 cm."""
    from openh_kin.io.lerobot import LeafReader

    out = {}
    for ep in LeafReader(built.path, root=built.path.parent):
        key = ep.key
        tr = ep.trajectory()
        pos = tr.position_m.copy()
        if perturb and key in perturb:
            pos[:, perturb[key]] += 0.05
        out[key] = ev.Prediction(key, tr.timestamp_s, pos, tr.quat_xyzw, tr.jaw_rad)
    return out


def test_manifest_intervals_select_frame_indices_not_row_positions(
    make_leaf: Callable[..., Any], tmp_path: Path
) -> None:
    from openh_kin.io.lerobot import LeafReader

    built = make_leaf(name="leafA", n_episodes=9, n_frames=60, gaps={2: (30,)})
    ep = LeafReader(built.path, root=built.path.parent).read_episode(2)
    assert ep.frame_index[30] == 30 and ep.frame_index[31] == 34  # the gap: 3 dropped frames
    root, splits, key, fold, rows = gap_fold(built, tmp_path)
    # wrong states on rows 57..59 (frame indices 60..62, outside the retained [40, 60))
    preds = _recorded_predictions(built, {key: slice(57, 60)})
    res = ev.evaluate_fold(root, {"Recorded": preds}, splits=splits, fold=fold, segmentation=False)
    assert res.cohort == "evaltest"  # taken from the splits file
    i = res.report.keys.index(key)
    ref = res.references[i]
    np.testing.assert_array_equal(ref.timestamp_s, ep.timestamp_s[rows])
    np.testing.assert_array_equal(ref.position_m, ep.position_m[:, rows])
    assert ref.intervals.n_intervals == 2  # [0, 20) and [40, 60) by frame index
    s = res.report.methods["Recorded"].summary()
    assert s["rigid_cm"] == pytest.approx(0.0, abs=1e-9)
    assert s["calibrated_cm"] == pytest.approx(0.0, abs=1e-12)
    assert s["path_cm"] == pytest.approx(0.0, abs=1e-12)
    # the same states restricted by the caller (retained frames only) align too
    short = {
        k: ev.Prediction.from_trajectory(r)
        for k, r in zip(res.report.keys, res.references, strict=True)
    }
    again = ev.evaluate_fold(
        root, {"Short": {**preds, **short}}, splits=splits, fold=fold, segmentation=False
    )
    assert again.report.methods["Short"].summary()["rigid_cm"] == pytest.approx(0.0, abs=1e-9)


def test_evaluate_fold_checks_the_cohort_and_writes_a_readable_summary(
    make_leaf: Callable[..., Any], tmp_path: Path
) -> None:
    built = make_leaf(name="leafA", n_episodes=9, n_frames=60, gaps={2: (30,)})
    root, splits, _, fold, _ = gap_fold(built, tmp_path)
    preds = _recorded_predictions(built)
    with pytest.raises(SplitError, match="splits of cohort 'evaltest', not 'main'"):
        ev.evaluate_fold(root, {"R": preds}, splits=splits, fold=fold, cohort="main")
    with pytest.raises(SplitError, match="not a fold"):
        ev.evaluate_fold(root, {"R": preds}, splits=splits, fold=7, segmentation=False)
    with pytest.raises(ArgumentError, match="no predictions"):
        ev.evaluate_fold(root, [], splits=splits, fold=fold, segmentation=False)
    res = ev.evaluate_fold(root, {"R": preds}, splits=splits, fold=fold, segmentation=False)
    written = res.write(tmp_path / "out")
    assert sorted(written) == sorted(ev.OUTPUT_FILES)
    with pytest.raises(OutputExistsError):
        res.write(tmp_path / "out")
    summary = ev.read_summary(written["summary.json"])
    assert summary["schema"] == ev.EVALUATION_SCHEMA and summary["parameters"]["fold"] == fold
    assert summary["inputs"]["predictions"] == {"R": "in memory"}
    assert summary["episodes"] == list(res.report.keys)
    # one predictions file given as a plain path is one method, with its hash recorded
    file = ev.write_predictions(tmp_path / "r.h5", list(preds.values()), method="R")
    one = ev.evaluate_fold(root, str(file), splits=splits, fold=fold, segmentation=False)
    assert list(one.methods) == ["R"]
    assert one.inputs["predictions"] == {str(file): hash_file(file)}
    assert one.report.methods["R"].summary() == pytest.approx(
        res.report.methods["R"].summary(), nan_ok=True
    )
    bad = json.loads(written["summary.json"].read_text())
    bad["methods"]["R"]["coverage"]["ldj"]["n_scored"] = "many"
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(FormatError, match=r"methods\.R\.coverage\.ldj\.n_scored: value 'many'"):
        ev.read_summary(tmp_path / "bad.json")
