"""Ground truth of synthetic episodes: the six landmarks, visibility, and the HDF5 sidecar.

Landmarks (paper, Method, "Instrument segmentation and landmarks": "the instrument centroid,
distal and entry endpoints of its principal axis, and the centroids of the wrist and two gripper
regions") are defined here as exact 3-D points of the rendered geometry and projected with the
camera, in the order of :data:`LANDMARK_NAMES`:

* The instrument *axis* is the polyline RCM -> wrist -> hinge -> distal point, the distal point
  being the midpoint of the two jaw tips (on the tool axis). Its visible part is its intersection
  with the view frustum (near plane and the four image borders).
* ``entry``: the first visible axis point from the RCM (where the instrument enters the image;
  a mask's principal-axis endpoint at the image border). ``distal``: the last visible axis point
  (the tip when it is in view; between open jaws it lies on the background, as does the end of a
  mask's principal axis).
* ``centroid``: the arc-length midpoint of the visible part of RCM -> wrist -> hinge (the shaft
  and wrist; it always lies on the instrument). A mask centroid is an area-weighted 2-D mean and
  sits a little off this axis point when perspective widens the near shaft or jaws are open.
* ``wrist``: midpoint of wrist and hinge. ``left_gripper`` / ``right_gripper``: midpoints of each
  jaw's axis, base to tip (the left jaw opens to the tool's ``+x``).

``in_view`` says a landmark exists and projects inside the image; ``visible`` adds that it is not
occluded: the rendered surface at its pixel is not a part other than its own (its own arm for
the axis landmarks) lying in front of it. A perception stage computing landmarks from masks
should match these within a few pixels when the landmark is visible.

The sidecar ``<leaf>/synth/ground_truth.h5`` holds one group per episode; see
``docs/synthetic.md`` for every dataset. It is written deterministically (no timestamps, fixed
creation order), so the same seed gives the same bytes.
"""

from __future__ import annotations

import contextlib
import json
import os
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import DatasetNotFoundError, FormatError
from openh_kin.files import atomic_path, package_version
from openh_kin.synth.camera import PinholeCamera, clip_segments_to_frustum
from openh_kin.synth.kinematics import MOTION_CLASSES
from openh_kin.synth.render import LABEL_NAMES, part_label

__all__ = [
    "GT_SCHEMA",
    "GT_SCHEMA_VERSION",
    "LANDMARK_NAMES",
    "EpisodeGroundTruth",
    "GroundTruth",
    "GroundTruthWriter",
    "compress_frames",
    "landmark_visibility",
    "landmarks_3d",
]

GT_SCHEMA = "openh_kin.synth.ground_truth"
GT_SCHEMA_VERSION = 1
LANDMARK_NAMES: tuple[str, ...] = (
    "centroid",
    "distal",
    "entry",
    "wrist",
    "left_gripper",
    "right_gripper",
)
"""Landmark order of every ``(..., 6, ...)`` array (the paper's order)."""

FloatArray = NDArray[np.float64]


def landmarks_3d(
    camera: PinholeCamera,
    rcm_m: NDArray[Any],
    wrist_m: NDArray[Any],
    hinge_m: NDArray[Any],
    jaw_bases_m: NDArray[Any],
    jaw_tips_m: NDArray[Any],
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """The six landmarks of one instrument over ``T`` frames, camera frame.

    Args:
        camera: The camera whose frustum defines the visible axis.
        rcm_m: ``(3,)`` or ``(T, 3)`` remote centre of motion.
        wrist_m: ``(T, 3)``.
        hinge_m: ``(T, 3)``.
        jaw_bases_m: ``(T, 2, 3)`` left and right jaw axis starts.
        jaw_tips_m: ``(T, 2, 3)`` left and right jaw tips.

    Returns:
        ``(points (T, 6, 3), in_view (T, 6))``; undefined points (nothing of the axis in view)
        are NaN with ``in_view`` false.
    """
    w = np.asarray(wrist_m, dtype=np.float64)
    h = np.asarray(hinge_m, dtype=np.float64)
    tips = np.asarray(jaw_tips_m, dtype=np.float64)
    bases = np.asarray(jaw_bases_m, dtype=np.float64)
    t = w.shape[0]
    r = np.broadcast_to(np.asarray(rcm_m, dtype=np.float64), (t, 3))
    distal_pt = tips.mean(axis=1)
    nodes = np.stack([r, w, h, distal_pt], axis=1)  # (T, 4, 3)
    a, b = nodes[:, :-1], nodes[:, 1:]  # (T, 3, 3) segments
    s_in, s_out = clip_segments_to_frustum(a, b, camera.frustum_planes())
    seg_len = np.linalg.norm(b - a, axis=-1)
    has = s_in <= s_out  # (T, 3)
    out = np.full((t, 6, 3), np.nan)
    in_view = np.zeros((t, 6), dtype=bool)

    def point(seg: NDArray[np.int64], s: FloatArray) -> FloatArray:
        rows = np.arange(t)
        return np.asarray(a[rows, seg] + s[:, None] * (b[rows, seg] - a[rows, seg]))

    any_vis = has.any(axis=1)
    first = np.argmax(has, axis=1)
    last = 2 - np.argmax(has[:, ::-1], axis=1)
    rows = np.arange(t)
    entry = point(first, s_in[rows, first])
    dist = point(last, s_out[rows, last])
    out[any_vis, 2] = entry[any_vis]
    out[any_vis, 1] = dist[any_vis]
    in_view[any_vis, 1] = in_view[any_vis, 2] = True
    # centroid: arc-length midpoint of the visible shaft + wrist
    vis_len = np.where(has[:, :2], (s_out[:, :2] - s_in[:, :2]) * seg_len[:, :2], 0.0)
    total = vis_len.sum(axis=1)
    ok = total > 0
    half = total / 2.0
    on_first = half <= vis_len[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        s0 = s_in[:, 0] + half / seg_len[:, 0]
        s1 = s_in[:, 1] + (half - vis_len[:, 0]) / seg_len[:, 1]
    seg = np.where(on_first, 0, 1).astype(np.int64)
    s = np.where(on_first, s0, s1)
    c = point(seg, np.nan_to_num(s))
    out[ok, 0] = c[ok]
    in_view[ok, 0] = True
    parts = np.stack(
        [(w + h) / 2.0, (bases[:, 0] + tips[:, 0]) / 2.0, (bases[:, 1] + tips[:, 1]) / 2.0], axis=1
    )
    out[:, 3:6] = parts
    in_view[:, 3:6] = camera.in_view(parts)
    out[:, 3:6][~in_view[:, 3:6]] = np.nan
    return out, in_view


def landmark_visibility(
    camera: PinholeCamera,
    arm: int,
    points_m: NDArray[Any],
    in_view: NDArray[np.bool_],
    labels: NDArray[np.uint8],
    instrument_depth_m: NDArray[Any],
    scene_depth_m: NDArray[Any],
) -> NDArray[np.bool_]:
    """``(6,)`` visibility of one arm's landmarks in one rendered frame.

    Args:
        camera: The camera.
        arm: 0 (PSM1) or 1 (PSM2).
        points_m: ``(6, 3)`` landmarks (:func:`landmarks_3d`).
        in_view: ``(6,)``.
        labels: ``(H, W)`` rendered labels.
        instrument_depth_m: ``(H, W)`` rendered instrument depth (used where ``labels > 0``).
        scene_depth_m: ``(H, W)`` tissue depth (used where ``labels == 0``).

    Returns:
        ``in_view`` and not occluded: a landmark is occluded when the label at its pixel is not
        one of its own (its part for wrist and grippers, any part of its arm for centroid,
        distal and entry) and that surface lies in front of the landmark.
    """
    vis = np.array(in_view, dtype=bool, copy=True)
    if not vis.any():
        return vis
    pts = np.asarray(points_m, dtype=np.float64)
    px = camera.pixel_of(camera.project(pts))
    own_arm = {part_label(arm, p) for p in range(4)}
    for k in np.flatnonzero(vis):
        col, row = int(px[k, 0]), int(px[k, 1])
        lab = int(labels[row, col])
        own = own_arm if k < 3 else {part_label(arm, k - 2)}
        surface = instrument_depth_m[row, col] if lab else scene_depth_m[row, col]
        if lab not in own and float(surface) < float(pts[k, 2]):
            vis[k] = False
    return vis


@dataclass(frozen=True, eq=False)
class EpisodeGroundTruth:
    """Ground truth of one episode, per video frame ``t`` (``T`` frames, ``A = 2`` arms).

    Attributes:
        episode_index: Index in the leaf.
        offset_frames: ``k``: video frame ``t`` shows the state at frame index
            ``frame_index[t] + k`` (row ``t + k`` when no gap lies in between).
        video_frame_index: ``(T,)`` int64 frame index (recording clock) of the state each video
            frame shows; may fall in a dropped run or outside the episode.
        landmarks_px: ``(T, A, 6, 2)`` float32 pixel coordinates (NaN when not in view).
        landmarks_cam_m: ``(T, A, 6, 3)`` float64 camera-frame points.
        in_view: ``(T, A, 6)`` bool.
        visible: ``(T, A, 6)`` bool.
        motion_class: ``(T, A)`` uint8 class of each *parquet row* (recorded kinematics).
        video_motion_class: ``(T, A)`` uint8 class of the state each video frame shows.
        video_state: ``(T, A, 8)`` float64 state each video frame shows, in the arm's base
            frame, ``[position_m, quat_xyzw, jaw_rad]``.
        rcm_cam_m: ``(A, 3)``.
        wrist_cam_m: ``(T, A, 3)``.
        hinge_cam_m: ``(T, A, 3)``.
        jaw_bases_cam_m: ``(T, A, 2, 3)``.
        jaw_tips_cam_m: ``(T, A, 2, 3)``.
        camera_to_base: ``(A, 4, 4)`` rigid transforms ``p_base = R p_cam + t``.
        scene_depth_m: ``(H, W)`` float32 tissue depth (static).
        gaps: Recording gaps as dicts (see :func:`openh_kin.synth.make_cohort`).
        attrs: The group's other attributes.
    """

    episode_index: int
    offset_frames: int
    video_frame_index: NDArray[np.int64]
    landmarks_px: NDArray[np.float32]
    landmarks_cam_m: FloatArray
    in_view: NDArray[np.bool_]
    visible: NDArray[np.bool_]
    motion_class: NDArray[np.uint8]
    video_motion_class: NDArray[np.uint8]
    video_state: FloatArray
    rcm_cam_m: FloatArray
    wrist_cam_m: FloatArray
    hinge_cam_m: FloatArray
    jaw_bases_cam_m: FloatArray
    jaw_tips_cam_m: FloatArray
    camera_to_base: FloatArray
    scene_depth_m: NDArray[np.float32]
    gaps: tuple[Mapping[str, Any], ...]
    attrs: Mapping[str, Any]

    @property
    def n_frames(self) -> int:
        """Number of video frames ``T``."""
        return int(self.video_frame_index.shape[0])


_SMALL = (
    "video_frame_index",
    "landmarks_px",
    "landmarks_cam_m",
    "in_view",
    "visible",
    "motion_class",
    "video_motion_class",
    "video_state",
    "rcm_cam_m",
    "wrist_cam_m",
    "hinge_cam_m",
    "jaw_bases_cam_m",
    "jaw_tips_cam_m",
    "camera_to_base",
    "scene_depth_m",
)


GZIP_LEVEL = 4
"""Deflate level of the per-pixel datasets (chunks of one frame, byte-shuffled first)."""


def compress_frames(maps: NDArray[Any], level: int = GZIP_LEVEL) -> list[bytes]:
    """HDF5 ``shuffle`` + ``gzip`` chunks of ``(T, H, W)`` maps, one chunk per frame.

    The bytes equal what HDF5's filter pipeline writes for chunks ``(1, H, W)`` with
    ``shuffle=True, compression="gzip"``, so workers can compress and the writer stores them
    with ``write_direct_chunk``.
    """
    a = np.ascontiguousarray(maps)
    size = a.dtype.itemsize
    out = []
    for frame in a:
        raw = frame.reshape(-1).view(np.uint8)
        if size > 1:
            raw = raw.reshape(-1, size).T
        out.append(zlib.compress(np.ascontiguousarray(raw).tobytes(), level))
    return out


def _group_name(episode_index: int) -> str:
    return f"episode_{episode_index:06d}"


class GroundTruthWriter:
    """Write ``ground_truth.h5`` for one leaf, atomically and deterministically.

    Args:
        path: Target file.
        camera: The leaf's camera (stored as attributes).
        leaf: Leaf path relative to the Open-H root.
        fps: Frame rate.
        attrs: More root attributes (JSON-encoded when not scalar).
        force: Replace an existing file.

    Raises:
        OutputExistsError: ``path`` exists and ``force`` is false.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        camera: PinholeCamera,
        leaf: str,
        fps: float,
        attrs: Mapping[str, Any] | None = None,
        force: bool = False,
    ) -> None:
        import h5py

        self.path = Path(path)
        self.camera = camera
        self._ctx = atomic_path(self.path, force=force)
        tmp = self._ctx.__enter__()
        self._file = h5py.File(tmp, "w", track_order=False)
        root = self._file.attrs
        root["schema"] = GT_SCHEMA
        root["schema_version"] = GT_SCHEMA_VERSION
        root["openh_kin_version"] = package_version()
        root["leaf"] = leaf
        root["fps"] = float(fps)
        root["camera"] = json.dumps(camera.to_dict(), sort_keys=True)
        root["camera_matrix"] = camera.matrix
        root["label_names"] = json.dumps(list(LABEL_NAMES))
        root["landmark_names"] = json.dumps(list(LANDMARK_NAMES))
        root["motion_class_names"] = json.dumps(list(MOTION_CLASSES))
        root["arms"] = json.dumps(["psm1", "psm2"])
        for key, value in sorted((attrs or {}).items()):
            root[key] = value if isinstance(value, (int, float, str)) else json.dumps(value)
        self._gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
        self._gcpl.set_obj_track_times(False)
        self._closed = False

    def _dataset(self, group: Any, name: str, data: NDArray[Any]) -> None:
        a = np.ascontiguousarray(data)
        kw: dict[str, Any] = {"track_times": False}
        if a.size > 256:
            kw.update(compression="gzip", compression_opts=GZIP_LEVEL, shuffle=True)
        group.create_dataset(name, data=a, **kw)

    def _maps(
        self,
        group: Any,
        name: str,
        dtype: Any,
        n_frames: int,
        maps: NDArray[Any] | None,
        chunks: Sequence[bytes] | None,
    ) -> None:
        h, w = self.camera.height, self.camera.width
        if chunks is None:
            if maps is None:
                raise FormatError(f"{name}: give the maps or their compressed chunks")
            arr = np.asarray(maps, dtype=dtype)
            if arr.shape != (n_frames, h, w):
                raise FormatError(f"{name} has shape {arr.shape}, expected ({n_frames}, {h}, {w})")
            chunks = compress_frames(arr)
        if len(chunks) != n_frames:
            raise FormatError(f"{name}: {len(chunks)} chunks for {n_frames} frames")
        d = group.create_dataset(
            name,
            shape=(n_frames, h, w),
            dtype=dtype,
            chunks=(1, h, w) if n_frames else None,
            compression="gzip",
            compression_opts=GZIP_LEVEL,
            shuffle=True,
            track_times=False,
        )
        for t, chunk in enumerate(chunks):
            d.id.write_direct_chunk((t, 0, 0), chunk)

    def add_episode(
        self,
        gt: EpisodeGroundTruth,
        *,
        labels: NDArray[np.uint8] | None = None,
        instrument_depth_m: NDArray[Any] | None = None,
        label_chunks: Sequence[bytes] | None = None,
        depth_chunks: Sequence[bytes] | None = None,
    ) -> None:
        """Write one episode group.

        Args:
            gt: The small per-frame arrays and attributes.
            labels: ``(T, H, W)`` uint8 part labels of the video frames, or
            instrument_depth_m: ``(T, H, W)`` instrument depth in metres (0 off instruments),
                stored as float16; or
            label_chunks: :func:`compress_frames` of the labels (uint8), and
            depth_chunks: :func:`compress_frames` of the float16 depth.

        Raises:
            FormatError: a map has the wrong shape or is missing.
        """
        import h5py

        if self._closed:
            raise FormatError(f"{self.path}: writer is closed")
        name = _group_name(gt.episode_index)
        gid = h5py.h5g.create(self._file.id, name.encode(), gcpl=self._gcpl)
        g = h5py.Group(gid)
        g.attrs["episode_index"] = gt.episode_index
        g.attrs["offset_frames"] = gt.offset_frames
        g.attrs["n_frames"] = gt.n_frames
        g.attrs["gaps"] = json.dumps([dict(x) for x in gt.gaps], sort_keys=True)
        for key, value in sorted(gt.attrs.items()):
            g.attrs[key] = value if isinstance(value, (int, float, str)) else json.dumps(value)
        for field_name in _SMALL:
            self._dataset(g, field_name, getattr(gt, field_name))
        self._maps(g, "labels", np.uint8, gt.n_frames, labels, label_chunks)
        self._maps(
            g, "instrument_depth_m", np.float16, gt.n_frames, instrument_depth_m, depth_chunks
        )

    def close(self) -> Path:
        """Finish the file and move it into place."""
        if not self._closed:
            self._closed = True
            self._file.close()
            self._ctx.__exit__(None, None, None)
        return self.path

    def abort(self) -> None:
        """Discard the file."""
        if not self._closed:
            self._closed = True
            self._file.close()
            err = RuntimeError("aborted")
            with contextlib.suppress(RuntimeError):
                self._ctx.__exit__(RuntimeError, err, None)

    def __enter__(self) -> GroundTruthWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class GroundTruth:
    """Read a ground-truth sidecar (``<leaf>/synth/ground_truth.h5``).

    Use as a context manager. ``gt.episode(i)`` gives the small arrays; ``gt.labels(i)`` and
    ``gt.depth_m(i)`` read per-pixel maps for all frames or selected ones.

    Raises:
        DatasetNotFoundError: the file does not exist.
        FormatError: it is not a ground-truth file of a supported schema version.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        import h5py

        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetNotFoundError(
                f"{self.path} does not exist; generate it with `openh-kin synth`"
            )
        self._file = h5py.File(self.path, "r")
        attrs = self._file.attrs
        if attrs.get("schema") != GT_SCHEMA:
            raise FormatError(f"{self.path}: schema is {attrs.get('schema')!r}, not {GT_SCHEMA!r}")
        if int(attrs["schema_version"]) > GT_SCHEMA_VERSION:
            raise FormatError(
                f"{self.path}: schema_version {int(attrs['schema_version'])} is newer than this "
                f"openh-kin reads ({GT_SCHEMA_VERSION}); upgrade openh-kin"
            )
        cam = json.loads(str(attrs["camera"]))
        cam.pop("model", None)
        self.camera = PinholeCamera(**cam)
        self.fps = float(attrs["fps"])
        self.leaf = str(attrs["leaf"])

    @property
    def episode_indices(self) -> tuple[int, ...]:
        """Episode indices present, sorted."""
        return tuple(sorted(int(k.split("_")[1]) for k in self._file if k.startswith("episode_")))

    def _group(self, episode_index: int) -> Any:
        name = _group_name(episode_index)
        if name not in self._file:
            raise DatasetNotFoundError(
                f"{self.path}: no ground truth for episode {episode_index} "
                f"(have {len(self.episode_indices)} episodes)"
            )
        return self._file[name]

    def episode(self, episode_index: int) -> EpisodeGroundTruth:
        """All per-frame small arrays of one episode."""
        g = self._group(episode_index)
        arrays = {k: np.asarray(g[k][()]) for k in _SMALL}
        skip = {"episode_index", "offset_frames", "n_frames", "gaps"}
        extra = {k: _attr(v) for k, v in g.attrs.items() if k not in skip}
        return EpisodeGroundTruth(
            episode_index=int(g.attrs["episode_index"]),
            offset_frames=int(g.attrs["offset_frames"]),
            gaps=tuple(json.loads(str(g.attrs["gaps"]))),
            attrs=extra,
            **arrays,
        )

    def labels(self, episode_index: int, frames: Sequence[int] | None = None) -> Any:
        """``(N, H, W)`` uint8 part labels (all frames when ``frames`` is ``None``)."""
        d = self._group(episode_index)["labels"]
        return np.asarray(d[()] if frames is None else d[np.asarray(frames)])

    def depth_m(self, episode_index: int, frames: Sequence[int] | None = None) -> Any:
        """``(N, H, W)`` float32 full depth maps: instrument depth over the tissue depth."""
        g = self._group(episode_index)
        d = g["instrument_depth_m"]
        inst = np.asarray(d[()] if frames is None else d[np.asarray(frames)], dtype=np.float32)
        scene = np.asarray(g["scene_depth_m"][()], dtype=np.float32)
        return np.where(inst > 0, inst, scene[None])

    def __iter__(self) -> Iterator[EpisodeGroundTruth]:
        for i in self.episode_indices:
            yield self.episode(i)

    def __len__(self) -> int:
        return len(self.episode_indices)

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def __enter__(self) -> GroundTruth:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _attr(value: Any) -> Any:
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str):
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    if isinstance(value, np.generic):
        return value.item()
    return value
