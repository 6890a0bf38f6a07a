"""``openh-kin inspect PATH``: what every leaf under PATH holds, and what had to be repaired.

For each leaf (a folder with ``meta/info.json``) it prints the format version, episodes, frames,
fps, duration, cameras and codecs, the arm fields found and their quaternion order, recording
gaps, repairs by kind, rejected and flagged episodes; ``--json`` prints the same as JSON
(:meth:`openh_kin.io.lerobot.LeafReader.summary` per leaf). A leaf that raises an
:class:`openh_kin.errors.OpenHError` while being read is reported as ``{"leaf", "path", "error"}``
(text: ``LEAF  unreadable: reason``) and the others are still read; the exit status is then 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from openh_kin.cli._common import Formatter, progress
from openh_kin.episode import DEFAULT_GAP_FACTOR

__all__ = ["format_summary", "inspect_path", "register", "run"]

EPILOG = """\
examples:
  openh-kin inspect ~/data/open-h/Surgical/jhu/lcsr/arcade/cholecystectomy
  openh-kin inspect ~/data/open-h/Surgical --json > leaves.json
  openh-kin inspect ~/data/open-h/Surgical/jhu/lcsr/arcade/cautery --check-videos
  openh-kin inspect ~/data/open-h/Surgical/hamlyn --quat-order xyzw
  openh-kin inspect my_leaf --arm-map arm_map.json --strict

A leaf is any folder with meta/info.json (LeRobot v2.1 or v3.0). A leaf that cannot be read
(e.g. a broken info.json) is reported as unreadable with its reason and the others are still
inspected. Exit status 1 when PATH holds no leaf, when any leaf is unreadable, or with --strict
when a leaf needs a repair (--strict stops at that leaf).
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
    """Summaries (:meth:`LeafReader.summary`) of every leaf under ``path``, sorted by path.

    A leaf whose reading raises an :class:`~openh_kin.errors.OpenHError` (other than the
    :class:`~openh_kin.errors.RepairError` of ``strict``) gives ``{"leaf": name, "path": str,
    "error": message}`` in its place; the other leaves are still read.

    Raises:
        DatasetNotFoundError: ``path`` does not exist or holds no leaf.
        RepairError: ``strict`` and a leaf needs a repair (the message names the leaf).
    """
    from openh_kin.errors import DatasetNotFoundError, OpenHError, RepairError
    from openh_kin.io.lerobot import LeafReader, find_leaves

    root = Path(path).expanduser()
    leaves = find_leaves(root)
    if not leaves:
        raise DatasetNotFoundError(
            f"{root} holds no LeRobot leaf: a leaf is a folder with meta/info.json (for Open-H, "
            "e.g. Surgical/jhu/lcsr/arcade/cholecystectomy); check the path"
        )
    out: list[dict[str, Any]] = []
    for leaf in progress(leaves, total=len(leaves), desc="leaves", enabled=show_progress):
        try:
            with LeafReader(
                leaf,
                strict=strict,
                gap_factor=gap_factor,
                root=root,
                quat_order=quat_order,
                arm_map=arm_map,
            ) as reader:
                out.append(
                    reader.summary(
                        check_videos=check_videos,
                        read_data=read_data,
                        progress=_bar(reader.leaf, len(reader.episodes), show_progress),
                    )
                )
        except RepairError as exc:
            if strict:
                name = _leaf_label(leaf, root)
                raise RepairError(f"leaf {name}: {exc}") from exc
            out.append(_unreadable(leaf, root, exc))
        except OpenHError as exc:
            out.append(_unreadable(leaf, root, exc))
    return out


def _leaf_label(leaf: Path, root: Path) -> str:
    try:
        rel = leaf.resolve().relative_to(root.resolve())
    except ValueError:
        rel = None
    return rel.as_posix() if rel is not None and rel.parts else leaf.resolve().name


def _unreadable(leaf: Path, root: Path, exc: Exception) -> dict[str, Any]:
    return {"leaf": _leaf_label(leaf, root), "path": str(leaf), "error": str(exc)}


def _bar(desc: str, total: int, enabled: bool) -> Callable[[Iterable[Any]], Iterable[Any]]:
    def wrap(items: Iterable[Any]) -> Iterable[Any]:
        return progress(items, total=total, desc=desc, enabled=enabled)

    return wrap


def _duration(seconds: float) -> str:
    s = round(seconds)
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else f"{m}m{sec:02d}s"


def _index_runs(indices: Iterable[int], limit: int = 8) -> str:
    runs: list[list[int]] = []
    for i in sorted(indices):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    text = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in runs[:limit])
    return text + (", ..." if len(runs) > limit else "")


def format_summary(s: Mapping[str, Any]) -> str:
    """The text block ``openh-kin inspect`` prints for one leaf summary.

    An unreadable leaf (``{"leaf", "path", "error"}``) prints as ``LEAF  unreadable: reason``.
    """
    if "error" in s:
        return f"{s['leaf']}  unreadable: {s['error']}"
    lines = [f"{s['leaf']}  [LeRobot {s['format_version']}, robot {s['robot_type']}]  {s['path']}"]
    fps = s["fps"]
    fps_text = f"{int(fps)}" if float(fps).is_integer() else f"{fps:g}"
    lines.append(
        f"  episodes  {s['episodes']} (declared {s['declared_episodes']}; table "
        f"{s['episode_table']}), {s['frames']} frames, {fps_text} fps, "
        f"{_duration(s['duration_s'])}"
    )
    cams = s["cameras"]
    if cams:
        for i, (key, c) in enumerate(cams.items()):
            head = "  cameras   " if i == 0 else "            "
            lines.append(
                f"{head}{key}: {c['codec'] or '?'} {c['width']}x{c['height']} "
                f"{c['pix_fmt'] or ''}, {c['files_present']}/{s['episodes']} episodes with a file"
            )
    else:
        lines.append("  cameras   none")
    arms = s["arms"]
    if "error" in arms:
        lines.append(f"  arms      NOT FOUND: {arms['error']}")
    else:
        for i, (arm, text) in enumerate(arms["fields"].items()):
            head = (
                f"  arms      ({arms['source']}) " if i == 0 else " " * (13 + len(arms["source"]))
            )
            lines.append(f"{head}{arm}: {text}")
    if s["gaps"] is None:
        lines.append("  gaps      not read (--metadata-only)")
    else:
        g = s["gaps"]
        lines.append(f"  gaps      {g['total']} gaps in {g['episodes_with_gaps']} episodes")
    reps = s["repairs"]  # counts are in each kind's own unit (rows, columns, quaternions)
    if reps:
        per_ep = s.get("repaired_episodes", {})
        parts = [
            f"{k}: {v}" + (f" in {per_ep[k]} episodes" if k in per_ep else " (leaf)")
            for k, v in sorted(reps.items())
        ]
        lines.append("  repairs   " + "; ".join(parts))
    else:
        lines.append("  repairs   none")
    for r in s["leaf_repairs"]:
        lines.append(f"    leaf    {r['kind']}: {r['detail']}")
    for note in s["notes"]:
        lines.append(f"  note      {note}")
    rej = s["rejected"]
    lines.append(f"  rejected  {len(rej)}" + (":" if rej else ""))
    for idx, reason in list(rej.items())[:10]:
        lines.append(f"    episode {idx}: {reason}")
    if len(rej) > 10:
        lines.append(f"    ... and {len(rej) - 10} more (see --json)")
    flagged = s["flagged"]
    by_flag: dict[str, list[int]] = {}
    for idx, flags in flagged.items():
        for f in flags:
            by_flag.setdefault(f, []).append(int(idx))
    lines.append(f"  flagged   {len(flagged)}" + (":" if flagged else ""))
    for f, idxs in sorted(by_flag.items()):
        lines.append(f"    {f}: {len(idxs)} episodes ({_index_runs(idxs)})")
    if "video_mismatches" in s:
        vm = s["video_mismatches"]
        if not cams:
            lines.append("  videos    no camera to check")
        elif not vm:
            checked, missing = s.get("videos_checked", 0), s.get("videos_missing", 0)
            if checked == 0:
                lines.append(f"  videos    no video file to check ({missing} without a file)")
            else:
                lines.append(
                    f"  videos    every video present matches its parquet rows ({checked} "
                    f"checked, {missing} without a file)"
                )
        else:
            n = sum(len(v) for v in vm.values())
            lines.append(f"  videos    {n} frame-count mismatches in {len(vm)} episodes:")
            for idx, cams_bad in list(vm.items())[:10]:
                for cam, d in cams_bad.items():
                    lines.append(
                        f"    episode {idx} {cam}: {d['video_frames']} frames, {d['rows']} rows"
                    )
    return "\n".join(lines)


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
                f"\n{len(summaries)} leaves, {eps} episodes, {frames} frames, {rej} rejected{tail}"
            )
        sys.stdout.flush()
    if bad:
        print(
            f"openh-kin: error: {len(bad)} of {len(summaries)} leaves unreadable: "
            + ", ".join(s["leaf"] for s in bad),
            file=sys.stderr,
        )
        return 1
    return 0
