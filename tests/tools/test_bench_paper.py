"""tools/bench_paper.py: the table and ordering helpers, and one tiny end-to-end run."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path
from types import ModuleType

import pytest
from train_fixtures import TINY

from openh_kin.errors import ArgumentError


def _load() -> ModuleType:
    path = Path(__file__).resolve().parents[2] / "tools" / "bench_paper.py"
    spec = importlib.util.spec_from_file_location("bench_paper", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_paper"] = mod
    spec.loader.exec_module(mod)
    return mod


bench = _load()

COLS = ("rigid_cm", "calibrated_cm", "orientation_deg", "jaw_deg", "path_cm")


def _row(cal: float, path: float) -> dict[str, float]:
    return {
        "rigid_cm": 0.1,
        "calibrated_cm": cal,
        "orientation_deg": 5.0,
        "jaw_deg": 2.0,
        "path_cm": path,
    }


def test_ordering_checks_reads_each_claim() -> None:
    vals = {
        "proposed": _row(0.12, 0.34),
        "transformer": _row(0.13, 0.30),  # better on path: that claim fails
        "direct_rts": _row(0.25, 1.48),
        "no_reconstruction": _row(0.14, 10.3),
    }
    got = {c: h for c, h, _ in bench.ordering_checks(vals)}
    assert got["proposed < transformer on path_cm"] is False
    assert got["proposed < transformer on calibrated_cm"] is True
    assert got["proposed < direct_rts on path_cm"] is True
    assert got["proposed < direct_rts on calibrated_cm"] is True
    assert got["no_reconstruction far worse on path_cm (>= 2x proposed)"] is True
    vals["no_reconstruction"] = _row(0.14, 0.5)  # 1.47x: not "far worse"
    got = {c: h for c, h, _ in bench.ordering_checks(vals)}
    assert got["no_reconstruction far worse on path_cm (>= 2x proposed)"] is False
    only = {c: h for c, h, _ in bench.ordering_checks({"proposed": _row(0.1, 0.2)})}
    assert set(only.values()) == {None}


def test_state_table_rows_panels_and_bold() -> None:
    vals = {"proposed": _row(0.12, 0.34), "direct": _row(0.25, math.nan)}
    md = bench.state_table(vals, bench.TABLE3, "T3")
    lines = md.splitlines()
    assert lines[0] == "### T3"
    body = [ln for ln in lines if ln.startswith("| ")][2:]
    # panels without a row are left out; the rows keep the paper's order and labels
    assert [ln.split("|")[1].strip() for ln in body] == [
        "*Training before position and jaw refinement*",
        "Direct state regression",
        "*Component removal*",
        "Proposed",
    ]
    direct = next(ln for ln in body if "Direct" in ln)
    proposed = next(ln for ln in body if "Proposed" in ln)
    assert "**0.1200**" in proposed and "**0.3400**" in proposed
    assert "0.2500" in direct and "**0.2500**" not in direct and "n/a" in direct


def test_unknown_model_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ArgumentError, match="not in the registry"):
        bench.run_bench(bench.BenchConfig(work=str(tmp_path), models=("nope",)))


@pytest.mark.slow
def test_tiny_end_to_end(tmp_path: Path) -> None:
    from openh_kin.models.registry import MODEL_NAMES

    models = tuple(m for m in ("proposed", "direct_rts") if m in MODEL_NAMES)
    cfg = bench.parse_args(
        [
            "--work",
            str(tmp_path / "w"),
            "--episodes",
            "15",
            "--frames",
            "20",
            "30",
            "--fps",
            "10",
            "--resolution",
            "64x36",
            "--image-size",
            "32x64",
            "--stage1-epochs",
            "1",
            "--max-steps",
            "2",
            "--eval-every",
            "1",
            "--models",
            *models,
            "--overrides",
            json.dumps({"proposed": TINY, "direct_rts": {"d_model": 16, "head_hidden": 16}}),
            "--quiet",
        ]
    )
    lines: list[str] = []
    res = bench.run_bench(cfg, echo=lines.append)
    out = tmp_path / "w" / "results"
    for name in ("tables.md", "summary.json", "table2.md", "table3.md", "ordering.md"):
        assert (out / "fold1" / name).is_file()
    assert [t.model for t in res.timings] == list(models)
    assert all(t.train_wall_s > 0 and not t.reused for t in res.timings)
    vals = res.tables["1"]
    assert set(vals) == set(models)
    assert all(math.isfinite(vals[m][c]) for m in models for c in COLS)
    data = json.loads((out / "bench.json").read_text())
    assert data["schema"] == "openh_kin.bench_paper"
    assert data["tables"]["1"]["proposed"]["path_cm"] == pytest.approx(vals["proposed"]["path_cm"])
    if len(models) == 2:
        assert len(res.files) > 0 and (out / "fold1" / "plots").is_dir()
        checks = {c: h for c, h, _ in res.ordering["1"]}
        assert checks["proposed < direct_rts on path_cm"] is not None
    # a second run resumes every stage and repredicts (the same table)
    res2 = bench.run_bench(cfg, echo=lines.append)
    assert all(t.reused for t in res2.timings)
    assert res2.tables["1"]["proposed"] == pytest.approx(vals["proposed"], nan_ok=True)


def test_stage1_options_and_threads_parse() -> None:
    cfg = bench.parse_args(
        [
            "--work",
            "w",
            "--stage1-options",
            '{"frames_per_episode": 48, "network": {"coord_scale": 10}}',
            "--threads",
            "2",
        ]
    )
    assert cfg.stage1_options == {"frames_per_episode": 48, "network": {"coord_scale": 10}}
    assert cfg.threads == 2
    assert bench.parse_args(["--work", "w"]).threads == 1  # one thread per process by default
    d = bench._config_dict(cfg)
    assert d["stage1_options"]["frames_per_episode"] == 48 and d["threads"] == 2


def test_stage1_of_other_settings_is_refused(tmp_path: Path) -> None:
    from openh_kin.errors import OutputExistsError
    from openh_kin.files import Schema

    out = tmp_path / "fold1" / "stage1"
    out.mkdir(parents=True)
    Schema("openh_kin.bench_paper_stage1", 1).write_json(
        out / "bench_stage1.json", {}, parameters={"max_epochs": 3, "seed": 0}
    )
    cfg = bench.BenchConfig(work=str(tmp_path), stage1_epochs=5)
    with pytest.raises(OutputExistsError, match="other settings"):
        bench.run_stage1(cfg, {}, 1)
