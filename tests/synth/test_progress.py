"""Tests of openh_kin.synth.progress and make_cohort(progress=...)."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from openh_kin.errors import ArgumentError
from openh_kin.synth import make_cohort
from openh_kin.synth.progress import CohortProgress

FAST = {"resolution": (64, 36), "episode_frames": (12, 16), "codec": "mpeg4"}


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_lines_at_every_tenth_when_not_a_terminal() -> None:
    buf = io.StringIO()
    p = CohortProgress(True, 40, "synth main", stream=buf)
    for i in range(40):
        p(f"k{i}")
    p.close()
    lines = buf.getvalue().splitlines()
    assert [ln.split(",")[0] for ln in lines] == [
        f"synth main: {n}/40 episodes ({n * 100 // 40}%)" for n in range(4, 41, 4)
    ]
    few = io.StringIO()
    q = CohortProgress(True, 3, "x", stream=few, steps=10)
    for i in range(3):
        q(str(i))
    assert len(few.getvalue().splitlines()) == 3  # one per episode, never more


def test_bar_on_a_terminal_and_nothing_when_off() -> None:
    tty = _Tty()
    p = CohortProgress(True, 5, "synth cao", stream=tty)
    for i in range(5):
        p(str(i))
    p.close()
    assert "synth cao" in tty.getvalue() and "episodes (" not in tty.getvalue()
    for off in (False, None):
        buf = io.StringIO()
        q = CohortProgress(off, 5, "x", stream=buf)
        q("a")
        q.close()
        assert buf.getvalue() == ""
    with pytest.raises(ArgumentError, match="progress='yes'"):
        CohortProgress("yes", 5, "x")  # type: ignore[arg-type]


def test_make_cohort_calls_a_progress_callable(tmp_path: Path) -> None:
    seen: list[tuple[int, int, str]] = []
    m = make_cohort(tmp_path, "cao", episodes=3, progress=lambda d, t, k: seen.append((d, t, k)),
                    **FAST)  # fmt: skip
    keys = [e["key"] for lf in m.leaves for e in lf["episodes"]]
    assert seen == [(i + 1, 3, k) for i, k in enumerate(keys)]


def test_make_cohort_progress_true_prints_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    make_cohort(tmp_path, "cao", episodes=2, progress=True, **FAST)
    err = capsys.readouterr().err
    assert "synth cao: 1/2 episodes (50%)" in err and "synth cao: 2/2 episodes (100%)" in err
