"""Metadata of one LeRobot leaf: ``meta/info.json``, its features and the path templates.

:func:`read_info` parses and validates ``info.json`` into a :class:`LeafInfo` (features as
:class:`FeatureSpec`); the episode table is :mod:`openh_kin.io.episode_table` and the splits
:mod:`openh_kin.io.leaf_splits`. Nothing here reads parquet data. Conventions: episode chunks are
``episode_index // chunks_size``; every defect that is worked around becomes a
:class:`~openh_kin.episode.Repair` with a stable ``kind`` (listed in ``docs/formats.md``);
conditions that change nothing we return become notes.

``info.json`` is LeRobot's format, not openh-kin's: it has no ``schema`` header, and its checks
stay hand-written because most of them repair or note (a non-integer or float ``fps``, an old
``codebase_version``) rather than refuse.
"""

from __future__ import annotations

import math
import os
import re
import string
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from openh_kin.episode import Repair
from openh_kin.errors import DatasetNotFoundError, FormatError
from openh_kin.user_files import decode_json, is_present, read_user_file

__all__ = [
    "DEFAULT_FEATURES",
    "FeatureSpec",
    "LeafInfo",
    "find_leaves",
    "flatten_names",
    "format_template",
    "read_info",
    "template_regex",
]

DEFAULT_FEATURES: tuple[str, ...] = (
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
)
"""Columns every LeRobot leaf has (``timestamp`` float32, the others int64)."""

_TEMPLATE_FIELDS = frozenset(
    {"episode_chunk", "episode_index", "video_key", "chunk_index", "file_index"}
)


# --------------------------------------------------------------------------------------------
# features and info.json
# --------------------------------------------------------------------------------------------
def flatten_names(names: Any) -> tuple[str, ...] | None:
    """Flatten a feature's ``names`` into one tuple of strings, or ``None`` when there are none.

    Accepts a flat list (``["x", "y"]``), nested lists (JHU ``[["psm1_pose.position.x", ...]]``)
    and dicts (``{"motors": [...]}``; several keys are concatenated in order). Non-string
    leaves are converted with ``str``.
    """
    if names is None:
        return None
    out: list[str] = []

    def walk(obj: Any) -> None:
        if isinstance(obj, Mapping):
            for v in obj.values():
                walk(v)
        elif isinstance(obj, list | tuple):
            for v in obj:
                walk(v)
        elif obj is not None:
            out.append(str(obj))

    walk(names)
    return tuple(out) if out else None


@dataclass(frozen=True)
class FeatureSpec:
    """One entry of ``info.json`` ``features``.

    Attributes:
        name: Feature (column) name.
        dtype: ``float32``, ``int64``, ``string``, ``video``, ``image``, ...
        shape: ``(1,)`` for scalars, ``(D,)`` for vectors, ``(H, W, C)`` for images and video.
        names: The raw ``names`` value from ``info.json``.
        flat_names: ``names`` flattened (:func:`flatten_names`), or ``None``.
        info: The video ``info`` block, or ``None``.
    """

    name: str
    dtype: str
    shape: tuple[int, ...]
    names: Any
    flat_names: tuple[str, ...] | None
    info: Mapping[str, Any] | None = None

    @property
    def size(self) -> int:
        """Number of elements per frame (product of ``shape``)."""
        return math.prod(self.shape) if self.shape else 1

    @property
    def is_video(self) -> bool:
        """Whether this is a camera stored as mp4."""
        return self.dtype == "video"


@dataclass(frozen=True)
class LeafInfo:
    """Validated ``meta/info.json`` of one leaf.

    Attributes:
        path: The leaf folder.
        codebase_version: ``"v2.0"``, ``"v2.1"`` or ``"v3.0"`` as written in the file.
        robot_type: e.g. ``"dvrk"``, or ``None``.
        fps: Frame rate (frames per second, > 0); ``30.0`` is read as ``30``.
        total_episodes: As declared (the episode table may disagree; see the reader's notes).
        total_frames: As declared.
        total_tasks: As declared.
        chunks_size: Episodes (v2) or files (v3) per chunk folder.
        data_path: Parquet path template, relative to ``path``.
        video_path: mp4 path template, or ``None`` for a leaf without video.
        features: Feature specs by name, in file order.
        splits: Raw ``splits`` strings by split name (any case kept).
        raw: The whole parsed JSON object.
    """

    path: Path
    codebase_version: str
    robot_type: str | None
    fps: float
    total_episodes: int
    total_frames: int
    total_tasks: int
    chunks_size: int
    data_path: str
    video_path: str | None
    features: Mapping[str, FeatureSpec]
    splits: Mapping[str, str]
    raw: Mapping[str, Any] = field(repr=False)

    @property
    def video_keys(self) -> tuple[str, ...]:
        """Names of the ``video`` features, in file order."""
        return tuple(k for k, f in self.features.items() if f.is_video)

    @property
    def is_v3(self) -> bool:
        """Whether the leaf uses the v3.0 layout (many episodes per file)."""
        return self.codebase_version.startswith("v3")


MAX_FPS = 10_000.0
"""The largest ``fps`` accepted in ``info.json`` (no camera or robot log of a leaf runs faster)."""


def show_value(value: Any, limit: int = 60) -> str:
    """``repr(value)`` for a message, shortened: huge integers by their digit count."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**15:
        return f"a {len(str(abs(value)))}-digit integer"
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _chunks_size(raw: Mapping[str, Any], path: Path) -> int:
    n = _int_field(raw, "chunks_size", path, 1000)
    if n < 1:
        raise FormatError(
            f"{path}: chunks_size must be >= 1 (episodes per chunk folder), found {n}; "
            "LeRobot writes 1000"
        )
    return n


def _int_field(raw: Mapping[str, Any], key: str, path: Path, default: int | None) -> int:
    value = raw.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
        if value is None and default is not None:
            return default
        raise FormatError(f"{path}: {key} must be an integer, found {show_value(value)}")
    if value < 0:
        raise FormatError(f"{path}: {key} must be >= 0, found {show_value(value)}")
    return int(value)


def read_info(leaf: Path) -> tuple[LeafInfo, list[Repair], list[str]]:
    """Parse and validate ``leaf/meta/info.json``.

    Returns:
        The :class:`LeafInfo`, leaf-level repairs (kind ``fps_non_integer``) and notes.

    Raises:
        DatasetNotFoundError: no ``meta/info.json``.
        FormatError: invalid JSON, an unsupported ``codebase_version``, or a missing or invalid
            required key (``codebase_version``, ``fps``, ``features``, ``data_path``).
    """
    path = leaf / "meta" / "info.json"
    if not is_present(path):
        raise DatasetNotFoundError(
            f"{leaf} is not a LeRobot leaf: {path} does not exist (a leaf is a folder with "
            "meta/info.json)"
        )
    data = read_user_file(path, what="")
    try:
        raw = decode_json(data, what="", path=path)
    except FormatError as exc:
        raise FormatError(
            f"{exc}; restore it from the dataset source (re-download the leaf's meta/ folder) "
            "or remove the leaf"
        ) from exc
    if not isinstance(raw, dict):
        raise FormatError(
            f"{path}: expected a JSON object, found {type(raw).__name__}; restore it from the "
            "dataset source (re-download the leaf's meta/ folder)"
        )
    repairs: list[Repair] = []
    notes: list[str] = []

    version = raw.get("codebase_version")
    if not isinstance(version, str) or not re.fullmatch(r"v[23]\.\d+", version):
        raise FormatError(
            f"{path}: codebase_version {version!r} is not supported; openh-kin reads LeRobot "
            "v2.0, v2.1 and v3.0 leaves (convert older ones with lerobot first)"
        )
    if version.startswith("v2") and version != "v2.1":
        notes.append(f"codebase_version {version} read with the v2.1 layout")

    fps_raw = raw.get("fps")
    if isinstance(fps_raw, bool) or not isinstance(fps_raw, int | float):
        raise FormatError(f"{path}: fps must be a number, found {show_value(fps_raw)}")
    try:
        fps = float(fps_raw)
    except OverflowError:
        fps = math.inf
    if not math.isfinite(fps) or fps <= 0 or fps > MAX_FPS:
        raise FormatError(
            f"{path}: fps must be a finite number in (0, {MAX_FPS:g}], found "
            f"{show_value(fps_raw)}; set the recording rate of the leaf (e.g. 30)"
        )
    if fps != round(fps):
        repairs.append(
            Repair(
                "fps_non_integer",
                f"{path}: fps {fps_raw!r} is not an integer; kept as {fps!r} for timestamps "
                "and gaps",
            )
        )
    elif isinstance(fps_raw, float):
        notes.append(f"fps stored as float {fps_raw!r}, read as {int(fps)}")

    feats_raw = raw.get("features")
    if not isinstance(feats_raw, dict) or not feats_raw:
        raise FormatError(f"{path}: features must be a non-empty object, found {feats_raw!r}")
    features: dict[str, FeatureSpec] = {}
    for name, spec in feats_raw.items():
        if not isinstance(spec, dict) or not isinstance(spec.get("dtype"), str):
            raise FormatError(f"{path}: feature {name!r} needs a dtype, found {spec!r}")
        shape_raw = spec.get("shape", [1])
        if not isinstance(shape_raw, list | tuple) or not all(
            isinstance(s, int) and not isinstance(s, bool) for s in shape_raw
        ):
            raise FormatError(f"{path}: feature {name!r} has shape {shape_raw!r}, expected ints")
        names_raw = spec.get("names")
        if names_raw is not None and not isinstance(names_raw, list | dict):
            raise FormatError(
                f"{path}: feature {name!r} has names {show_value(names_raw)}; expected a list "
                "(or nested lists, or an object of lists) of strings, or null"
            )
        info_block = spec.get("info", spec.get("video_info"))
        features[name] = FeatureSpec(
            name=name,
            dtype=spec["dtype"],
            shape=tuple(int(s) for s in shape_raw),
            names=spec.get("names"),
            flat_names=flatten_names(spec.get("names")),
            info=dict(info_block) if isinstance(info_block, dict) else None,
        )

    data_path = raw.get("data_path")
    if not isinstance(data_path, str) or not data_path:
        raise FormatError(f"{path}: data_path must be a path template, found {data_path!r}")
    _check_template(data_path, path, "data_path")
    video_path = raw.get("video_path")
    if video_path is not None:
        if not isinstance(video_path, str):
            raise FormatError(f"{path}: video_path must be a string or null, found {video_path!r}")
        _check_template(video_path, path, "video_path")
    if video_path is None and any(f.is_video for f in features.values()):
        raise FormatError(f"{path}: video features are declared but video_path is null")

    splits_raw = raw.get("splits") or {}
    if not isinstance(splits_raw, dict):
        raise FormatError(f"{path}: splits must be an object, found {splits_raw!r}")
    robot_type = raw.get("robot_type")
    info = LeafInfo(
        path=leaf,
        codebase_version=version,
        robot_type=robot_type if isinstance(robot_type, str) else None,
        fps=float(int(fps)) if fps == round(fps) else fps,
        total_episodes=_int_field(raw, "total_episodes", path, 0),
        total_frames=_int_field(raw, "total_frames", path, 0),
        total_tasks=_int_field(raw, "total_tasks", path, 0),
        chunks_size=_chunks_size(raw, path),
        data_path=data_path,
        video_path=video_path,
        features=features,
        splits={str(k): str(v) for k, v in splits_raw.items()},
        raw=raw,
    )
    return info, repairs, notes


def _check_template(template: str, path: Path, key: str) -> None:
    try:
        parsed = list(string.Formatter().parse(template))
    except ValueError as exc:
        raise FormatError(f"{path}: {key} {template!r} is not a format template: {exc}") from exc
    unknown = {f for _, f, _, _ in parsed if f is not None} - _TEMPLATE_FIELDS
    if unknown:
        raise FormatError(
            f"{path}: {key} {template!r} uses unknown fields {sorted(unknown)}; known are "
            f"{sorted(_TEMPLATE_FIELDS)}"
        )
    sample = {f: ("key" if f == "video_key" else 0) for f in _TEMPLATE_FIELDS}
    try:
        template.format(**sample)
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        raise FormatError(
            f"{path}: {key} {template!r} is not a usable format template ({exc}); LeRobot "
            "writes e.g. 'data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet'"
        ) from exc


def format_template(template: str, **fields: Any) -> str:
    """Format a ``data_path``/``video_path`` template (``case-000`` or ``chunk-000`` alike)."""
    return template.format(**fields)


def template_regex(template: str) -> re.Pattern[str]:
    """A regex matching the paths a template can produce, with one named group per field."""
    parts: list[str] = []
    seen: set[str] = set()
    for literal, name, _spec, _conv in string.Formatter().parse(template):
        parts.append(re.escape(literal))
        if name is None:
            continue
        if name in seen:
            parts.append(f"(?P={name})")
            continue
        seen.add(name)
        parts.append(f"(?P<{name}>[^/]+)" if name == "video_key" else f"(?P<{name}>\\d+)")
    return re.compile("".join(parts) + r"\Z")


def find_leaves(path: str | os.PathLike[str]) -> list[Path]:
    """Every folder under ``path`` (``path`` included) with ``meta/info.json``, sorted.

    A leaf's own sub-folders are not searched.

    Raises:
        DatasetNotFoundError: ``path`` does not exist.
    """
    root = Path(path).expanduser()
    if not root.exists():
        raise DatasetNotFoundError(f"{root} does not exist")
    if is_present(root / "meta" / "info.json"):
        return [root]
    out: list[Path] = []
    for dirpath, dirs, _files in os.walk(root):
        d = Path(dirpath)
        if is_present(d / "meta" / "info.json"):
            out.append(d)
            dirs[:] = []
            continue
        dirs[:] = sorted(x for x in dirs if not x.startswith("."))
    return sorted(out)
