"""``openh-kin convert``: LeRobot v2.1 to v3.0 (and back) with the reader's repairs applied.

A thin layer over :func:`openh_kin.convert.convert`; the converter is imported inside
:func:`run` so that ``openh-kin --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from openh_kin.cli._common import Formatter, add_force

__all__ = ["register", "run"]

EPILOG = """\
examples:
  openh-kin convert ~/data/open-h/Surgical/jhu/lcsr/arcade/cautery --to v3.0 --out cautery-v3
  openh-kin convert ~/data/open-h --to v3.0 --out ~/data/open-h-v3 --jobs 4
  openh-kin convert synth-data --to v3.0 --out synth-v3 --cameras observation.images.endoscope.left
  openh-kin convert synth-v3 --to v2.1 --out synth-v2 --force

A leaf is written to --out; a root's leaves to --out/<same relative path>. Video is copied, never
re-encoded. Episodes are renumbered 0..N-1; each output leaf carries
meta/openh_kin_conversion.json listing the source, every repair, the episodes left out and why,
and the episode mapping. timestamp becomes row/fps (the clock lerobot serves video by) and
recording gaps stay visible as frame_index jumps. See docs/data.md.
"""


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``convert`` subcommand to ``openh-kin``'s subparsers."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "convert",
        help="convert leaves between LeRobot v2.1 and v3.0, with repairs applied",
        description=(
            "Read leaves with openh-kin's reader (repairs applied and recorded) and write them "
            "as LeRobot v3.0 (what lerobot >= 0.4 loads) or v2.1, copying video streams."
        ),
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    p.add_argument("source", help="a leaf (folder with meta/info.json) or a root of leaves")
    p.add_argument("--to", required=True, choices=("v3.0", "v2.1"), help="version to write")
    p.add_argument("--out", required=True, help="output leaf, or output root for a root")
    p.add_argument(
        "--cameras",
        nargs="*",
        default=None,
        metavar="KEY",
        help="cameras to keep (default: all); with none given, no video is written",
    )
    p.add_argument("--jobs", type=int, default=1, help="processes preparing episodes")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    add_force(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``openh-kin convert`` with parsed arguments."""
    from tqdm import tqdm

    from openh_kin.convert import convert
    from openh_kin.errors import ArgumentError

    if args.jobs < 1:
        raise ArgumentError(f"--jobs {args.jobs}: must be at least 1")
    bar = tqdm(
        desc="episodes", unit="ep", leave=False, disable=args.json or not sys.stderr.isatty()
    )
    try:
        report = convert(
            args.source,
            args.out,
            to=args.to,
            cameras=args.cameras,
            jobs=args.jobs,
            force=args.force,
            progress=bar.update,
        )
    finally:
        bar.close()
    if args.json:
        out = [
            {
                "source": str(r.source),
                "target": str(r.target),
                "from": r.from_version,
                "to": r.to_version,
                "episodes": r.episodes,
                "frames": r.frames,
                "rejected": {str(k): v for k, v in r.rejected.items()},
                "repair_counts": dict(r.repair_counts),
                "record": str(r.record),
                "seconds": round(r.seconds, 3),
            }
            for r in report.leaves
        ]
        failed = {str(k): v for k, v in report.failed.items()}
        json.dump({"leaves": out, "failed": failed}, sys.stdout, indent=2, sort_keys=True)
        sys.stdout.write("\n")
        return 1 if report.failed else 0
    for r in report.leaves:
        reps = ", ".join(f"{k} {v}" for k, v in r.repair_counts.items()) or "none"
        print(
            f"{r.target}: {r.from_version} -> {r.to_version}, {r.episodes} episodes, "
            f"{r.frames:,} frames, {len(r.rejected)} left out; repairs: {reps}"
        )
        for k, reason in r.rejected.items():
            print(f"  left out episode {k}: {reason}")
    for leaf, reason in report.failed.items():
        print(f"openh-kin: error: {leaf} not converted: {reason}", file=sys.stderr)
    return 1 if report.failed else 0
