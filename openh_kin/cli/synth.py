"""``openh-kin synth``: write synthetic Open-H leaves with ground truth.

A thin layer over :func:`openh_kin.synth.make_cohort`; the generator is imported inside
:func:`run` so that ``openh-kin --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from openh_kin.cli._common import Formatter, add_force

__all__ = ["register", "run"]

EPILOG = """\
examples:
  openh-kin synth --cohort main --episodes 40 --out synth-data
  openh-kin synth --cohort cao --episodes 60 --out synth-data --seed 3 --version v3.0
  openh-kin synth --cohort hamlyn --episodes 7 --episode-frames 60 90 --out synth-data
  openh-kin synth --cohort main --scale paper --out bench-data --workers 2
  openh-kin synth --cohort main --episodes 6 --out quirky --quirks float32_epoch,missing_video
  openh-kin synth --cohort main --episodes 9 --resolution 960x540 --offset-range -5 5 \\
      --gap-share 0.5 --out hires --force

Leaves are written where the real ones sit under an Open-H root (for example
<out>/Surgical/jhu/lcsr/arcade/cholecystectomy), each with synth/ground_truth.h5; the
cohort's manifest (true offsets, gaps, camera, seeds) goes to <out>/synth/<cohort>.manifest.json.
The same arguments give byte-identical parquet, HDF5 and manifest files. See docs/synthetic.md.
"""


QUIRK_NAMES = (
    "float32_epoch",
    "singleton_lists",
    "missing_video",
    "stale_splits",
    "missing_episodes_jsonl",
    "missing_video_batch",
)
"""The built-in quirks (``openh_kin.synth.QUIRKS``; kept here so ``--help`` imports nothing)."""


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"resolution {text!r} must look like WIDTHxHEIGHT, e.g. 320x180"
        ) from None
    return w, h


def _quirks(text: str) -> tuple[str, ...]:
    from openh_kin.synth.generate import QUIRKS

    names = tuple(q.strip() for q in text.split(",") if q.strip())
    bad = [q for q in names if q not in QUIRKS]
    if bad:
        raise argparse.ArgumentTypeError(
            f"unknown quirks {', '.join(bad)}; choose from {', '.join(QUIRKS)}"
        )
    return names


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``synth`` subcommand to ``openh-kin``'s subparsers."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "synth",
        help="write synthetic Open-H leaves with ground truth",
        description=(
            "Render two dVRK instruments from known kinematics and write real Open-H leaves "
            "(LeRobot v2.1 or v3.0) with known video-to-kinematics offsets, recording gaps, "
            "optional format quirks, per-leaf HDF5 ground truth and a cohort manifest."
        ),
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    what = p.add_argument_group("what to synthesise")
    what.add_argument(
        "--cohort", required=True, choices=("main", "cao", "hamlyn"), help="cohort to synthesise"
    )
    size = what.add_mutually_exclusive_group(required=True)
    size.add_argument(
        "--episodes",
        type=int,
        metavar="N",
        help="total episodes, spread over the cohort's leaves like the paper's counts",
    )
    size.add_argument(
        "--scale",
        choices=("paper",),
        help="the paper's episode counts (930 main, 783 CAO, 1,019 Hamlyn)",
    )
    what.add_argument("--seed", type=int, default=0, metavar="N", help="cohort seed")
    fmt = p.add_argument_group("format")
    fmt.add_argument(
        "--resolution",
        type=_resolution,
        default="320x180",
        metavar="WxH",
        help="video width and height",
    )
    fmt.add_argument(
        "--fps",
        type=float,
        default=None,
        metavar="HZ",
        help="frame rate of every leaf (default: 30, Hamlyn tissue_lifting 15)",
    )
    fmt.add_argument("--version", choices=("v2.1", "v3.0"), default="v2.1", help="LeRobot format")
    fmt.add_argument(
        "--codec",
        default="libsvtav1",
        help="video encoder: libsvtav1 (AV1, as lerobot writes) or libx264",
    )
    fmt.add_argument(
        "--episode-frames",
        type=int,
        nargs=2,
        metavar=("MIN", "MAX"),
        default=None,
        help="override the episode length range of every leaf (frames)",
    )
    real = p.add_argument_group("Open-H realism")
    real.add_argument(
        "--gap-share",
        type=float,
        default=0.2,
        metavar="SHARE",
        help="share of episodes with recording gaps, 0 to 1 (use 0 for leaves meant for "
        "lerobot, which cannot serve episodes with timestamp gaps)",
    )
    real.add_argument(
        "--gap-frames",
        type=int,
        nargs=2,
        metavar=("MIN", "MAX"),
        default=(2, 15),
        help="frames dropped per gap",
    )
    real.add_argument(
        "--gap-encoding",
        choices=("timestamp", "frame_index"),
        default="timestamp",
        help="how a gap shows: only as a timestamp jump with frame_index 0..T-1 (as Open-H's "
        "dVRK converter writes), or as a jump of frame_index and timestamp",
    )
    real.add_argument(
        "--offset-range",
        type=int,
        nargs=2,
        metavar=("LO", "HI"),
        default=(-10, 10),
        help="video-to-kinematics offset range in frames (inclusive)",
    )
    real.add_argument(
        "--quirks",
        type=_quirks,
        default=(),
        metavar="NAMES",
        help="comma-separated defects to inject: " + ", ".join(QUIRK_NAMES),
    )
    out = p.add_argument_group("output")
    out.add_argument("--out", required=True, metavar="DIR", help="output Open-H root")
    add_force(out)  # type: ignore[arg-type]
    run_g = p.add_argument_group("running")
    run_g.add_argument(
        "--workers", type=int, default=1, metavar="N", help="processes rendering and encoding"
    )
    run_g.add_argument(
        "--quiet", action="store_true", help="no progress (bar or log lines) and no summary"
    )
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``openh-kin synth``; returns the exit status."""
    from openh_kin.synth import make_cohort

    manifest = make_cohort(
        args.out,
        args.cohort,
        episodes=args.episodes,
        scale=args.scale,
        seed=args.seed,
        resolution=args.resolution,
        fps=args.fps,
        version=args.version,
        codec=args.codec,
        gap_share=args.gap_share,
        gap_frames=tuple(args.gap_frames),
        gap_encoding=args.gap_encoding,
        offset_range=tuple(args.offset_range),
        quirks=args.quirks,
        episode_frames=tuple(args.episode_frames) if args.episode_frames else None,
        workers=args.workers,
        force=args.force,
        progress=not args.quiet,
    )
    if not args.quiet:
        tot = manifest.data["totals"]
        print(
            f"wrote {tot['episodes']} episodes ({tot['frames']} frames) in "
            f"{len(manifest.leaves)} leaves under {args.out}; manifest {manifest.path}",
            file=sys.stdout,
        )
    return 0
