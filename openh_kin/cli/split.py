"""``openh-split``: make, show and check the grouped cross-validation splits of a cohort.

A thin layer over :mod:`openh_kin.splits` and :mod:`openh_kin.cohorts`: each command parses
its options, calls one library function and prints what it returns. Heavy imports happen
inside the commands so that ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
import warnings
from collections.abc import Iterable, Sequence
from typing import Any

from openh_kin import __version__
from openh_kin.cli._common import Formatter, add_force, progress, run_main

__all__ = ["build_parser", "main"]

EPILOG = """\
examples:
  openh-split make --root ~/data/open-h --cohort main --folds 3 --seed 0 --out splits/main.json
  openh-split make --root ~/data/open-h --cohort main --manifest retained.json --out main.json
  openh-split make --root synth-out --cohort cao --out splits/cao.json --force
  openh-split make --root ~/data/open-h --cohort my_cohort.json --out splits/mine.json
  openh-split show splits/main.json
  openh-split show splits/main.json --json > main-summary.json
  openh-split check splits/main.json --root ~/data/open-h
  openh-split cohorts
"""

MAKE_EPILOG = """\
examples:
  openh-split make --root ~/data/open-h --cohort main --folds 3 --seed 0 --out splits/main.json
  openh-split make --root ~/data/open-h --cohort main --manifest keep.txt --out splits/keep.json
  openh-split make --root ~/data/open-h --cohort my_cohort.json --out splits/mine.json
  openh-split make --root synth-out --cohort cao --out splits/cao.json --allow-empty-val
"""

SHOW_EPILOG = """\
examples:
  openh-split show splits/main.json
  openh-split show splits/main.json --json > main-summary.json
"""

CHECK_EPILOG = """\
examples:
  openh-split check splits/main.json --root ~/data/open-h
  openh-split check splits/cao.json --root synth-out
"""

COHORTS_EPILOG = """\
examples:
  openh-split cohorts
  openh-split cohorts --json > cohorts.json
"""


def _para(text: str) -> str:
    """A description wrapped for the terminal (the formatter keeps descriptions as written)."""
    return textwrap.fill(text, width=88)


ROOT_HELP = (
    "Open-H root: the folder that holds Surgical/ (leaf paths such as "
    "Surgical/jhu/lcsr/arcade/cholecystectomy are relative to it)"
)


def build_parser() -> argparse.ArgumentParser:
    """The ``openh-split`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="openh-split",
        description=_para(
            "Grouped, stratified K-fold splits of an Open-H cohort, as the paper makes them: "
            "one fold tests, every fifth training group validates, train + val refits."
        ),
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    parser.add_argument("--version", action="version", version=f"openh-split {__version__}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND")

    make = sub.add_parser(
        "make",
        help="make the splits file of a cohort",
        description=_para(
            "Read every episode of a cohort's leaves with the reader, keep the episodes it "
            "accepts (with the cohort's camera video), and write the splits file: per episode "
            "its group, stratum, frame count (the rows read), test fold and validation folds, "
            "with a checksum."
        ),
        epilog=MAKE_EPILOG,
        formatter_class=Formatter,
    )
    src = make.add_argument_group("input")
    src.add_argument("--root", required=True, help=ROOT_HELP)
    src.add_argument(
        "--cohort",
        required=True,
        help="cohort name (see 'openh-split cohorts') or a cohort JSON file",
    )
    src.add_argument(
        "--manifest",
        default=None,
        help="episode-key list or retained-interval manifest narrowing the episodes "
        "(overrides the cohort's)",
    )
    pol = make.add_argument_group("policy")
    pol.add_argument(
        "--folds",
        type=int,
        default=None,
        help="number of folds of a k-fold cohort (default: the cohort's n_folds, 3 for the "
        "built-in k-fold cohorts)",
    )
    pol.add_argument("--seed", type=int, default=0, help="seed of the group order")
    pol.add_argument(
        "--val-every",
        type=int,
        default=None,
        help="every N-th training group validates (default: the cohort's val_every, 5 for "
        "the built-in k-fold cohorts)",
    )
    pol.add_argument(
        "--allow-empty-val",
        action="store_true",
        help="make the splits even when a fold has no validation group (too few groups); "
        "without it that is an error giving the counts",
    )
    out = make.add_argument_group("output")
    out.add_argument("--out", required=True, help="splits file to write (JSON)")
    add_force(out)  # type: ignore[arg-type]
    make.set_defaults(func=_make)

    show = sub.add_parser(
        "show",
        help="table of episodes, frames and strata per fold and split",
        description=_para(
            "Verify a splits file's checksum and assignment, then print its policy and, for "
            "each fold and split (train, val, test, trainval), the episodes, groups, frames "
            "and episodes per stratum. Reads only the file."
        ),
        epilog=SHOW_EPILOG,
        formatter_class=Formatter,
    )
    show.add_argument("file", help="splits file (made by openh-split make)")
    show.add_argument("--json", action="store_true", help="print the table as JSON")
    show.set_defaults(func=_show)

    check = sub.add_parser(
        "check",
        help="verify checksum, coverage, leakage and that the leaves are unchanged",
        description=_para(
            "Verify a splits file against the leaves it was made from: the checksum, the "
            "assignment (every episode in one test fold, no group in two partitions), and that "
            "each leaf still holds the same usable episodes with the same frame counts. Every "
            "episode is read again, so one that became unreadable is found. Also says whether "
            "this openh-kin regenerates the same assignment."
        ),
        epilog=CHECK_EPILOG,
        formatter_class=Formatter,
    )
    check.add_argument("file", help="splits file (made by openh-split make)")
    check.add_argument("--root", required=True, help=ROOT_HELP + "; the one the splits used")
    check.set_defaults(func=_check)

    cohorts = sub.add_parser(
        "cohorts",
        help="list the known cohorts and their policies",
        description=_para(
            "List the built-in cohorts (and any registered in this process): policy, grouping, "
            "balance, the paper's episode count and each leaf with its stratum. --json prints "
            "the full definitions, in the format of a cohort file."
        ),
        epilog=COHORTS_EPILOG,
        formatter_class=Formatter,
    )
    cohorts.add_argument("--json", action="store_true", help="print the definitions as JSON")
    cohorts.set_defaults(func=_cohorts)
    return parser


def _bar(items: Sequence[Any], leaf: str) -> Iterable[Any]:
    """A progress bar over one leaf's episodes (shown on a terminal only)."""
    return progress(items, total=len(items), desc=leaf.rsplit("/", 1)[-1])


def _print_warnings(caught: Sequence[warnings.WarningMessage]) -> None:
    for w in caught:
        print(f"openh-split: warning: {w.message}", file=sys.stderr)


def _make(args: argparse.Namespace) -> int:
    from openh_kin.files import check_output
    from openh_kin.splits import make_splits

    check_output(args.out, args.force)  # fail before reading terabytes
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        splits = make_splits(
            args.root,
            args.cohort,
            n_folds=args.folds,
            seed=args.seed,
            val_every=args.val_every,
            manifest=args.manifest,
            allow_empty_val=args.allow_empty_val,
            progress=_bar,
        )
    _print_warnings(caught)
    path = splits.save(args.out, force=args.force)
    o = splits.overview()
    print(
        f"wrote {path}: cohort {splits.cohort}, {splits.policy}, {splits.n_folds} fold(s), "
        f"seed {splits.seed}, {o['episodes']} episodes, {o['frames']:,} frames"
    )
    return 0


def _table(o: dict[str, Any], strata: Sequence[str]) -> list[str]:
    """The per-fold table of ``Splits.overview()``, columns aligned."""
    head = ["fold", "split", "episodes", "groups", "frames", *strata]
    body = [
        [
            str(r["fold"]),
            r["split"],
            f"{r['episodes']:,}",
            f"{r['groups']:,}",
            f"{r['frames']:,}",
            *(f"{r['strata'][s]:,}" for s in strata),
        ]
        for r in o["rows"]
    ]
    widths = [max(len(row[i]) for row in [head, *body]) for i in range(len(head))]
    lines = []
    for row in [head, *body]:
        cells = [
            c.ljust(w) if i == 1 else c.rjust(w)
            for i, (c, w) in enumerate(zip(row, widths, strict=True))
        ]
        lines.append("  ".join(cells).rstrip())
    return lines


def _show(args: argparse.Namespace) -> int:
    from openh_kin.splits import load_splits

    splits = load_splits(args.file)
    o = splits.overview()
    if args.json:
        json.dump(o, sys.stdout, indent=2, sort_keys=True)
        sys.stdout.write("\n")
        return 0
    print(f"{args.file}: cohort {o['cohort']} ({o['policy']})")
    policy = f"grouping {o['grouping']}, balance {o['balance']}, seed {o['seed']}"
    if o["policy"] == "kfold":
        policy += f", {o['n_folds']} folds, every {o['val_every']}th training group validates"
    print(policy)
    if o["fit_on"] is not None:
        f = o["fit_on"]
        fit = f"cohort {f['cohort']}, fold {f['fold']}, {f['split']}"
        print(f"evaluated with networks fitted on {fit}")
    totals = f"{o['episodes']:,} episodes in {o['groups']:,} groups, {o['frames']:,} frames"
    print(f"{totals}; {o['checksum']}")
    print()
    for line in _table(o, splits.strata):
        print(line)
    return 0


def _check(args: argparse.Namespace) -> int:
    from openh_kin.splits import check_splits

    report = check_splits(args.file, args.root, progress=_bar)
    for line in report.lines:
        print(line)
    print(f"{args.file}: ok")
    return 0


def _cohorts(args: argparse.Namespace) -> int:
    from openh_kin.cohorts import get_cohort, known_cohorts

    cohorts = [get_cohort(n) for n in known_cohorts()]
    if args.json:
        json.dump([c.to_dict() for c in cohorts], sys.stdout, indent=2, sort_keys=True)
        sys.stdout.write("\n")
        return 0
    for c in cohorts:
        for line in c.describe():
            print(line)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``openh-split``; returns the exit status."""
    return run_main(build_parser, argv, "openh-split")


if __name__ == "__main__":
    raise SystemExit(main())
