"""``openh-kin features``: frozen backbone patch features of a cohort -> HDF5 feature store.

A thin layer over :func:`openh_kin.features.extract_features` and
:func:`openh_kin.features.merge_feature_stores`; heavy imports happen inside the commands.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from openh_kin.cli._common import Formatter, add_io, add_merge, add_shard, report_merge, require

__all__ = ["register", "run", "run_merge"]

EPILOG = """\
examples:
  openh-kin features --root synth-data --cohort main --backbone pixels --out features/main.h5
  openh-kin features --root ~/data/open-h --cohort main --backbone dinov3 \\
      --weights facebook/dinov3-vitl16-pretrain-lvd1689m --device cuda --batch-size 64 \\
      --out features/main.h5
  openh-kin features ... --shard 0/4 --out features/main.h5
  torchrun --nproc-per-node 4 -m openh_kin.cli.main features ... --device cuda \\
      --out features/main.h5
  openh-kin features merge features/main.shard-*-of-004.h5 --out features/main.h5

Each episode's video is decoded once; frames go in batches through the frozen backbone and
the patch grid is projected to 128 dimensions by a fixed seeded Gaussian projection
(float16 (T, h, w, 128) per episode). A run is resumable: complete episodes are skipped
(--force starts over). With --shard i/n (or under torchrun, one shard per rank) each shard
writes <out stem>.shard-III-of-NNN.h5; `features merge` joins them after checking that they
cover the cohort exactly once. On CUDA the dinov3 backbone runs in bfloat16. See
docs/features.md.
"""


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--image-size {text!r} must be HxW in pixels, e.g. 224x400"
        ) from None
    return h, w


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``features`` (and ``features merge``) to ``openh-kin``'s subparsers."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "features",
        help="frozen backbone patch features of a cohort -> HDF5 feature store",
        description=(
            "Decode each episode's video once, run the frames through a frozen backbone "
            "(DINOv3 or the weight-free pixels backbone), project the patch grid to 128 "
            "dimensions with a fixed Gaussian projection and write float16 features per frame."
        ),
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    add_io(p, "feature store")
    bb = p.add_argument_group("backbone")
    bb.add_argument("--backbone", choices=("dinov3", "pixels"), default="dinov3")
    bb.add_argument("--weights", help="DINOv3 weights: local folder or hub id")
    bb.add_argument(
        "--image-size",
        type=_size,
        help="HxW pixels fed to the backbone, multiples of the patch size "
        "(default dinov3 224x400, pixels 72x128)",
    )
    bb.add_argument("--patch-size", type=int, default=8, help="patch side of --backbone pixels")
    bb.add_argument("--projection-seed", type=int, default=0, help="seed of the projection")
    bb.add_argument("--batch-size", type=int, default=16, help="frames per backbone call")
    bb.add_argument("--device", default="cpu", help="torch device (cuda: bfloat16 backbone)")
    add_shard(p)
    p.set_defaults(func=run)
    add_merge(p, run_merge)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``openh-kin features``."""
    from openh_kin.features import extract_features
    from openh_kin.io.array_stores import FeatureStore

    require(args, "openh-kin features", ("root", "cohort", "out"))
    path = extract_features(
        args.root,
        args.cohort,
        args.out,
        backbone=args.backbone,
        weights=args.weights,
        image_size=args.image_size,
        patch_size=args.patch_size,
        projection_seed=args.projection_seed,
        batch_size=args.batch_size,
        device=args.device,
        shard=args.shard,
        force=args.force,
        resume=not args.force,
        progress=not args.quiet,
    )
    if not args.quiet:
        with FeatureStore(path) as st:
            h, w = st.grid
            print(
                f"{path}: {len(st)} episodes, {h}x{w}x{st.dim} ({args.backbone})", file=sys.stderr
            )
    return 0


def run_merge(args: argparse.Namespace) -> int:
    """Run ``openh-kin features merge``."""
    from openh_kin.features import merge_feature_stores

    path = merge_feature_stores(args.shards, args.out, force=args.force, progress=not args.quiet)
    report_merge(args, path)
    return 0
