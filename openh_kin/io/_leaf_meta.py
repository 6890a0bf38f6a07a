"""Metadata of one LeRobot leaf: ``meta/info.json``, path templates, the episode table, splits.

Nothing here reads parquet *data*: episode tables come from ``meta/episodes.jsonl``,
``meta/episodes_stats.jsonl``, parquet footers (row counts and row-group statistics) or the v3.0
``meta/episodes/*.parquet`` table. Conventions: episode chunks are ``episode_index //
chunks_size``; ``splits`` strings ``"a:b"`` are end-exclusive ranges as in LeRobot; every defect
that is worked around becomes a :class:`~openh_kin.episode.Repair` with a stable ``kind``
(listed in ``docs/formats.md``); conditions that change nothing we return become notes.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import string
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from openh_kin.episode import Repair
from openh_kin.errors import DatasetNotFoundError, FormatError

__all__ = [
    "DEFAULT_FEATURES",
    "EpisodeMeta",
    "FeatureSpec",
    "LeafInfo",
    "VideoRef",
    "flatten_names",
    "format_template",
    "load_episode_table",
    "load_tasks",
    "parse_splits",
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


def _int_field(raw: Mapping[str, Any], key: str, path: Path, default: int | None) -> int:
    value = raw.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
        if value is None and default is not None:
            return default
        raise FormatError(f"{path}: {key} must be an integer, found {value!r}")
    if value < 0:
        raise FormatError(f"{path}: {key} must be >= 0, found {value!r}")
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
    if not path.is_file():
        raise DatasetNotFoundError(
            f"{leaf} is not a LeRobot leaf: {path} does not exist (a leaf is a folder with "
            "meta/info.json)"
        )
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(
            f"{path} is not valid JSON: {exc}; restore it from the dataset source (re-download "
            "the leaf's meta/ folder) or remove the leaf"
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
        raise FormatError(f"{path}: fps must be a number, found {fps_raw!r}")
    fps = float(fps_raw)
    if not math.isfinite(fps) or fps <= 0:
        raise FormatError(f"{path}: fps must be finite and > 0, found {fps_raw!r}")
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
        chunks_size=max(_int_field(raw, "chunks_size", path, 1000), 1),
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


# --------------------------------------------------------------------------------------------
# episode table
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VideoRef:
    """Where one episode's frames of one camera are.

    Attributes:
        path: The mp4 file.
        from_timestamp_s: Start of the episode inside the file (0 for v2.1), seconds.
        to_timestamp_s: End (exclusive) inside the file, or ``None`` for a whole v2.1 file.
    """

    path: Path
    from_timestamp_s: float = 0.0
    to_timestamp_s: float | None = None


@dataclass(frozen=True)
class EpisodeMeta:
    """One row of a leaf's episode table; no parquet data is read to build it.

    Attributes:
        episode_index: The leaf's ``episode_index``.
        length: Declared number of frames.
        tasks: Task strings (empty when the table does not say).
        data_file: Parquet file holding the episode's rows.
        row_range: ``(start, stop)`` rows of this episode inside ``data_file``.
        videos: ``VideoRef`` per camera key whose file exists on disk.
        flags: e.g. ``"missing_video:<key>"`` for every declared camera without a file.
    """

    episode_index: int
    length: int
    tasks: tuple[str, ...]
    data_file: Path
    row_range: tuple[int, int]
    videos: Mapping[str, VideoRef]
    flags: tuple[str, ...] = ()


@dataclass
class EpisodeTable:
    """What :func:`load_episode_table` found."""

    episodes: list[EpisodeMeta]
    source: str
    repairs: list[Repair] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    rejected: dict[int, str] = field(default_factory=dict)


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise FormatError(f"{path}:{lineno}: invalid JSON line: {exc}") from exc
            if not isinstance(obj, dict):
                raise FormatError(f"{path}:{lineno}: expected an object, found {obj!r}")
            rows.append(obj)
    return rows


def _as_index(value: Any, where: str) -> int:
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
        raise FormatError(f"{where}: expected an integer, found {value!r}")
    return int(value)


def _existing_files(leaf: Path, rel_paths: Iterable[str]) -> set[str]:
    """Which of ``rel_paths`` exist, listing each parent folder once (cheap on big leaves)."""
    by_dir: dict[str, list[str]] = {}
    for rel in rel_paths:
        d, _, name = rel.rpartition("/")
        by_dir.setdefault(d, []).append(name)
    found: set[str] = set()
    for d, names in by_dir.items():
        folder = leaf / d if d else leaf
        try:
            present = {e.name for e in os.scandir(folder) if e.is_file()}
        except (FileNotFoundError, NotADirectoryError):
            continue
        for name in names:
            if name in present:
                found.add(f"{d}/{name}" if d else name)
    return found


def _scan_templates(leaf: Path, template: str) -> list[tuple[str, dict[str, str]]]:
    """Every file under ``leaf`` matching ``template``: ``(relative path, fields)``, sorted."""
    rx = template_regex(template)
    literal_prefix = template.split("{", 1)[0]
    top = literal_prefix.rsplit("/", 1)[0] if "/" in literal_prefix else ""
    base = leaf / top if top else leaf
    out: list[tuple[str, dict[str, str]]] = []
    if not base.is_dir():
        return out
    for dirpath, _dirs, files in os.walk(base):
        rel_dir = Path(dirpath).relative_to(leaf).as_posix()
        for name in files:
            rel = f"{rel_dir}/{name}" if rel_dir != "." else name
            m = rx.match(rel)
            if m:
                out.append((rel, m.groupdict()))
    out.sort()
    return out


def _length_from_stats(stats: Any) -> int | None:
    if not isinstance(stats, dict):
        return None
    for key in ("frame_index", "index", "timestamp", "episode_index", *stats.keys()):
        entry = stats.get(key)
        if isinstance(entry, dict) and "count" in entry:
            try:
                return _as_index(entry["count"], "count")
            except FormatError:
                continue
    return None


def _v2_rows(leaf: Path) -> tuple[list[tuple[int, int | None, tuple[str, ...]]], str, list[Repair]]:
    """``(episode_index, length, tasks)`` rows of a v2 leaf and where they came from."""
    meta = leaf / "meta"
    ep_path = meta / "episodes.jsonl"
    if ep_path.is_file():
        rows = []
        for i, obj in enumerate(_read_jsonl(ep_path), 1):
            where = f"{ep_path}:{i}"
            tasks = obj.get("tasks") or []
            if isinstance(tasks, str):
                tasks = [tasks]
            length = obj.get("length")
            rows.append(
                (
                    _as_index(obj.get("episode_index"), where),
                    None if length is None else _as_index(length, where),
                    tuple(str(t) for t in tasks),
                )
            )
        return rows, "meta/episodes.jsonl", []
    stats_path = meta / "episodes_stats.jsonl"
    if stats_path.is_file():
        rows = []
        for i, obj in enumerate(_read_jsonl(stats_path), 1):
            idx = _as_index(obj.get("episode_index"), f"{stats_path}:{i}")
            rows.append((idx, _length_from_stats(obj.get("stats")), ()))
        return (
            rows,
            "meta/episodes_stats.jsonl",
            [
                Repair(
                    "episodes_table_missing",
                    f"{ep_path} is missing; episodes and lengths taken from {stats_path}",
                )
            ],
        )
    return (
        [],
        "data files",
        [
            Repair(
                "episodes_table_missing",
                f"{ep_path} and {stats_path} are missing; episodes found from the parquet files "
                "and lengths from their footers",
            )
        ],
    )


def _video_refs_v2(
    info: LeafInfo, leaf: Path, indices: Sequence[int]
) -> tuple[dict[int, dict[str, VideoRef]], dict[int, list[str]]]:
    refs: dict[int, dict[str, VideoRef]] = {i: {} for i in indices}
    flags: dict[int, list[str]] = {i: [] for i in indices}
    if info.video_path is None or not info.video_keys:
        return refs, flags
    wanted: dict[tuple[int, str], str] = {}
    for i in indices:
        for key in info.video_keys:
            wanted[(i, key)] = format_template(
                info.video_path,
                episode_chunk=i // info.chunks_size,
                episode_index=i,
                video_key=key,
                chunk_index=i // info.chunks_size,
                file_index=0,
            )
    present = _existing_files(leaf, wanted.values())
    for (i, key), rel in wanted.items():
        if rel in present:
            refs[i][key] = VideoRef(leaf / rel)
        else:
            flags[i].append(f"missing_video:{key}")
    return refs, flags


def load_episode_table(info: LeafInfo) -> EpisodeTable:
    """Build the episode table of a leaf without reading parquet data.

    v2: ``meta/episodes.jsonl``, else ``meta/episodes_stats.jsonl`` (lengths from stats
    ``count``), else the parquet files matching ``data_path`` (lengths from their footers).
    v3: ``meta/episodes/**/*.parquet``, else the data files' row groups (``episode_index``
    statistics). Episodes whose data file is missing are listed and rejected with the reason.
    """
    return _load_v3(info) if info.is_v3 else _load_v2(info)


def _load_v2(info: LeafInfo) -> EpisodeTable:
    leaf = info.path
    rows, source, repairs = _v2_rows(leaf)
    table = EpisodeTable([], source, repairs=list(repairs))

    def rel_data(i: int) -> str:
        return format_template(
            info.data_path,
            episode_chunk=i // info.chunks_size,
            episode_index=i,
            chunk_index=i // info.chunks_size,
            file_index=0,
        )

    if not rows:
        for _rel, fields in _scan_templates(leaf, info.data_path):
            if "episode_index" not in fields:
                raise FormatError(
                    f"{leaf}: data_path {info.data_path!r} has no {{episode_index}} field, so "
                    "episodes cannot be found without meta/episodes.jsonl"
                )
            rows.append((int(fields["episode_index"]), None, ()))
    seen: set[int] = set()
    unique: list[tuple[int, int | None, tuple[str, ...]]] = []
    for row in rows:
        if row[0] in seen:
            table.repairs.append(
                Repair("duplicate_episode", f"episode_index {row[0]} listed twice; first kept")
            )
            continue
        seen.add(row[0])
        unique.append(row)
    unique.sort(key=lambda r: r[0])
    indices = [r[0] for r in unique]
    rels = {i: rel_data(i) for i in indices}
    present = _existing_files(leaf, rels.values())
    refs, flags = _video_refs_v2(info, leaf, indices)
    for idx, length, tasks in unique:
        rel = rels[idx]
        path = leaf / rel
        if rel not in present:
            table.rejected[idx] = f"data file missing: {path}"
            n = length or 0
        elif length is None:
            n = pq.read_metadata(path).num_rows
        else:
            n = length
        table.episodes.append(
            EpisodeMeta(
                episode_index=idx,
                length=n,
                tasks=tasks,
                data_file=path,
                row_range=(0, n),
                videos=refs[idx],
                flags=tuple(flags[idx]),
            )
        )
    return table


_V3_META_COLUMNS = (
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)


def _load_v3(info: LeafInfo) -> EpisodeTable:
    leaf = info.path
    ep_dir = leaf / "meta" / "episodes"
    files = sorted(ep_dir.glob("**/*.parquet")) if ep_dir.is_dir() else []
    if not files:
        return _load_v3_from_data(info)
    table = EpisodeTable([], "meta/episodes")
    video_cols = [
        f"videos/{k}/{s}"
        for k in info.video_keys
        for s in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
    ]
    records: list[dict[str, Any]] = []
    for f in files:
        pf = pq.ParquetFile(f)
        names = set(pf.schema_arrow.names)
        missing = [
            c for c in ("episode_index", "dataset_from_index", "dataset_to_index") if c not in names
        ]
        if missing:
            raise FormatError(f"{f}: episode table lacks columns {missing}")
        cols = [c for c in (*_V3_META_COLUMNS, *video_cols) if c in names]
        records.extend(pf.read(columns=cols).to_pylist())
    records.sort(key=lambda r: int(r["episode_index"]))
    # first global index of each data file: from row-group statistics of `index`, else the
    # smallest dataset_from_index of the episodes stored in it
    file_first: dict[str, int] = {}
    for r in records:
        rel = _v3_data_rel(info, r)
        start = int(r["dataset_from_index"])
        file_first[rel] = min(file_first.get(rel, start), start)
    present = _existing_files(leaf, file_first)
    for rel in file_first:
        if rel in present:
            first = _first_index_from_footer(leaf / rel)
            if first is not None:
                file_first[rel] = first
    wanted_videos: dict[tuple[int, str], str] = {}
    for r in records:
        idx = int(r["episode_index"])
        for key in info.video_keys:
            ci, fi = r.get(f"videos/{key}/chunk_index"), r.get(f"videos/{key}/file_index")
            if ci is None or fi is None or info.video_path is None:
                continue
            wanted_videos[(idx, key)] = format_template(
                info.video_path, video_key=key, chunk_index=int(ci), file_index=int(fi)
            )
    present_videos = _existing_files(leaf, set(wanted_videos.values()))
    seen: set[int] = set()
    for r in records:
        idx = int(r["episode_index"])
        if idx in seen:
            table.repairs.append(
                Repair("duplicate_episode", f"episode_index {idx} listed twice; first kept")
            )
            continue
        seen.add(idx)
        rel = _v3_data_rel(info, r)
        start, stop = int(r["dataset_from_index"]), int(r["dataset_to_index"])
        length = r.get("length")
        n = stop - start if length is None else int(length)
        offset = file_first[rel]
        videos: dict[str, VideoRef] = {}
        flags: list[str] = []
        for key in info.video_keys:
            vrel = wanted_videos.get((idx, key))
            t0, t1 = r.get(f"videos/{key}/from_timestamp"), r.get(f"videos/{key}/to_timestamp")
            if vrel is None or vrel not in present_videos or t0 is None:
                flags.append(f"missing_video:{key}")
                continue
            videos[key] = VideoRef(leaf / vrel, float(t0), None if t1 is None else float(t1))
        if rel not in present:
            table.rejected[idx] = f"data file missing: {leaf / rel}"
        tasks = r.get("tasks") or []
        table.episodes.append(
            EpisodeMeta(
                episode_index=idx,
                length=n,
                tasks=tuple(str(t) for t in ([tasks] if isinstance(tasks, str) else tasks)),
                data_file=leaf / rel,
                row_range=(start - offset, stop - offset),
                videos=videos,
                flags=tuple(flags),
            )
        )
    return table


def _v3_data_rel(info: LeafInfo, r: Mapping[str, Any]) -> str:
    ci = r.get("data/chunk_index")
    fi = r.get("data/file_index")
    return format_template(
        info.data_path,
        chunk_index=int(ci or 0),
        file_index=int(fi or 0),
        episode_chunk=int(ci or 0),
        episode_index=int(r["episode_index"]),
    )


def _first_index_from_footer(path: Path) -> int | None:
    md = pq.read_metadata(path)
    if md.num_row_groups == 0:
        return None
    names = md.schema.to_arrow_schema().names
    if "index" not in names:
        return None
    col = md.row_group(0).column(names.index("index"))
    st = col.statistics
    if st is None or not st.has_min_max:
        return None
    return int(st.min)


def _load_v3_from_data(info: LeafInfo) -> EpisodeTable:
    leaf = info.path
    table = EpisodeTable(
        [],
        "data files",
        repairs=[
            Repair(
                "episodes_table_missing",
                f"{leaf / 'meta' / 'episodes'} has no parquet file; episodes found from the data "
                "files' episode_index column",
            )
        ],
    )
    spans: dict[int, tuple[Path, int, int]] = {}
    for rel, _fields in _scan_templates(leaf, info.data_path):
        path = leaf / rel
        pf = pq.ParquetFile(path)
        ep = pf.read(columns=["episode_index"]).column(0)
        values = ep.combine_chunks()
        if pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type):
            values = values.flatten()
        arr = values.to_numpy(zero_copy_only=False)
        if arr.size == 0:
            continue
        cuts = [0, *(int(c) + 1 for c in (arr[1:] != arr[:-1]).nonzero()[0]), int(arr.size)]
        for a, b in itertools.pairwise(cuts):
            idx = int(arr[a])
            if idx in spans:
                table.repairs.append(
                    Repair("duplicate_episode", f"episode_index {idx} found twice; first kept")
                )
                continue
            spans[idx] = (path, a, b)
    for idx in sorted(spans):
        path, a, b = spans[idx]
        table.episodes.append(
            EpisodeMeta(
                episode_index=idx,
                length=b - a,
                tasks=(),
                data_file=path,
                row_range=(a, b),
                videos={},
                flags=tuple(f"missing_video:{k}" for k in info.video_keys),
            )
        )
    return table


# --------------------------------------------------------------------------------------------
# tasks and splits
# --------------------------------------------------------------------------------------------
def load_tasks(info: LeafInfo) -> dict[int, str]:
    """``task_index -> task`` from ``meta/tasks.jsonl`` (v2) or ``meta/tasks.parquet`` (v3).

    The v3.0 task string is the pandas index named ``task`` (stored as a column ``task``, or
    ``__index_level_0__`` by older writers). Returns ``{}`` when the file is absent.
    """
    meta = info.path / "meta"
    out: dict[int, str] = {}
    jsonl = meta / "tasks.jsonl"
    if jsonl.is_file():
        for i, obj in enumerate(_read_jsonl(jsonl), 1):
            out[_as_index(obj.get("task_index"), f"{jsonl}:{i}")] = str(obj.get("task", ""))
        return out
    pq_path = meta / "tasks.parquet"
    if pq_path.is_file():
        tbl = pq.read_table(pq_path)
        names = tbl.column_names
        text_col = next((c for c in ("task", "__index_level_0__") if c in names), None)
        if text_col is None or "task_index" not in names:
            raise FormatError(
                f"{pq_path}: expected columns task_index and task (pandas index), found {names}"
            )
        for ti, task in zip(
            tbl.column("task_index").to_pylist(), tbl.column(text_col).to_pylist(), strict=True
        ):
            out[int(ti)] = str(task)
    return out


_SPLIT_RE = re.compile(r"\s*(\d+)\s*:\s*(\d+)\s*")


def parse_splits(
    info: LeafInfo, episode_indices: Sequence[int]
) -> tuple[dict[str, tuple[int, int]], dict[str, tuple[int, int]], list[Repair], list[str]]:
    """Parse ``splits`` (``"a:b"``, end-exclusive as in LeRobot) and check them.

    ``total_episodes`` is a count, and episode indices may be non-contiguous (an index at or
    above the count is legal), so ranges are checked against ``limit = max(total_episodes,
    max(episode_indices) + 1)``, not against ``total_episodes``.

    Returns:
        ``(ranges, ranges_inclusive, repairs, notes)``: ``ranges`` is ``{name: (start, stop)}``
        read end-exclusive (LeRobot's reading, the one openh-kin uses), clipped to ``limit``;
        ``ranges_inclusive`` is the same strings read end-inclusive (``"a:b"`` as ``(a, b + 1)``,
        clipped to ``limit``), for leaves whose writer meant ``a..b``; names are kept as
        written, any case. Repairs are leaf-level: ``splits_out_of_range`` for a range past
        ``limit``, ``splits_unparsed`` for a value that is not ``"a:b"`` with ``a <= b``.
        Notes list the episodes covered by no split; when reading the ranges end-inclusive
        would cover every episode, the note says so and gives both readings.
    """
    total = info.total_episodes
    limit = max(total, max(episode_indices) + 1) if episode_indices else total
    ranges: dict[str, tuple[int, int]] = {}
    inclusive: dict[str, tuple[int, int]] = {}
    repairs: list[Repair] = []
    notes: list[str] = []
    for name, value in info.splits.items():
        m = _SPLIT_RE.fullmatch(value)
        if m is None:
            repairs.append(
                Repair("splits_unparsed", f"split {name!r} = {value!r} is not 'a:b'; ignored")
            )
            continue
        a, b = int(m.group(1)), int(m.group(2))
        if b < a:
            repairs.append(
                Repair(
                    "splits_unparsed", f"split {name!r} = {value!r} ends before it starts; ignored"
                )
            )
            continue
        if b > limit:
            repairs.append(
                Repair(
                    "splits_out_of_range",
                    f"split {name!r} = {value!r} reaches past the episodes (total_episodes="
                    f"{total}, largest index {limit - 1}); clipped to {min(a, limit)}:{limit}",
                )
            )
        ranges[name] = (min(a, limit), min(b, limit))
        inclusive[name] = (min(a, limit), min(b + 1, limit))
    if ranges:
        uncovered = [i for i in episode_indices if not _covered(i, ranges)]
        if uncovered and all(_covered(i, inclusive) for i in episode_indices):
            readings = "; ".join(
                f"{name!r} = {info.splits[name]!r} covers {_span(ranges[name])} end-exclusive "
                f"(LeRobot), {_span(inclusive[name])} end-inclusive"
                for name in ranges
            )
            notes.append(
                f"{len(uncovered)} episodes are in no split ({_ranges_text(uncovered)}) read "
                "end-exclusive as LeRobot does; the ranges look end-inclusive: read "
                f"end-inclusive they cover every episode ({readings}); openh-kin keeps the "
                "end-exclusive reading (LeafReader.split_ranges_inclusive has the other)"
            )
        elif uncovered:
            notes.append(
                f"{len(uncovered)} episodes are in no split ({_ranges_text(uncovered)}); "
                "splits may be stale"
            )
    return ranges, inclusive, repairs, notes


def _covered(i: int, ranges: Mapping[str, tuple[int, int]]) -> bool:
    return any(a <= i < b for a, b in ranges.values())


def _span(r: tuple[int, int]) -> str:
    """``(0, 3)`` (end-exclusive) -> ``"0-2"``; an empty range -> ``"nothing"``."""
    a, b = r
    return "nothing" if b <= a else (f"{a}" if b == a + 1 else f"{a}-{b - 1}")


def _ranges_text(indices: Sequence[int], limit: int = 6) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"`` (first ``limit`` runs)."""
    runs: list[tuple[int, int]] = []
    for i in sorted(indices):
        if runs and i == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], i)
        else:
            runs.append((i, i))
    text = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in runs[:limit])
    return text + (", ..." if len(runs) > limit else "")
