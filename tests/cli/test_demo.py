"""``openh-kin demo`` in a tiny configuration, in-process: every stage, the report, reuse."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

import openh_kin.sync as sync
from openh_kin.cli.demo import DemoConfig, demo_dir, run_demo
from openh_kin.cli.main import main
from openh_kin.errors import ArgumentError, OutputExistsError

TINY = DemoConfig(episodes=9, resolution=(96, 54), episode_frames=(45, 60), workers=1)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))


@pytest.fixture(scope="module")
def first_run(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    out = tmp_path_factory.mktemp("demo") / "run"
    lines: list[str] = []
    res = run_demo(out, config=TINY, progress=False, echo=lines.append)
    return out, res, lines


def test_demo_runs_every_available_stage(first_run):  # type: ignore[no-untyped-def]
    out, res, lines = first_run
    assert res.workdir == out
    assert res.stages["synthetic cohort"].startswith("generated 9 episodes")
    assert res.stages["landmarks"].startswith("written landmarks/main.h5")
    for stage in ("sync estimate", "sync review"):
        want_available = hasattr(
            sync, "estimate_cohort" if "estimate" in stage else "review_cohort"
        )
        assert res.stages[stage].startswith("written") == want_available
        assert (res.stages[stage] == "skipped (not available)") == (not want_available)
    assert res.stages["splits"].startswith("made splits/main.json")
    assert "ridge baseline" in res.stages and res.stages["ridge baseline"].startswith("fitted")
    assert (out / "report.md").read_text() == res.report
    assert "\n".join(lines) + "\n" == res.report
    for p in res.figures:
        assert p.is_file() and p.stat().st_size > 1000
    assert {p.name for p in res.figures} >= {"paired_calibrated_cm.png", "trajectory_psm1.png"}
    stamp = json.loads((out / "demo.json").read_text())
    assert stamp["schema"] == "openh_kin.demo" and stamp["parameters"]["episodes"] == 9


def test_demo_report_sections(first_run):  # type: ignore[no-untyped-def]
    _, res, _ = first_run
    md = res.report
    for heading in (
        "## Stages",
        "## Episodes per split (fold 1)",
        "## Offsets recovered vs true",
        "## Repairs and rejections",
        "## One sample",
        "## Landmark-to-state ridge baseline",
        "## Instrument-state reconstruction",
    ):
        assert heading in md, heading
    assert "| `position_m` | (2, " in md and "| `features` | (2, " in md
    assert "| `pad_mask`" not in md  # a sample, not a batch
    rows = {r["split"]: r for r in res.summary["splits"]}
    assert rows["train"]["episodes"] + rows["val"]["episodes"] == rows["trainval"]["episodes"]
    assert sum(rows[s]["episodes"] for s in ("trainval", "test")) == 9
    methods = res.summary["baseline"]["methods"]
    assert set(methods) == {"training mean state", "ridge (landmark features)"}
    for m in methods.values():
        assert m["calibrated_cm"] >= 0 and m["orientation_deg"] >= 0


def test_demo_second_run_reuses_everything(first_run):  # type: ignore[no-untyped-def]
    out, res, _ = first_run
    again = run_demo(out, config=TINY, progress=False, plots=False, echo=None)
    assert again.stages["synthetic cohort"].startswith("reused 9 episodes")
    assert again.stages["landmarks"].startswith("reused")
    assert again.stages["splits"].startswith("reused")
    assert again.summary["baseline"]["methods"] == res.summary["baseline"]["methods"]


def test_demo_reports_the_sync_stage_against_the_truth(first_run):  # type: ignore[no-untyped-def]
    out, res, _ = first_run
    if not hasattr(sync, "estimate_cohort"):
        pytest.skip("this build has no openh_kin.sync.estimate_cohort")
    off = res.summary["offsets"]
    assert off["episodes"] == 9 and sum(off["status"].values()) == 9
    assert 0 <= off["within_one_frame"] <= off["estimated"] <= 9
    assert "estimated offsets within one frame of the truth" in res.report
    rv = res.summary["review"]
    assert rv["episodes"] == 9 and rv["frames_retained"] >= 0
    # the review's retained intervals are applied by default, and shown per split
    assert "applied to the dataset (--no-review builds it on every paired frame)" in res.report
    assert "offsets" in res.stages["dataset"] and "retained intervals" in res.stages["dataset"]
    assert all("retained" in v for v in res.summary["excluded"].values())
    from openh_kin.splits import load_splits
    from openh_kin.sync import load_retained

    kept = load_retained(out / "sync" / "retained.json")
    splits = load_splits(out / "splits" / "main.json")
    rows = {r["split"]: r for r in res.summary["splits"]}
    for name, r in rows.items():
        keys = splits.keys(1, name)
        assert r["retained_frames"] == sum(b - a for k in keys for a, b in kept.get(k) or ())
        assert r["retained_episodes"] == sum(1 for k in keys if kept.get(k))
        assert f"| {name} | {r['episodes']} | {r['frames']} | {r['retained_episodes']} | " in (
            res.report
        )
    assert "| retained episodes (used) | retained frames |" in res.report
    assert (
        rows["train"]["retained_frames"] + rows["val"]["retained_frames"]
        == (rows["trainval"]["retained_frames"])
    )
    # the dataset's whole-episode lengths are the retained rows of the kept episodes
    from openh_kin.dataset import OpenHKinematics

    train = OpenHKinematics(
        out,
        "main",
        1,
        "train",
        offsets=out / "sync" / "offsets.json",
        retained=out / "sync" / "retained.json",
        stats_cache=False,
        progress=False,
    )
    assert int(train.lengths.sum()) == rows["train"]["retained_frames"]
    plain = run_demo(
        out, config=replace(TINY, apply_review=False), progress=False, plots=False, echo=None
    )
    assert plain.stages["synthetic cohort"].startswith("reused")  # not a data setting
    assert "retained" not in plain.stages["dataset"]
    assert "reported, not applied to the dataset (--no-review)" in plain.report
    assert "| retained episodes (not used: --no-review) |" in plain.report


def test_demo_review_that_empties_a_partition_says_what_to_do(first_run, monkeypatch):  # type: ignore[no-untyped-def]
    out, _, _ = first_run
    if not hasattr(sync, "review_cohort"):
        pytest.skip("this build has no openh_kin.sync.review_cohort")
    from openh_kin.errors import SplitError
    from openh_kin.sync import read_retained, write_retained

    rf = read_retained(out / "sync" / "retained.json")
    empty = out.parent / "empty"
    if not empty.exists():
        import shutil

        shutil.copytree(out, empty)
    write_retained(
        empty / "sync" / "retained.json",
        {k: [] for k in rf.retained},
        offsets=rf.offsets,
        force=True,
    )
    with pytest.raises(SplitError, match="with --no-review to use every paired frame"):
        run_demo(empty, config=TINY, progress=False, plots=False, echo=None)


def test_demo_refuses_other_settings_in_an_explicit_folder(first_run):  # type: ignore[no-untyped-def]
    out, _, _ = first_run
    other = DemoConfig(episodes=10, resolution=(96, 54), episode_frames=(45, 60), workers=1)
    with pytest.raises(OutputExistsError, match="other settings"):
        run_demo(out, config=other, progress=False, echo=None)
    foreign = out.parent / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(OutputExistsError, match="not a demo folder"):
        run_demo(foreign, config=TINY, progress=False, echo=None)
    with pytest.raises(ArgumentError, match="at least 9 episodes"):
        run_demo(out, config=DemoConfig(episodes=3), progress=False, echo=None)


def test_demo_never_reuses_outputs_of_another_version():
    run_demo(None, config=TINY, progress=False, plots=False, echo=None)
    cache = demo_dir(None)
    stamp = cache / "demo.json"
    data = json.loads(stamp.read_text())
    data["openh_kin_version"] = "0.0.1"
    stamp.write_text(json.dumps(data))
    # named explicitly, the folder is the user's: refused without --force
    with pytest.raises(OutputExistsError, match="another openh-kin version.*'0.0.1'"):
        run_demo(cache, config=TINY, progress=False, plots=False, echo=None)
    # as the default folder (the cache) it is regenerated instead
    res = run_demo(None, config=TINY, progress=False, plots=False, echo=None)
    assert res.stages["synthetic cohort"].startswith("generated")
    assert res.stages["sync estimate"].startswith("written")
    assert json.loads(stamp.read_text())["openh_kin_version"] != "0.0.1"


def test_demo_default_folder_is_the_cache(tmp_path: Path):
    assert demo_dir(None) == tmp_path / "xdg" / "openh-kin" / "demo"


def test_demo_skips_stages_that_are_not_available(tmp_path: Path, monkeypatch, first_run):  # type: ignore[no-untyped-def]
    out, _, _ = first_run
    for name in ("estimate_cohort", "review_cohort"):
        monkeypatch.delattr(sync, name, raising=False)
    res = run_demo(out, config=TINY, progress=False, plots=False, echo=None)
    assert res.stages["sync estimate"] == "skipped (not available)"
    assert res.stages["sync review"] == "skipped (not available)"
    if "offsets" not in res.summary:
        assert "the released pairing (offset 0) is used" in res.report


def test_demo_cli(first_run, capsys):  # type: ignore[no-untyped-def]
    out, _, _ = first_run
    args = ["demo", "--out", str(out), "--episodes", "9", "--resolution", "96x54"]
    args += ["--episode-frames", "45", "60", "--workers", "1", "--quiet", "--no-plots"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("# openh-kin demo") and "| synthetic cohort | reused 9" in printed
    assert main([*args[:4], "10", *args[5:]]) == 1  # other settings in an explicit folder
    assert "other settings" in capsys.readouterr().err
