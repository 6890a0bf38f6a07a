"""``openh-kin landmarks`` and ``landmarks merge`` in-process."""

from __future__ import annotations

from pathlib import Path

import pytest

from openh_kin.cli.main import main
from openh_kin.io.stores import LandmarkStore


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from openh_kin.synth import make_cohort

    r = tmp_path_factory.mktemp("cli-synth")
    make_cohort(r, "main", episodes=3, seed=5, episode_frames=(20, 24), gap_share=0.0)
    return r


def test_landmarks_command(root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "lm.h5"
    args = ["landmarks", "--root", str(root), "--cohort", "main", "--segmenter", "gt"]
    assert main([*args, "--out", str(out)]) == 0
    assert "3 episodes (gt)" in capsys.readouterr().err
    with LandmarkStore(out) as st:
        assert len(st) == 3
    # resumable: a second run has nothing to do and succeeds
    assert main([*args, "--out", str(out), "--quiet"]) == 0
    # other settings on an existing store: one line, exit 1
    assert main([*args, "--out", str(out), "--depth", "none", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("openh-kin: error:") and "--force" in err and err.count("\n") == 1
    assert main([*args, "--out", str(out), "--depth", "none", "--force", "--quiet"]) == 0
    with LandmarkStore(out) as st:
        assert st.attrs["parameters"]["depth"] == "none"
    side = tmp_path / "side.h5"
    assert main([*args, "--out", str(side), "--check-sides", "--psm1-side", "left"]) == 0
    # these clips are under a second: too short for a verdict (see test_pipeline for one)
    assert "side check: 0 of 3 episodes disagree" in capsys.readouterr().err


def test_shards_and_merge_command(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "lm.h5"
    base = ["landmarks", "--root", str(root), "--cohort", "main", "--segmenter", "gt", "--quiet"]
    for i in range(2):
        assert main([*base, "--shard", f"{i}/2", "--out", str(out)]) == 0
    shards = sorted(str(p) for p in tmp_path.glob("lm.shard-*-of-002.h5"))
    assert len(shards) == 2
    merged = tmp_path / "merged.h5"
    assert main(["landmarks", "merge", shards[0], "--out", str(merged), "--quiet"]) == 1
    assert "missing" in capsys.readouterr().err
    cmd = ["landmarks", "merge", *shards, "--out", str(merged), "--root", str(root)]
    assert main([*cmd, "--cohort", "main"]) == 0
    assert "merged 2 shards" in capsys.readouterr().err
    with LandmarkStore(merged) as st:
        assert len(st) == 3


def test_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["landmarks", "--shard", "3/2"])
    assert info.value.code == 2
    assert main(["landmarks", "--cohort", "main"]) == 1
    assert "needs --root, --out" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["landmarks", "--help"])
    assert "landmarks merge" in capsys.readouterr().out


def test_keep_going_flag(root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    import cv2

    from openh_kin.perception.pipeline import cohort_episodes
    from openh_kin.synth import GroundTruth

    eps, _ = cohort_episodes(root, "main")
    masks = tmp_path / "masks"
    for e in eps:
        (masks / e.key).mkdir(parents=True)
        with GroundTruth(e.leaf_dir / "synth" / "ground_truth.h5") as gt:
            lab = gt.labels(e.episode_index)
        for t in range(lab.shape[0]):
            cv2.imwrite(str(masks / e.key / f"{t:06d}.png"), lab[t])
    bad = masks / eps[0].key / "000003.png"
    bad.write_bytes(bad.read_bytes()[:25])
    out = tmp_path / "lm.h5"
    args = ["landmarks", "--root", str(root), "--cohort", "main", "--segmenter", "masks"]
    args += ["--masks", str(masks), "--depth", "none", "--out", str(out), "--quiet"]
    # without --keep-going: one line naming the file and the episode, exit 1
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(bad) in err and eps[0].key in err
    # with it: the bad episode is skipped (one line), the others are written, exit 1
    assert main([*args, "--keep-going"]) == 1
    err = capsys.readouterr().err
    assert err.count(f"skipped {eps[0].key}: ") == 1 and err.count("\n") == 1
    with LandmarkStore(out) as st:
        assert st.keys() == [e.key for e in eps[1:]]
        assert [f["key"] for f in st.failures] == [eps[0].key]
    shutil.rmtree(masks / eps[0].key)  # a missing mask folder is skipped the same way
    assert main([*args, "--keep-going", "--force"]) == 1
    assert f"skipped {eps[0].key}: " in capsys.readouterr().err
