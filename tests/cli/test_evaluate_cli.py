"""Tests of ``openh-kin evaluate``: the thin command over openh_kin.evaluate.evaluate_fold."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import torch
from evaluation_cases import gap_fold, noisy

from openh_kin import evaluate as ev
from openh_kin.cli.main import main
from openh_kin.errors import FormatError, OutputExistsError, SplitError
from openh_kin.metrics import Trajectory
from openh_kin.models.mstcn import MotionSegmenter


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """Tiny models run fastest on one thread (and do not stall on a loaded machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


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


def test_help_has_no_raw_restructured_text(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["evaluate", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert "--cohort" in text and "examples:" in text and "splits file" in text
    for markup in (":mod:", ":func:", ":class:", "``"):
        assert markup not in text, markup
    # inputs come before outputs
    assert text.index("--pred") < text.index("--out ") and text.index("--fold") < text.index(
        "--out "
    )


def test_cli_takes_the_cohort_from_the_splits_and_manifest_frames_by_index(
    make_leaf: Callable[..., Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from openh_kin.io.lerobot import LeafReader

    built = make_leaf(name="leafA", n_episodes=9, n_frames=60, gaps={2: (30,)})
    root, splits, key, fold, _ = gap_fold(built, tmp_path)
    preds = []
    for ep in LeafReader(built.path, root=root):
        tr = ep.trajectory()
        pos = tr.position_m.copy()
        if ep.key == key:  # rows 57..59 hold frame indices 60..62, outside [40, 60): not scored
            pos[:, 57:60] += 0.05
        preds.append(ev.Prediction(ep.key, tr.timestamp_s, pos, tr.quat_xyzw, tr.jaw_rad))
    ev.write_predictions(tmp_path / "rec.h5", preds, method="Recorded")
    out = tmp_path / "out"
    argv = ["evaluate", "--pred", str(tmp_path / "rec.h5"), "--root", str(root), "--splits",
            str(splits), "--fold", str(fold), "--out", str(out), "--no-segmentation"]  # fmt: skip
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["parameters"]["cohort"] == "evaltest"
    assert summary["methods"]["Recorded"]["summary"]["rigid_cm"] == pytest.approx(0.0, abs=1e-9)
    assert summary["methods"]["Recorded"]["summary"]["calibrated_cm"] == pytest.approx(0.0)
    assert "| Recorded |" in capsys.readouterr().out
    # predictions whose timestamps are not numbers: the one-line error of a malformed file
    with h5py.File(tmp_path / "rec.h5", "a") as f:
        g = f["episodes/000000"]
        n = g["timestamp_s"].shape[0]
        del g["timestamp_s"]
        g.create_dataset("timestamp_s", data=np.array([b"t%d" % i for i in range(n)]))
    assert main([*argv, "--force"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("openh-kin: error: ")
    assert "rec.h5" in err and "timestamp_s" in err and "not numbers" in err
