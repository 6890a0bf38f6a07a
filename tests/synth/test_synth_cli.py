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


def test_help_wording(capsys: pytest.CaptureFixture[str]) -> None:
    from openh_kin.synth import QUIRKS

    with pytest.raises(SystemExit):
        _main(["synth", "--help"])
    text = capsys.readouterr().out
    assert "(default: 320x180)" in text  # in the form --resolution accepts
    assert "(default: 0.2)" in text and "(default: 2 15)" in text and "(default: -10 10)" in text
    assert "GAP_SHARE" not in text and "WORKERS" not in text  # short numeric metavars
    # input options (what, format, realism) before output options
    groups = [text.index(g) for g in ("what to synthesise:", "format:", "Open-H realism:",
                                      "output:", "running:")]  # fmt: skip
    assert groups == sorted(groups)
    assert text.index("--cohort {") < text.index("--gap-share") < text.index("--out DIR")
    assert text.index("--out DIR") < text.index("--force")
    assert synth_cli.QUIRK_NAMES == QUIRKS  # every quirk is listed
    assert ", ".join(QUIRKS) in " ".join(text.split())


def test_progress_lines_when_stderr_is_not_a_terminal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["synth", "--cohort", "cao", "--episodes", "3", "--out", str(tmp_path),
            "--resolution", "64x36", "--episode-frames", "12", "16", "--codec", "mpeg4"]  # fmt: skip
    assert _main(argv) == 0
    err = capsys.readouterr().err.splitlines()
    assert [ln.split(",")[0] for ln in err] == [
        "synth cao: 1/3 episodes (33%)",
        "synth cao: 2/3 episodes (66%)",
        "synth cao: 3/3 episodes (100%)",
    ]
    assert _main([*argv, "--force", "--quiet"]) == 0
    assert capsys.readouterr().err == ""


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
