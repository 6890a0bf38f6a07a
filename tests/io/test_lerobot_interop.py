"""Format compatibility with the real lerobot, proven both ways.

* Leaves written by ``LeafWriter`` load in lerobot's ``LeRobotDataset`` (v2.1 with lerobot 0.3.3,
  v3.0 with lerobot >= 0.4): every row's ``observation.state``, ``action``, timestamps, indices
  and task equal what was written, and decoded frames equal the frames our ``VideoReader``
  decodes from the same file (and are close to the frames that were encoded).
* Datasets created by lerobot's own ``LeRobotDataset.create`` + ``add_frame`` +
  ``save_episode`` (+ ``finalize``) read correctly with ``LeafReader``.

These tests need lerobot and are skipped without it; run them in a separate venv as described
in ``docs/lerobot.md``. Each format runs under the lerobot release that reads it; the other one
is skipped with a reason.
"""

from __future__ import annotations

import importlib.util
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # any hub access must fail fast, never hang

import pytest

lerobot = pytest.importorskip("lerobot")
lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")

import json  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from factories import BuiltLeaf, synthetic_episode  # noqa: E402

from openh_kin.errors import DatasetNotFoundError, FormatError  # noqa: E402
from openh_kin.io.lerobot import LeafReader, LeafWriter  # noqa: E402
from openh_kin.io.lerobot_adapter import (  # noqa: E402
    episode_from_lerobot,
    frames_from_lerobot,
    installed_lerobot_version,
    lerobot_format,
    load_lerobot_dataset,
)
from openh_kin.io.video import VideoReader  # noqa: E402

pytestmark = pytest.mark.lerobot

LeRobotDataset = lerobot_dataset.LeRobotDataset
VERSION = installed_lerobot_version() or str(getattr(lerobot, "__version__", "0"))
READS = lerobot_format(VERSION)
CAM = "observation.images.endoscope.left"
HW = (64, 96)  # SVT-AV1 needs at least 64 pixels a side
LENGTHS = [12, 8, 10]
FPS = 30


def _torchcodec_loads() -> bool:
    if importlib.util.find_spec("torchcodec") is None:
        return False
    try:  # torchcodec needs the system FFmpeg libraries; lerobot falls back to pyav without them
        from torchcodec.decoders import VideoDecoder  # noqa: F401
    except Exception:
        return False
    return True


BACKENDS = [
    "pyav",
    pytest.param(
        "torchcodec",
        marks=pytest.mark.skipif(
            not _torchcodec_loads(), reason="torchcodec not loadable (system FFmpeg libs missing)"
        ),
    ),
]


def _needs(fmt: str) -> None:
    if fmt != READS:
        pytest.skip(
            f"lerobot {VERSION} reads LeRobot {READS}, not {fmt}: run this case in the "
            f"{'lerobot==0.3.3' if fmt == 'v2.1' else 'lerobot>=0.4'} venv (docs/lerobot.md)"
        )


def _written_state(b: BuiltLeaf, e: int) -> np.ndarray:
    """(T, 16) float32 JHU state exactly as LeafWriter stores it (xyzw, psm1 then psm2)."""
    ep = b.episodes[e]
    parts = [
        np.concatenate(
            [ep.arms[a].position_m, ep.arms[a].quat_xyzw, ep.arms[a].jaw_rad[:, None]], 1
        )
        for a in ("psm1", "psm2")
    ]
    return np.concatenate(parts, axis=1).astype(np.float32)


def _frames(n: int, seed: int) -> np.ndarray:
    """(n, H, W, 3) uint8: smooth moving waves and a moving bright square, so each frame stays
    close to itself after AV1 coding (> 30 dB) and far from its neighbours (< 22 dB)."""
    h, w = HW
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.empty((n, h, w, 3), dtype=np.uint8)
    for i in range(n):
        k = i + 7 * seed
        out[i, ..., 0] = 128 + 100 * np.sin(xx / 15 + 0.4 * k)
        out[i, ..., 1] = 128 + 80 * np.cos(yy / 11 - 0.3 * k)
        out[i, ..., 2] = 110 + 60 * np.sin((xx + yy) / 20 + 0.25 * k)
        y0, x0 = (5 * k) % (h - 16), (7 * k) % (w - 16)
        out[i, y0 : y0 + 16, x0 : x0 + 16] = 235
    return out


def _write(path: Path, fmt: str, lengths: list[int], cameras: bool = True) -> BuiltLeaf:
    """A LeafWriter leaf (JHU layout, one AV1 camera) and what was written."""
    episodes, frames = [], {}
    with LeafWriter(
        path, fps=FPS, version=fmt, cameras={CAM: HW} if cameras else None, codec="libsvtav1"
    ) as w:
        for e, n in enumerate(lengths):
            ep = synthetic_episode(
                n, seed=e, fps=FPS, task=("clipping", "dissection")[e % 2], leaf=path.name, index=e
            )
            frames[e] = _frames(n, seed=e)
            w.add_episode(ep, frames={CAM: frames[e]} if cameras else None)
            episodes.append(ep)
    return BuiltLeaf(path, episodes, frames, CAM if cameras else None)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


@pytest.fixture(scope="module")
def our_leaf(tmp_path_factory: pytest.TempPathFactory) -> BuiltLeaf:
    """A LeafWriter leaf in the format the installed lerobot reads: 3 episodes, one AV1 camera."""
    return _write(tmp_path_factory.mktemp("ours") / "leaf", READS, LENGTHS)


# -- (1), (2): LeafWriter -> lerobot --------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_leafwriter_leaf_loads_in_lerobot(our_leaf: BuiltLeaf, fmt: str, backend: str) -> None:
    _needs(fmt)
    b = our_leaf
    ds = load_lerobot_dataset(b.path, video_backend=backend)
    info = ds.meta.info
    assert (info["codebase_version"] if isinstance(info, dict) else info.codebase_version) == fmt
    assert ds.num_episodes == len(LENGTHS)
    assert len(ds) == sum(LENGTHS)
    assert ds.fps == FPS
    reader = LeafReader(b.path)
    row = 0
    for e, n in enumerate(LENGTHS):
        state = _written_state(b, e)
        with reader.open_video(e, CAM) as vr:
            ours = vr.read(list(range(n)))
        for t in range(n):
            item = ds[row]
            np.testing.assert_array_equal(item["observation.state"].numpy(), state[t])
            # LeafWriter's default action is the measured state
            np.testing.assert_array_equal(item["action"].numpy(), state[t])
            assert item["timestamp"].dtype.is_floating_point
            assert float(item["timestamp"]) == float(np.float32(b.episodes[e].timestamp_s[t]))
            assert int(item["frame_index"]) == t
            assert int(item["episode_index"]) == e
            assert int(item["index"]) == row
            assert item["task"] == b.episodes[e].task
            assert item["instruction.text"] == b.episodes[e].task
            assert item["observation.meta.tool.psm1"] == b.episodes[e].tools["psm1"]
            img = item[CAM]
            assert tuple(img.shape) == (3, *HW)
            frame = np.rint(img.numpy() * 255.0).astype(np.uint8).transpose(1, 2, 0)
            # the same bitstream decoded by lerobot and by our VideoReader: identical pixels
            np.testing.assert_array_equal(frame, ours[t])
            # and it is the right frame: close to what was encoded, unlike its neighbours
            src = b.frames[e]
            assert _psnr(frame, src[t]) > 30.0
            if t + 1 < n:
                assert _psnr(frame, src[t]) > _psnr(frame, src[t + 1]) + 8.0
            row += 1


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_episode_from_lerobot_equals_leafreader(our_leaf: BuiltLeaf, fmt: str) -> None:
    _needs(fmt)
    ds = load_lerobot_dataset(our_leaf.path, video_backend="pyav")
    reader = LeafReader(our_leaf.path)
    for e in range(len(LENGTHS)):
        theirs = episode_from_lerobot(ds, e, reader=reader)
        ours = reader.read_episode(e)
        assert theirs.key == ours.key
        assert theirs.provenance["source"] == "lerobot"
        np.testing.assert_array_equal(theirs.timestamp_s, ours.timestamp_s)
        np.testing.assert_array_equal(theirs.frame_index, ours.frame_index)
        np.testing.assert_array_equal(theirs.state8(), ours.state8())
        np.testing.assert_array_equal(theirs.valid, ours.valid)
        assert theirs.intervals == ours.intervals
        assert (theirs.task, dict(theirs.tools)) == (ours.task, dict(ours.tools))
        # and both equal what was written (float32 storage)
        np.testing.assert_array_equal(
            theirs.state8(),
            np.stack(
                [_written_state(our_leaf, e)[:, :8], _written_state(our_leaf, e)[:, 8:]]
            ).astype(np.float64),
        )


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_episode_subset_and_frames_from_lerobot(our_leaf: BuiltLeaf, fmt: str) -> None:
    _needs(fmt)
    ds = load_lerobot_dataset(our_leaf.path, episodes=[1, 2], video_backend="pyav")
    assert len(ds) == LENGTHS[1] + LENGTHS[2]
    reader = LeafReader(our_leaf.path)
    with reader.open_video(2, CAM) as vr:
        ours = vr.read([0, 3, LENGTHS[2] - 1])
    theirs = frames_from_lerobot(ds, 2, CAM, [0, 3, LENGTHS[2] - 1])
    np.testing.assert_array_equal(theirs, ours)
    ep = episode_from_lerobot(ds, 2, reader=reader)
    np.testing.assert_array_equal(ep.state8(), reader.read_episode(2).state8())
    with pytest.raises(DatasetNotFoundError, match="no rows of episode 0"):
        episode_from_lerobot(ds, 0, reader=reader)


def test_missing_video_is_caught_before_lerobot_goes_to_the_hub(tmp_path: Path) -> None:
    """One episode without its mp4: lerobot alone would fall back to the hub; the adapter names
    the file, and ``skip_missing_videos`` loads the complete episodes."""
    b = _write(tmp_path / "leaf", READS, LENGTHS)
    reader = LeafReader(b.path)
    victim = reader.meta(1).videos[CAM].path
    if READS == "v2.1":
        Path(victim).unlink()
        with pytest.raises(DatasetNotFoundError, match=r"episode 1: video observation\.images"):
            load_lerobot_dataset(b.path)
        ds = load_lerobot_dataset(b.path, skip_missing_videos=True, video_backend="pyav")
        assert ds.num_episodes == 2
        assert len(ds) == LENGTHS[0] + LENGTHS[2]
        assert sorted({int(x) for x in ds.hf_dataset["episode_index"]}) == [0, 2]
        last = ds[len(ds) - 1]
        assert int(last["episode_index"]) == 2 and int(last["frame_index"]) == LENGTHS[2] - 1
    else:  # v3.0: one concatenated mp4 holds every episode's frames
        Path(victim).unlink()
        with pytest.raises(DatasetNotFoundError, match="no episode has all its data and video"):
            load_lerobot_dataset(b.path, skip_missing_videos=True)
    # and lerobot itself really does try the hub here (so the check is needed)
    with pytest.raises(Exception, match="(?i)offline|hub|huggingface|connect"):
        LeRobotDataset("local/leaf", root=b.path, video_backend="pyav")


def test_gap_episode_is_not_servable_by_lerobot(tmp_path: Path) -> None:
    """Pin a limit of the format, not of our writer: LeRobot uses ``timestamp`` as the video
    clock, so an episode with a recording gap (frame index and timestamp jump by 4 frames while
    the video holds consecutive frames) cannot be served correctly by lerobot. 0.3.3 refuses the
    leaf at load; >= 0.4 loads it, then silently returns the frame 3 positions later for rows
    after the gap, and raises once the query runs past the end of the video. LeafReader pairs
    video frame i with row i and reports the gap. ``load_lerobot_dataset`` therefore refuses
    such leaves unless told ``allow_timestamp_gaps=True``."""
    lengths = [12, 10]
    episodes, frames = [], {}
    with LeafWriter(tmp_path / "leaf", fps=FPS, version=READS, cameras={CAM: HW}) as w:
        for e, n in enumerate(lengths):
            ep = synthetic_episode(n, seed=e, fps=FPS, gap_after=(4,) if e else (), index=e)
            frames[e] = _frames(n, seed=e)
            w.add_episode(ep, frames={CAM: frames[e]})
            episodes.append(ep)
    reader = LeafReader(tmp_path / "leaf")
    assert reader.read_episode(1).intervals.n_gaps == 1
    # the adapter refuses by default, naming the episode and the fix
    with pytest.raises(FormatError, match=r"episode 1: 1 recording gap .*--gap-share 0"):
        load_lerobot_dataset(tmp_path / "leaf", video_backend="pyav")
    # the gap-free episode loads; the opt-in loads everything, with a warning
    assert (
        load_lerobot_dataset(tmp_path / "leaf", episodes=[0], video_backend="pyav").num_episodes
        == 1
    )
    if READS == "v2.1":
        with (
            pytest.warns(UserWarning, match="episode 1: 1 recording gap"),
            pytest.raises(ValueError, match="timestamps unexpectedly violate the tolerance"),
        ):
            load_lerobot_dataset(tmp_path / "leaf", video_backend="pyav", allow_timestamp_gaps=True)
        return
    with pytest.warns(UserWarning, match="episode 1: 1 recording gap"):
        ds = load_lerobot_dataset(
            tmp_path / "leaf", video_backend="pyav", allow_timestamp_gaps=True
        )
    with reader.open_video(1, CAM) as vr:
        ours = vr.read(list(range(lengths[1])))
    t = 5  # first frame after the gap: timestamp (5 + 3) / fps
    np.testing.assert_array_equal(reader.read_columns(1, ["frame_index"])["frame_index"][t], 8)
    theirs = frames_from_lerobot(ds, 1, CAM, [t])[0]  # silently the frame of row t + 3
    assert not np.array_equal(theirs, ours[t])
    assert _psnr(theirs, frames[1][t + 3]) > 30.0
    # row 7 (frame_index 10) asks for a time past the end of the video
    with pytest.raises(Exception, match="violate the tolerance"):
        frames_from_lerobot(ds, 1, CAM, [7])


def test_other_format_is_refused_with_the_fix(tmp_path: Path) -> None:
    other = "v3.0" if READS == "v2.1" else "v2.1"
    b = _write(tmp_path / "leaf", other, [5], cameras=False)
    with pytest.raises(FormatError, match=r"reads only v\d\.\d; use a venv with lerobot"):
        load_lerobot_dataset(b.path)


# -- (3): lerobot's own writer -> LeafReader ------------------------------------------------------
JHU_NAMES = (
    [f"psm1_pose.position.{c}" for c in "xyz"]
    + [f"psm1_pose.orientation.{c}" for c in "xyzw"]
    + ["psm1_jaw"]
    + [f"psm2_pose.position.{c}" for c in "xyz"]
    + [f"psm2_pose.orientation.{c}" for c in "xyzw"]
    + ["psm2_jaw"]
)
NATIVE_TASKS = ["clip the cystic duct", "dissect the triangle", "clip the cystic duct"]
NATIVE_LENGTHS = [11, 7, 9]


def _native_states(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rng.normal(scale=0.05, size=(n, 16)).astype(np.float32)
    for q in (slice(3, 7), slice(11, 15)):
        v = rng.normal(size=(n, 4))
        s[:, q] = (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)
    s[:, 7] = rng.uniform(-0.3, 1.2, n)
    s[:, 15] = rng.uniform(-0.3, 1.2, n)
    return s


def _add_frame(ds: Any, frame: dict[str, Any], task: str) -> None:
    if READS == "v2.1":  # lerobot 0.3.x: add_frame(frame, task=...)
        ds.add_frame(frame, task=task)
    else:  # lerobot >= 0.4: the task is a key of the frame
        ds.add_frame({**frame, "task": task})


@pytest.fixture(scope="module")
def native(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A dataset written by lerobot's own LeRobotDataset.create (JHU-like features, AV1 video)."""
    root = tmp_path_factory.mktemp("native") / "native"
    features = {
        "observation.state": {"dtype": "float32", "shape": (16,), "names": [JHU_NAMES]},
        "action": {
            "dtype": "float32",
            "shape": (16,),
            "names": [[n.replace("_pose", "_sp").replace("_jaw", "_jaw_sp") for n in JHU_NAMES]],
        },
        "observation.meta.tool.psm1": {"dtype": "string", "shape": (1,), "names": None},
        "observation.meta.tool.psm2": {"dtype": "string", "shape": (1,), "names": None},
        "instruction.text": {"dtype": "string", "shape": (1,), "names": None},
        CAM: {"dtype": "video", "shape": (*HW, 3), "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create(
        "local/native", fps=FPS, features=features, root=root, robot_type="dvrk", use_videos=True
    )
    states, frames = [], []
    for e, (n, task) in enumerate(zip(NATIVE_LENGTHS, NATIVE_TASKS, strict=True)):
        s = _native_states(n, seed=e)
        fr = _frames(n, seed=10 + e)
        for t in range(n):
            _add_frame(
                ds,
                {
                    "observation.state": s[t],
                    "action": s[t] + np.float32(0.001),
                    "observation.meta.tool.psm1": "Large Needle Driver",
                    "observation.meta.tool.psm2": "Debakey Forceps",
                    "instruction.text": task,
                    CAM: fr[t],
                },
                task,
            )
        ds.save_episode()
        states.append(s)
        frames.append(fr)
    finalize: Callable[[], None] | None = getattr(ds, "finalize", None)
    if finalize is not None:  # lerobot >= 0.4: writes the parquet footers
        finalize()
    return {"root": root, "states": states, "frames": frames}


def test_lerobot_created_dataset_reads_with_leafreader(native: dict[str, Any]) -> None:
    reader = LeafReader(native["root"])
    assert reader.info.codebase_version == READS
    assert reader.info.fps == FPS
    assert [m.episode_index for m in reader.episodes] == [0, 1, 2]
    assert [m.length for m in reader.episodes] == NATIVE_LENGTHS
    assert [m.tasks[0] for m in reader.episodes] == NATIVE_TASKS
    assert sorted(reader.tasks.values()) == sorted(set(NATIVE_TASKS))
    assert reader.info.video_keys == (CAM,)
    assert not reader.rejected
    for e, n in enumerate(NATIVE_LENGTHS):
        ep = reader.read_episode(e)
        s = native["states"][e].astype(np.float64)
        assert ep.n_frames == n
        np.testing.assert_array_equal(ep.frame_index, np.arange(n))
        np.testing.assert_allclose(ep.timestamp_s, np.arange(n) / FPS, atol=1e-6)
        assert ep.intervals.n_intervals == 1
        np.testing.assert_array_equal(ep.arms["psm1"].position_m, s[:, 0:3])
        np.testing.assert_array_equal(ep.arms["psm2"].jaw_rad, s[:, 15])
        # unit quaternions stored as float32: renormalised only if off by more than the
        # reader's tolerance, so they match to float32 precision
        np.testing.assert_allclose(ep.arms["psm1"].quat_xyzw, s[:, 3:7], atol=1e-6)
        np.testing.assert_allclose(ep.arms["psm2"].quat_xyzw, s[:, 11:15], atol=1e-6)
        assert ep.task == NATIVE_TASKS[e]
        assert dict(ep.tools) == {"psm1": "Large Needle Driver", "psm2": "Debakey Forceps"}
        cols = reader.read_columns(e, ["action", "index", "task_index"])
        np.testing.assert_array_equal(cols["action"], native["states"][e] + np.float32(0.001))
        start = sum(NATIVE_LENGTHS[:e])
        np.testing.assert_array_equal(cols["index"], np.arange(start, start + n))
        with reader.open_video(e, CAM) as vr:
            assert len(vr) == n
            ours = vr.read(list(range(n)))
        src = native["frames"][e]
        for t in range(n):
            assert _psnr(ours[t], src[t]) > 30.0
            if t + 1 < n:
                assert _psnr(ours[t], src[t]) > _psnr(ours[t], src[t + 1]) + 8.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_lerobot_created_frames_equal_lerobot_decoding(
    native: dict[str, Any], backend: str
) -> None:
    ds = load_lerobot_dataset(native["root"], video_backend=backend)
    reader = LeafReader(native["root"])
    for e, n in enumerate(NATIVE_LENGTHS):
        theirs = frames_from_lerobot(ds, e, CAM)
        with reader.open_video(e, CAM) as vr:
            ours = vr.read(list(range(n)))
        np.testing.assert_array_equal(theirs, ours)
        conv = episode_from_lerobot(ds, e, reader=reader)
        np.testing.assert_array_equal(conv.state8(), reader.read_episode(e).state8())


def test_lerobot_created_meta_files_are_what_leafreader_expects(native: dict[str, Any]) -> None:
    """Pin the on-disk layout lerobot writes, so a lerobot change shows up here first."""
    root: Path = native["root"]
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == READS
    assert info["features"][CAM]["info"]["video.codec"] == "av1"
    if READS == "v2.1":
        assert (root / "meta" / "episodes_stats.jsonl").is_file()
        assert (root / "videos" / "chunk-000" / CAM / "episode_000002.mp4").is_file()
    else:
        assert (root / "meta" / "tasks.parquet").is_file()
        mp4 = root / "videos" / CAM / "chunk-000" / "file-000.mp4"
        reader = LeafReader(root)
        # episodes concatenated in one mp4; episode k starts where k-1 ended
        refs = [m.videos[CAM] for m in reader.episodes]
        assert {Path(r.path) for r in refs} == {mp4}
        starts = [r.from_timestamp_s for r in refs]
        np.testing.assert_allclose(starts, np.cumsum([0, *NATIVE_LENGTHS[:-1]]) / FPS, atol=1e-9)
        with VideoReader(mp4, fps=FPS) as whole:
            assert len(whole) == sum(NATIVE_LENGTHS)


# -- image statistics: the same sampling as lerobot's compute_stats --------------------------------
@pytest.mark.parametrize(("n", "hw"), [(134, (180, 320)), (30, (64, 96)), (600, (90, 160))])
def test_image_stats_match_lerobot_compute_stats(n: int, hw: tuple[int, int]) -> None:
    """lerobot's own functions (sample_indices, auto_downsample_height_width, get_feature_stats)
    on the same frames give the stats LeafWriter writes: the same frames, pixels and counts
    (0.6's quantiles are histogram estimates: equal within its 5000-bin resolution)."""
    from lerobot.datasets import compute_stats as cs

    from openh_kin.io.leaf_stats import ImageStats

    rng = np.random.default_rng(n)
    frames = rng.integers(0, 256, size=(n, *hw, 3), dtype=np.uint8)
    frames[..., 1] //= 2
    ours = ImageStats(n)
    for f in frames:
        ours.add(f)
    st = ours.stats(quantiles=READS == "v3.0")
    chw = [
        cs.auto_downsample_height_width(frames[i].transpose(2, 0, 1)) for i in cs.sample_indices(n)
    ]
    theirs = cs.get_feature_stats(np.stack(chw), axis=(0, 2, 3), keepdims=True)
    theirs = {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in theirs.items()}
    assert st["count"] == theirs["count"].tolist()
    # 0.3.3 computes in float64 (agrees to rounding); >= 0.5 accumulates the mean of squares in
    # float32, which puts its std ~1e-3 off the exact value (checked: ours equals numpy float64)
    loose = READS == "v3.0"
    exact = 1e-6 if loose else 1e-10  # lerobot's float32 (or float64) values / 255
    tol = {
        "min": exact,
        "max": exact,
        "mean": 1e-4 if loose else 1e-10,
        "std": 5e-3 if loose else 1e-10,
    }
    for key, rtol in tol.items():
        np.testing.assert_allclose(np.asarray(st[key]), theirs[key], rtol=rtol, err_msg=key)
    for key in ("q01", "q10", "q50", "q90", "q99"):
        if READS == "v3.0":
            np.testing.assert_allclose(np.asarray(st[key]), theirs[key], atol=2e-4, err_msg=key)
        else:  # lerobot 0.3.3 writes no quantiles
            assert key not in st and key not in theirs
