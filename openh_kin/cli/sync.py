"""``openh-sync``: estimate video-to-state offsets, show them, and review tracking.

A thin layer over :mod:`openh_kin.sync`; heavy imports happen inside the commands so that
``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from openh_kin import __version__
from openh_kin.cli._common import Formatter, add_force, run_main

__all__ = ["build_parser", "main"]

EPILOG = """\
examples:
  openh-sync estimate --root ~/data/open-h --cohort main --landmarks landmarks/main.h5 \\
      --out offsets/main.json --jobs 2
  openh-sync estimate --root synth --cohort hamlyn --landmarks lm.h5 --out off.json --all
  openh-sync show offsets/main.json
  openh-sync show offsets/main.json --plot plots/ --episode KEY --root ~/data/open-h \\
      --landmarks landmarks/main.h5
  openh-sync review --root ~/data/open-h --cohort main --landmarks landmarks/main.h5 \\
      --offsets offsets/main.json --out offsets/main.retained.json
"""


def _common_inputs(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("input")
    g.add_argument("--root", required=True, help="Open-H root: the folder holding Surgical/")
    g.add_argument("--cohort", required=True, help="cohort name or cohort JSON file")
    g.add_argument("--landmarks", required=True, help="landmark store (openh_kin.stores.landmarks)")


def build_parser() -> argparse.ArgumentParser:
    """The ``openh-sync`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="openh-sync",
        description=(
            "Video-to-state synchronisation: one offset per clip from detected landmarks and "
            "recorded kinematics (blocked-CV ridge regression), and the tracking review that "
            "retains intervals with coverage, motion and agreement."
        ),
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    parser.add_argument("--version", action="version", version=f"openh-sync {__version__}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND")

    est = sub.add_parser(
        "estimate",
        help="estimate the offset of every episode of a cohort",
        description="Estimate one offset per episode and write the offsets file.",
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    _common_inputs(est)
    est.add_argument("--out", required=True, help="offsets file to write (JSON)")
    est.add_argument("--jobs", type=int, default=1, help="worker processes")
    est.add_argument(
        "--all",
        action="store_true",
        dest="all_cohorts",
        help="estimate also for cohorts that keep the released pairing (CAO, Hamlyn)",
    )
    tune = est.add_argument_group("estimation")
    tune.add_argument("--max-offset-s", type=float, default=1.0, help="search range, seconds")
    tune.add_argument("--min-frames", type=int, default=40, help="fewest scored frames")
    tune.add_argument(
        "--features",
        choices=("axis", "pose", "pose_quadratic"),
        default="axis",
        help="kinematic features per arm",
    )
    tune.add_argument(
        "--grippers",
        choices=("auto", "sides", "midpoint"),
        default="auto",
        help="gripper targets: both as detected ('sides'), or their midpoint and distance, "
        "which a left/right swap leaves unchanged ('midpoint'); 'auto': sides for "
        "ground-truth landmark stores, midpoint for a segmenter's",
    )
    tune.add_argument(
        "--cross-arm", action="store_true", help="regress each landmark on both arms' features"
    )
    tune.add_argument(
        "--pool",
        choices=("auto", "leaf", "cohort", "none"),
        default="auto",
        help="second pass: estimate each clip again with the state-to-image map learned from "
        "the other clips of its leaf ('auto': else of the whole cohort), where that group "
        "holds one setup; a clip the map does not fit keeps its own estimate; 'none': the "
        "first pass alone (docs/sync.md)",
    )
    tune.add_argument(
        "--pool-min-clips",
        type=int,
        default=8,
        help="fewest estimated clips a group needs for the pooled pass",
    )
    add_force(est)
    est.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    est.set_defaults(func=_cmd_estimate)

    show = sub.add_parser(
        "show",
        help="summarise an offsets file; optionally plot curves and traces",
        description="Counts by status and reason, the offset histogram; PNG plots with --plot.",
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    show.add_argument("file", help="offsets file")
    show.add_argument("--plot", metavar="DIR", help="write PNGs to DIR")
    show.add_argument(
        "--episode",
        action="append",
        default=[],
        metavar="KEY",
        help="episode to plot (repeatable; default: the first 4 estimated)",
    )
    show.add_argument("--root", help="Open-H root (for landmark vs predicted traces)")
    show.add_argument("--landmarks", help="landmark store (for landmark vs predicted traces)")
    show.add_argument("--force", action="store_true", help="overwrite existing PNGs")
    show.set_defaults(func=_cmd_show)

    rev = sub.add_parser(
        "review",
        help="review tracking at the chosen offsets; write the retained-interval manifest",
        description="Mark retained intervals (coverage, motion, agreement) per episode.",
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    _common_inputs(rev)
    rev.add_argument("--offsets", required=True, help="offsets file (openh-sync estimate)")
    rev.add_argument("--out", required=True, help="retained-interval manifest to write (JSON)")
    rev.add_argument("--jobs", type=int, default=1, help="worker processes")
    th = rev.add_argument_group("thresholds")
    from openh_kin.sync.review import ReviewParams

    d = ReviewParams()
    th.add_argument("--window-s", type=float, default=d.window_s, help="coverage window, s")
    th.add_argument(
        "--min-coverage", type=float, default=d.min_coverage, help="least landmark share"
    )
    th.add_argument(
        "--motion-window-s", type=float, default=d.motion_window_s, help="motion-test window, s"
    )
    th.add_argument(
        "--min-motion-significance",
        type=float,
        default=d.min_motion_significance,
        help="least matched-filter motion statistic (noise units)",
    )
    th.add_argument(
        "--predicted-motion-s",
        type=float,
        default=d.predicted_motion_s,
        help="span of the predicted-motion check, s",
    )
    th.add_argument(
        "--min-predicted-motion",
        type=float,
        default=d.min_predicted_motion,
        help="least predicted landmark displacement (noise units)",
    )
    th.add_argument(
        "--noise-floor", type=float, default=d.noise_floor, help="least detection noise assumed"
    )
    th.add_argument(
        "--min-tip-motion-m",
        type=float,
        default=d.min_tip_motion_m,
        help="an arm whose tool tip, rotation and jaw move less than these over the "
        "predicted-motion span holds its state (idle); 0 turns the test off (m)",
    )
    th.add_argument(
        "--min-rotation-rad", type=float, default=d.min_rotation_rad, help="see above (rad)"
    )
    th.add_argument(
        "--min-jaw-motion-rad", type=float, default=d.min_jaw_motion_rad, help="see above (rad)"
    )
    th.add_argument(
        "--max-residual", type=float, default=d.max_residual, help="largest held-out error"
    )
    th.add_argument(
        "--min-interval-s", type=float, default=d.min_interval_s, help="shortest interval, s"
    )
    add_force(rev)
    rev.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    rev.set_defaults(func=_cmd_review)
    return parser


def _cmd_estimate(args: argparse.Namespace) -> int:
    from openh_kin.sync import estimate_cohort, load_offsets

    out = estimate_cohort(
        args.root,
        args.cohort,
        args.landmarks,
        args.out,
        jobs=args.jobs,
        all_cohorts=args.all_cohorts,
        force=args.force,
        progress=not args.quiet and sys.stderr.isatty(),
        max_offset_s=args.max_offset_s,
        min_frames=args.min_frames,
        features=args.features,
        cross_arm=args.cross_arm,
        pool=args.pool,
        pool_min_clips=args.pool_min_clips,
        **({} if args.grippers == "auto" else {"grippers": args.grippers}),
    )
    if not args.quiet:
        recs = load_offsets(out)
        counts = Counter(r.status for r in recs.values())
        parts = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
        print(f"wrote {out}: {len(recs)} episodes ({parts})")
    return 0


def _summary_lines(recs: dict[str, Any]) -> list[str]:
    status = Counter(r.status for r in recs.values())
    reasons = Counter((r.status, r.reason) for r in recs.values())
    lines = [f"{len(recs)} episodes"]
    lines += [f"  {s:10s} {n}" for s, n in sorted(status.items())]
    lines.append("by reason:")
    lines += [f"  {s:10s} {r:28s} {n}" for (s, r), n in sorted(reasons.items())]
    hist = Counter(r.offset_frames for r in recs.values() if r.status == "estimated")
    if hist:
        top = max(hist.values())
        lines.append("offset histogram (estimated, frames):")
        for k in range(min(hist), max(hist) + 1):
            n = hist.get(k, 0)
            bar = "#" * max(1 if n else 0, round(40 * n / top))
            lines.append(f"  {k:+4d} {n:5d} {bar}")
    return lines


def _cmd_show(args: argparse.Namespace) -> int:
    from openh_kin.sync import load_offsets

    recs = load_offsets(args.file)
    print(f"{args.file}:")
    for line in _summary_lines(recs):
        print(line)
    if args.plot:
        from openh_kin.sync.plot import plot_episodes

        keys = (
            list(args.episode)
            or [k for k, r in sorted(recs.items()) if r.status == "estimated"][:4]
        )
        written = plot_episodes(
            recs, keys, Path(args.plot), root=args.root, landmarks=args.landmarks, force=args.force
        )
        for path in written:
            print(f"wrote {path}")
    return 0


def _cmd_review(args: argparse.Namespace) -> int:
    from openh_kin.sync import read_retained, review_cohort

    out = review_cohort(
        args.root,
        args.cohort,
        args.landmarks,
        args.offsets,
        args.out,
        force=args.force,
        progress=not args.quiet and sys.stderr.isatty(),
        jobs=args.jobs,
        window_s=args.window_s,
        min_coverage=args.min_coverage,
        motion_window_s=args.motion_window_s,
        min_motion_significance=args.min_motion_significance,
        predicted_motion_s=args.predicted_motion_s,
        min_predicted_motion=args.min_predicted_motion,
        noise_floor=args.noise_floor,
        min_tip_motion_m=args.min_tip_motion_m,
        min_rotation_rad=args.min_rotation_rad,
        min_jaw_motion_rad=args.min_jaw_motion_rad,
        max_residual=args.max_residual,
        min_interval_s=args.min_interval_s,
    )
    if not args.quiet:
        s = read_retained(out).header["summary"]
        print(
            f"wrote {out}: {s['episodes_retained']} of {s['episodes']} episodes keep frames, "
            f"{s['frames_retained']} of {s['frames']} frames retained"
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``openh-sync``; returns the exit status."""
    return run_main(build_parser, argv, "openh-sync")


if __name__ == "__main__":
    raise SystemExit(main())
