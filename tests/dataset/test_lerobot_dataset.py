"""OpenHKinematics against the real lerobot: the same states (and frames) as ``LeRobotDataset``.

A gap-free LeafWriter leaf in the format the installed lerobot reads is opened both ways: through
``OpenHKinematics`` (a one-leaf cohort, whole episodes, no normalisation) and through lerobot's
``LeRobotDataset(..., video_backend="pyav")``. Every frame's state, timestamp and decoded image
must agree. Skipped without lerobot; run it in a lerobot venv as described in docs/lerobot.md.
"""

from __future__ import annotations

import json
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # any hub access must fail fast, never hang

import pytest

lerobot = pytest.importorskip("lerobot")
lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from factories import synthetic_episode  # noqa: E402

from openh_kin.dataset import OpenHKinematics  # noqa: E402
from openh_kin.io.lerobot import LeafWriter  # noqa: E402
from openh_kin.io.lerobot_adapter import installed_lerobot_version, lerobot_format  # noqa: E402
from openh_kin.splits import make_splits  # noqa: E402

pytestmark = pytest.mark.lerobot

VERSION = installed_lerobot_version() or str(getattr(lerobot, "__version__", "0"))
READS = lerobot_format(VERSION)
CAM = "observation.images.endoscope.left"
HW = (64, 96)  # SVT-AV1 needs at least 64 pixels a side
LENGTHS = [12, 8, 10]
LEAF = "Surgical/test/interop"


def _frames(n: int, seed: int) -> np.ndarray:
    h, w = HW
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.empty((n, h, w, 3), dtype=np.uint8)
    for i in range(n):
        k = i + 7 * seed
        out[i, ..., 0] = 128 + 100 * np.sin(xx / 15 + 0.4 * k)
        out[i, ..., 1] = 128 + 80 * np.cos(yy / 11 - 0.3 * k)
        out[i, ..., 2] = 110 + 60 * np.sin((xx + yy) / 20 + 0.25 * k)
    return out


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An Open-H-style root with one gap-free leaf, a one-leaf cohort file and its splits."""
    base = tmp_path_factory.mktemp("interop")
    with LeafWriter(base / LEAF, fps=30, version=READS, cameras={CAM: HW}, codec="libsvtav1") as w:
        for e, n in enumerate(LENGTHS):
            ep = synthetic_episode(n, seed=e, task="clipping", leaf="interop", index=e)
            w.add_episode(ep, frames={CAM: _frames(n, e)})
    cohort = {
        "name": "interop",
        "policy": "kfold",
        "n_folds": 3,
        "val_every": 2,
        "grouping": "episode",
        "balance": "none",
        "camera_key": CAM,
        "leaves": [{"path": LEAF, "stratum": "interop"}],
        "episode_manifest": None,
    }
    (base / "interop.json").write_text(json.dumps(cohort))
    make_splits(base, str(base / "interop.json")).save(base / "splits" / "interop.json")
    return base


def test_openhkinematics_equals_lerobot_dataset(root: Path) -> None:
    ds = OpenHKinematics(
        root,
        str(root / "interop.json"),
        1,
        "all",
        normalize=False,
        with_frames=True,
        stats_cache=False,
        progress=False,
    )
    theirs = lerobot_dataset.LeRobotDataset("local/interop", root=root / LEAF, video_backend="pyav")
    assert len(theirs) == sum(LENGTHS) and len(ds) == len(LENGTHS)
    starts = np.concatenate([[0], np.cumsum(LENGTHS)])
    for i in range(len(ds)):
        s = ds[i]
        e = s["episode_index"]
        n = LENGTHS[e]
        assert s["timestamp_s"].shape == (n,) and int(s["interval_id"].max()) == 0
        for t in range(n):
            item = theirs[int(starts[e] + t)]
            assert int(item["episode_index"]) == e and int(item["frame_index"]) == t
            state = item["observation.state"].numpy()  # JHU layout: psm1 then psm2, each p q jaw
            for a in range(2):
                part = state[8 * a : 8 * a + 8]
                np.testing.assert_array_equal(s["position_m"][a, t].numpy(), part[:3])
                q = s["quat_xyzw"][a, t].numpy()
                # our samples align quaternion signs (same rotation): q == +-theirs exactly
                assert np.array_equal(q, part[3:7]) or np.array_equal(q, -part[3:7])
                assert float(s["jaw_rad"][a, t]) == float(part[7])
            assert abs(float(s["timestamp_s"][t]) - float(item["timestamp"])) < 1e-6
            frame = np.rint(item[CAM].numpy() * 255.0).astype(np.uint8).transpose(1, 2, 0)
            np.testing.assert_array_equal(s["frames"][t].numpy(), frame)
