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


@pytest.mark.parametrize("cache", [False, "preload"])
def test_synthetic_main_cohort_states_equal_lerobot(tmp_path: Path, cache: object) -> None:
    """``openh-kin synth --gap-share 0`` leaves: every episode's states, both ways, exactly."""
    from openh_kin.cohorts import get_cohort, parse_episode_key
    from openh_kin.synth import make_cohort

    root = tmp_path / "root"
    make_cohort(
        root,
        "main",
        episodes=9,
        resolution=(64, 64),
        codec="libx264",
        episode_frames=(20, 40),
        gap_share=0.0,
        version=READS,
        seed=11,
        progress=False,
    )
    make_splits(root, "main").save(root / "splits" / "main.json")
    ds = OpenHKinematics(
        root, "main", 1, "all", normalize=False, cache=cache, stats_cache=False, progress=False
    )
    assert ds.cached == (cache == "preload")
    seen = 0
    for spec in get_cohort("main").leaves:
        theirs = lerobot_dataset.LeRobotDataset(
            f"local/{spec.path.rsplit('/', 1)[-1]}", root=root / spec.path, video_backend="pyav"
        )
        hf = theirs.hf_dataset
        ep_col = np.asarray([int(x) for x in hf["episode_index"]])
        for i, key in enumerate(ds.keys):
            leaf, idx = parse_episode_key(key)
            if leaf != spec.path:
                continue
            rows = np.flatnonzero(ep_col == idx)
            sl = hf[int(rows[0]) : int(rows[-1]) + 1]
            state = np.stack([np.asarray(x) for x in sl["observation.state"]])
            ts = np.asarray([float(x) for x in sl["timestamp"]])
            s = ds[i]
            assert s["timestamp_s"].shape == (rows.size,) and int(s["interval_id"].max()) == 0
            np.testing.assert_allclose(s["timestamp_s"].numpy(), ts, atol=1e-6)
            for a in range(2):
                part = state[:, 8 * a : 8 * a + 8]
                np.testing.assert_array_equal(s["position_m"][a].numpy(), part[:, :3])
                q = s["quat_xyzw"][a].numpy()
                same = np.all(q == part[:, 3:7], axis=1) | np.all(q == -part[:, 3:7], axis=1)
                assert same.all()  # signs aligned, rotations identical
                np.testing.assert_array_equal(s["jaw_rad"][a].numpy(), part[:, 7])
            seen += 1
    assert seen == len(ds.keys) == 9
