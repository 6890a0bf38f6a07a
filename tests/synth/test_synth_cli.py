from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from openh_kin.cli import synth as synth_cli
from openh_kin.cli._common import Formatter, run_main


def _build() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="openh-kin", formatter_class=Formatter)
    sub = parser.add_subparsers()
    synth_cli.register(sub)
    return parser


def _main(argv: list[str]) -> int:
    return run_main(_build, argv, "openh-kin")


def test_help_lists_examples(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        _main(["synth", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "openh-kin synth --cohort main --episodes 40 --out synth-data" in text
    assert "--scale" in text and "--quirks" in text and "manifest" in text


def test_cli_writes_a_cohort_and_refuses_to_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["synth", "--cohort", "cao", "--episodes", "2", "--out", str(tmp_path),
            "--resolution", "64x36", "--episode-frames", "12", "16", "--codec", "mpeg4",
            "--seed", "3", "--offset-range", "-2", "2", "--gap-share", "0",
            "--quirks", "stale_splits"]  # fmt: skip
    assert _main(argv) == 0
    assert "wrote 2 episodes" in capsys.readouterr().out
    m = json.loads((tmp_path / "synth" / "cao.manifest.json").read_text())
    assert m["parameters"]["seed"] == 3 and m["parameters"]["offset_range"] == [-2, 2]
    assert [q["quirk"] for q in m["quirks"]] == ["stale_splits"]
    assert all(-2 <= e["offset_frames"] <= 2 for e in m["leaves"][0]["episodes"])
    # existing output: one line on stderr, exit 1
    assert _main(argv) == 1
    assert "already exists" in capsys.readouterr().err
    assert _main([*argv, "--force", "--quiet"]) == 0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--resolution", "big"], "WIDTHxHEIGHT"),
        (["--quirks", "nope"], "unknown quirks"),
        (["--scale", "huge"], "invalid choice"),
    ],
)
def test_bad_arguments_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    base = ["synth", "--cohort", "main", "--out", str(tmp_path)]
    size = [] if "--scale" in args else ["--episodes", "3"]
    with pytest.raises(SystemExit) as exc:
        _main([*base, *size, *args])
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err


def test_invalid_values_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = _main(["synth", "--cohort", "main", "--episodes", "2", "--out", str(tmp_path)])
    assert rc == 1
    assert "fewer than the cohort's 3 leaves" in capsys.readouterr().err
