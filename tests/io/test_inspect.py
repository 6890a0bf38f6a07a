"""``openh-kin inspect``: text, --json, --check-videos, --strict and the no-leaf exit status."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pytest
from factories import edit_json, rewrite_parquet
from leaf_helpers import data_file

from openh_kin.cli.main import main
from openh_kin.errors import RepairError
from openh_kin.io.inspect import summarize_leaf
from openh_kin.io.lerobot import LeafReader


def run(capsys, *argv):
    rc = main(["inspect", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def test_text_output(make_leaf, capsys):
    built = make_leaf(n_episodes=4, gaps={1: (10,), 2: (3, 20)}, name="cholecystectomy")
    (built.path / "data/chunk-000/episode_000003.parquet").unlink()
    rc, out, err = run(capsys, built.path)
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0].startswith("cholecystectomy  [LeRobot v2.1, robot dvrk]")
    assert "episodes  4 (declared 4; table meta/episodes.jsonl), 90 frames, 30 fps, 0m03s" in out
    assert "cameras   none" in out
    assert "psm1: position observation.state[0:3], quaternion observation.state[3:7] (xyzw)" in out
    assert "gaps      3 gaps in 2 episodes" in out
    # the arm lines start in one column, and a legend line explains the (names) marker
    arm_lines = [ln for ln in lines if "psm1: position" in ln or "psm2: position" in ln]
    assert len(arm_lines) == 2
    assert arm_lines[0].startswith("  arms      (names) psm1: ")
    assert arm_lines[0].index("psm1:") == arm_lines[1].index("psm2:")
    assert "            (names): located from the feature names in info.json" in out
    assert "repairs   none" in out
    assert "rejected  1:" in out
    assert "episode 3: data file missing" in out


def test_json_output_and_repairs(make_leaf, capsys):
    built = make_leaf(n_episodes=2, with_video=True)
    (built.path / f"videos/chunk-000/{built.camera}/episode_000001.mp4").unlink()
    edit_json(built.path / "meta/info.json", lambda i: i.update(fps=30.3785))
    rc, out, _ = run(capsys, built.path.parent, "--json")
    assert rc == 0
    doc = json.loads(out)
    (leaf,) = doc["leaves"]
    assert leaf["leaf"] == "leaf"
    assert leaf["format_version"] == "v2.1"
    assert leaf["episodes"] == 2 and leaf["frames"] == 54
    assert leaf["cameras"][built.camera]["codec"] == "mpeg4"
    assert leaf["arms"]["quat_order"] == {"psm1": "xyzw", "psm2": "xyzw"}
    assert leaf["repairs"] == {"fps_non_integer": 1}
    assert leaf["flagged"] == {"1": [f"missing_video:{built.camera}"]}
    assert leaf["rejected"] == {}
    rc, out, _ = run(capsys, built.path)
    assert "fps_non_integer: 1 (leaf)" in out
    assert f"missing_video:{built.camera}: 1 episode (1)" in out


def test_check_videos_and_many_leaves(make_leaf, capsys):
    from openh_kin.io.video import encode_video

    a = make_leaf(n_episodes=2, with_video=True, name="a")
    b = make_leaf(n_episodes=1, version="v3.0", name="b")
    shutil.move(b.path, a.path.parent / "b")
    cam = a.camera
    encode_video(
        a.path / f"videos/chunk-000/{cam}/episode_000001.mp4",
        a.frames[1][:-1],
        fps=30,
        codec="mpeg4",
        force=True,
    )
    rc, out, _ = run(capsys, a.path.parent, "--check-videos")
    assert rc == 0
    assert "videos    1 frame-count mismatch in 1 episode:" in out
    assert f"episode 1 {cam}: 29 frames, 30 rows" in out
    assert "videos    no camera to check" in out  # leaf b
    assert out.rstrip().endswith("2 leaves, 3 episodes, 78 frames, 0 rejected")


def test_strict_exits_1_with_the_repair(make_leaf, capsys):
    built = make_leaf(n_episodes=1)
    edit_json(built.path / "meta/info.json", lambda i: i.update(splits={"train": "0:9"}))
    rc, _, _ = run(capsys, built.path)
    assert rc == 0
    rc, out, err = run(capsys, built.path, "--strict")
    assert rc == 1 and out == ""
    assert err.count("\n") == 1
    assert "splits_out_of_range" in err and "0:9" in err


def test_no_leaf_exits_1(tmp_path, capsys):
    rc, out, err = run(capsys, tmp_path)
    assert rc == 1 and out == ""
    assert err == (
        f"openh-kin: error: {tmp_path} holds no LeRobot leaf: a leaf is a folder with "
        "meta/info.json (for Open-H, e.g. Surgical/jhu/lcsr/arcade/cholecystectomy); check the "
        "path\n"
    )
    rc, _, err = run(capsys, tmp_path / "absent")
    assert rc == 1 and "does not exist" in err


def test_quat_order_option_and_arm_error(make_leaf, capsys):
    built = make_leaf(n_episodes=1, layout="hamlyn", with_modality=False)

    def drop(info):
        for k in ("observation.state.left_arm_cartesian", "observation.state.right_arm_cartesian"):
            info["features"][k]["names"] = None

    edit_json(built.path / "meta/info.json", drop)
    rc, out, _ = run(capsys, built.path)
    assert rc == 0
    assert "arms      NOT FOUND:" in out and "refusing to guess" in out
    assert "gaps      0 gaps in 0 episodes" in out  # the clock is still read
    rc, out, _ = run(capsys, built.path, "--quat-order", "wxyz")
    assert "(layout) psm1: position observation.state.right_arm_cartesian[0:3]" in out
    assert "(wxyz)" in out


def test_help_has_examples(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["inspect", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out and "openh-kin inspect ~/data/open-h" in out
    assert "--check-videos" in out and "--json" in out


def test_unreadable_leaf_is_reported_and_the_others_read(make_leaf, capsys):
    good = make_leaf(n_episodes=2, name="good")
    bad = make_leaf(n_episodes=1, name="bad")
    shutil.move(bad.path, good.path.parent / "bad")
    info = good.path.parent / "bad/meta/info.json"
    info.write_text(info.read_text()[:40])  # truncated
    rc, out, err = run(capsys, good.path.parent)
    assert rc == 1
    lines = out.splitlines()
    assert lines[0].startswith(f"bad  unreadable: {info} is not valid JSON")
    assert "restore it from the dataset source" in lines[0]
    assert any(line.startswith("good  [LeRobot v2.1") for line in lines)
    assert out.rstrip().endswith("2 leaves, 2 episodes, 54 frames, 0 rejected, 1 unreadable")
    assert err == "openh-kin: error: 1 of 2 leaves unreadable: bad\n"
    rc, out, err = run(capsys, good.path.parent, "--json")
    assert rc == 1 and err.count("\n") == 1
    by_leaf = {x["leaf"]: x for x in json.loads(out)["leaves"]}
    assert set(by_leaf) == {"bad", "good"}
    assert by_leaf["bad"]["path"] == str(good.path.parent / "bad")
    assert "is not valid JSON" in by_leaf["bad"]["error"]
    assert by_leaf["good"]["episodes"] == 2


def test_check_videos_counts_missing_files_and_uses_the_bar(make_leaf, capsys, monkeypatch):
    import openh_kin.cli.inspect as cli

    built = make_leaf(n_episodes=2, with_video=True)
    rc, out, _ = run(capsys, built.path, "--check-videos")
    assert rc == 0
    assert "videos    every video present matches its parquet rows (2 checked, 0 without" in out
    (built.path / f"videos/chunk-000/{built.camera}/episode_000001.mp4").unlink()
    rc, out, _ = run(capsys, built.path, "--check-videos")
    assert "(1 checked, 1 without a file)" in out
    (built.path / f"videos/chunk-000/{built.camera}/episode_000000.mp4").unlink()
    rc, out, _ = run(capsys, built.path, "--check-videos")
    assert "every video" not in out
    assert "videos    no video file to check (2 without a file)" in out
    # The per-leaf bar wraps the data pass and the video check.
    descs: list[str] = []
    real = cli.progress

    def spy(items, **kw):
        descs.append(kw.get("desc", ""))
        return real(items, **kw)

    monkeypatch.setattr(cli, "progress", spy)
    cli.inspect_path(built.path, check_videos=True, show_progress=False)
    assert descs == ["leaves", "leaf", "leaf"]


def test_repair_counts_are_labelled_by_unit(make_leaf, capsys):
    built = make_leaf(n_episodes=2)
    edit_json(built.path / "meta/info.json", lambda i: i.update(fps=30.3785))
    rc, out, _ = run(capsys, built.path)
    assert rc == 0
    assert "fps_non_integer: 1 (leaf)" in out and "values" not in out


# --- the report as data (summarize_leaf) ---------------------------------------------------


def test_clock_repairs_do_not_depend_on_finding_the_arms(make_leaf):
    # the report reads only the clock when the arms cannot be located; it must record the same
    # repairs as reading the episodes does
    built = make_leaf(n_episodes=3, layout="hamlyn", with_modality=False)
    epoch = pa.array(1.7e9 + np.arange(24) / 30, type=pa.float32())
    rewrite_parquet(
        data_file(built.path, 0),
        lambda t: t.set_column(t.column_names.index("timestamp"), "timestamp", epoch),
    )
    rewrite_parquet(data_file(built.path, 1), lambda t: t.drop_columns(["timestamp"]))
    rewrite_parquet(
        data_file(built.path, 2), lambda t: t.drop_columns(["frame_index"]).slice(0, 35)
    )

    def drop_names(info):
        for k in ("observation.state.left_arm_cartesian", "observation.state.right_arm_cartesian"):
            info["features"][k]["names"] = None

    edit_json(built.path / "meta/info.json", drop_names)
    blind = summarize_leaf(LeafReader(built.path))
    assert "error" in blind["arms"]
    located = summarize_leaf(LeafReader(built.path, quat_order="xyzw"))
    assert "error" not in located["arms"]
    expected = {
        "timestamps_broken": 24,
        "timestamps_missing": 1,
        "frame_index_missing": 1,
        "length_mismatch": 1,
    }
    assert located["repairs"] == expected
    assert blind["repairs"] == expected
    assert blind["repaired_episodes"] == located["repaired_episodes"] == dict.fromkeys(expected, 1)
    assert (blind["frames"], blind["gaps"]) == (located["frames"], located["gaps"])
    assert blind["frames"] == 24 + 30 + 35 and blind["rejected"] == {}
    with pytest.raises(
        RepairError, match=r"episode_000000\.parquet \(episode 0\): first timestamp"
    ):
        summarize_leaf(LeafReader(built.path, strict=True))


def test_summary_method_is_a_deprecated_wrapper(make_leaf):
    built = make_leaf(n_episodes=2, gaps={1: (10,)})
    expected = summarize_leaf(LeafReader(built.path), read_data=True)
    with pytest.deprecated_call(match=r"summarize_leaf\(reader\)"):
        got = LeafReader(built.path).summary(read_data=True)
    assert got == expected
    assert got["gaps"] == {"total": 1, "episodes_with_gaps": 1}


def test_library_inspect_path_without_and_with_bars(make_leaf):
    from openh_kin.io.inspect import format_summary, inspect_path

    a = make_leaf(n_episodes=2, name="a")
    b = make_leaf(n_episodes=1, name="b")
    shutil.move(b.path, a.path.parent / "b")
    plain = inspect_path(a.path.parent)  # no bar: the library prints nothing
    assert [s["leaf"] for s in plain] == ["a", "b"]
    seen: list[tuple[str, int]] = []

    def bar(items, *, total, desc):
        seen.append((desc, total))
        return items

    assert inspect_path(a.path.parent, progress=bar) == plain
    assert seen == [("leaves", 2), ("a", 2), ("b", 1)]
    assert format_summary(plain[0]).startswith("a  [LeRobot v2.1, robot dvrk]")


_SHIM_SCRIPT = """
import importlib, sys, warnings

old_new = {
    "openh_kin.io._leaf_writer": ("openh_kin.io.leaf_writer", "LeafWriter"),
    "openh_kin.io._leaf_meta": ("openh_kin.io.leaf_splits", "parse_splits"),
    "openh_kin.io._arm_map": ("openh_kin.io.arm_locate", "locate_arms"),
    "openh_kin.io._columns": ("openh_kin.io.columns", "to_numpy"),
}
for old, (new, name) in old_new.items():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mod = importlib.import_module(old)
    kinds = {w.category.__name__ for w in caught}
    assert kinds == {"DeprecationWarning"}, (old, kinds)
    assert old + " is deprecated" in str(caught[0].message), caught[0].message
    assert getattr(mod, name) is getattr(importlib.import_module(new), name), old
    for attr in mod.__all__:
        getattr(mod, attr)
print("ok")
"""


def test_old_private_modules_are_deprecated_shims():
    # In a fresh interpreter, so that this test session never imports the shims.
    import subprocess
    import sys
    from pathlib import Path

    out = subprocess.run(
        [sys.executable, "-c", _SHIM_SCRIPT],
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_plurals() -> None:
    from openh_kin.io.inspect import plural

    assert [plural(n, "episode") for n in (0, 1, 2)] == ["0 episodes", "1 episode", "2 episodes"]
    assert plural(1, "leaf", "leaves") == "1 leaf" and plural(3, "leaf", "leaves") == "3 leaves"


def test_singular_counts_in_the_text(make_leaf, capsys):
    built = make_leaf(n_episodes=1, gaps={0: (10,)}, name="one")
    rc, out, err = run(capsys, built.path)
    assert rc == 0, err
    assert "gaps      1 gap in 1 episode" in out
    assert "1 episodes" not in out and "1 gaps" not in out
