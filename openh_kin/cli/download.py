"""``openh-kin download``: fetch a cohort's Open-H leaves from the Hugging Face Hub.

A thin layer over :func:`openh_kin.hub.download`; huggingface_hub is imported inside the
command, so ``openh-kin --help`` works without the ``hub`` extra.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from openh_kin.cli._common import Formatter

__all__ = ["register", "run"]

EPILOG = """\
examples:
  openh-kin download --cohort cao --root ~/data/open-h --dry-run
  openh-kin download --cohort main --root ~/data/open-h --meta-only
  openh-kin download --cohort main --root ~/data/open-h \\
      --leaves Surgical/jhu/lcsr/arcade/cautery --episodes 0-4
  openh-kin download --cohort hamlyn --root ~/data/open-h --jobs 16 --revision <commit>

Files land at <root>/<path in the repository> (<root>/Surgical/...), the layout every other
command reads. Each run pins one commit and records it, with every file's size and hash, in
<root>/downloads/<cohort>.download.json; running the same command again resumes (complete
files are skipped). HF_TOKEN, HF_ENDPOINT and HF_HUB_OFFLINE apply (offline: the recorded
files are verified, nothing is fetched). Needs: pip install 'openh-kin[hub]'. See docs/data.md.
"""


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``download`` subcommand to ``openh-kin``'s subparsers."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "download",
        help="fetch a cohort's leaves from the Hugging Face Hub",
        description=(
            "Fetch the Open-H leaves of a cohort (or some leaves, their meta/ folders, or a few "
            "episodes) from the Hugging Face dataset repository, resumably and in parallel."
        ),
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    what = p.add_argument_group("what to fetch")
    what.add_argument("--cohort", default=None, help="cohort name (see 'openh-split cohorts')")
    what.add_argument(
        "--leaves",
        nargs="+",
        default=None,
        metavar="LEAF",
        help="only these leaves (relative to the root, e.g. Surgical/jhu/lcsr/arcade/cautery)",
    )
    sel = what.add_mutually_exclusive_group()
    sel.add_argument(
        "--meta-only",
        action="store_true",
        help="only meta/ of each leaf (megabytes: enough for inspect, openh-split make, planning)",
    )
    sel.add_argument(
        "--episodes",
        default=None,
        metavar="LIST",
        help="only these episodes' parquet and video files, e.g. 0-9,15 (v2.1 leaves)",
    )
    what.add_argument(
        "--revision",
        default=None,
        help="branch, tag or commit (default: the recorded commit, else main)",
    )
    what.add_argument("--repo-id", default=None, help="dataset repository (default: Open-H's)")
    where = p.add_argument_group("where and how")
    where.add_argument("--root", required=True, help="Open-H root: the folder that holds Surgical/")
    where.add_argument("--jobs", type=int, default=8, help="files fetched at once")
    where.add_argument(
        "--dry-run",
        action="store_true",
        help="print files, total bytes and free disk; fetch nothing",
    )
    where.add_argument("--json", action="store_true", help="print the plan or result as JSON")
    where.add_argument(
        "--force",
        action="store_true",
        help="move a cohort on disk to another commit than the recorded one",
    )
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``openh-kin download`` with parsed arguments."""
    from openh_kin.errors import ArgumentError
    from openh_kin.hub import REPO_ID, download, plan_to_text

    if args.jobs < 1:
        raise ArgumentError(f"--jobs {args.jobs}: must be at least 1")
    if args.cohort is None and not args.leaves:
        raise ArgumentError("give --cohort NAME, or --leaves LEAF ... to fetch leaves directly")
    result = download(
        args.root,
        args.cohort,
        leaves=args.leaves,
        meta_only=args.meta_only,
        episodes=args.episodes,
        revision=args.revision,
        jobs=args.jobs,
        dry_run=args.dry_run,
        force=args.force,
        repo_id=args.repo_id or REPO_ID,
        progress=not args.json,
    )
    if args.json:
        out = {
            **result.plan.to_dict(),
            "dry_run": result.dry_run,
            "root": str(result.root),
            "manifest": str(result.manifest) if result.manifest else None,
            "fetched": list(result.fetched),
            "skipped": list(result.skipped),
            "bytes_fetched": result.bytes_fetched,
            "bytes_to_fetch": result.bytes_to_fetch,
            "free_bytes": result.free_bytes,
        }
        json.dump(out, sys.stdout, indent=2, sort_keys=True)
        sys.stdout.write("\n")
        return 0
    if result.dry_run:
        for line in plan_to_text(result):
            print(line)
        shown = result.plan.files if len(result.plan.files) <= 40 else result.plan.files[:20]
        for f in shown:
            print(f"  {f.size:>14,}  {f.path}")
        if len(shown) < len(result.plan.files):
            print(f"  ... {len(result.plan.files) - len(shown):,} more files (--json lists all)")
        return 0
    print(
        f"{result.root}: {len(result.fetched):,} files fetched ({result.bytes_fetched:,} bytes), "
        f"{len(result.skipped):,} already complete; commit {result.plan.commit[:12]}; "
        f"manifest {result.manifest}"
    )
    return 0
