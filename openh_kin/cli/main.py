"""``openh-kin``: inspect, synthesise and evaluate Open-H kinematics.

Each subcommand lives in its own module with ``register(subparsers)``; heavy imports happen
inside the command, so ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Sequence

from openh_kin import __version__
from openh_kin.cli._common import Formatter, run_main

__all__ = ["build_parser", "main"]

SUBCOMMANDS: tuple[str, ...] = (
    "inspect",
    "synth",
    "evaluate",
    "download",
    "convert",
    "landmarks",
    "demo",
    "features",
    "train",
)
"""Modules ``openh_kin.cli.<name>`` that register a subcommand, in ``--help`` order."""

EPILOG = """\
examples:
  openh-kin synth --cohort main --episodes 40 --out synth-data
  openh-kin inspect synth-data
  openh-kin inspect ~/data/open-h/Surgical/jhu/lcsr/arcade/cholecystectomy
  openh-kin inspect ~/data/open-h --json > leaves.json
  openh-kin evaluate --pred ours.h5 --root ~/data/open-h --cohort main \\
      --splits splits/main.json --fold 1 --out results/main-fold1
"""


def build_parser() -> argparse.ArgumentParser:
    """The ``openh-kin`` argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="openh-kin",
        description="Open-H-Embodiment surgical-robot kinematics: read, check and evaluate.",
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    parser.add_argument("--version", action="version", version=f"openh-kin {__version__}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(f"openh_kin.cli.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``openh-kin``; returns the exit status."""
    return run_main(build_parser, argv, "openh-kin")


if __name__ == "__main__":
    raise SystemExit(main())
