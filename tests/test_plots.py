"""Tests of openh_kin.plots: PNG files, no global matplotlib state, a named missing extra."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from evaluation_cases import noisy, trajectory

from openh_kin import evaluate as ev
from openh_kin import plots
from openh_kin.errors import ArgumentError, MissingDependencyError, OutputExistsError


def test_plots_are_written(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    g = np.random.default_rng(4)
    refs = [trajectory(g, f"e{i}", 60) for i in range(5)]
    rep = ev.evaluate(
        refs,
        {"Ours": [noisy(g, r, 0.01) for r in refs], "Base": [noisy(g, r, 0.05) for r in refs]},
        0.5,
        groups=["A", "B", "A", "B", "A"],
    )
    p1 = plots.plot_paired_errors(rep, "orientation_deg", "Base", "Ours", tmp_path / "pair.png")
    p2 = plots.plot_trajectory(refs[0], {"Ours": noisy(g, refs[0], 0.01)}, tmp_path / "traj.png")
    for p in (p1, p2):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(OutputExistsError):
        plots.plot_trajectory(refs[0], {}, p2)
    with pytest.raises(ArgumentError, match="'Nope' is not in the report"):
        plots.plot_paired_errors(rep, "ldj", "Nope", "Ours", tmp_path / "x.png")
    with pytest.raises(ArgumentError, match="arm=2"):
        plots.plot_trajectory(refs[0], {}, tmp_path / "y.png", arm=2)


def test_plotting_leaves_the_backend_and_pyplot_alone(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    code = f"""
import sys
import matplotlib
matplotlib.use("svg")  # the user's choice, which plotting must not switch
import numpy as np
from openh_kin.evaluate import evaluate
from openh_kin.plots import plot_trajectory
sys.path.insert(0, {str(Path(__file__).parent)!r})
from evaluation_cases import trajectory
ref = trajectory(np.random.default_rng(0), "e", 40)
plot_trajectory(ref, {{"same": ref}}, {str(tmp_path / "t.png")!r})
print(matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules)
"""
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.split() == ["svg", "False"], out.stderr
    assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"


def test_missing_matplotlib_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ref = trajectory(np.random.default_rng(5), "e", 30)
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # import fails as if absent
    with pytest.raises(MissingDependencyError, match=r"pip install 'openh-kin\[vision\]'"):
        plots.plot_trajectory(ref, {}, tmp_path / "t.png")
    assert not (tmp_path / "t.png").exists()


def test_plot_fold_writes_the_paired_plots_and_one_trace(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    g = np.random.default_rng(6)
    refs = [trajectory(g, f"e{i}", 50) for i in range(4)]
    methods = {n: [noisy(g, r, s) for r in refs] for n, s in (("Ours", 0.01), ("Base", 0.05))}
    rep = ev.evaluate(refs, methods, 0.5)
    got = plots.plot_fold(rep, refs, methods, tmp_path / "plots")
    assert sorted(p.name for p in got) == [
        "paired_calibrated_cm.png", "paired_orientation_deg.png", "paired_path_cm.png",
        "trajectory.png",
    ]  # fmt: skip
    with pytest.raises(ArgumentError, match="baseline 'x'"):
        plots.plot_fold(rep, refs, methods, tmp_path / "p2", baseline="x")
