"""Leaves converted by ``openh_kin.convert`` load in lerobot >= 0.4 (LeRobot v3.0).

The source is the quirky synthetic v2.1 cohort (every quirk of ``openh_kin.synth.QUIRKS``, with
recording gaps), which lerobot 0.4+ cannot open at all (v2.1) and which lerobot 0.3.3 refuses
(float32 epoch clock, gaps). After ``convert(..., to="v3.0")``, ``LeRobotDataset`` returns for
every row the state that :class:`LeafReader` reads from the *source* after its repairs, and the
frame of that row bit-identical to our decoder's frame of the source episode.

Skipped without lerobot; run it in the lerobot venv as described in ``docs/lerobot.md``.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # any hub access must fail fast, never hang

import pytest

lerobot = pytest.importorskip("lerobot")
pytest.importorskip("lerobot.datasets.lerobot_dataset")

from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from openh_kin.convert import convert, read_record  # noqa: E402
from openh_kin.io.lerobot import LeafReader  # noqa: E402
from openh_kin.io.lerobot_adapter import (  # noqa: E402
    installed_lerobot_version,
    lerobot_format,
    load_lerobot_dataset,
)
from openh_kin.synth import QUIRKS, make_cohort  # noqa: E402

pytestmark = pytest.mark.lerobot

VERSION = installed_lerobot_version() or str(getattr(lerobot, "__version__", "0"))
CAM = "observation.images.endoscope.left"

if lerobot_format(VERSION) != "v3.0":
    pytest.skip(
        f"lerobot {VERSION} reads LeRobot v2.1; converted v3.0 leaves need lerobot >= 0.4",
        allow_module_level=True,
    )


@pytest.fixture(scope="module")
def converted(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    base = tmp_path_factory.mktemp("lerobot-convert")
    src = base / "src"
    make_cohort(
        src, "main", episodes=7, resolution=(64, 64), episode_frames=(24, 36), quirks=QUIRKS[:5],
        seed=3, gap_share=0.5, gap_frames=(2, 4),
        gap_encoding="frame_index",  # gaps survive float32_epoch only where frame_index jumps
        # QUIRKS[:5]: missing_video_batch re-encodes PNG frames (lossy), which the bit-identity
        # checks here cannot take; tests/test_convert.py tests it on its own
    )  # fmt: skip
    report = convert(src, base / "v3", to="v3.0")
    return {"src": src, "out": base / "v3", "report": report}


def _leaves(converted: dict[str, Any]) -> list[Path]:
    return [r.target for r in converted["report"].leaves]


@pytest.mark.parametrize("backend", ["pyav"])
def test_converted_quirky_leaves_load_with_repaired_states_and_identical_frames(
    converted: dict[str, Any], backend: str
) -> None:
    assert len(_leaves(converted)) == 2
    gaps = 0
    for target in _leaves(converted):
        rel = target.relative_to(converted["out"])
        src = LeafReader(converted["src"] / rel)
        rec = read_record(target)
        ds = load_lerobot_dataset(target, video_backend=backend)
        assert ds.num_episodes == len(rec["episodes"])
        assert len(ds) == sum(e["frames"] for e in rec["episodes"])
        row = 0
        for e in rec["episodes"]:
            ep = src.read_episode(e["source_episode_index"])
            gaps += ep.intervals.n_gaps
            # (A, T, 8) -> (T, 16): psm1 then psm2, as the JHU observation.state stores them
            state = ep.state8().transpose(1, 0, 2).reshape(ep.n_frames, 16).astype(np.float32)
            with src.open_video(e["source_episode_index"], CAM) as vr:
                ours = vr.read(list(range(ep.n_frames)))
            for t in range(ep.n_frames):
                item = ds[row]
                np.testing.assert_array_equal(item["observation.state"].numpy(), state[t])
                assert int(item["episode_index"]) == e["episode_index"]
                assert int(item["index"]) == row
                assert item["task"] == ep.task
                frame = np.rint(item[CAM].numpy() * 255.0).astype(np.uint8).transpose(1, 2, 0)
                np.testing.assert_array_equal(frame, ours[t])
                row += 1
    assert gaps >= 1


def test_png_served_episodes_converted_to_v3_load_in_lerobot(tmp_path: Path) -> None:
    """missing_video_batch: the episodes encoded from PNG frames load like the others."""
    make_cohort(
        tmp_path / "src", "cao", episodes=14, resolution=(64, 48), episode_frames=(16, 20),
        quirks=["missing_video_batch"], gap_share=0.0, seed=4, codec="mpeg4",
    )  # fmt: skip
    [lc] = convert(tmp_path / "src", tmp_path / "v3", to="v3.0").leaves
    assert lc.episodes == 14 and lc.repair_counts == {"video_encoded_from_images": 2}
    ds = load_lerobot_dataset(lc.target, video_backend="pyav")
    ours = LeafReader(lc.target)
    assert ds.num_episodes == 14
    row = 0
    for e in range(14):
        ep = ours.read_episode(e)
        state = ep.state8().transpose(1, 0, 2).reshape(ep.n_frames, 16).astype(np.float32)
        with ours.open_video(e, CAM) as vr:
            frames = vr.read(list(range(ep.n_frames)))
        for t in range(ep.n_frames):
            item = ds[row]
            np.testing.assert_array_equal(item["observation.state"].numpy(), state[t])
            frame = np.rint(item[CAM].numpy() * 255.0).astype(np.uint8).transpose(1, 2, 0)
            np.testing.assert_array_equal(frame, frames[t])
            row += 1
