"""``openh-kin landmarks``: masks -> arms -> landmarks and descriptors -> HDF5 landmark store.

A thin layer over :func:`openh_kin.perception.run_landmarks` and
:func:`openh_kin.perception.merge_stores`; heavy imports happen inside the commands.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from openh_kin.cli._common import Formatter, add_io, add_merge, add_shard, report_merge, require

__all__ = ["register", "run", "run_merge"]

EPILOG = """\
examples:
  openh-kin landmarks --root synth-data --cohort main --segmenter gt --out landmarks/main.h5
  openh-kin landmarks --root synth-data --cohort main --segmenter classical --depth none \\
      --out landmarks/main-classical.h5
  openh-kin landmarks --root ~/data/open-h --cohort main --segmenter masks \\
      --masks ~/masks/main.h5 --depth depth-anything --depth-weights ~/models/endosynth \\
      --device cuda --out landmarks/main.h5
  openh-kin landmarks --root ~/data/open-h --cohort main --segmenter sam3 \\
      --sam3-weights ~/models/sam3.1-surgical --device cuda --shard 0/4 --out landmarks/main.h5
  torchrun --nproc-per-node 4 -m openh_kin.cli.main landmarks ... --out landmarks/main.h5
  openh-kin landmarks merge landmarks/main.shard-*-of-004.h5 --root ~/data/open-h \\
      --cohort main --out landmarks/main.h5

A run is resumable: episodes already complete in the store are skipped (--force starts over).
With --keep-going an episode whose video or mask file is unreadable is skipped (one line each;
the exit status is then 1) and a later run retries it.
With --shard i/n (or under torchrun, one shard per rank) each shard writes
<out stem>.shard-III-of-NNN.h5; `landmarks merge` joins them after checking that they cover
the cohort exactly once. See docs/perception.md.
"""


def _sides(text: str) -> dict[str, str]:
    side = text.strip().lower()
    opposite = {"left": "right", "right": "left", "top": "bottom", "bottom": "top"}
    if side not in opposite:
        raise argparse.ArgumentTypeError(
            f"--psm1-side {text!r} must be one of left, right, top, bottom"
        )
    return {"psm1": side, "psm2": opposite[side]}


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``landmarks`` (and ``landmarks merge``) to ``openh-kin``'s subparsers."""
    from openh_kin.perception.depth import DEPTH_SOURCES
    from openh_kin.perception.segmenters import SEGMENTERS

    p: argparse.ArgumentParser = subparsers.add_parser(
        "landmarks",
        help="instrument landmarks and descriptors of a cohort -> HDF5 landmark store",
        description=(
            "Segment each episode's video, assign instruments to PSM1/PSM2 by image entry "
            "point, track them, and write six landmarks per arm with the 46-value mask and "
            "41-value depth descriptors to an HDF5 landmark store."
        ),
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    add_io(p, "landmark store")
    seg = p.add_argument_group("segmentation and depth")
    seg.add_argument("--segmenter", choices=SEGMENTERS, default="classical")
    seg.add_argument("--masks", help="label maps for --segmenter masks (folder or .h5)")
    seg.add_argument("--sam3-weights", help="SAM 3 weights for --segmenter sam3 (folder or id)")
    seg.add_argument("--prompt", default="surgical instrument", help="SAM 3 text prompt")
    seg.add_argument("--depth", choices=DEPTH_SOURCES, default="gt")
    seg.add_argument("--depth-weights", help="Depth Anything weights (folder or hub id)")
    seg.add_argument("--device", default="cpu", help="torch device of the model-based sources")
    trk = p.add_argument_group("assignment")
    trk.add_argument(
        "--psm1-side",
        type=_sides,
        help="side PSM1 enters the image from (default: the cohort's convention)",
    )
    trk.add_argument(
        "--check-sides",
        action="store_true",
        help="check each episode's assignment against its recorded kinematics",
    )
    p.add_argument(
        "--keep-going",
        action="store_true",
        help="skip an episode whose video or mask file is unreadable (one line each, listed "
        "in the store's 'failures' attribute) and go on; without it the first such error "
        "stops the run",
    )
    add_shard(p)
    p.set_defaults(func=run)
    m = add_merge(p, run_merge)
    m.add_argument("--root", help="Open-H root: also check against the cohort on disk")
    m.add_argument("--cohort", help="cohort name (with --root)")
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``openh-kin landmarks``."""
    from openh_kin.perception import run_landmarks

    require(args, "openh-kin landmarks", ("root", "cohort", "out"))
    options: dict[str, Any] = {}
    if args.segmenter == "sam3":
        options["prompt"] = args.prompt
    path = run_landmarks(
        args.root,
        args.cohort,
        args.out,
        segmenter=args.segmenter,
        depth=args.depth,
        masks=args.masks,
        shard=args.shard,
        force=args.force,
        resume=not args.force,
        progress=not args.quiet,
        sides=args.psm1_side,
        sam3_weights=args.sam3_weights,
        depth_weights=args.depth_weights,
        device=args.device,
        segmenter_options=options,
        check_sides=args.check_sides,
        keep_going=args.keep_going,
    )
    from openh_kin.io.stores import LandmarkStore

    with LandmarkStore(path) as st:
        failures = st.failures
        if not args.quiet:
            print(f"{path}: {len(st)} episodes ({st.segmenter})", file=sys.stderr)
            if failures:
                print(
                    f"{len(failures)} episodes skipped (unreadable inputs; see the lines above "
                    "or the store's 'failures' attribute)",
                    file=sys.stderr,
                )
            if args.check_sides:
                verdicts = [st.episode_attrs(k).get("side_check") for k in st]
                bad = [k for k, v in zip(st.keys(), verdicts, strict=True) if _disagrees(v)]
                print(
                    f"side check: {len(bad)} of {len(st)} episodes disagree with the kinematics"
                    + (f" (first: {bad[0]})" if bad else ""),
                    file=sys.stderr,
                )
    return 1 if failures else 0


def _disagrees(verdict: Any) -> bool:
    import json

    if isinstance(verdict, str):
        verdict = json.loads(verdict)
    return isinstance(verdict, dict) and verdict.get("agree") is False


def run_merge(args: argparse.Namespace) -> int:
    """Run ``openh-kin landmarks merge``."""
    from openh_kin.perception import merge_stores

    path = merge_stores(
        args.shards,
        args.out,
        root=args.root,
        cohort=args.cohort,
        force=args.force,
        progress=not args.quiet,
    )
    report_merge(args, path)
    return 0
