"""Tests of openh_kin.synth.card: the dataset card (meta/README.md) of synthetic leaves."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from openh_kin.errors import FormatError, OutputExistsError
from openh_kin.synth import make_cohort
from openh_kin.synth.card import card_path, dataset_card, read_card_header, write_dataset_card

FAST = {"resolution": (96, 54), "episode_frames": (24, 32), "codec": "mpeg4"}

# Headings of Open-H's dataset README template (v1.0) and the words its validator looks for.
TEMPLATE_SECTIONS = (
    "## 📋 At a Glance",
    "## 📖 Dataset Overview",
    "## 🎯 Tasks & Domain",
    "## 🔬 Data Collection Details",
    "## 💡 Diversity Dimensions",
    "## 🛠️ Equipment & Setup",
    "## 🎯 Action & State Space Representation",
    "## ⏱️ Data Synchronization Approach",
    "## 👥 Attribution & Contact",
)
VALIDATOR_WORDS = (
    "synchronization",
    "dataset description",
    "collection procedure",
    "robot",
    "sensor",
)


@pytest.fixture(scope="module")
def cao(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("card")
    old = os.umask(0o022)
    try:
        make_cohort(out, "cao", episodes=3, seed=4, gap_share=1.0, quirks=["stale_splits"], **FAST)
    finally:
        os.umask(old)
    return out


def test_every_leaf_gets_a_card_filled_from_the_parameters(cao: Path) -> None:
    from openh_kin.synth import load_manifest, manifest_path

    m = load_manifest(manifest_path(cao, "cao"))
    for lf in m.leaves:
        p = card_path(cao / lf["path"])
        assert p == cao / lf["path"] / "meta" / "README.md"
        text = p.read_text(encoding="utf-8")
        for heading in TEMPLATE_SECTIONS:
            assert heading in text
        low = text.lower()
        for word in VALIDATOR_WORDS:
            assert word in low, word
        assert f"| **Total Trajectories** | {lf['n_episodes']} |" in text
        hours = lf["n_frames"] / lf["fps"] / 3600
        assert f"| **Total Hours** | {hours:.4f} |" in text
        assert "96x54 @ 30 fps, mpeg4" in text
        for rec in lf["episodes"]:
            assert f"- {rec['task']}" in text
            assert rec["tools"]["psm1"] in text
        n_gap = sum(bool(r["gaps"]) for r in lf["episodes"])
        assert f"{n_gap} of {lf['n_episodes']} episodes have recording gaps" in text
        assert "`stale_splits`: splits set to train" in text  # the injected defect is listed
        header = read_card_header(p)
        assert header["schema"] == "openh_kin.synth.dataset_card"
        assert header["parameters"]["seed"] == 4
        assert header["parameters"]["leaf"] == lf["path"]
        mode = stat.S_IMODE(p.stat().st_mode)
        assert mode & 0o044 == 0o044  # group and others can read it under umask 022


def test_same_parameters_give_the_same_card(cao: Path, tmp_path: Path) -> None:
    make_cohort(tmp_path, "cao", episodes=3, seed=4, gap_share=1.0, quirks=["stale_splits"], **FAST)
    from openh_kin.synth import load_manifest, manifest_path

    for lf in load_manifest(manifest_path(cao, "cao")).leaves:
        a = card_path(cao / lf["path"]).read_bytes()
        b = card_path(tmp_path / lf["path"]).read_bytes()
        assert a == b


def _record(layout: str) -> dict[str, object]:
    return {
        "path": "Surgical/hamlyn/suturing_1",
        "stratum": "suturing_1",
        "camera_key": "observation.images.color",
        "layout": layout,
        "fps": 15.0,
        "n_episodes": 1,
        "n_frames": 54000,
        "camera": {"width": 64, "height": 36},
        "episodes": [
            {"task": "suture", "tools": {"psm1": "A", "psm2": "B"}, "gaps": [], "offset_frames": 3}
        ],
    }


def test_card_describes_the_layout_and_counts() -> None:
    params = {"seed": 1, "codec": "libx264", "gap_frames": [2, 5], "offset_range": [-4, 4]}
    hamlyn = dataset_card(_record("hamlyn"), params)
    assert "left_arm_cartesian" in hamlyn and "float32[16]" not in hamlyn
    assert "1 episode of two" in hamlyn  # singular
    assert "| **Total Hours** | 1.0000 |" in hamlyn  # 54000 frames at 15 fps
    assert "64x36 @ 15 fps, libx264" in hamlyn
    assert "drawn per episode from -4 to 4 (here 3 to 3)" in hamlyn
    assert "only as a `timestamp` jump" in hamlyn  # the default gap encoding
    jhu = dataset_card(_record("jhu"), {**params, "gap_encoding": "frame_index"})
    assert "float32[16]" in jhu and "left_arm_cartesian" not in jhu
    assert "jump of both `frame_index` and `timestamp`" in jhu
    assert "Injected defects" not in jhu


def test_write_refuses_to_overwrite_and_header_is_checked(tmp_path: Path) -> None:
    (tmp_path / "meta").mkdir()
    p = write_dataset_card(tmp_path, _record("jhu"), {"seed": 0})
    with pytest.raises(OutputExistsError):
        write_dataset_card(tmp_path, _record("jhu"), {"seed": 0})
    write_dataset_card(tmp_path, _record("jhu"), {"seed": 1}, force=True)
    assert read_card_header(p)["parameters"]["seed"] == 1
    p.write_text("# a hand-written card\n", encoding="utf-8")
    with pytest.raises(FormatError, match="no openh_kin provenance comment"):
        read_card_header(p)
    p.write_text(p.read_text().replace("# a", "<!-- openh_kin provenance\n{no\n-->\n# a"))
    with pytest.raises(FormatError, match="not JSON"):
        read_card_header(p)
