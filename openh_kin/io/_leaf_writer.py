"""Write LeRobot leaves (v2.1, the Open-H default, and v3.0) that lerobot loads.

The writer follows the rules of ``reference/LEROBOT_FORMAT.md``: data files in sorted path
order with ``index`` equal to the global row position, episodes ``0..N-1`` in call order,
``timestamp`` float32, the default features, ``info.json`` keys per version, features with
``dtype``/``shape``/``names`` and a video ``info`` block, the per-version episode, task and
stats tables, and (v3.0) one row group per episode and one concatenated mp4 per camera whose
presentation times stay continuous across episodes. The JHU layout uses the real feature names
(``observation.state`` with nested ``names``); the Hamlyn layout uses
``observation.state.left_arm_cartesian`` (PSM2) and ``right_arm_cartesian`` (PSM1).

Videos are encoded per episode, either here (``frames=``) or beforehand, e.g. in worker
processes, through :meth:`LeafWriter.video_spec` (``videos=``); v3.0 joins each camera's
episode files by stream copy at :meth:`LeafWriter.close`. Camera statistics sample frames as
lerobot does (:func:`image_sample_indices`, :func:`image_downsample_step`) and are exact for the
sampled pixels (:class:`ImageStats`).

Everything is written into a hidden staging folder next to the target and renamed into place
by :meth:`LeafWriter.close`, so a leaf appears whole or not at all (each file is therefore also
written atomically); an existing leaf is replaced only with ``force=True``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from openh_kin.episode import ARMS, Episode
from openh_kin.errors import FormatError, OpenHError, OutputExistsError

from ._columns import to_numpy
from ._leaf_meta import LeafInfo, format_template, read_info

if TYPE_CHECKING:
    from openh_kin.io.video import VideoInfo

__all__ = [
    "EncodedVideo",
    "ImageStats",
    "LeafWriter",
    "VideoSpec",
    "image_downsample_step",
    "image_sample_indices",
]

V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = ("q01", "q10", "q50", "q90", "q99")
JHU_CAMERAS = {
    "observation.images.endoscope.left": (540, 960),
    "observation.images.endoscope.right": (540, 960),
    "observation.images.wrist.left": (480, 640),
    "observation.images.wrist.right": (480, 640),
}
HAMLYN_LEFT = "observation.state.left_arm_cartesian"
HAMLYN_RIGHT = "observation.state.right_arm_cartesian"
_CODEC_NAMES = {"libsvtav1": "av1", "libaom-av1": "av1", "libdav1d": "av1", "libx264": "h264"}


def jhu_state_names(quat_order: str = "xyzw", *, action: bool = False) -> list[str]:
    """The 16 JHU names: ``psm1_pose.position.x`` ... ``psm1_jaw``, then psm2 (or ``_sp``)."""
    out = []
    for arm in ARMS:
        base = f"{arm}_sp" if action else f"{arm}_pose"
        out += [f"{base}.position.{a}" for a in "xyz"]
        out += [f"{base}.orientation.{c}" for c in quat_order]
        out.append(f"{arm}_jaw_sp" if action else f"{arm}_jaw")
    return out


def hamlyn_names(quat_order: str = "xyzw") -> list[str]:
    """The 8 Hamlyn element names: ``x y z`` then ``q<c>`` in stored order, then ``gripper``."""
    return ["x", "y", "z", *(f"q{c}" for c in quat_order), "gripper"]


def _stored_state8(ep: Episode, arm: str, order: str) -> NDArray[np.float64]:
    st = ep.arms[arm]
    perm = ["xyzw".index(c) for c in order]
    return np.concatenate([st.position_m, st.quat_xyzw[:, perm], st.jaw_rad[:, None]], axis=1)


def _vector(values: NDArray[Any], dtype: Any) -> pa.Array:
    v = np.ascontiguousarray(values, dtype=dtype)
    if v.ndim == 1:
        return pa.array(v)
    return pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), int(v.shape[1]))


def _stats(values: NDArray[Any], *, quantiles: bool) -> dict[str, list[Any]]:
    """LeRobot per-feature stats over axis 0 of ``(T,)`` or ``(T, D)`` values."""
    v = np.asarray(values, dtype=np.float64)
    v = v.reshape(v.shape[0], -1)
    out: dict[str, list[Any]] = {
        "min": v.min(axis=0).tolist(),
        "max": v.max(axis=0).tolist(),
        "mean": v.mean(axis=0).tolist(),
        "std": v.std(axis=0).tolist(),
        "count": [int(v.shape[0])],
    }
    if quantiles:
        qs = np.quantile(v, QUANTILES, axis=0)
        for key, row in zip(QUANTILE_KEYS, qs, strict=True):
            out[key] = row.tolist()
    return out


IMAGE_STATS_MIN_SAMPLES = 100
"""Episodes shorter than this sample every frame for image statistics (lerobot's minimum)."""
IMAGE_STATS_MAX_SAMPLES = 10_000
IMAGE_STATS_POWER = 0.75
IMAGE_STATS_TARGET_SIZE = 150
IMAGE_STATS_DOWNSAMPLE_FROM = 300


def image_sample_indices(n_frames: int) -> NDArray[np.int64]:
    """Frames of an episode whose pixels enter its image statistics (lerobot's choice).

    ``k = n_frames`` below 100 frames, else ``max(100, min(int(n_frames ** 0.75), 10000))``
    frames, at ``round(linspace(0, n_frames - 1, k))`` (numpy rounding: half to even), as
    ``lerobot.datasets.compute_stats.sample_indices`` (0.3.3 and 0.6.1). E.g. 134 frames ->
    100 samples, 1000 -> 177, 10000 -> 1000.

    Raises:
        FormatError: ``n_frames < 1``.
    """
    n = int(n_frames)
    if n < 1:
        raise FormatError(f"n_frames={n_frames}: an episode needs at least one frame")
    lo = min(IMAGE_STATS_MIN_SAMPLES, n)
    k = max(lo, min(int(n**IMAGE_STATS_POWER), IMAGE_STATS_MAX_SAMPLES))
    return np.round(np.linspace(0, n - 1, k)).astype(np.int64)


def image_downsample_step(height: int, width: int) -> int:
    """Pixel stride of the sampled frames (lerobot's ``auto_downsample_height_width``).

    1 when both sides are below 300 pixels, else ``int(long side / 150)`` (``int(width / 150)``
    when ``width > height``, else ``int(height / 150)``): every ``step``-th row and column is
    used, so 320x180 -> 160x90 and 960x540 -> 160x90.
    """
    if max(width, height) < IMAGE_STATS_DOWNSAMPLE_FROM:
        return 1
    side = width if width > height else height
    return max(1, int(side / IMAGE_STATS_TARGET_SIZE))


class ImageStats:
    """Per-channel statistics of one episode's frames of one camera, as LeRobot stores them.

    Frames are fed in order with :meth:`add`; the frames at :func:`image_sample_indices`
    are downsampled by :func:`image_downsample_step` and their pixels counted in a
    ``(3, 256)`` histogram per channel (RGB), which is all that is kept: the statistics
    are then exact for those pixels (min, max, mean, population std, and ``numpy.quantile``'s
    linear-interpolation quantiles), divided by 255, shape ``(3, 1, 1)``; ``count`` is the
    number of sampled frames. This is lerobot's sampling; lerobot >= 0.5 estimates the
    quantiles from a 5000-bin histogram of the float values, so its quantiles can differ from
    these exact ones by about 1/5000 of the value range. The object is small and picklable
    (worker processes compute it next to the encoder, see :meth:`VideoSpec.encode`).

    Args:
        n_frames: The episode's frame count (decides the sampled frames).
    """

    def __init__(self, n_frames: int) -> None:
        self.n_frames = int(n_frames)
        wanted, reps = np.unique(image_sample_indices(self.n_frames), return_counts=True)
        self._wanted = wanted
        self._reps = reps
        self._next = 0
        self._seen = 0
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.n_sampled = 0

    def add(self, frame: NDArray[np.uint8]) -> None:
        """Feed the next frame, ``(H, W, 3)`` uint8 RGB."""
        k = self._next
        if k < self._wanted.size and self._seen == self._wanted[k]:
            h, w = frame.shape[:2]
            s = image_downsample_step(h, w)
            px = np.ascontiguousarray(frame[::s, ::s]).reshape(-1, 3).astype(np.intp)
            px += np.array([0, 256, 512], dtype=np.intp)
            counts = np.bincount(px.ravel(), minlength=768).reshape(3, 256)
            reps = int(self._reps[k])
            self.hist += counts * reps
            self.n_sampled += reps
            self._next += 1
        self._seen += 1

    def stats(self, *, quantiles: bool) -> dict[str, list[Any]]:
        """The LeRobot stats dict of the sampled pixels.

        ``min max mean std`` (and ``q01 .. q99``) as ``(3, 1, 1)`` lists in ``[0, 1]``,
        ``count`` as ``[n_sampled]``.

        Raises:
            FormatError: fewer frames were fed than the sampled indices need.
        """
        if self.n_sampled == 0 or self._next < self._wanted.size:
            raise FormatError(
                f"image statistics: {self._seen} frames were given for an episode of "
                f"{self.n_frames}; every frame must be fed"
            )
        values = np.arange(256, dtype=np.float64)
        total = self.hist.sum(axis=1).astype(np.float64)
        nonzero = self.hist > 0
        lo = np.argmax(nonzero, axis=1).astype(np.float64)
        hi = 255.0 - np.argmax(nonzero[:, ::-1], axis=1)
        mean = (self.hist * values).sum(axis=1) / total
        var = (self.hist * (values[None, :] - mean[:, None]) ** 2).sum(axis=1) / total
        raw: dict[str, NDArray[np.float64]] = {
            "min": lo,
            "max": hi,
            "mean": mean,
            "std": np.sqrt(var),
        }
        if quantiles:
            cum = np.cumsum(self.hist, axis=1)
            for key, q in zip(QUANTILE_KEYS, QUANTILES, strict=True):
                raw[key] = np.array([_hist_quantile(cum[c], q) for c in range(3)], dtype=np.float64)
        out: dict[str, list[Any]] = {
            k: (v / 255.0).reshape(3, 1, 1).tolist() for k, v in raw.items()
        }
        out["count"] = [int(self.n_sampled)]
        return out


def _hist_quantile(cum: NDArray[np.int64], q: float) -> float:
    """``numpy.quantile(x, q)`` (linear method) from cumulative counts.

    ``cum[v]`` is the number of values ``<= v`` (values are the integers 0..255).
    """
    n = int(cum[-1])
    pos = q * (n - 1)
    k = math.floor(pos)
    frac = pos - k
    a = int(np.searchsorted(cum, k, side="right"))
    if frac == 0.0:
        return float(a)
    b = int(np.searchsorted(cum, k + 1, side="right"))
    return float(a + frac * (b - a))


@dataclass(frozen=True)
class VideoSpec:
    """How a :class:`LeafWriter` encodes one camera's per-episode videos (picklable).

    Get it from :meth:`LeafWriter.video_spec` and send it to worker processes: there
    :meth:`encode` writes an episode's video and image statistics, and the main process hands
    the result to :meth:`LeafWriter.add_episode` (``videos=``), which checks and moves it into
    the leaf. Encoding thus runs in parallel while the writer stays the only code that knows
    the leaf layout.

    Attributes:
        key: Camera (video feature) name.
        fps: Leaf frame rate, frames per second.
        height: Frame height in pixels.
        width: Frame width in pixels.
        codec: Encoder name given to the writer (see :func:`openh_kin.io.video.resolve_encoder`).
    """

    key: str
    fps: float
    height: int
    width: int
    codec: str

    def encode(
        self,
        path: str | os.PathLike[str],
        frames: Iterable[NDArray[np.uint8]],
        *,
        n_frames: int,
        threads: int | None = None,
        force: bool = False,
    ) -> EncodedVideo:
        """Encode one episode's frames into ``path`` and collect its image statistics.

        Args:
            path: The mp4 to write (anywhere; ``add_episode`` moves it into the leaf).
            frames: ``(height, width, 3)`` uint8 RGB frames, exactly ``n_frames`` of them.
            n_frames: The episode's row count.
            threads: Encoder threads (``None``: the encoder's choice; 1 in worker processes).
            force: Replace an existing ``path``.

        Returns:
            The :class:`EncodedVideo` to pass to :meth:`LeafWriter.add_episode`.

        Raises:
            FormatError: a frame has the wrong shape or dtype, or the count is not
                ``n_frames`` (nothing is left at ``path``).
            VideoError: the encoder fails.
        """
        from openh_kin.io.video import encode_video

        img = ImageStats(n_frames)
        where = f"camera {self.key}"
        counted = _checked_frames(frames, (self.height, self.width), img, where)
        info = encode_video(
            path, counted, fps=self.fps, codec=self.codec, threads=threads, force=force
        )
        if counted.count != n_frames:
            Path(path).unlink(missing_ok=True)
            raise FormatError(f"{where}: {counted.count} frames given for {n_frames} rows")
        return EncodedVideo(spec=self, path=Path(path), n_frames=n_frames, info=info, stats=img)


@dataclass(frozen=True)
class EncodedVideo:
    """One episode's video of one camera, encoded by :meth:`VideoSpec.encode`.

    Attributes:
        spec: The settings it was encoded with (must equal the writer's).
        path: The mp4 file (moved into the leaf by :meth:`LeafWriter.add_episode`).
        n_frames: Frames it holds (the episode's rows).
        info: Its :class:`~openh_kin.io.video.VideoInfo` right after encoding.
        stats: Its :class:`ImageStats`.
    """

    spec: VideoSpec
    path: Path
    n_frames: int
    info: VideoInfo
    stats: ImageStats


class _CheckedFrames:
    """Iterate frames, checking shape and dtype, feeding image stats and counting."""

    def __init__(
        self,
        frames: Iterable[NDArray[np.uint8]],
        hw: tuple[int, int],
        img: ImageStats,
        where: str,
    ) -> None:
        self._it = iter(frames)
        self._shape = (*hw, 3)
        self._img = img
        self._where = where
        self.count = 0

    def __iter__(self) -> _CheckedFrames:
        return self

    def __next__(self) -> NDArray[np.uint8]:
        a = np.asarray(next(self._it))
        if a.shape != self._shape or a.dtype != np.uint8:
            raise FormatError(
                f"{self._where}: frame {self.count} has shape {a.shape} dtype {a.dtype}, "
                f"expected {self._shape} uint8"
            )
        self._img.add(a)
        self.count += 1
        return a


def _checked_frames(
    frames: Iterable[NDArray[np.uint8]], hw: tuple[int, int], img: ImageStats, where: str
) -> _CheckedFrames:
    return _CheckedFrames(frames, hw, img, where)


def _aggregate(stats: list[dict[str, list[Any]]]) -> dict[str, list[Any]]:
    """Combine per-episode stats: exact min/max/mean/std; count-weighted quantiles (as LeRobot)."""
    counts = np.array([s["count"][0] for s in stats], dtype=np.float64)
    total = counts.sum()
    w = counts / total
    shape = np.asarray(stats[0]["mean"]).shape
    means = np.stack([np.asarray(s["mean"], dtype=np.float64) for s in stats])
    stds = np.stack([np.asarray(s["std"], dtype=np.float64) for s in stats])
    wb = w.reshape((-1,) + (1,) * len(shape))
    mean = (wb * means).sum(axis=0)
    var = (wb * (stds**2 + (means - mean) ** 2)).sum(axis=0)
    out: dict[str, list[Any]] = {
        "min": np.min(np.stack([np.asarray(s["min"]) for s in stats]), axis=0).tolist(),
        "max": np.max(np.stack([np.asarray(s["max"]) for s in stats]), axis=0).tolist(),
        "mean": mean.tolist(),
        "std": np.sqrt(var).tolist(),
        "count": [int(total)],
    }
    for key in QUANTILE_KEYS:
        if key in stats[0]:
            qs = np.stack([np.asarray(s[key], dtype=np.float64) for s in stats])
            out[key] = (wb * qs).sum(axis=0).tolist()
    return out


def _move(src: Path, dst: Path) -> None:
    """Rename ``src`` onto ``dst`` (copy and delete across file systems)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.replace(src, dst)
    except OSError:
        shutil.move(src, dst)


def _json_text(obj: Any) -> str:
    return json.dumps(obj, indent=4, ensure_ascii=False) + "\n"


class LeafWriter:
    """Write a leaf from :class:`~openh_kin.episode.Episode` objects and RGB frames.

    Use as a context manager (``close`` on success, discard on an exception)::

        with LeafWriter(out / "cholecystectomy", cameras={"observation.images.endoscope.left":
                        (240, 320)}) as w:
            w.add_episode(episode, frames={"observation.images.endoscope.left": frames})

    Args:
        path: Leaf folder to create.
        fps: Frame rate written to ``info.json`` (integers are written as ``int``).
        version: ``"v2.1"`` (Open-H's format) or ``"v3.0"``.
        robot_type: ``info.json`` ``robot_type``.
        layout: ``"jhu"`` (``observation.state`` float32[16], ``action``, tool and instruction
            columns) or ``"hamlyn"`` (``left_arm_cartesian`` = PSM2 and
            ``right_arm_cartesian`` = PSM1, float32[8] each).
        cameras: ``{video_key: (H, W)}``; ``None`` writes no video features.
        codec: Encoder for the mp4 files (``libsvtav1`` as lerobot 0.3.3; ``libx264`` works).
        force: Replace an existing leaf at ``path``.
        with_modality: Also write GR00T-style ``meta/modality.json``.
        quat_order: Stored quaternion order (``"xyzw"`` as Open-H JHU, or ``"wxyz"``); the
            feature names say which.
        chunks_size: Episodes (v2.1) or files (v3.0) per chunk folder.
        data_path: v2.1 data template override (e.g. the SMARTS ``data/case-{episode_chunk:03d}/
            episode_{episode_index:06d}.parquet``); ``video_path`` likewise.
        data_files_size_in_mb: v3.0 size after which a new data file is started.
        video_files_size_in_mb: v3.0 value written to ``info.json`` (one mp4 per camera is
            written whatever its size).

    Raises:
        OutputExistsError: ``path`` exists and ``force`` is false.
        FormatError: an invalid ``version``, ``layout`` or ``quat_order``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        fps: float = 30.0,
        version: str = "v2.1",
        robot_type: str = "dvrk",
        layout: str = "jhu",
        cameras: Mapping[str, tuple[int, int]] | None = None,
        codec: str = "libsvtav1",
        force: bool = False,
        with_modality: bool = True,
        quat_order: str = "xyzw",
        chunks_size: int = 1000,
        data_path: str | None = None,
        video_path: str | None = None,
        data_files_size_in_mb: int = 100,
        video_files_size_in_mb: int = 200,
    ) -> None:
        if version not in ("v2.1", "v3.0"):
            raise FormatError(f"version={version!r}: LeafWriter writes 'v2.1' or 'v3.0'")
        if layout not in ("jhu", "hamlyn"):
            raise FormatError(f"layout={layout!r}: expected 'jhu' or 'hamlyn'")
        if quat_order not in ("xyzw", "wxyz"):
            raise FormatError(f"quat_order={quat_order!r}: expected 'xyzw' or 'wxyz'")
        if not (math.isfinite(fps) and fps > 0):
            raise FormatError(f"fps={fps!r} must be finite and > 0")
        if chunks_size < 1:
            raise FormatError(f"chunks_size={chunks_size} must be >= 1")
        self.path = Path(path).expanduser()
        if self.path.exists() and not force:
            raise OutputExistsError(
                f"{self.path} already exists; pass force=True (--force) to replace the leaf"
            )
        self.force = force
        self.fps = float(fps)
        self.version = version
        self.robot_type = robot_type
        self.layout = layout
        self.cameras = dict(cameras or {})
        for key, hw in self.cameras.items():
            if "/" in key or len(hw) != 2 or min(hw) <= 0:
                raise FormatError(f"camera {key!r}: expected a name without '/' and (H, W) > 0")
        self.codec = codec
        self.with_modality = with_modality
        self.quat_order = quat_order
        self.chunks_size = int(chunks_size)
        v3 = version == "v3.0"
        self.data_path = data_path or (V30_DATA_PATH if v3 else V21_DATA_PATH)
        self.video_path = video_path or (V30_VIDEO_PATH if v3 else V21_VIDEO_PATH)
        self.data_files_size_in_mb = int(data_files_size_in_mb)
        self.video_files_size_in_mb = int(video_files_size_in_mb)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stage = Path(
            tempfile.mkdtemp(prefix=f".{self.path.name}.writing-", dir=self.path.parent)
        )
        self._episodes: list[dict[str, Any]] = []
        self._tasks: dict[str, int] = {}
        self._n_frames = 0
        self._schema: pa.Schema | None = None
        self._features: dict[str, dict[str, Any]] = {}
        self._extra_specs: dict[str, tuple[str, tuple[int, ...]]] = {}
        self._has_action = False
        self._video_info: dict[str, VideoInfo] = {}
        self._videos_written = 0
        self._incoming = self._stage / ".incoming"
        # v3.0 state
        self._pq_writer: pq.ParquetWriter | None = None
        self._file = (0, 0)
        self._file_bytes = 0
        self._v3_parts: dict[str, list[Path]] = {}
        self._v3_frames: dict[str, int] = {}
        self._closed = False

    # -- context manager ----------------------------------------------------------------------
    def __enter__(self) -> LeafWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def abort(self) -> None:
        """Discard everything written so far (the target is left untouched)."""
        if self._closed:
            return
        self._closed = True
        if self._pq_writer is not None:
            with contextlib.suppress(Exception):
                self._pq_writer.close()
        shutil.rmtree(self._stage, ignore_errors=True)

    # -- pre-encoded videos -----------------------------------------------------------------------
    def video_spec(self, key: str) -> VideoSpec:
        """The encoding settings of camera ``key`` (send them to worker processes).

        Raises:
            FormatError: ``key`` is not one of the writer's cameras.
        """
        if key not in self.cameras:
            raise FormatError(f"{self.path}: no camera {key!r}; cameras are {sorted(self.cameras)}")
        h, w = self.cameras[key]
        return VideoSpec(key=key, fps=self.fps, height=h, width=w, codec=self.codec)

    def incoming_path(self, key: str, episode_index: int) -> Path:
        """Where a worker may encode episode ``episode_index`` of camera ``key``.

        The path lies inside the writer's hidden staging folder, so moving the file into the
        leaf is a rename, and :meth:`abort` (or an exception in the ``with`` block) removes it
        with everything else.

        Raises:
            FormatError: ``key`` is not one of the writer's cameras, or the writer is closed.
        """
        if self._closed:
            raise FormatError(f"{self.path}: writer is closed")
        self.video_spec(key)
        folder = self._incoming / key
        folder.mkdir(parents=True, exist_ok=True)
        return folder / f"episode_{int(episode_index):06d}.mp4"

    # -- schema -----------------------------------------------------------------------------------
    def _build_features(self, extra: Mapping[str, NDArray[Any]], has_action: bool) -> None:
        f: dict[str, dict[str, Any]] = {}
        if self.layout == "jhu":
            f["observation.state"] = {
                "dtype": "float32",
                "shape": [16],
                "names": [jhu_state_names(self.quat_order)],
            }
            f["action"] = {
                "dtype": "float32",
                "shape": [16],
                "names": [jhu_state_names(self.quat_order, action=True)],
            }
        else:
            for key in (HAMLYN_LEFT, HAMLYN_RIGHT):
                f[key] = {"dtype": "float32", "shape": [8], "names": hamlyn_names(self.quat_order)}
            if has_action:
                f["action"] = {"dtype": "float32", "shape": [16], "names": None}
        for key, (h, w) in self.cameras.items():
            f[key] = {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": None,
            }
        if self.layout == "jhu":
            for arm in ARMS:
                f[f"observation.meta.tool.{arm}"] = {"dtype": "string", "shape": [1], "names": None}
        f["instruction.text"] = {"dtype": "string", "shape": [1], "names": None}
        for name, arr in extra.items():
            if "/" in name or name in f:
                raise FormatError(f"extra column {name!r} clashes with a feature or contains '/'")
            a = np.asarray(arr)
            dtype = "string" if a.dtype.kind in "OUS" else str(a.dtype)
            shape = (1,) if a.ndim == 1 else tuple(int(s) for s in a.shape[1:])
            if len(shape) != 1:
                raise FormatError(f"extra column {name!r} must be (T,) or (T, D), got {a.shape}")
            self._extra_specs[name] = (dtype, shape)
            f[name] = {"dtype": dtype, "shape": list(shape), "names": None}
        f["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        for k in ("frame_index", "episode_index", "index", "task_index"):
            f[k] = {"dtype": "int64", "shape": [1], "names": None}
        self._features = f
        self._has_action = has_action or self.layout == "jhu"

    # -- episodes ---------------------------------------------------------------------------------
    def add_episode(
        self,
        episode: Episode,
        *,
        frames: Mapping[str, Iterable[NDArray[np.uint8]]] | None = None,
        videos: Mapping[str, EncodedVideo] | None = None,
        action: NDArray[Any] | None = None,
        extra_columns: Mapping[str, NDArray[Any]] | None = None,
    ) -> int:
        """Append one episode; returns its ``episode_index`` (0, 1, ... in call order).

        Args:
            episode: States (SI, ``xyzw``); ``timestamp = episode.timestamp_s`` (float32),
                ``frame_index`` as in the episode, task and tools from the episode.
            frames: ``{video_key: (H, W, 3) uint8 RGB frames}``, exactly ``T`` per camera,
                encoded here. In v2.1 a camera may be left out (its file is then missing, as
                in real leaves); in v3.0 every camera needs frames or a video for every
                episode.
            videos: ``{video_key: EncodedVideo}``: the episode's video already encoded with
                :meth:`video_spec` ``(key).encode(...)`` (e.g. in a worker process, into
                :meth:`incoming_path`). It is checked (same settings as this writer, ``T``
                frames on the ``1 / fps`` grid from 0, the camera's size and codec) and moved
                into the leaf; its image statistics are used as they are.
            action: ``(T, 16)`` setpoints in the JHU layout; default: the measured state.
            extra_columns: More columns, ``(T,)`` or ``(T, D)``, the same for every episode.

        Raises:
            FormatError: wrong shapes, unknown cameras, a camera given both frames and a
                video, frame counts that differ from ``T``, a pre-encoded video that fails
                the checks, or columns that differ from the first episode's.
        """
        if self._closed:
            raise FormatError(f"{self.path}: writer is closed")
        extra = dict(extra_columns or {})
        T = episode.n_frames
        if T == 0:
            raise FormatError(f"{episode.key}: an episode needs at least one frame")
        if not self._features:
            self._build_features(extra, action is not None)
        elif set(extra) != set(self._extra_specs):
            raise FormatError(
                f"{episode.key}: extra columns {sorted(extra)} differ from the first episode's "
                f"{sorted(self._extra_specs)}"
            )
        if self.layout == "hamlyn" and (action is not None) != self._has_action:
            raise FormatError(f"{episode.key}: action given for some episodes but not others")
        idx = len(self._episodes)
        task = episode.task
        task_index = self._tasks.setdefault(task, len(self._tasks))
        cols: dict[str, pa.Array] = {}
        if self.layout == "jhu":
            state = np.concatenate(
                [_stored_state8(episode, a, self.quat_order) for a in ARMS], axis=1
            )
            cols["observation.state"] = _vector(state, np.float32)
            act = state if action is None else np.asarray(action)
            if act.shape != (T, 16):
                raise FormatError(f"{episode.key}: action must be ({T}, 16), got {act.shape}")
            cols["action"] = _vector(act, np.float32)
            for arm in ARMS:
                cols[f"observation.meta.tool.{arm}"] = pa.array(
                    [episode.tools.get(arm, "")] * T, pa.string()
                )
        else:
            cols[HAMLYN_LEFT] = _vector(
                _stored_state8(episode, "psm2", self.quat_order), np.float32
            )
            cols[HAMLYN_RIGHT] = _vector(
                _stored_state8(episode, "psm1", self.quat_order), np.float32
            )
            if action is not None:
                act = np.asarray(action)
                if act.shape != (T, 16):
                    raise FormatError(f"{episode.key}: action must be ({T}, 16), got {act.shape}")
                cols["action"] = _vector(act, np.float32)
        cols["instruction.text"] = pa.array([task] * T, pa.string())
        for name, arr in extra.items():
            a = np.asarray(arr)
            dtype, shape = self._extra_specs[name]
            if a.shape[0] != T or (a.shape[1:] or (1,)) != shape:
                want = f"({T},)" if shape == (1,) else f"({T}, {shape[0]})"
                raise FormatError(
                    f"{episode.key}: extra column {name!r} has shape {a.shape}, expected {want}"
                )
            cols[name] = (
                pa.array([str(x) for x in a], pa.string())
                if dtype == "string"
                else _vector(a, dtype)
            )
        cols["timestamp"] = pa.array(episode.timestamp_s.astype(np.float32))
        cols["frame_index"] = pa.array(episode.frame_index.astype(np.int64))
        cols["episode_index"] = pa.array(np.full(T, idx, dtype=np.int64))
        cols["index"] = pa.array(np.arange(self._n_frames, self._n_frames + T, dtype=np.int64))
        cols["task_index"] = pa.array(np.full(T, task_index, dtype=np.int64))
        table = pa.table(cols)
        if self._schema is None:
            self._schema = table.schema
        else:
            table = table.cast(self._schema)
        v3 = self.version == "v3.0"
        where = f"{self.path} (episode {idx})"
        stats = {
            name: _stats(to_numpy(col, name, scalar=False, where=where)[0], quantiles=v3)
            for name, col in zip(table.column_names, table.itercolumns(), strict=True)
            if self._features[name]["dtype"] != "string"
        }
        frames = dict(frames or {})
        videos = dict(videos or {})
        for what, given in (("frames", frames), ("videos", videos)):
            unknown = set(given) - set(self.cameras)
            if unknown:
                raise FormatError(f"{episode.key}: {what} for unknown cameras {sorted(unknown)}")
        both = set(frames) & set(videos)
        if both:
            raise FormatError(
                f"{episode.key}: cameras {sorted(both)} are given both frames and a pre-encoded "
                "video; give one of them"
            )
        if v3 and self.cameras and set(frames) | set(videos) != set(self.cameras):
            raise FormatError(
                f"{episode.key}: v3.0 concatenates every camera's episodes; give frames or a "
                f"video for all of {sorted(self.cameras)} (got {sorted({*frames, *videos})})"
            )
        for key, ev in videos.items():
            self._check_encoded(key, ev, T, episode.key)
        record: dict[str, Any] = {"episode_index": idx, "tasks": [task], "length": T}
        record.update(self._write_data(table, idx))
        for key, it in frames.items():
            spec = self.video_spec(key)
            try:
                videos[key] = spec.encode(self.incoming_path(key, idx), it, n_frames=T)
            except FormatError as exc:
                raise FormatError(f"episode {idx}: {exc}") from exc
        for key in self.cameras:
            if key in videos:
                record.update(self._place_video(key, videos[key], idx))
                stats[key] = videos[key].stats.stats(quantiles=v3)
        record["stats"] = stats
        self._episodes.append(record)
        self._n_frames += T
        return idx

    def _write_data(self, table: pa.Table, idx: int) -> dict[str, Any]:
        if self.version == "v2.1":
            chunk = idx // self.chunks_size
            rel = format_template(
                self.data_path,
                episode_chunk=chunk,
                episode_index=idx,
                chunk_index=chunk,
                file_index=0,
            )
            target = self._stage / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, target, compression="snappy")
            return {}
        limit = self.data_files_size_in_mb * 1024 * 1024
        if self._pq_writer is not None and self._file_bytes + table.nbytes > limit:
            self._pq_writer.close()
            self._pq_writer = None
            chunk, file = self._file
            file += 1
            if file >= self.chunks_size:
                chunk, file = chunk + 1, 0
            self._file = (chunk, file)
            self._file_bytes = 0
        chunk, file = self._file
        if self._pq_writer is None:
            rel = format_template(self.data_path, chunk_index=chunk, file_index=file)
            target = self._stage / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            self._pq_writer = pq.ParquetWriter(target, table.schema, compression="snappy")
        self._pq_writer.write_table(table, row_group_size=max(table.num_rows, 1))
        self._file_bytes += table.nbytes
        return {
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": self._n_frames,
            "dataset_to_index": self._n_frames + table.num_rows,
        }

    def _check_encoded(self, key: str, ev: EncodedVideo, n_rows: int, who: str) -> None:
        """Check a pre-encoded video before anything of the episode is written."""
        from openh_kin.io.video import VideoReader

        where = f"{who}: pre-encoded video of {key}"
        if not isinstance(ev, EncodedVideo):
            raise FormatError(
                f"{where}: expected an EncodedVideo from LeafWriter.video_spec(key).encode(...), "
                f"got {type(ev).__name__}"
            )
        spec = self.video_spec(key)
        if ev.spec != spec:
            raise FormatError(
                f"{where}: encoded with {ev.spec}, but this writer encodes {spec}; encode it "
                "with writer.video_spec(key)"
            )
        if ev.n_frames != n_rows or ev.stats.n_frames != n_rows:
            raise FormatError(
                f"{where}: {ev.n_frames} frames for an episode of {n_rows} rows; "
                "one frame per row is needed"
            )
        if not ev.path.is_file():
            raise FormatError(f"{where}: {ev.path} does not exist (moved or deleted?)")
        try:
            with VideoReader(ev.path, fps=self.fps) as r:
                n_window, n_found, missing = len(r), r.n_found, r.missing
                codec, size = r.codec, (r.height, r.width)
        except OpenHError as exc:
            raise FormatError(f"{where}: {ev.path} cannot be read: {exc}") from exc
        if n_window != n_rows or n_found != n_rows or missing:
            raise FormatError(
                f"{where}: {ev.path} holds {n_found} frames on the 1/fps grid (window "
                f"{n_window}, missing {list(missing)[:5]}) for {n_rows} rows"
            )
        first = self._video_info.get(key)
        want_codec = first.codec if first is not None else ev.info.codec
        if size != self.cameras[key] or codec != want_codec:
            raise FormatError(
                f"{where}: {ev.path} is {codec} {size[1]}x{size[0]}, expected {want_codec} "
                f"{self.cameras[key][1]}x{self.cameras[key][0]}"
            )

    def _place_video(self, key: str, ev: EncodedVideo, idx: int) -> dict[str, Any]:
        """Move a checked episode video into the leaf (v2.1) or queue it for joining (v3.0)."""
        if self.version == "v2.1":
            chunk = idx // self.chunks_size
            rel = format_template(
                self.video_path,
                episode_chunk=chunk,
                episode_index=idx,
                video_key=key,
                chunk_index=chunk,
                file_index=0,
            )
            target = self._stage / rel
            _move(ev.path, target)
            self._video_info.setdefault(key, replace(ev.info, path=target))
            self._videos_written += 1
            return {}
        part = self._incoming / key / f"episode_{idx:06d}.mp4"
        if ev.path != part:
            _move(ev.path, part)
        self._video_info.setdefault(key, replace(ev.info, path=part))
        self._v3_parts.setdefault(key, []).append(part)
        rate = self._rate()
        start = self._v3_frames.get(key, 0)
        self._v3_frames[key] = start + ev.n_frames
        return {
            f"videos/{key}/chunk_index": 0,
            f"videos/{key}/file_index": 0,
            f"videos/{key}/from_timestamp": float(Fraction(start) / rate),
            f"videos/{key}/to_timestamp": float(Fraction(start + ev.n_frames) / rate),
        }

    def _rate(self) -> Fraction:
        from openh_kin.io.video.codecs import exact_rate

        return exact_rate(self.fps, f"LeafWriter({self.path})")

    def _join_v3_videos(self) -> None:
        """Join each camera's episode videos into its v3.0 file (stream copy) and check it."""
        from openh_kin.io.video import check_frame_count, concat_videos

        for key, parts in self._v3_parts.items():
            rel = format_template(self.video_path, video_key=key, chunk_index=0, file_index=0)
            target = self._stage / rel
            self._video_info[key] = concat_videos(parts, target, fps=self.fps)
            for e in self._episodes:
                res = check_frame_count(
                    target,
                    e["length"],
                    fps=self.fps,
                    from_timestamp_s=e[f"videos/{key}/from_timestamp"],
                    to_timestamp_s=e[f"videos/{key}/to_timestamp"],
                    episode_index=e["episode_index"],
                    key=key,
                )
                if not res.ok:
                    raise FormatError(f"{self.path}: joined video is wrong: {res.message}")
        self._v3_parts.clear()

    # -- closing ----------------------------------------------------------------------------------
    def _fps_json(self) -> int | float:
        return int(self.fps) if self.fps == round(self.fps) else self.fps

    def _video_block(self, key: str) -> dict[str, Any]:
        h, w = self.cameras[key]
        vi = self._video_info.get(key)
        return {
            "video.height": vi.height if vi else h,
            "video.width": vi.width if vi else w,
            "video.codec": vi.codec if vi else _CODEC_NAMES.get(self.codec, self.codec),
            "video.pix_fmt": vi.pix_fmt if vi else "yuv420p",
            "video.is_depth_map": False,
            "video.fps": self._fps_json(),
            "video.channels": 3,
            "has_audio": False,
        }

    def _write_text(self, rel: str, text: str) -> None:
        p = self._stage / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")

    def close(self) -> LeafInfo:
        """Write the metadata, move the leaf into place and return its :class:`LeafInfo`.

        Raises:
            FormatError: no episode was added.
            OutputExistsError: ``path`` appeared meanwhile and ``force`` is false.
        """
        if self._closed:
            raise FormatError(f"{self.path}: writer already closed")
        if not self._episodes:
            self.abort()
            raise FormatError(f"{self.path}: no episodes were added; a leaf needs at least one")
        try:
            self._finish()
        except BaseException:
            self.abort()
            raise
        self._closed = True
        if self.path.exists():
            if not self.force:
                shutil.rmtree(self._stage, ignore_errors=True)
                raise OutputExistsError(f"{self.path} already exists; pass force=True")
            old = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.old-", dir=self.path.parent))
            os.replace(self.path, old / "leaf")
            os.replace(self._stage, self.path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self._stage, self.path)
        return read_info(self.path)[0]

    def _finish(self) -> None:
        v3 = self.version == "v3.0"
        if self._pq_writer is not None:
            self._pq_writer.close()
            self._pq_writer = None
        self._join_v3_videos()
        shutil.rmtree(self._incoming, ignore_errors=True)
        for key in self.cameras:
            self._features[key]["info"] = self._video_block(key)
        n_eps = len(self._episodes)
        info: dict[str, Any] = {
            "codebase_version": self.version,
            "robot_type": self.robot_type,
            "total_episodes": n_eps,
            "total_frames": self._n_frames,
            "total_tasks": len(self._tasks),
        }
        if v3:
            info.update(
                {
                    "chunks_size": self.chunks_size,
                    "data_files_size_in_mb": self.data_files_size_in_mb,
                    "video_files_size_in_mb": self.video_files_size_in_mb,
                }
            )
        else:
            info.update(
                {
                    "total_videos": self._videos_written,
                    "total_chunks": (n_eps - 1) // self.chunks_size + 1,
                    "chunks_size": self.chunks_size,
                }
            )
        info.update(
            {
                "fps": self._fps_json(),
                "splits": {"train": f"0:{n_eps}"},
                "data_path": self.data_path,
                "video_path": self.video_path if self.cameras else None,
                "features": self._features,
            }
        )
        tasks_sorted = sorted(self._tasks.items(), key=lambda kv: kv[1])
        if v3:
            self._write_episodes_v3()
            self._write_tasks_v3(tasks_sorted)
            stats = {
                name: _aggregate([e["stats"][name] for e in self._episodes if name in e["stats"]])
                for name in self._episodes[0]["stats"]
            }
            self._write_text("meta/stats.json", _json_text(stats))
        else:
            self._write_text(
                "meta/episodes.jsonl",
                "".join(
                    json.dumps(
                        {
                            "episode_index": e["episode_index"],
                            "tasks": e["tasks"],
                            "length": e["length"],
                        },
                        ensure_ascii=False,
                    )
                    + "\n"
                    for e in self._episodes
                ),
            )
            self._write_text(
                "meta/tasks.jsonl",
                "".join(
                    json.dumps({"task_index": i, "task": t}, ensure_ascii=False) + "\n"
                    for t, i in tasks_sorted
                ),
            )
            self._write_text(
                "meta/episodes_stats.jsonl",
                "".join(
                    json.dumps({"episode_index": e["episode_index"], "stats": e["stats"]}) + "\n"
                    for e in self._episodes
                ),
            )
        if self.with_modality:
            self._write_text("meta/modality.json", _json_text(self._modality()))
        self._write_text("meta/info.json", _json_text(info))

    def _modality(self) -> dict[str, Any]:
        state: dict[str, Any] = {}
        action: dict[str, Any] = {}
        if self.layout == "jhu":
            for i, arm in enumerate(ARMS):
                state[f"{arm}_pose"] = {"start": 8 * i, "end": 8 * i + 7}
                state[f"{arm}_gripper"] = {"start": 8 * i + 7, "end": 8 * i + 8}
                action[f"{arm}_pose"] = {"start": 8 * i, "end": 8 * i + 7}
                action[f"{arm}_gripper"] = {"start": 8 * i + 7, "end": 8 * i + 8}
        else:
            for key in (HAMLYN_LEFT, HAMLYN_RIGHT):
                state[key.rsplit(".", 1)[1]] = {"start": 0, "end": 8, "original_key": key}
        out: dict[str, Any] = {"state": state}
        if action:
            out["action"] = action
        out["video"] = {
            key.removeprefix("observation.images.").replace(".", "_"): {"original_key": key}
            for key in self.cameras
        }
        out["annotation"] = {"human.task_description": {"original_key": "task_index"}}
        return out

    def _write_episodes_v3(self) -> None:
        rows = []
        for e in self._episodes:
            row = {k: v for k, v in e.items() if k != "stats"}
            for feat, st in e["stats"].items():
                for s, val in st.items():
                    row[f"stats/{feat}/{s}"] = val
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            rows.append(row)
        names = list(rows[0])
        arrays = []
        for name in names:
            values = [r[name] for r in rows]
            if name == "tasks":
                arrays.append(pa.array(values, pa.list_(pa.string())))
            elif name.endswith("_timestamp"):
                arrays.append(pa.array(values, pa.float64()))
            elif name.startswith("stats/") and not name.endswith("/count"):
                arrays.append(pa.array(values))
            else:
                arrays.append(pa.array(values))
        table = pa.Table.from_arrays(arrays, names=names)
        target = self._stage / "meta/episodes/chunk-000/file-000.parquet"
        target.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, target, compression="snappy")

    def _write_tasks_v3(self, tasks_sorted: list[tuple[str, int]]) -> None:
        """``meta/tasks.parquet``: column ``task_index`` and the pandas index ``task``.

        pandas is not needed: the ``pandas`` schema metadata that ``DataFrame.to_parquet``
        writes is written by hand, so ``pandas.read_parquet`` restores ``task`` as the index.
        """
        table = pa.table(
            {
                "task_index": pa.array([i for _, i in tasks_sorted], pa.int64()),
                "task": pa.array([t for t, _ in tasks_sorted], pa.string()),
            }
        )
        pandas_meta = {
            "index_columns": ["task"],
            "column_indexes": [
                {
                    "name": None,
                    "field_name": None,
                    "pandas_type": "unicode",
                    "numpy_type": "object",
                    "metadata": {"encoding": "UTF-8"},
                }
            ],
            "columns": [
                {
                    "name": "task_index",
                    "field_name": "task_index",
                    "pandas_type": "int64",
                    "numpy_type": "int64",
                    "metadata": None,
                },
                {
                    "name": "task",
                    "field_name": "task",
                    "pandas_type": "unicode",
                    "numpy_type": "object",
                    "metadata": None,
                },
            ],
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3",
        }
        table = table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
        target = self._stage / "meta/tasks.parquet"
        target.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, target)
