"""The table-driven corruption suite: every defect of ``corruption_cases.CASES`` on v2.1 and v3.0.

Each case copies a small leaf (three episodes, one mpeg4 camera) written once per version,
injects its defect, and reads it three ways: :class:`~openh_kin.io.lerobot.LeafReader` (every
episode and the video check), ``openh-kin inspect --check-videos --json`` in-process (the leaf
alone, and next to an intact leaf that must still be read), and the split inventory that
``openh_kin.splits.make_splits`` builds (:meth:`~openh_kin.inventory.LeafInventory.from_reader`)
where the case says so. A case passes only when every declared outcome is observed (nothing
silent) and no exception other than an ``OpenHError`` escapes (no traceback).
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import shutil
from pathlib import Path
from typing import Any

import pytest
from corruption_cases import (
    CASES,
    VERSIONS,
    ArmsNotFound,
    Case,
    Flagged,
    Noted,
    Outcome,
    Rejected,
    Repaired,
    Unreadable,
    VideoMismatch,
)
from factories import write_leaf

from openh_kin.cli.main import main
from openh_kin.errors import OpenHError
from openh_kin.io.lerobot import LeafReader
from openh_kin.io.parquet_rows import EpisodeRejectedError

PARAMS = [
    pytest.param(case, v, id=f"{case.name}-{v}")
    for case in CASES
    for v in VERSIONS
    if v in case.expect
]


@pytest.fixture(scope="session")
def base_leaves(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("corruption_base")
    return {v: write_leaf(root / v / "leaf", version=v, with_video=True).path for v in VERSIONS}


def observe(leaf: Path) -> dict[str, Any]:
    """What the reader says about ``leaf``: error, repairs, rejections, notes, flags, videos."""
    seen: dict[str, Any] = {
        "error": None,
        "repairs": [],
        "rejected": {},
        "notes": [],
        "flags": [],
        "videos": [],
        "arms": None,
    }
    try:
        reader = LeafReader(leaf)
    except OpenHError as exc:
        seen["error"] = exc
        return seen
    with reader:
        seen["repairs"] = [(r.kind, r.detail) for r in reader.repairs]
        seen["notes"] = list(reader.notes)
        seen["flags"] = [f for m in reader.episodes for f in m.flags]
        err = reader.arm_map_error
        seen["arms"] = None if err is None else str(err)
        for m in reader.episodes:
            try:
                if err is None:
                    ep = reader.read_episode(m.episode_index)
                    reps = ep.repairs
                else:
                    reps = reader.read_clock(m.episode_index).repairs
            except EpisodeRejectedError:
                continue
            seen["repairs"].extend((r.kind, r.detail) for r in reps)
        seen["rejected"] = dict(reader.rejected)
        for cams in reader.check_videos().values():
            seen["videos"].extend(d["message"] for d in cams.values())
    return seen


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _matches(pattern: str, texts: list[str]) -> bool:
    return any(re.search(pattern, t, re.S) for t in texts)


def check_reader(seen: dict[str, Any], outcome: Outcome) -> str | None:
    """``None`` when ``outcome`` is observed, else what was seen instead."""
    error = seen["error"]
    if isinstance(outcome, Unreadable):
        if isinstance(error, outcome.cls) and re.search(outcome.pattern, str(error), re.S):
            return None
        return f"expected {outcome}, reader gave {error!r}"
    if error is not None:
        return f"expected {outcome}, the leaf could not be opened: {error!r}"
    texts: dict[type, list[str]] = {
        Rejected: list(seen["rejected"].values()),
        Noted: seen["notes"],
        Flagged: seen["flags"],
        VideoMismatch: seen["videos"],
        ArmsNotFound: [seen["arms"]] if seen["arms"] is not None else [],
    }
    if isinstance(outcome, Repaired):
        hits = [d for k, d in seen["repairs"] if k == outcome.kind]
        if hits and (not outcome.pattern or _matches(outcome.pattern, hits)):
            return None
    elif _matches(outcome.pattern, texts[type(outcome)]):
        return None
    return f"expected {outcome}, saw {_brief(seen)}"


def _brief(seen: dict[str, Any]) -> str:
    return json.dumps({k: v for k, v in seen.items() if v and k != "error"}, default=str)[:1500]


@pytest.mark.parametrize(("case", "version"), PARAMS)
def test_corruption(case: Case, version: str, base_leaves: dict[str, Path], tmp_path: Path) -> None:
    expected = case.expect[version]
    assert expected, f"{case.name}: a case must declare an outcome"
    root = tmp_path / "root"
    leaf = root / "bad"
    shutil.copytree(base_leaves[version], leaf, symlinks=True)
    shutil.copytree(base_leaves[version], root / "good", symlinks=True)
    case.corrupt(leaf, version)

    seen = observe(leaf)
    problems = [p for o in expected if (p := check_reader(seen, o)) is not None]

    unreadable = any(isinstance(o, Unreadable) for o in expected)
    rc, out, err = run_cli(["inspect", str(leaf), "--check-videos", "--json"])
    report = json.loads(out)["leaves"]
    if unreadable:
        if rc != 1 or not report or "error" not in report[0]:
            problems.append(f"inspect LEAF: expected unreadable and exit 1, got {rc}: {out}")
    else:
        if rc != 0 or "error" in report[0]:
            problems.append(f"inspect LEAF: expected exit 0, got {rc}: {err.strip()}")
        else:
            problems.extend(_inspect_problems(report[0], expected))
    # next to an intact leaf: both reported, the intact one read
    rc, out, err = run_cli(["inspect", str(root), "--json"])
    leaves = {s["leaf"]: s for s in json.loads(out)["leaves"]}
    if "good" not in leaves or "error" in leaves["good"] or leaves["good"]["episodes"] != 3:
        problems.append(f"inspect ROOT: the intact leaf was not read: {out[:500]}")
    if "bad" not in leaves:
        problems.append(f"inspect ROOT: the corrupted leaf is not reported: {sorted(leaves)}")
    if rc != (1 if unreadable else 0):
        problems.append(f"inspect ROOT: exit {rc} ({err.strip()})")
    # text output renders too
    rc, out, err = run_cli(["inspect", str(leaf), "--check-videos"])
    if "-1 frames" in out:
        problems.append(f"inspect text shows an unreadable video as -1 frames: {out}")
    if case.splits and not unreadable:
        problems.extend(_splits_problems(leaf, expected))
    assert not problems, f"{case.name} ({version}):\n  " + "\n  ".join(problems)


def _inspect_problems(summary: dict[str, Any], expected: tuple[Outcome, ...]) -> list[str]:
    out = []
    for o in expected:
        if isinstance(o, Repaired) and o.kind not in summary["repairs"]:
            out.append(f"inspect does not count repair {o.kind}: {summary['repairs']}")
        if isinstance(o, Rejected) and not _matches(o.pattern, list(summary["rejected"].values())):
            out.append(f"inspect does not report the rejection {o.pattern!r}")
        if isinstance(o, VideoMismatch):
            msgs = [d["message"] for c in summary["video_mismatches"].values() for d in c.values()]
            if not _matches(o.pattern, msgs):
                out.append(f"inspect does not report the video mismatch {o.pattern!r}")
    return out


def _splits_problems(leaf: Path, expected: tuple[Outcome, ...]) -> list[str]:
    from openh_kin.inventory import LeafInventory

    with LeafReader(leaf) as reader:
        inv = LeafInventory.from_reader(reader, stratum="s", camera_key=None)
        rejected = set(reader.rejected)
    out = []
    if not rejected <= set(inv.excluded):
        out.append(f"splits keep rejected episodes {sorted(rejected - set(inv.excluded))}")
    if any(isinstance(o, Rejected) for o in expected) and not inv.excluded:
        out.append("splits exclude nothing although an episode is rejected")
    for idx, n in inv.lengths.items():
        with LeafReader(leaf) as reader:
            got = reader.read_episode(idx).n_frames
        if got != n:
            out.append(f"splits count {n} frames for episode {idx}, the reader {got}")
    return out


def test_case_table_is_large_and_declared() -> None:
    """At least 120 cases over both versions, each with a declared outcome."""
    assert len(PARAMS) >= 120
    for case in CASES:
        assert case.expect and all(case.expect.values()), case.name
    assert {v for c in CASES for v in c.expect} == set(VERSIONS)


@pytest.mark.parametrize("value", ["1", "0.5", "nan", "inf", "-3"])
def test_bad_gap_factor_is_one_line_exit_1(value: str, base_leaves: dict[str, Path]) -> None:
    """``--gap-factor`` <= 1 or not finite: one ArgumentError line, before any leaf is read."""
    rc, out, err = run_cli(["inspect", str(base_leaves["v2.1"]), f"--gap-factor={value}"])
    assert rc == 1
    assert out == ""
    assert err.count("\n") == 1 and "gap_factor=" in err and "finite number > 1" in err
