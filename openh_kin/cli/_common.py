"""Shared CLI plumbing: error handling, argument helpers, progress bars."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, TypeVar

from openh_kin.errors import ArgumentError, OpenHError

__all__ = [
    "Formatter",
    "add_force",
    "add_io",
    "add_merge",
    "add_shard",
    "parse_shard",
    "progress",
    "report_merge",
    "require",
    "run_main",
]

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


def parse_shard(text: str) -> tuple[int, int]:
    """``--shard`` value ``"i/n"`` -> ``(i, n)`` with ``0 <= i < n`` (argparse type).

    Raises:
        argparse.ArgumentTypeError: not two integers ``i/n``, or ``i`` outside ``[0, n)``.
    """
    try:
        a, b = text.split("/")
        i, n = int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"shard {text!r} is not 'i/n' (e.g. --shard 0/4)"
        ) from None
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"shard {i}/{n}: need 0 <= i < n (e.g. --shard 0/4)")
    return i, n


def add_shard(parser: argparse.ArgumentParser) -> None:
    """Add the ``distribution`` group with ``--shard i/n`` (``args.shard``: ``(i, n)`` or None).

    ``None`` leaves the choice to the library call, which under ``torchrun`` (``RANK``,
    ``WORLD_SIZE`` with more than one rank) takes one shard per rank
    (:func:`openh_kin.perception.pipeline.shard_from_env`).
    """
    group = parser.add_argument_group("distribution")
    group.add_argument(
        "--shard",
        type=parse_shard,
        help="i/n: episodes i, i+n, ... (default under torchrun: rank)",
    )


def add_io(parser: argparse.ArgumentParser, store: str) -> Any:
    """Add the ``input and output`` group of a command that writes one store per cohort.

    The group holds ``--root``, ``--cohort``, ``--out`` (help names ``store``, e.g.
    ``landmark store``), ``--force`` and ``--quiet``; it is returned so that a command can add
    its own options to it.
    """
    io = parser.add_argument_group("input and output")
    io.add_argument("--root", help="Open-H root (or synthetic leaf set)")
    io.add_argument("--cohort", help="cohort name (main, cao, hamlyn, ...)")
    io.add_argument("--out", help=f"{store} to write (.h5)")
    io.add_argument("--force", action="store_true", help="start the store over")
    io.add_argument("--quiet", action="store_true", help="no progress bar or summary line")
    return io


def require(args: argparse.Namespace, command: str, names: Sequence[str]) -> None:
    """Raise ArgumentError naming every option of ``names`` that ``args`` lacks (is None)."""
    missing = [f"--{n}" for n in names if getattr(args, n) is None]
    if missing:
        raise ArgumentError(f"{command} needs {', '.join(missing)}")


def add_merge(
    parser: argparse.ArgumentParser, func: Callable[[argparse.Namespace], int]
) -> argparse.ArgumentParser:
    """Add the ``merge`` subcommand, running ``func``, to a command that writes shard stores.

    ``merge`` takes ``shards`` (one or more paths), ``--out`` (required), ``--force`` and
    ``--quiet``; the ``merge`` parser is returned for a command's extra options.
    """
    sub = parser.add_subparsers(title="subcommands", metavar="SUBCOMMAND")
    m: argparse.ArgumentParser = sub.add_parser(
        "merge",
        help="join shard stores, checking that they cover the cohort exactly once",
        formatter_class=Formatter,
    )
    m.add_argument("shards", nargs="+", help="shard stores (.shard-III-of-NNN.h5)")
    m.add_argument("--out", required=True, help="merged store to write")
    add_force(m)
    m.add_argument("--quiet", action="store_true", help="no progress bar or summary line")
    m.set_defaults(func=func)
    return m


def report_merge(args: argparse.Namespace, path: object) -> None:
    """The summary line of a ``merge`` subcommand on stderr (none with ``--quiet``)."""
    if not args.quiet:
        print(f"{path}: merged {len(args.shards)} shards", file=sys.stderr)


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
