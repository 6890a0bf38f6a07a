"""The episode table of a leaf (:class:`EpisodeMeta` per episode) and its tasks, from metadata.

Nothing here reads parquet *data*: episode tables come from ``meta/episodes.jsonl``,
``meta/episodes_stats.jsonl``, parquet footers (row counts and row-group statistics) or the v3.0
``meta/episodes/*.parquet`` table; tasks from ``meta/tasks.jsonl`` or ``meta/tasks.parquet``.
Episodes whose data file is missing are listed and rejected with the reason; every defect that
is worked around is a :class:`~openh_kin.episode.Repair`.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa

from openh_kin.episode import Repair
from openh_kin.errors import FormatError
from openh_kin.io.leaf_meta import LeafInfo, format_template, show_value, template_regex
from openh_kin.user_files import (
    is_present,
    open_parquet,
    read_parquet_metadata,
    read_parquet_table,
    read_user_jsonl,
    why_unusable,
)

__all__ = ["EpisodeMeta", "EpisodeTable", "VideoRef", "load_episode_table", "load_tasks"]


@dataclass(frozen=True)
class VideoRef:
    """Where one episode's frames of one camera are.

    Attributes:
        path: The mp4 file, or with ``images`` the episode's PNG folder.
        from_timestamp_s: Start of the episode inside the file (0 for v2.1), seconds.
        to_timestamp_s: End (exclusive) inside the file, or ``None`` for a whole v2.1 file.
        images: The mp4 is missing and the frames are PNG files left by the converter
            (``images/<video_key>/episode_<index:06d>/frame_<n:06d>.png``); the episode carries
            the flag ``video_from_images:<key>``.
    """

    path: Path
    from_timestamp_s: float = 0.0
    to_timestamp_s: float | None = None
    images: bool = False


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


def _read_jsonl(path: Path, what: str = "episode table") -> list[dict[str, Any]]:
    return read_user_jsonl(path, what=what)


def _as_index(value: Any, where: str, name: str = "episode_index") -> int:
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
        kind = " (a string)" if isinstance(value, str) else ""
        absent = " (absent)" if value is None else ""
        raise FormatError(
            f"{where}: {name} must be an integer, found {show_value(value)}{kind}{absent}"
        )
    return int(value)


def missing_reason(path: Path) -> str:
    """Why an episode's data file cannot be used, for its rejection."""
    why = why_unusable(path)
    if why is None or why == "does not exist":
        return f"data file missing: {path}"
    return f"data file {path} {why}"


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
            present = {e.name for e in os.scandir(folder) if _is_file(e)}
        except OSError:  # missing, not a folder, looping link, no permission
            continue
        for name in names:
            if name in present:
                found.add(f"{d}/{name}" if d else name)
    return found


def _is_file(entry: os.DirEntry[str]) -> bool:
    try:
        return entry.is_file()
    except OSError:  # a looping symbolic link
        return False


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
                return _as_index(entry["count"], "stats", "count")
            except FormatError:
                continue
    return None


def _v2_rows(leaf: Path) -> tuple[list[tuple[int, int | None, tuple[str, ...]]], str, list[Repair]]:
    """``(episode_index, length, tasks)`` rows of a v2 leaf and where they came from."""
    meta = leaf / "meta"
    ep_path = meta / "episodes.jsonl"
    stats_path = meta / "episodes_stats.jsonl"
    why_not = f"{ep_path} is missing"
    if is_present(ep_path):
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
                    None if length is None else _as_index(length, where, "length"),
                    tuple(str(t) for t in tasks),
                )
            )
        if rows:
            return rows, "meta/episodes.jsonl", []
        why_not = f"{ep_path} is empty"
    if is_present(stats_path):
        rows = []
        for i, obj in enumerate(_read_jsonl(stats_path, "episode stats table"), 1):
            idx = _as_index(obj.get("episode_index"), f"{stats_path}:{i}")
            rows.append((idx, _length_from_stats(obj.get("stats")), ()))
        if rows:
            return (
                rows,
                "meta/episodes_stats.jsonl",
                [
                    Repair(
                        "episodes_table_missing",
                        f"{why_not}; episodes and lengths taken from {stats_path}",
                    )
                ],
            )
        why_not += f" and {stats_path} is empty"
    else:
        why_not += f" and {stats_path} is missing"
    return (
        [],
        "data files",
        [
            Repair(
                "episodes_table_missing",
                f"{why_not}; episodes found from the parquet files and lengths from their footers",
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
        elif (folder := image_folder(leaf, key, i)) is not None:
            refs[i][key] = VideoRef(folder, images=True)
            flags[i].append(f"video_from_images:{key}")
        else:
            flags[i].append(f"missing_video:{key}")
    return refs, flags


IMAGES_TEMPLATE = "images/{video_key}/episode_{episode_index:06d}"
"""Where the converter leaves the PNG frames of an episode whose mp4 was never encoded
(lerobot's image-writer layout as we assume it; see docs/formats.md)."""


def image_folder(leaf: Path, key: str, episode_index: int) -> Path | None:
    """The episode's PNG folder under ``images/`` when it holds a ``frame_*.png``, else None."""
    folder = leaf / IMAGES_TEMPLATE.format(video_key=key, episode_index=episode_index)
    try:
        if not folder.is_dir():
            return None
        return folder if any(folder.glob("frame_*.png")) else None
    except OSError:
        return None


def unusable_note(leaf: Path, rels: Iterable[str], what: str) -> str | None:
    """A note naming the files of ``rels`` that are there but cannot be read as files."""
    bad = [
        (rel, why) for rel in rels if is_present(leaf / rel) and (why := why_unusable(leaf / rel))
    ]
    if not bad:
        return None
    rel, why = bad[0]
    return (
        f"{len(bad)} {what} {'file is' if len(bad) == 1 else 'files are'} present but not "
        f"readable files (first {rel} {why}); those episodes are flagged missing_video"
    )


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
    if (
        not is_present(leaf / "meta" / "episodes.jsonl")
        and (leaf / "meta" / "episodes").is_dir()
        and "{episode_index" not in info.data_path
    ):
        raise FormatError(
            f"{leaf / 'meta' / 'info.json'}: codebase_version {info.codebase_version} is "
            "declared but the leaf has the v3.0 layout (a meta/episodes/ parquet table, data "
            f'files {info.data_path!r}); set codebase_version to "v3.0"'
        )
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
    missing_videos = [
        format_template(
            info.video_path,
            episode_chunk=i // info.chunks_size,
            episode_index=i,
            video_key=k,
            chunk_index=i // info.chunks_size,
            file_index=0,
        )
        for i in indices
        for k in info.video_keys
        if info.video_path is not None and f"missing_video:{k}" in flags[i]
    ]
    if (note := unusable_note(leaf, missing_videos, "video")) is not None:
        table.notes.append(note)
    no_length = [r[0] for r in unique if r[1] is None]
    if no_length and source != "data files":
        table.repairs.append(
            Repair(
                "length_missing",
                f"{leaf / source}: {len(no_length)} rows without length (episodes "
                f"{no_length[:5]}); lengths taken from the data files' footers",
                len(no_length),
            )
        )
    for idx, length, tasks in unique:
        rel = rels[idx]
        path = leaf / rel
        if rel not in present:
            table.rejected[idx] = missing_reason(path)
            n = length or 0
        elif length is None:
            try:
                n = read_parquet_metadata(path, what="data file", episode=idx).num_rows
            except FormatError as exc:
                table.rejected[idx] = f"cannot open parquet: {exc}"
                n = 0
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
    if is_present(ep_dir) and not ep_dir.is_dir():
        raise FormatError(
            f"episode table {ep_dir} {why_unusable(ep_dir)}; a v3.0 leaf keeps its episode table "
            "as parquet files in the folder meta/episodes/"
        )
    files = sorted(ep_dir.glob("**/*.parquet")) if ep_dir.is_dir() else []
    if not files:
        if is_present(leaf / "meta" / "episodes.jsonl") or "{episode_index" in info.data_path:
            raise FormatError(
                f"{leaf / 'meta' / 'info.json'}: codebase_version {info.codebase_version} is "
                "declared but the leaf has the v2.1 layout (meta/episodes.jsonl, one data file "
                f'per episode: data_path {info.data_path!r}); set codebase_version to "v2.1"'
            )
        return _load_v3_from_data(info)
    table = EpisodeTable([], "meta/episodes")
    video_cols = [
        f"videos/{k}/{s}"
        for k in info.video_keys
        for s in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
    ]
    records: list[dict[str, Any]] = []
    no_length = False
    for f in files:
        pf = open_parquet(f, what="episode table")
        try:
            names = set(pf.schema_arrow.names)
            missing = [
                c
                for c in ("episode_index", "dataset_from_index", "dataset_to_index")
                if c not in names
            ]
            if missing:
                raise FormatError(f"episode table {f} lacks columns {missing}")
            no_length |= "length" not in names
            cols = [c for c in (*_V3_META_COLUMNS, *video_cols) if c in names]
            part = read_parquet_table(f, what="episode table", columns=cols).to_pylist()
        finally:
            pf.close()
        for i, r in enumerate(part):
            where = f"episode table {f} row {i}"
            r["episode_index"] = _as_index(r["episode_index"], where)
            for c in ("dataset_from_index", "dataset_to_index"):
                r[c] = _as_index(r[c], where, c)
            if r.get("length") is None:
                no_length = True
            else:
                r["length"] = _as_index(r["length"], where, "length")
        records.extend(part)
    if not records:
        table = _load_v3_from_data(info)
        table.repairs[0] = Repair(
            "episodes_table_missing",
            f"the episode table under {ep_dir} has no rows; episodes found from the data files' "
            "episode_index column",
        )
        return table
    if no_length:
        table.repairs.append(
            Repair(
                "length_missing",
                f"episode table under {ep_dir}: rows without length; lengths taken from "
                "dataset_from_index/dataset_to_index",
            )
        )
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
    note = unusable_note(leaf, sorted(set(wanted_videos.values()) - present_videos), "video")
    if note is not None:
        table.notes.append(note)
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
            table.rejected[idx] = missing_reason(leaf / rel)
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
    try:
        md = read_parquet_metadata(path, what="data file")
    except FormatError:
        return None  # the episodes in it are rejected when their rows are read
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
        tbl = read_parquet_table(path, what="data file")
        if "episode_index" not in tbl.column_names:
            raise FormatError(
                f"data file {path} has no episode_index column, so its episodes cannot be found "
                "without the episode table meta/episodes/"
            )
        ep = tbl.column("episode_index")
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
    if is_present(jsonl):
        for i, obj in enumerate(_read_jsonl(jsonl, "task table"), 1):
            out[_as_index(obj.get("task_index"), f"task table {jsonl}:{i}", "task_index")] = str(
                obj.get("task", "")
            )
        return out
    pq_path = meta / "tasks.parquet"
    if is_present(pq_path):
        tbl = read_parquet_table(pq_path, what="task table")
        names = tbl.column_names
        text_col = next((c for c in ("task", "__index_level_0__") if c in names), None)
        if text_col is None or "task_index" not in names:
            raise FormatError(
                f"{pq_path}: expected columns task_index and task (pandas index), found {names}"
            )
        for i, (ti, task) in enumerate(
            zip(tbl.column("task_index").to_pylist(), tbl.column(text_col).to_pylist(), strict=True)
        ):
            out[_as_index(ti, f"task table {pq_path} row {i}", "task_index")] = str(task)
    return out
