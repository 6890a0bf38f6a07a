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
episode files by stream copy at :meth:`LeafWriter.close`. Statistics are lerobot's
(:mod:`openh_kin.io.leaf_stats`); pre-encoded videos are :mod:`openh_kin.io.leaf_videos`.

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
from dataclasses import replace
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from openh_kin.episode import ARMS, Episode
from openh_kin.errors import ArgumentError, FormatError, OutputError, OutputExistsError
from openh_kin.files import current_umask, glob_escape
from openh_kin.io._errors import LeafArgumentError
from openh_kin.io.columns import to_numpy
from openh_kin.io.leaf_layout import (
    CODEC_NAMES,
    HAMLYN_LEFT,
    HAMLYN_RIGHT,
    TASK_COLUMN,
    TOOL_COLUMNS,
    V21_DATA_PATH,
    V21_VIDEO_PATH,
    V30_DATA_PATH,
    V30_VIDEO_PATH,
    default_features,
    episodes_jsonl,
    episodes_stats_jsonl,
    episodes_table_v3,
    hamlyn_names,
    jhu_state_names,
    modality_json,
    state_features,
    tasks_jsonl,
    tasks_table_v3,
    video_feature,
)
from openh_kin.io.leaf_meta import LeafInfo, format_template, read_info
from openh_kin.io.leaf_stats import ImageStats, aggregate_stats, feature_stats
from openh_kin.io.leaf_videos import EncodedVideo, VideoSpec, check_encoded

if TYPE_CHECKING:
    from openh_kin.io.video import VideoInfo

__all__ = [
    "HAMLYN_LEFT",
    "HAMLYN_RIGHT",
    "EncodedVideo",
    "ImageStats",
    "LeafWriter",
    "VideoSpec",
    "hamlyn_names",
    "jhu_state_names",
]


def _stored_state8(ep: Episode, arm: str, order: str) -> NDArray[np.float64]:
    st = ep.arms[arm]
    perm = ["xyzw".index(c) for c in order]
    return np.concatenate([st.position_m, st.quat_xyzw[:, perm], st.jaw_rad[:, None]], axis=1)


def _vector(values: NDArray[Any], dtype: Any) -> pa.Array:
    v = np.ascontiguousarray(values, dtype=dtype)
    if v.ndim == 1:
        return pa.array(v)
    return pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), int(v.shape[1]))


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
        data_files_size_in_mb: v3.0 size after which a new data file is started (0: one file
            per episode).
        video_files_size_in_mb: v3.0 value written to ``info.json`` (one mp4 per camera is
            written whatever its size).

    Raises:
        OutputExistsError: ``path`` exists and ``force`` is false.
        ArgumentError: an invalid ``version``, ``layout``, ``quat_order``, ``fps`` or camera
            size, ``chunks_size < 1`` or a negative file size (also a ``FormatError``, as
            before).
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
            raise LeafArgumentError(f"version={version!r}: LeafWriter writes 'v2.1' or 'v3.0'")
        if layout not in ("jhu", "hamlyn"):
            raise LeafArgumentError(f"layout={layout!r}: expected 'jhu' or 'hamlyn'")
        if quat_order not in ("xyzw", "wxyz"):
            raise LeafArgumentError(f"quat_order={quat_order!r}: expected 'xyzw' or 'wxyz'")
        if (
            isinstance(fps, bool)
            or not isinstance(fps, (int, float, np.number))
            or not (math.isfinite(fps) and fps > 0)
        ):
            raise LeafArgumentError(f"fps={fps!r} must be finite and > 0")
        for name, value, least in (
            ("chunks_size", chunks_size, 1),
            ("data_files_size_in_mb", data_files_size_in_mb, 0),
            ("video_files_size_in_mb", video_files_size_in_mb, 0),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
                raise LeafArgumentError(f"{name}={value!r} must be an integer >= {least}")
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
                raise LeafArgumentError(
                    f"camera {key!r}: expected a name without '/' and (H, W) > 0, got {hw!r}"
                )
        self.codec = codec
        self.with_modality = with_modality
        self.quat_order = quat_order
        self.chunks_size = int(chunks_size)
        v3 = version == "v3.0"
        self.data_path = data_path or (V30_DATA_PATH if v3 else V21_DATA_PATH)
        self.video_path = video_path or (V30_VIDEO_PATH if v3 else V21_VIDEO_PATH)
        self.data_files_size_in_mb = int(data_files_size_in_mb)
        self.video_files_size_in_mb = int(video_files_size_in_mb)
        self._stage = _make_stage(self.path, "writing")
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
            ArgumentError: ``key`` is not one of the writer's cameras (also a ``FormatError``).
        """
        if key not in self.cameras:
            raise LeafArgumentError(
                f"{self.path}: no camera {key!r}; cameras are {sorted(self.cameras)}"
            )
        h, w = self.cameras[key]
        return VideoSpec(key=key, fps=self.fps, height=h, width=w, codec=self.codec)

    def incoming_path(self, key: str, episode_index: int) -> Path:
        """Where a worker may encode episode ``episode_index`` of camera ``key``.

        The path lies inside the writer's hidden staging folder, so moving the file into the
        leaf is a rename, and :meth:`abort` (or an exception in the ``with`` block) removes it
        with everything else.

        Raises:
            ArgumentError: ``key`` is not one of the writer's cameras, or the writer is closed
                (also a ``FormatError``, as before).
        """
        if self._closed:
            raise LeafArgumentError(f"{self.path}: writer is closed")
        self.video_spec(key)
        folder = self._incoming / key
        folder.mkdir(parents=True, exist_ok=True)
        return folder / f"episode_{int(episode_index):06d}.mp4"

    # -- schema -----------------------------------------------------------------------------------
    def _build_features(self, extra: Mapping[str, NDArray[Any]], has_action: bool) -> None:
        f = state_features(self.layout, self.quat_order, has_action=has_action)
        for key, (h, w) in self.cameras.items():
            f[key] = video_feature(h, w)
        if self.layout == "jhu":
            for col in TOOL_COLUMNS.values():
                f[col] = {"dtype": "string", "shape": [1], "names": None}
        f[TASK_COLUMN] = {"dtype": "string", "shape": [1], "names": None}
        for name, arr in extra.items():
            if "/" in name or name in f:
                raise LeafArgumentError(
                    f"extra column {name!r} clashes with a feature or contains '/'"
                )
            a = np.asarray(arr)
            dtype = "string" if a.dtype.kind in "OUS" else str(a.dtype)
            shape = (1,) if a.ndim == 1 else tuple(int(s) for s in a.shape[1:])
            if len(shape) != 1:
                raise LeafArgumentError(
                    f"extra column {name!r} must be (T,) or (T, D), got {a.shape}"
                )
            self._extra_specs[name] = (dtype, shape)
            f[name] = {"dtype": dtype, "shape": list(shape), "names": None}
        f.update(default_features())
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
            ArgumentError: wrong shapes, unknown cameras, a camera given both frames and a
                video, frame counts that differ from ``T``, a pre-encoded video made with
                other settings, columns that differ from the first episode's, or a closed
                writer (also a ``FormatError``, as before).
            FormatError: a pre-encoded video's file is gone, unreadable or holds other frames.
        """
        if self._closed:
            raise LeafArgumentError(f"{self.path}: writer is closed")
        extra = dict(extra_columns or {})
        T = episode.n_frames
        if T == 0:
            raise LeafArgumentError(f"{episode.key}: an episode needs at least one frame")
        if not self._features:
            self._build_features(extra, action is not None)
        elif set(extra) != set(self._extra_specs):
            raise LeafArgumentError(
                f"{episode.key}: extra columns {sorted(extra)} differ from the first episode's "
                f"{sorted(self._extra_specs)}"
            )
        if self.layout == "hamlyn" and (action is not None) != self._has_action:
            raise LeafArgumentError(f"{episode.key}: action given for some episodes but not others")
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
                raise LeafArgumentError(f"{episode.key}: action must be ({T}, 16), got {act.shape}")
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
                    raise LeafArgumentError(
                        f"{episode.key}: action must be ({T}, 16), got {act.shape}"
                    )
                cols["action"] = _vector(act, np.float32)
        cols["instruction.text"] = pa.array([task] * T, pa.string())
        for name, arr in extra.items():
            a = np.asarray(arr)
            dtype, shape = self._extra_specs[name]
            if a.shape[0] != T or (a.shape[1:] or (1,)) != shape:
                want = f"({T},)" if shape == (1,) else f"({T}, {shape[0]})"
                raise LeafArgumentError(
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
            name: feature_stats(to_numpy(col, name, scalar=False, where=where)[0], quantiles=v3)
            for name, col in zip(table.column_names, table.itercolumns(), strict=True)
            if self._features[name]["dtype"] != "string"
        }
        frames = dict(frames or {})
        videos = dict(videos or {})
        for what, given in (("frames", frames), ("videos", videos)):
            unknown = set(given) - set(self.cameras)
            if unknown:
                raise LeafArgumentError(
                    f"{episode.key}: {what} for unknown cameras {sorted(unknown)}"
                )
        both = set(frames) & set(videos)
        if both:
            raise LeafArgumentError(
                f"{episode.key}: cameras {sorted(both)} are given both frames and a pre-encoded "
                "video; give one of them"
            )
        if v3 and self.cameras and set(frames) | set(videos) != set(self.cameras):
            raise LeafArgumentError(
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
                wrap = LeafArgumentError if isinstance(exc, ArgumentError) else FormatError
                raise wrap(f"episode {idx}: {exc}") from exc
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
        first = self._video_info.get(key)
        check_encoded(
            ev,
            self.video_spec(key),
            n_rows,
            codec=None if first is None else first.codec,
            who=f"{who}: pre-encoded video of {key}",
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
            "video.codec": vi.codec if vi else CODEC_NAMES.get(self.codec, self.codec),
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

    def _write_parquet(self, rel: str, table: pa.Table, **kwargs: Any) -> None:
        p = self._stage / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, p, **kwargs)

    def close(self) -> LeafInfo:
        """Write the metadata, move the leaf into place and return its :class:`LeafInfo`.

        Raises:
            ArgumentError: no episode was added, or the writer is closed (also a
                ``FormatError``, as before).
            FormatError: a joined v3.0 video does not hold its episodes' frames.
            OutputExistsError: ``path`` appeared meanwhile and ``force`` is false.
        """
        if self._closed:
            raise LeafArgumentError(f"{self.path}: writer already closed")
        if not self._episodes:
            self.abort()
            raise LeafArgumentError(
                f"{self.path}: no episodes were added; a leaf needs at least one"
            )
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
            old = _make_stage(self.path, "old")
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
            self._write_parquet(
                "meta/episodes/chunk-000/file-000.parquet",
                episodes_table_v3(self._episodes),
                compression="snappy",
            )
            self._write_parquet("meta/tasks.parquet", tasks_table_v3(tasks_sorted))
            stats = {
                name: aggregate_stats(
                    [e["stats"][name] for e in self._episodes if name in e["stats"]]
                )
                for name in self._episodes[0]["stats"]
            }
            self._write_text("meta/stats.json", _json_text(stats))
        else:
            self._write_text("meta/episodes.jsonl", episodes_jsonl(self._episodes))
            self._write_text("meta/tasks.jsonl", tasks_jsonl(tasks_sorted))
            self._write_text("meta/episodes_stats.jsonl", episodes_stats_jsonl(self._episodes))
        if self.with_modality:
            modality = modality_json(self.layout, self.cameras)
            self._write_text("meta/modality.json", _json_text(modality))
        self._write_text("meta/info.json", _json_text(info))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process: alive
        return True
    return True


def stale_stages(path: Path) -> list[Path]:
    """Staging folders of ``path`` left by writers that are no longer running.

    A :class:`LeafWriter` stages into ``.<name>.writing-<pid>-<random>`` (and moves a replaced
    leaf aside into ``.<name>.old-<pid>-<random>``) next to the leaf; a killed run leaves them
    behind. Those whose process id is not running on this machine (or that carry no process
    id: older versions) are stale.
    """
    out = []
    for kind in ("writing", "old"):
        for d in path.parent.glob(f".{glob_escape(path.name)}.{kind}-*"):
            pid_text = d.name.rsplit(f".{kind}-", 1)[-1].split("-", 1)[0]
            if pid_text.isdigit() and _pid_alive(int(pid_text)):
                continue  # a writer still running (or this process)
            out.append(d)
    return sorted(out)


def _make_stage(path: Path, kind: str) -> Path:
    """A fresh staging folder next to ``path`` with the mode ``mkdir`` would give (umask).

    Stale staging folders of ``path`` (:func:`stale_stages`) are removed first.

    Raises:
        OutputError: the parent folder cannot be created or written (read-only, permissions,
            a file in the way).
    """
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if kind == "writing":
            for d in stale_stages(path):
                shutil.rmtree(d, ignore_errors=True)
        stage = Path(
            tempfile.mkdtemp(prefix=f".{path.name}.{kind}-{os.getpid()}-", dir=path.parent)
        )
        os.chmod(stage, 0o777 & ~current_umask())
    except OSError as exc:
        raise OutputError(
            f"cannot write {path}: {exc.strerror or exc} (choose a writable folder)"
        ) from None
    return stage
