"""Shared CLI plumbing: error handling, argument helpers, progress bars."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import TypeVar

from openh_kin.errors import OpenHError

__all__ = ["Formatter", "add_force", "progress", "run_main"]

T = TypeVar("T")


class Formatter(argparse.RawDescriptionHelpFormatter):
    """Keep the examples in ``epilog`` as written; show defaults that say something.

    A default is appended as ``(default: X)`` unless it is ``None``, ``False``, suppressed, or
    the help text already mentions a default.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            "default" in text
            or default is None
            or default is False
            or default is argparse.SUPPRESS
            or not action.option_strings
        ):
            return text
        if isinstance(default, (tuple, list)):
            shown = " ".join(str(x) for x in default) if default else "none"
        else:
            shown = str(default)
        return f"{text} (default: {shown})"


def add_force(parser: argparse.ArgumentParser) -> None:
    """Add ``--force``: replace an existing output file."""
    parser.add_argument("--force", action="store_true", help="overwrite an existing output")


def progress(
    items: Iterable[T], *, total: int | None = None, desc: str = "", enabled: bool = True
) -> Iterator[T]:
    """A tqdm progress bar on stderr, shown only when stderr is a terminal and ``enabled``."""
    from tqdm import tqdm

    yield from tqdm(
        items, total=total, desc=desc, disable=not enabled or not sys.stderr.isatty(), leave=False
    )


def run_main(
    build: Callable[[], argparse.ArgumentParser], argv: Sequence[str] | None, prog: str
) -> int:
    """Parse ``argv``, run the chosen command, map :class:`OpenHError` to one line and exit 1.

    Bad arguments exit 2 (argparse). Any other exception is a bug and keeps its traceback.
    """
    parser = build()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        rc = func(args)
    except OpenHError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)
