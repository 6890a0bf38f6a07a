"""openh_kin.train.staged and the train / predict commands on a tiny synthetic cohort."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from train_fixtures import TINY, make_inputs

from openh_kin.cli.main import main
from openh_kin.errors import ArgumentError, OutputExistsError
from openh_kin.train.objectives import STAGE_MODULES


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return make_inputs(tmp_path_factory.mktemp("train-data"))


def _sets() -> list[str]:
    out = []
    for k, v in TINY.items():
        out += ["--set", f"{k}={json.dumps(v)}"]
    return out


def _train_args(inputs: dict[str, Path], out: Path, *extra: str) -> list[str]:
    return [
        "train",
        "--root",
        str(inputs["root"]),
        "--cohort",
        "main",
        "--fold",
        "1",
        "--landmarks",
        str(inputs["landmarks"]),
        "--visual",
        str(inputs["visual"]),
        "--stages",
        "2",
        "3",
        "4",
        "--max-steps",
        "4",
        "--eval-every",
        "2",
        "--no-progress",
        "--out",
        str(out),
        *_sets(),
        *extra,
    ]


@pytest.fixture(scope="module")
def run(inputs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run") / "run"
    assert main(_train_args(inputs, out)) == 0
    return out


def _ck(path: Path) -> dict[str, Any]:
    ck: dict[str, Any] = torch.load(path, weights_only=False)
    return ck


def test_checkpoints_log_and_protocol(run: Path) -> None:
    from openh_kin.splits import load_splits

    cks = {k: _ck(run / f"stage{k}.pt") for k in (2, 3, 4)}
    root_splits = load_splits(Path(cks[2]["data"]["root"]) / "splits" / "main.json")
    for k, ck in cks.items():
        assert ck["schema"] == "openh_kin.checkpoints.train" and ck["schema_version"] == 1
        assert ck["openh_kin_version"] and ck["parameters"]["model"] == "proposed"
        assert ck["fold"] == 1 and ck["stage"] == k
        assert ck["splits_checksum"] == root_splits.checksum
        assert ck["inputs"]["visual"]["sha256"]
        # the selected duration is the validation minimum of the selection run
        steps, losses = zip(*ck["curve"], strict=True)
        assert int(ck["selected_steps"][str(k)]) == steps[int(np.argmin(losses))]
        assert set(ck["stats_train"]) >= {"position_std_m", "jaw_range_rad"}
        gain = ck["calibration"]["position_gain"]
        alpha = ck["calibration"]["jaw_affine"][0]
        assert all(0.1 <= g <= 10 for g in gain) and alpha > 0
        # the calibrated gain is in the network's buffer, both chains
        for chain in ("state_select", "state_refit"):
            torch.testing.assert_close(
                ck[chain]["stat_position_gain"], torch.tensor(gain, dtype=torch.float32)
            )
    # frozen parts stay put: stage 3 leaves stage 2's parameters, stage 4 stage 2's and 3's
    for later, frozen in ((3, (2,)), (4, (2, 3))):
        for name, v in cks[later]["state_refit"].items():
            if any(name.startswith(p) for s in frozen for p in STAGE_MODULES[s]):
                torch.testing.assert_close(v, cks[later - 1]["state_refit"][name], msg=name)
        changed = [
            n
            for n, v in cks[later]["state_refit"].items()
            if any(n.startswith(p) for p in STAGE_MODULES[later])
            and not torch.equal(v, cks[later - 1]["state_refit"][n])
        ]
        assert changed
    # λ_p before refinement (the position-removal ablation's) is stage 2's, stage 4 trains λ_p
    for chain in ("state_select", "state_refit"):
        lam2 = torch.exp(cks[2][chain]["log_lambda_p"])
        for k in (2, 3, 4):
            torch.testing.assert_close(cks[k][chain]["lambda_p_before_refinement"], lam2)
        assert not torch.equal(cks[4][chain]["log_lambda_p"], cks[2][chain]["log_lambda_p"])
    records = [json.loads(line) for line in (run / "train.log.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in records} == {2, 3, 4}
    train_lines = [r for r in records if "losses" in r]
    val_lines = [r for r in records if "validation" in r and "step" in r]
    assert train_lines and val_lines
    assert {"loss", "ramp"} <= set(train_lines[0]["losses"])
    assert {"loss", "calibrated_cm", "path_cm", "orientation_deg", "jaw_deg"} <= set(
        val_lines[0]["validation"]
    )
    assert {r["chain"] for r in train_lines} == {"select", "refit"}


def test_resume_reuses_and_refuses_another_run(inputs: dict[str, Path], run: Path) -> None:
    before = {k: (run / f"stage{k}.pt").read_bytes() for k in (2, 3, 4)}
    assert main(_train_args(inputs, run)) == 0  # resumes: nothing to do
    assert {k: (run / f"stage{k}.pt").read_bytes() for k in (2, 3, 4)} == before
    with pytest.raises(OutputExistsError, match="another run"):
        from openh_kin.cli.main import build_parser

        args = build_parser().parse_args(_train_args(inputs, run, "--lr", "0.01"))
        args.func(args)


def test_resume_after_an_interrupted_run(
    inputs: dict[str, Path], run: Path, tmp_path: Path
) -> None:
    import shutil

    part = tmp_path / "part"
    part.mkdir()
    for name in ("stage2.pt", "stage3.pt"):
        shutil.copy(run / name, part / name)
    assert main(_train_args(inputs, part)) == 0  # trains stage 4 only
    a, b = _ck(part / "stage4.pt"), _ck(run / "stage4.pt")
    for name, v in a["state_refit"].items():  # deterministic on CPU for a seed
        torch.testing.assert_close(v, b["state_refit"][name], msg=name)


def test_predict_then_evaluate_end_to_end(
    inputs: dict[str, Path], run: Path, tmp_path: Path
) -> None:
    from openh_kin.evaluate import evaluate_fold
    from openh_kin.predictions import read_predictions
    from openh_kin.splits import load_splits

    preds = tmp_path / "preds.h5"
    assert main(["predict", "--run", str(run), "--out", str(preds), "--no-progress"]) == 0
    assert main(["predict", "--run", str(run), "--out", str(preds), "--no-progress"]) != 0
    method, got = read_predictions(preds)
    sp = load_splits(inputs["root"] / "splits" / "main.json")
    assert method == "proposed" and set(got) == set(sp.keys(1, "test"))
    ck = _ck(run / "stage4.pt")
    lo, hi = ck["stats_trainval"]["jaw_range_rad"]
    for p in got.values():
        assert np.isfinite(p.position_m).all() and np.isfinite(p.quat_xyzw).all()
        np.testing.assert_allclose(np.linalg.norm(p.quat_xyzw, axis=-1), 1.0, atol=1e-5)
        assert (p.jaw_rad >= lo - 1e-9).all() and (p.jaw_rad <= hi + 1e-9).all()
        assert np.abs(p.position_m).max() < 1.0  # metres, not standardised
    ev = evaluate_fold(inputs["root"], preds, splits=sp, fold=1, segmentation=False, progress=False)
    md = ev.markdown()
    assert "proposed" in md


def test_stage_one_through_the_command_and_bad_requests(
    inputs: dict[str, Path], tmp_path: Path
) -> None:
    from openh_kin.cli.main import build_parser
    from openh_kin.train.staged import StageSchedule, TrainConfig

    with pytest.raises(ArgumentError, match="stages"):
        TrainConfig(stages=(3, 2))
    with pytest.raises(ArgumentError, match="at least 1 step"):
        StageSchedule(max_steps=0).resolve(3)
    args = build_parser().parse_args(
        [*_train_args(inputs, tmp_path / "r")[:14], "--stages", "3", "--out", str(tmp_path / "r")]
    )
    with pytest.raises(ArgumentError, match="does not exist"):
        args.func(args)
    bad = build_parser().parse_args(_train_args(inputs, tmp_path / "m", "--model", "nope"))
    with pytest.raises(ArgumentError, match="unknown model"):
        bad.func(bad)


def test_calibrate_jaw_affine_matches_least_squares(inputs: dict[str, Path]) -> None:
    from types import SimpleNamespace

    from openh_kin.temporal_input import collate_temporal
    from openh_kin.train.objectives import model_inputs, prepare_batch
    from openh_kin.train.staged import DataSpec, _dataset, calibrate

    class Affine(torch.nn.Module):
        def forward(self, x: torch.Tensor, *rest: torch.Tensor) -> SimpleNamespace:
            jaw_v = rest[-1]
            b, a, t, _ = x.shape
            q = torch.zeros(b, a, t, 4)
            q[..., 3] = 1
            return SimpleNamespace(position=torch.zeros(b, a, t, 3), quat_xyzw=q, jaw=0.5 * jaw_v)

    spec = DataSpec(
        root=str(inputs["root"]), cohort="main", fold=1, landmarks=str(inputs["landmarks"])
    )
    val = _dataset(spec, "val", visual=str(inputs["visual"]))
    got = calibrate(Affine(), val, batch_size=3)
    xs, ys = [], []
    st = val.stats
    for i in range(len(val)):
        b = prepare_batch(collate_temporal([val[i]]), st)
        out = Affine()(*model_inputs(b))
        xs.append((out.jaw[b.valid].double() * st.jaw_std_rad + st.jaw_mean_rad).numpy())
        ys.append((b.jaw[b.valid].double() * st.jaw_std_rad + st.jaw_mean_rad).numpy())
    slope, icpt = np.polyfit(np.concatenate(xs), np.concatenate(ys), 1)
    assert got["position_gain"] == [1.0, 1.0, 1.0]  # no heads: no gain to calibrate
    if slope > 1e-3:
        np.testing.assert_allclose(got["jaw_affine"], [slope, icpt], rtol=1e-6, atol=1e-9)
    else:  # a non-positive slope falls back to the mean offset
        assert got["jaw_affine"][0] == 1.0
    assert calibrate(Affine(), val, jaw=False)["jaw_affine"] == [1.0, 0.0]


def test_inference_removal_predicts_with_the_proposed_weights(run: Path, tmp_path: Path) -> None:
    from openh_kin.predictions import read_predictions

    base, rem = tmp_path / "proposed.h5", tmp_path / "norec.h5"
    assert main(["predict", "--run", str(run), "--out", str(base), "--no-progress"]) == 0
    args = ["predict", "--run", str(run), "--out", str(rem), "--no-progress"]
    assert main([*args, "--model", "no_reconstruction"]) == 0
    m0, p0 = read_predictions(base)
    m1, p1 = read_predictions(rem)
    assert (m0, m1) == ("proposed", "no_reconstruction") and set(p0) == set(p1)
    # the same weights: orientation does not go through the position reconstruction, position
    # does (the WLS is bypassed), so positions differ and stay finite
    assert any(not np.allclose(p0[k].position_m, p1[k].position_m) for k in p0)
    assert all(np.isfinite(p1[k].position_m).all() for k in p1)


def test_rts_model_smooths_with_validation_selected_parameters(
    inputs: dict[str, Path], tmp_path: Path
) -> None:
    from openh_kin.predictions import read_predictions
    from openh_kin.smoothing import cv_rts_smooth, cv_rts_smooth_quaternion
    from openh_kin.train.staged import (
        RTS_GRIDS,
        DataSpec,
        StageSchedule,
        TrainConfig,
        predict_run,
        train_run,
    )

    spec = DataSpec(
        root=str(inputs["root"]),
        cohort="main",
        fold=1,
        landmarks=str(inputs["landmarks"]),
        visual=str(inputs["visual"]),
    )
    sched = StageSchedule(max_steps=3, eval_every=1)
    cfg = TrainConfig(
        model="direct_rts",
        config_overrides={"d_model": 16, "head_hidden": 16, "time_frequencies": 2},
        stages=(2, 3, 4),
        schedules={2: sched, 3: sched, 4: sched},
    )
    res = train_run(spec, tmp_path / "run", cfg, progress=False)
    assert set(res.checkpoints) == {2}  # a baseline has no stage 3 / 4
    rts = _ck(res.checkpoints[2])["calibration"]["rts"]
    for k, (q, r) in rts.items():
        assert q in RTS_GRIDS[k][0] and r in RTS_GRIDS[k][1]
    smooth, raw = tmp_path / "rts.h5", tmp_path / "raw.h5"
    predict_run(tmp_path / "run", smooth, progress=False)
    predict_run(tmp_path / "run", raw, progress=False, model="direct")  # same weights, no RTS
    (m_s, ps), (m_r, pr) = read_predictions(smooth), read_predictions(raw)
    assert (m_s, m_r) == ("direct_rts", "direct")
    from openh_kin.dataset import OpenHKinematics

    ds = OpenHKinematics(inputs["root"], "main", 1, "test", stats_cache=False, progress=False)
    pm = {str(ds[i]["key"]): ds[i]["pair_mask"].numpy().astype(bool) for i in range(len(ds))}
    for key, p in ps.items():
        q = pr[key]
        kw = {"intervals": pm[key]}
        ts = q.timestamp_s
        np.testing.assert_allclose(
            p.position_m,
            cv_rts_smooth(
                q.position_m,
                ts,
                process_noise=rts["position"][0],
                measurement_noise=rts["position"][1],
                **kw,
            ),
            atol=1e-9,
        )
        np.testing.assert_allclose(
            p.quat_xyzw,
            cv_rts_smooth_quaternion(
                q.quat_xyzw,
                ts,
                process_noise=rts["quaternion"][0],
                measurement_noise=rts["quaternion"][1],
                **kw,
            ),
            atol=1e-6,
        )
        for a in range(2):
            np.testing.assert_allclose(
                p.jaw_rad[a],
                cv_rts_smooth(
                    q.jaw_rad[a],
                    ts,
                    process_noise=rts["jaw"][0],
                    measurement_noise=rts["jaw"][1],
                    **kw,
                ),
                atol=1e-9,
            )
