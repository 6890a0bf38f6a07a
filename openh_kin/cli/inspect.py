"""``openh-kin inspect PATH``: what every leaf under PATH holds, and what had to be repaired.

For each leaf (a folder with ``meta/info.json``) it prints the format version, episodes, frames,
fps, duration, cameras and codecs, the arm fields found and their quaternion order, recording
gaps, repairs by kind, rejected and flagged episodes; ``--json`` prints the same as JSON
(:func:`openh_kin.io.inspect.summarize_leaf` per leaf). A leaf that raises an
:class:`openh_kin.errors.OpenHError` while being read is reported as ``{"leaf", "path", "error"}``
(text: ``LEAF  unreadable: reason``) and the others are still read; the exit status is then 1.
The report itself is library code (:mod:`openh_kin.io.inspect`); this module parses arguments
and prints.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from openh_kin.cli._common import Formatter, progress
from openh_kin.episode import DEFAULT_GAP_FACTOR

__all__ = ["format_summary", "inspect_path", "register", "run"]

T = TypeVar("T")

EPILOG = """\
examples:
  openh-kin inspect ~/data/open-h/Surgical/jhu/lcsr/arcade/cholecystectomy
  openh-kin inspect ~/data/open-h/Surgical --json > leaves.json
  openh-kin inspect ~/data/open-h/Surgical/jhu/lcsr/arcade/cautery --check-videos
  openh-kin inspect ~/data/open-h/Surgical/hamlyn --quat-order xyzw
  openh-kin inspect my_leaf --arm-map arm_map.json --strict

A leaf is any folder with meta/info.json (LeRobot v2.1 or v3.0). A leaf that cannot be read
(e.g. a broken info.json) is reported as unreadable with its reason and the others are still
inspected. Exit status 1 when PATH holds no leaf, when any leaf is unreadable, when a
synthetic leaf has no cohort manifest (its synth run was stopped), or with --strict when a leaf
needs a repair (--strict stops at that leaf).
"""


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``inspect`` subcommand."""
    p = subparsers.add_parser(
        "inspect",
        help="summarise the Open-H leaves under a folder (episodes, arms, gaps, repairs)",
        description=(
            "Find every LeRobot leaf under PATH and print its format, episodes, frames, fps,\n"
            "duration, cameras and codecs, arm fields and quaternion order, recording gaps,\n"
            "repairs by kind, and rejected and flagged episodes."
        ),
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    p.add_argument("path", type=Path, help="a leaf, or a folder holding leaves")
    out = p.add_argument_group("output")
    out.add_argument("--json", action="store_true", help="print JSON instead of text")
    checks = p.add_argument_group("checks")
    checks.add_argument(
        "--check-videos",
        action="store_true",
        help="compare every video's frame count with its episode's parquet rows",
    )
    checks.add_argument(
        "--strict", action="store_true", help="treat any repair as an error (exit status 1)"
    )
    checks.add_argument(
        "--metadata-only",
        action="store_true",
        help="read metadata only (no episode data: no gaps, data repairs or rejections)",
    )
    checks.add_argument(
        "--gap-factor",
        type=float,
        default=DEFAULT_GAP_FACTOR,
        help="a timestamp step above this many frame periods is a recording gap",
    )
    arms = p.add_argument_group("arm mapping (for leaves whose names do not say)")
    arms.add_argument(
        "--quat-order",
        choices=("xyzw", "wxyz"),
        default=None,
        help=(
            "stored quaternion order where the names locate the quaternion but not its order;"
            " it must agree with the order the feature names give, if they give one (a"
            " conflict is an error: use --arm-map to override the names)"
        ),
    )
    arms.add_argument(
        "--arm-map", type=Path, default=None, help="ArmMap JSON file (see docs/formats.md)"
    )
    p.set_defaults(func=run)


def inspect_path(
    path: str | Path,
    *,
    check_videos: bool = False,
    strict: bool = False,
    read_data: bool = True,
    gap_factor: float = DEFAULT_GAP_FACTOR,
    quat_order: str | None = None,
    arm_map: str | Path | None = None,
    show_progress: bool = True,
) -> list[dict[str, Any]]:
    """:func:`openh_kin.io.inspect.inspect_path` with the CLI's progress bars (tqdm on stderr).

    Same arguments and result; ``show_progress=False`` hides the bars.
    """
    from openh_kin.io import inspect as report

    def bar(items: Iterable[T], *, total: int, desc: str) -> Iterable[T]:
        return progress(items, total=total, desc=desc, enabled=show_progress)

    return report.inspect_path(
        path,
        check_videos=check_videos,
        strict=strict,
        read_data=read_data,
        gap_factor=gap_factor,
        quat_order=quat_order,
        arm_map=arm_map,
        progress=bar,
    )


def format_summary(s: Mapping[str, Any]) -> str:
    """The text block ``openh-kin inspect`` prints for one leaf report.

    See :func:`openh_kin.io.inspect.format_summary`.
    """
    from openh_kin.io.inspect import format_summary as render

    return render(s)


def run(args: argparse.Namespace) -> int:
    """Run ``openh-kin inspect``; 1 when any leaf is unreadable."""
    summaries = inspect_path(
        args.path,
        check_videos=args.check_videos,
        strict=args.strict,
        read_data=not args.metadata_only,
        gap_factor=args.gap_factor,
        quat_order=args.quat_order,
        arm_map=args.arm_map,
    )
    from openh_kin.io.inspect import plural

    bad = [s for s in summaries if "error" in s]
    good = [s for s in summaries if "error" not in s]
    if args.json:
        print(json.dumps({"path": str(args.path), "leaves": summaries}, indent=2, sort_keys=True))
        sys.stdout.flush()
    else:
        blocks = [format_summary(s) for s in summaries]
        print("\n\n".join(blocks))
        if len(summaries) > 1:
            eps = sum(s["episodes"] for s in good)
            frames = sum(s["frames"] for s in good)
            rej = sum(len(s["rejected"]) for s in good)
            tail = f", {len(bad)} unreadable" if bad else ""
            print(
                f"\n{plural(len(summaries), 'leaf', 'leaves')}, {plural(eps, 'episode')}, "
                f"{plural(frames, 'frame')}, {rej} rejected{tail}"
            )
        sys.stdout.flush()
    if bad:
        print(
            f"openh-kin: error: {len(bad)} of {len(summaries)} leaves unreadable: "
            + ", ".join(s["leaf"] for s in bad),
            file=sys.stderr,
        )
        return 1
    partial = [s for s in good if s.get("incomplete")]
    if partial:
        print(
            f"openh-kin: error: {len(partial)} synthetic "
            f"{'leaf is' if len(partial) == 1 else 'leaves are'} incomplete (no cohort "
            "manifest; rerun openh-kin synth --force): " + ", ".join(s["leaf"] for s in partial),
            file=sys.stderr,
        )
        return 1
    return 0
