"""``--help`` of every console script and subcommand: it runs, and it prints no markup.

The console scripts are read from pyproject.toml, so a script declared there without a module
(or a module without ``build_parser``) fails here.
"""

from __future__ import annotations

import argparse
import importlib
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"
SCRIPTS: dict[str, str] = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))["project"]["scripts"]
MARKUP = re.compile(r"``|:(mod|class|func|meth|attr|data|exc|ref|doc):`|\.\. \w+::")


def _parser(entry: str) -> argparse.ArgumentParser:
    module, _, func = entry.partition(":")
    mod = importlib.import_module(module)
    assert hasattr(mod, func), f"{entry}: no function {func}"
    build = getattr(mod, "build_parser", None)
    assert build is not None, f"{module} has no build_parser()"
    parser = build()
    assert isinstance(parser, argparse.ArgumentParser)
    return parser


def _walk(parser: argparse.ArgumentParser, path: tuple[str, ...]) -> Iterator[tuple[str, str]]:
    yield " ".join(path), parser.format_help()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _walk(sub, (*path, name))


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_every_help_page_is_plain_text(script: str) -> None:
    pages = list(_walk(_parser(SCRIPTS[script]), (script,)))
    assert pages
    for where, text in pages:
        found = MARKUP.search(text)
        assert found is None, f"{where} --help shows markup {found.group(0)!r}:\n{text}"
        assert "usage:" in text, where


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_every_console_script_answers_help(script: str, capsys: pytest.CaptureFixture[str]) -> None:
    module, _, func = SCRIPTS[script].partition(":")
    main = getattr(importlib.import_module(module), func)
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.startswith("usage:")


def test_scripts_are_declared() -> None:
    assert {"openh-kin", "openh-split", "openh-sync"} <= set(SCRIPTS)
