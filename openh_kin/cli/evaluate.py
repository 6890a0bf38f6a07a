"""``openh-kin evaluate``: a thin command over :func:`openh_kin.evaluate.evaluate_fold`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from openh_kin.cli._common import Formatter, add_force

__all__ = ["register", "run"]

DESCRIPTION = """\
Score reconstructions of one fold's test episodes with the paper's metrics (Tables 2 and 5).

Reads the fold's recorded test episodes through the cohort's leaves and each method's
predictions file (HDF5, schema openh_kin.predictions), derives the jaw and motion thresholds
from the fold's training episodes (every training episode of the fold), trains (or loads) the
MS-TCN motion classifier on the recorded training kinematics, and writes tables.md (Tables 2
and 5 layout, per group and worst group), episodes.csv (tidy, per episode and arm),
summary.csv and summary.json into --out; with --plots DIR also PNG plots.

The cohort is the splits file's unless --cohort names one. A loaded --segmenter must record
this cohort, fold, splits checksum and training-episode set (written by --save-segmenter for
the same fold); --allow-foreign-segmenter skips the check. A prediction with a NaN frame (or a
zero quaternion) where the reference is usable is an error unless --allow-missing is given
(docs/metrics.md, "Missing predictions").
"""

EPILOG = """\
examples:
  openh-kin evaluate --pred ours.h5 --pred baseline.h5 --root ~/data/open-h \\
      --splits splits/main.json --fold 1 --out results/main-fold1
  openh-kin evaluate --pred ours.h5 --root synth --cohort main --splits splits.json --fold 2 \\
      --segmenter seg-fold2.pt --plots results/plots --out results/fold2 --force
"""


def register(subparsers: Any) -> None:
    """Add the ``evaluate`` subcommand."""
    p = subparsers.add_parser(
        "evaluate",
        help="score reconstructions with the paper's metrics and motion segmentation",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``openh-kin evaluate`` (shared with tests)."""
    io_ = p.add_argument_group("inputs")
    io_.add_argument(
        "--pred",
        action="append",
        required=True,
        metavar="FILE",
        help="predictions file (HDF5, schema openh_kin.predictions); repeat for more methods",
    )
    io_.add_argument("--root", required=True, type=Path, help="Open-H root (holds Surgical/)")
    io_.add_argument("--splits", required=True, type=Path, help="splits file (openh-split make)")
    io_.add_argument("--fold", required=True, type=int, help="test fold (1..K)")
    io_.add_argument(
        "--cohort",
        help="cohort name or cohort JSON file (default: the cohort the splits file was made for)",
    )
    io_.add_argument("--time-tol", type=float, default=1e-4, help="timestamp tolerance, seconds")
    io_.add_argument(
        "--allow-missing",
        action="store_true",
        help="score predictions with NaN frames on the predicted frames only (the reference "
        "is unchanged); excluded frames are counted per method and column and marked in the "
        "tables. By default a missing frame is an error",
    )
    seg = p.add_argument_group("motion segmentation")
    seg.add_argument("--segmenter", type=Path, help="trained classifier to load (else trained)")
    seg.add_argument(
        "--allow-foreign-segmenter",
        action="store_true",
        help="use a --segmenter whose recorded cohort, fold, splits checksum or training set "
        "differs from this evaluation (or is not recorded); by default that is an error, since "
        "it may have been trained on this fold's test episodes",
    )
    seg.add_argument("--no-segmentation", action="store_true", help="skip MS-TCN and mAP")
    seg.add_argument("--epochs", type=int, default=None, help="MS-TCN epochs (default: 15)")
    seg.add_argument("--seed", type=int, default=0, help="MS-TCN training seed")
    out = p.add_argument_group("outputs")
    out.add_argument("--out", required=True, type=Path, help="output folder")
    out.add_argument("--save-segmenter", type=Path, help="write the trained classifier here")
    out.add_argument("--plots", type=Path, help="also write PNG plots here (needs matplotlib)")
    out.add_argument("--baseline", help="method on the x axis of paired plots (default: 2nd)")
    add_force(p)


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Run ``openh-kin evaluate``; returns the exit status."""
    from openh_kin.errors import ArgumentError
    from openh_kin.evaluate import OUTPUT_FILES, evaluate_fold
    from openh_kin.files import check_output

    # refuse existing outputs before the (long) evaluation, not after it
    for name in OUTPUT_FILES:
        check_output(args.out / name, args.force)
    if args.save_segmenter is not None:
        check_output(args.save_segmenter, args.force)
    if args.epochs is not None and args.epochs < 1:
        raise ArgumentError(f"--epochs {args.epochs} must be at least 1")
    config = None
    if not args.no_segmentation and args.segmenter is None:
        from openh_kin.models.mstcn import MSTCNConfig

        config = MSTCNConfig(seed=args.seed)
        if args.epochs is not None:
            config = MSTCNConfig(seed=args.seed, epochs=args.epochs)
    result = evaluate_fold(
        args.root,
        args.pred,
        splits=args.splits,
        fold=args.fold,
        cohort=args.cohort,
        segmenter=args.segmenter,
        segmentation=not args.no_segmentation,
        config=config,
        allow_foreign_segmenter=args.allow_foreign_segmenter,
        allow_missing=args.allow_missing,
        time_tol_s=args.time_tol,
        log=_stderr,
    )
    result.write(args.out, force=args.force)
    if args.save_segmenter is not None and result.segmenter is not None:
        if result.trained_segmenter:
            result.segmenter.save(args.save_segmenter, force=args.force)
        else:
            _stderr(f"note: --save-segmenter ignored: the classifier came from {args.segmenter}")
    if args.plots is not None:
        result.write_plots(args.plots, baseline=args.baseline, force=args.force)
    print(result.markdown())
    return 0
