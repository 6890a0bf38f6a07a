"""Tests of openh_kin.report: tidy rows, the summary JSON and its reader."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from evaluation_cases import noisy, trajectory

from openh_kin import evaluate as ev
from openh_kin import report as R
from openh_kin.errors import FormatError


def test_tidy_rows_and_summary_match_the_report_and_read_back(tmp_path: Path) -> None:
    g = np.random.default_rng(7)
    refs = [trajectory(g, f"e{i}", 60) for i in range(3)]
    rep = ev.evaluate(
        refs, {"Ours": [noisy(g, r, 0.01) for r in refs]}, 0.5, groups=["A", "A", "B"]
    )
    rows = R.tidy_rows(rep)
    assert rows == rep.tidy_rows() and len(rows) == 3 * 8 * 3
    ep = {
        r["episode"]: r["value"] for r in rows if r["arm"] == "episode" and r["metric"] == "jaw_deg"
    }
    np.testing.assert_allclose(
        [ep[f"e{i}"] for i in range(3)], rep.methods["Ours"].state.episode("jaw_deg")
    )
    body = R.summary_dict(rep)
    assert body == rep.to_dict() and body["methods"]["Ours"]["groups"]["B"]["jaw_deg"]["n"] == 1
    path = R.EVALUATION.write_json(tmp_path / "summary.json", body, parameters={"fold": 1})
    back = R.read_summary(path)
    assert back["methods"]["Ours"]["summary"]["rigid_cm"] == pytest.approx(
        rep.methods["Ours"].summary()["rigid_cm"]
    )
    assert ev.read_summary is R.read_summary and ev.EVALUATION is R.EVALUATION
    tidy = list(csv.DictReader(R.write_tidy_csv(rep, tmp_path / "e.csv").read_text().splitlines()))
    assert [float(x["value"] or math.nan) for x in tidy[:3]] == pytest.approx(
        [r["value"] for r in rows[:3]], nan_ok=True
    )
    wrong = json.loads(path.read_text())
    wrong["schema_version"] = 2
    (tmp_path / "newer.json").write_text(json.dumps(wrong))
    with pytest.raises(FormatError, match="newer openh-kin"):
        R.read_summary(tmp_path / "newer.json")
