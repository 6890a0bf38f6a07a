"""Synthetic leaves load in the real lerobot (skipped without it; see docs/lerobot.md).

Run in the lerobot venvs with ``bash .ci/lerobot-envs`` (docs/lerobot.md), or by hand with a
lerobot venv's python: ``python -m pytest -m lerobot tests/synth/test_synth_lerobot.py``. lerobot >= 0.4 reads v3.0; 0.3.3 reads v2.1.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("lerobot.datasets.lerobot_dataset")

from openh_kin.errors import FormatError
from openh_kin.io.lerobot import LeafReader
from openh_kin.io.lerobot_adapter import (
    frames_from_lerobot,
    installed_lerobot_version,
    lerobot_format,
    load_lerobot_dataset,
)
from openh_kin.synth import make_cohort

pytestmark = pytest.mark.lerobot
READS = lerobot_format(installed_lerobot_version() or "0")


@pytest.mark.parametrize("cohort", ["main", "hamlyn"])
def test_gap_free_synthetic_leaves_are_served_by_lerobot(tmp_path: Path, cohort: str) -> None:
    n = 3 if cohort == "main" else 7
    m = make_cohort(
        tmp_path, cohort, episodes=n, seed=1, version=READS, resolution=(64, 64),
        episode_frames=(10, 14), gap_share=0.0,
    )  # fmt: skip
    for lf in m.leaves:
        leaf = tmp_path / lf["path"]
        ds = load_lerobot_dataset(leaf, video_backend="pyav")
        assert ds.num_episodes == lf["n_episodes"] and len(ds) == lf["n_frames"]
        reader = LeafReader(leaf)
        key = lf["camera_key"]
        for rec in lf["episodes"]:
            e = rec["episode_index"]
            with reader.open_video(e, key) as vr:
                ours = vr.read(list(range(rec["n_frames"])))
            theirs = frames_from_lerobot(ds, e, key, list(range(rec["n_frames"])))
            np.testing.assert_array_equal(np.asarray(theirs), ours)
            item = ds[int(ds.meta.episodes[e]["dataset_from_index"]) if READS == "v3.0" else 0]
            assert item["task"] == rec["task"]


@pytest.mark.parametrize(
    ("gap_encoding", "refusal"),
    [
        # frame_index jumps over the dropped run (openh-kin's own encoding)
        ("frame_index", r"episode 0: 1 recording gap.*--gap-share 0"),
        # Open-H's converter: frame_index stays 0..T-1, only the timestamp jumps (the default)
        (
            "timestamp",
            r"episode 0: from row \d+ the timestamp is \+[\d.]+ s off row / fps.*--gap-share 0",
        ),
    ],
)
def test_synthetic_leaves_with_gaps_are_refused_unless_allowed(
    tmp_path: Path, gap_encoding: str, refusal: str
) -> None:
    m = make_cohort(
        tmp_path, "main", episodes=3, seed=2, version=READS, resolution=(64, 64),
        episode_frames=(30, 36), gap_share=1.0, gap_encoding=gap_encoding,
    )  # fmt: skip
    for lf in m.leaves:
        with pytest.raises(FormatError, match=refusal):
            load_lerobot_dataset(tmp_path / lf["path"], video_backend="pyav")
    if READS != "v3.0":
        return  # lerobot 0.3.3 refuses timestamp jumps at load even when we allow them
    for lf in m.leaves:
        with pytest.warns(UserWarning, match="timestamp gaps that lerobot cannot serve"):
            ds = load_lerobot_dataset(
                tmp_path / lf["path"], video_backend="pyav", allow_timestamp_gaps=True
            )
        assert len(ds) == lf["n_frames"]
        reader = LeafReader(tmp_path / lf["path"])
        rec = lf["episodes"][0]
        first_gap = rec["gaps"][0]["after_row"]
        with reader.open_video(0, lf["camera_key"]) as vr:
            ours = vr.read(list(range(first_gap + 1)))
        # rows before the first gap are served exactly (after it lerobot's timestamp-based
        # lookup pairs rows with later frames: see tests/io/test_lerobot_interop.py)
        theirs = frames_from_lerobot(ds, 0, lf["camera_key"], list(range(first_gap + 1)))
        np.testing.assert_array_equal(np.asarray(theirs), ours)
