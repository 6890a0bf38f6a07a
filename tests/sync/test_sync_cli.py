"""Whole cohorts and the ``openh-sync`` CLI, in process, on a tiny synthetic main cohort."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from openh_kin.cli.sync import main
from openh_kin.sync import estimate_cohort, load_offsets, load_retained, review_cohort
from openh_kin.sync.synthetic import ground_truth_landmarks, write_ground_truth_store
from openh_kin.synth import load_manifest, make_cohort


@pytest.fixture(scope="module")
def cohort(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("synth")
    make_cohort(
        root,
        "main",
        episodes=4,
        seed=3,
        resolution=(32, 18),
        codec="libx264",
        episode_frames=(110, 130),
        gap_share=0.5,
    )
    store = root / "lm.h5"
    write_ground_truth_store(root, "main", store, noise_px=1.0, missing=0.05, seed=1)
    return root, store


def test_ground_truth_store_noise_and_misses() -> None:
    rng = np.random.default_rng(0)
    px = rng.uniform([10, 10], [310, 170], (500, 2, 6, 2))  # inside a 320x180 image
    vis = rng.random((500, 2, 6)) > 0.1
    out = ground_truth_landmarks(px, vis, (320, 180), noise_px=2.0, missing=0.1, rng=rng)
    av = out["available"]
    assert not av[~vis].any()
    missed = ~av.any(axis=2) & vis.any(axis=2)
    assert 0.07 < missed.mean() < 0.13  # one arm in one frame
    d = (out["landmarks"][av] * np.array([320, 180]) - 0.5) - px[av]
    assert 1.8 < d.std() < 2.2
    assert np.all(np.isnan(out["landmarks"][~av]))


def test_estimate_cohort_and_cli(cohort: tuple[Path, Path], tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    root, store = cohort
    truth = load_manifest(root / "synth" / "main.manifest.json").offsets()
    out1 = estimate_cohort(root, "main", store, tmp_path / "a.json", progress=False)
    recs = load_offsets(out1)
    assert set(recs) == set(truth)
    for key, rec in recs.items():
        assert rec.status in ("estimated", "released")
        if rec.status == "estimated":
            assert abs(rec.offset_frames - truth[key]) <= 3
    assert sum(r.status == "estimated" for r in recs.values()) >= 1
    obj = json.loads(out1.read_text())
    assert obj["schema"] == "openh_kin.sync.offsets"
    assert obj["summary"]["episodes"] == len(truth)
    assert obj["inputs"]["landmarks"].startswith("sha256:")
    # jobs=2 gives the same file
    rc = main(
        [
            "estimate",
            "--root",
            str(root),
            "--cohort",
            "main",
            "--landmarks",
            str(store),
            "--out",
            str(tmp_path / "b.json"),
            "--jobs",
            "2",
            "--quiet",
        ]
    )
    assert rc == 0
    assert (tmp_path / "b.json").read_bytes() == out1.read_bytes()
    # an existing output needs --force: one line, exit 1
    rc = main(
        [
            "estimate",
            "--root",
            str(root),
            "--cohort",
            "main",
            "--landmarks",
            str(store),
            "--out",
            str(tmp_path / "b.json"),
        ]
    )
    assert rc == 1
    assert "--force" in capsys.readouterr().err
    # show: summary, then plots drawn on Figure objects
    assert main(["show", str(out1)]) == 0
    text = capsys.readouterr().out
    assert "by reason:" in text and "estimated" in text
    key = next(k for k, r in recs.items() if r.status == "estimated")
    rc = main(
        [
            "show",
            str(out1),
            "--plot",
            str(tmp_path / "plots"),
            "--episode",
            key,
            "--root",
            str(root),
            "--landmarks",
            str(store),
        ]
    )
    assert rc == 0
    pngs = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert len(pngs) == 2 and all(p.endswith(".png") for p in pngs)
    # review: the retained manifest
    rc = main(
        [
            "review",
            "--root",
            str(root),
            "--cohort",
            "main",
            "--landmarks",
            str(store),
            "--offsets",
            str(out1),
            "--out",
            str(tmp_path / "r.json"),
        ]
    )
    assert rc == 0
    ret = load_retained(tmp_path / "r.json")
    assert set(ret) == set(truth)
    for runs in ret.values():
        for a, b in runs:
            assert 0 <= a < b


def test_released_cohort_and_bad_episode(cohort: tuple[Path, Path], tmp_path: Path) -> None:
    root, store = cohort
    # a cohort file over the same leaves that keeps the released pairing
    from openh_kin.cohorts import get_cohort

    d = get_cohort("main").to_dict()
    d.update(name="main_released", pairing="released", episode_manifest=None)
    cfile = tmp_path / "cohort.json"
    cfile.write_text(json.dumps(d))
    recs = load_offsets(
        estimate_cohort(root, str(cfile), store, tmp_path / "r.json", progress=False)
    )
    assert {(r.status, r.reason) for r in recs.values()} == {
        ("released", "released_pairing_cohort")
    }
    forced = load_offsets(
        estimate_cohort(
            root, str(cfile), store, tmp_path / "f.json", all_cohorts=True, progress=False
        )
    )
    assert any(r.status == "estimated" for r in forced.values())
    # one unreadable episode: rejected with its reason, the others still estimated
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    leaf = copy / "Surgical/jhu/lcsr/arcade/cholecystectomy"
    victim = sorted((leaf / "data").rglob("*.parquet"))[0]
    victim.write_bytes(b"not parquet")
    recs = load_offsets(estimate_cohort(copy, "main", store, tmp_path / "x.json", progress=False))
    bad = [r for r in recs.values() if r.status == "rejected"]
    assert len(bad) == 1 and bad[0].reason
    others = [r for r in recs.values() if r.status != "rejected"]
    assert len(others) == len(recs) - 1 and all(r.reason for r in others)  # the run went on
    # review drops the rejected episode entirely
    ret = load_retained(
        review_cohort(
            copy, "main", store, tmp_path / "x.json", tmp_path / "xr.json", progress=False
        )
    )
    assert sum(1 for v in ret.values() if not v) >= 1


def test_the_store_segmenter_picks_the_gripper_targets(
    cohort: tuple[Path, Path], tmp_path: Path
) -> None:
    import shutil

    import h5py

    from openh_kin.sync.estimate import grippers_for

    root, store = cohort
    seg = tmp_path / "segmented.h5"
    shutil.copy(store, seg)
    with h5py.File(seg, "r+") as f:
        f.attrs["segmenter"] = "classical"
    for path, want in ((store, "sides"), (seg, "midpoint")):
        out = estimate_cohort(root, "main", path, tmp_path / f"{want}.json", progress=False)
        assert json.loads(out.read_text())["parameters"]["grippers"] == want
    given = estimate_cohort(
        root, "main", seg, tmp_path / "given.json", progress=False, grippers="sides"
    )
    assert json.loads(given.read_text())["parameters"]["grippers"] == "sides"
    assert grippers_for("gt_noisy") == "sides"
    assert grippers_for("sam3") == grippers_for("masks") == "midpoint"
