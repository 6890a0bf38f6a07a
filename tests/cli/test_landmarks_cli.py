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
