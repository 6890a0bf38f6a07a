"""``openh-split``: make, show and check the grouped cross-validation splits of a cohort.

A thin layer over :mod:`openh_kin.splits` and :mod:`openh_kin.cohorts`; heavy imports happen
inside the commands so that ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from openh_kin import __version__
from openh_kin.cli._common import Formatter, add_force, run_main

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


def build_parser() -> argparse.ArgumentParser:
    """The ``openh-split`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="openh-split",
        description=(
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
        description="Scan a cohort's leaves (metadata only) and write its splits file.",
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    src = make.add_argument_group("input")
    src.add_argument("--root", required=True, help="Open-H root: the folder holding Surgical/")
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
        "--folds", type=int, default=None, help="number of folds; the cohort's when omitted (3)"
    )
    pol.add_argument("--seed", type=int, default=0, help="seed of the group order")
    pol.add_argument(
        "--val-every",
        type=int,
        default=None,
        help="every N-th training group validates; the cohort's when omitted (5)",
    )
    out = make.add_argument_group("output")
    out.add_argument("--out", required=True, help="splits file to write (JSON)")
    add_force(out)  # type: ignore[arg-type]
    make.set_defaults(func=_make)

    show = sub.add_parser(
        "show",
        help="table of episodes, frames and strata per fold and split",
        formatter_class=Formatter,
    )
    show.add_argument("file", help="splits file")
    show.add_argument("--json", action="store_true", help="print the table as JSON")
    show.set_defaults(func=_show)

    check = sub.add_parser(
        "check",
        help="verify checksum, coverage, leakage and that the leaves are unchanged",
        formatter_class=Formatter,
    )
    check.add_argument("file", help="splits file")
    check.add_argument("--root", required=True, help="Open-H root the splits were made from")
    check.set_defaults(func=_check)

    cohorts = sub.add_parser(
        "cohorts", help="list the known cohorts and their policies", formatter_class=Formatter
    )
    cohorts.add_argument("--json", action="store_true", help="print the definitions as JSON")
    cohorts.set_defaults(func=_cohorts)
    return parser


def _make(args: argparse.Namespace) -> int:
    from openh_kin.files import check_output
    from openh_kin.splits import make_splits

    check_output(args.out, args.force)  # fail before scanning terabytes
    splits = make_splits(
        args.root,
        args.cohort,
        n_folds=args.folds,
        seed=args.seed,
        val_every=args.val_every,
        manifest=args.manifest,
    )
    path = splits.save(args.out, force=args.force)
    frames = sum(a.n_frames for a in splits.episodes.values())
    print(
        f"wrote {path}: cohort {splits.cohort}, {splits.policy}, {splits.n_folds} fold(s), "
        f"seed {splits.seed}, {len(splits)} episodes, {frames:,} frames"
    )
    return 0


def _table(splits: Any) -> list[str]:
    strata = list(splits.strata)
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
        for r in splits.summary()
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
    recs = list(splits.episodes.values())
    frames = sum(a.n_frames for a in recs)
    groups = len({a.group for a in recs})
    d = splits.cohort_definition
    if args.json:
        out = {
            "file": str(args.file),
            "cohort": splits.cohort,
            "policy": splits.policy,
            "n_folds": splits.n_folds,
            "seed": splits.seed,
            "val_every": splits.val_every,
            "grouping": d.get("grouping"),
            "balance": d.get("balance"),
            "fit_on": splits.fit_on.to_dict() if splits.fit_on else None,
            "episodes": len(recs),
            "groups": groups,
            "frames": frames,
            "checksum": splits.checksum,
            "rows": splits.summary(),
        }
        json.dump(out, sys.stdout, indent=2, sort_keys=True)
        sys.stdout.write("\n")
        return 0
    print(f"{args.file}: cohort {splits.cohort} ({splits.policy})")
    policy = f"grouping {d.get('grouping')}, balance {d.get('balance')}, seed {splits.seed}"
    if splits.policy == "kfold":
        policy += f", {splits.n_folds} folds, every {splits.val_every}th training group validates"
    print(policy)
    if splits.fit_on is not None:
        f = splits.fit_on
        print(f"evaluated with networks fitted on cohort {f.cohort}, fold {f.fold}, {f.split}")
    print(f"{len(recs):,} episodes in {groups:,} groups, {frames:,} frames; {splits.checksum}")
    print()
    for line in _table(splits):
        print(line)
    return 0


def _check(args: argparse.Namespace) -> int:
    from openh_kin.splits import check_splits

    report = check_splits(args.file, args.root)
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
        paper = c.paper.get("episodes")
        extra = f", paper: {paper:,} episodes" if isinstance(paper, int) else ""
        print(f"{c.name}: {c.policy}, grouping {c.grouping}, balance {c.balance}{extra}")
        for spec in c.leaves:
            print(f"    {spec.path}  [{spec.stratum}]")
        if not c.leaves:
            print("    (no leaves: give the episodes with --manifest)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``openh-split``; returns the exit status."""
    return run_main(build_parser, argv, "openh-split")


if __name__ == "__main__":
    raise SystemExit(main())
