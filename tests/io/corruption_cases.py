"""The case table of the corruption suite (``tests/io/test_corruption.py``).

Each :class:`Case` names a defect, how to inject it into a small leaf written by
``factories.write_leaf`` (three episodes, one camera) and the outcome declared for each format
version. Outcomes:

* :class:`Repaired` ``(kind, pattern)``: a repair of that kind recorded (leaf or episode);
* :class:`Rejected` ``(pattern)``: an episode rejected with a reason matching ``pattern``;
* :class:`Unreadable` ``(cls, pattern)``: opening the leaf raises ``cls`` (an ``OpenHError``)
  whose message matches; ``inspect`` reports the leaf unreadable, exit status 1;
* :class:`Noted` ``(pattern)``: a leaf note; :class:`Flagged` ``(pattern)``: an episode flag;
* :class:`VideoMismatch` ``(pattern)``: ``check_videos`` lists a mismatch with that message;
* :class:`ArmsNotFound` ``(pattern)``: the arms cannot be located, for that reason.

Every case declares at least one outcome and every declared outcome must be observed: a case
that reads as clean is a failure (a silent corruption), and so is any exception that is not an
``OpenHError`` (a traceback).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from factories import edit_json, edit_jsonl, rewrite_parquet

from openh_kin.errors import DatasetNotFoundError, FormatError, OpenHError

CAM = "observation.images.endoscope.left"
VERSIONS = ("v2.1", "v3.0")


@dataclass(frozen=True)
class Repaired:
    kind: str
    pattern: str = ""


@dataclass(frozen=True)
class Rejected:
    pattern: str


@dataclass(frozen=True)
class Unreadable:
    cls: type[OpenHError]
    pattern: str


@dataclass(frozen=True)
class Noted:
    pattern: str


@dataclass(frozen=True)
class Flagged:
    pattern: str


@dataclass(frozen=True)
class VideoMismatch:
    pattern: str


@dataclass(frozen=True)
class ArmsNotFound:
    pattern: str


Outcome = Repaired | Rejected | Unreadable | Noted | Flagged | VideoMismatch | ArmsNotFound
Corrupt = Callable[[Path, str], None]


@dataclass(frozen=True)
class Case:
    """One defect: ``corrupt(leaf, version)`` and the outcomes declared per version."""

    name: str
    klass: int
    corrupt: Corrupt
    expect: Mapping[str, tuple[Outcome, ...]]
    splits: bool = False
    marks: tuple[str, ...] = field(default_factory=tuple)


# ------------------------------------------------------------------------------ file helpers
def data_file(leaf: Path, v: str, ep: int = 1) -> Path:
    if v == "v2.1":
        return leaf / f"data/chunk-000/episode_{ep:06d}.parquet"
    return leaf / "data/chunk-000/file-000.parquet"


def video_file(leaf: Path, v: str, ep: int = 1) -> Path:
    if v == "v2.1":
        return leaf / f"videos/chunk-000/{CAM}/episode_{ep:06d}.mp4"
    return leaf / f"videos/{CAM}/chunk-000/file-000.mp4"


def episodes_file(leaf: Path, v: str) -> Path:
    if v == "v2.1":
        return leaf / "meta/episodes.jsonl"
    return leaf / "meta/episodes/chunk-000/file-000.parquet"


def tasks_file(leaf: Path, v: str) -> Path:
    return leaf / ("meta/tasks.jsonl" if v == "v2.1" else "meta/tasks.parquet")


INFO = "meta/info.json"
MODALITY = "meta/modality.json"


def garbage(path: Path, data: bytes = b"\xff\xfe\x00garbage\x80\x81" * 8) -> None:
    path.write_bytes(data)


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: max(1, int(len(data) * keep))])


def self_loop(path: Path) -> None:
    path.unlink()
    os.symlink(path.name, path)


def dangling(path: Path) -> None:
    path.unlink()
    os.symlink(path.name + ".gone", path)


def directory(path: Path) -> None:
    path.unlink()
    path.mkdir()
    (path / "x").write_text("x")


def not_utf8_text(path: Path) -> None:
    """Valid-looking structure with a non-UTF-8 byte inside a string."""
    data = path.read_bytes()
    i = data.find(b'"', 2)
    path.write_bytes(data[: i + 1] + b"\xff\xfe" + data[i + 1 :])


def info(leaf: Path, fn: Callable[[dict[str, Any]], Any]) -> None:
    edit_json(leaf / INFO, fn)


def set_info(**kv: Any) -> Corrupt:
    def go(leaf: Path, v: str) -> None:
        info(leaf, lambda o: o.update(kv))

    return go


def on_file(pick: Callable[[Path, str], Path], fn: Callable[[Path], None]) -> Corrupt:
    def go(leaf: Path, v: str) -> None:
        fn(pick(leaf, v))

    return go


def rows(fn: Callable[[pa.Table], pa.Table], *, ep: int = 1) -> Corrupt:
    """Rewrite the data rows of episode ``ep`` (v3.0: its row group in the shared file)."""

    def go(leaf: Path, v: str) -> None:
        if v == "v2.1":
            rewrite_parquet(data_file(leaf, v, ep), fn)
            return

        def one(t: pa.Table) -> pa.Table:
            if t.num_rows and t.column("episode_index")[0].as_py() == ep:
                return fn(t)
            return _conform(t, fn)

        rewrite_parquet(data_file(leaf, v), one)

    return go


def _conform(t: pa.Table, fn: Callable[[pa.Table], pa.Table]) -> pa.Table:
    """Other episodes' row groups in the schema ``fn`` gives (one file holds one schema)."""
    changed = fn(t)
    return t if changed.schema.equals(t.schema) else _cast_like(t, changed.schema)


def _cast_like(t: pa.Table, schema: pa.Schema) -> pa.Table:
    cols = []
    for f in schema:
        if f.name in t.column_names:
            try:
                cols.append(t.column(f.name).cast(f.type))
            except pa.ArrowException:
                cols.append(pa.nulls(t.num_rows, f.type))
        else:
            cols.append(pa.nulls(t.num_rows, f.type))
    return pa.Table.from_arrays(cols, schema=schema)


def set_column(name: str, make: Callable[[pa.Table], pa.Array]) -> Callable[[pa.Table], pa.Table]:
    def fn(t: pa.Table) -> pa.Table:
        i = t.column_names.index(name)
        return t.set_column(i, name, make(t))

    return fn


def drop_column(name: str) -> Callable[[pa.Table], pa.Table]:
    return lambda t: t.drop_columns([name])


def state_np(t: pa.Table) -> np.ndarray:
    return np.asarray(t.column("observation.state").to_pylist(), dtype=np.float64)


def episodes_edit(
    jsonl: Callable[[list[dict[str, Any]]], list[dict[str, Any]]],
    table: Callable[[pa.Table], pa.Table],
) -> Corrupt:
    def go(leaf: Path, v: str) -> None:
        p = episodes_file(leaf, v)
        if v == "v2.1":
            edit_jsonl(p, jsonl)
        else:
            t = pq.read_table(p)
            pq.write_table(table(t), p)

    return go


def drop_length(rows_: list[dict[str, Any]]) -> list[dict[str, Any]]:
    for r in rows_:
        if r["episode_index"] == 1:
            del r["length"]
    return rows_


def drop_length_v3(t: pa.Table) -> pa.Table:
    return t.drop_columns(["length"])


def both(*fns: Corrupt) -> Corrupt:
    def go(leaf: Path, v: str) -> None:
        for f in fns:
            f(leaf, v)

    return go


def per_version(v21: Corrupt, v30: Corrupt) -> Corrupt:
    def go(leaf: Path, v: str) -> None:
        (v21 if v == "v2.1" else v30)(leaf, v)

    return go


def same(*outcomes: Outcome) -> dict[str, tuple[Outcome, ...]]:
    return {v: outcomes for v in VERSIONS}


def only(v: str, *outcomes: Outcome) -> dict[str, tuple[Outcome, ...]]:
    return {v: outcomes}


# ------------------------------------------------------------------------------ corruptions
def _video_fewer_frames(leaf: Path, v: str) -> None:
    from factories import synthetic_frames

    from openh_kin.io.video import encode_video

    p = video_file(leaf, v)
    encode_video(p, synthetic_frames(10, (32, 48)), fps=30, codec="mpeg4", force=True)


def _to_images(drop: Callable[[list[Path]], None] | None = None) -> Corrupt:
    """The converter's last partial batch: episode 1's mp4 left as PNG frames under images/."""

    def corrupt(leaf: Path, v: str) -> None:
        from openh_kin.io.video import VideoReader
        from openh_kin.synth.quirks import _encode_png

        mp4 = video_file(leaf, v)
        folder = leaf / f"images/{CAM}/episode_000001"
        folder.mkdir(parents=True)
        with VideoReader(mp4, fps=30) as vr:
            for i, rgb in enumerate(vr):
                (folder / f"frame_{i:06d}.png").write_bytes(_encode_png(rgb))
        mp4.unlink()
        if drop is not None:
            drop(sorted(folder.iterdir()))

    return corrupt


def _info_v30_on_v21(leaf: Path, v: str) -> None:
    other = "v3.0" if v == "v2.1" else "v2.1"

    def fn(o: dict[str, Any]) -> None:
        o["codebase_version"] = other

    info(leaf, fn)


def _state_int64(t: pa.Table) -> pa.Table:
    mm = np.round(state_np(t) * 1000).astype(np.int64)
    arr = pa.array(list(mm), type=pa.list_(pa.int64(), mm.shape[1]))
    return set_column("observation.state", lambda _t: arr)(t)


def _state_strings(t: pa.Table) -> pa.Table:
    s = state_np(t)
    arr = pa.array([[f"{x:.5f}" for x in row] for row in s], type=pa.list_(pa.string()))
    return set_column("observation.state", lambda _t: arr)(t)


def _state_narrow(t: pa.Table) -> pa.Table:
    s = state_np(t)[:, :12].astype(np.float32)
    arr = pa.array(list(s), type=pa.list_(pa.float32(), 12))
    return set_column("observation.state", lambda _t: arr)(t)


def _state_shape_32(leaf: Path, v: str) -> None:
    def fn(o: dict[str, Any]) -> None:
        o["features"]["observation.state"]["shape"] = [32]

    info(leaf, fn)


def _frac_frame_index(t: pa.Table) -> pa.Table:
    fi = np.asarray(t.column("frame_index").to_pylist(), dtype=np.float64) + 0.5
    return set_column("frame_index", lambda _t: pa.array(fi))(t)


def _null_frame_index(t: pa.Table) -> pa.Table:
    fi = t.column("frame_index").to_pylist()
    fi[3] = None
    return set_column("frame_index", lambda _t: pa.array(fi, type=pa.int64()))(t)


def _null_timestamp(t: pa.Table) -> pa.Table:
    ts = t.column("timestamp").to_pylist()
    ts[3] = None
    return set_column("timestamp", lambda _t: pa.array(ts, type=pa.float32()))(t)


def _ep_index_strings(t: pa.Table) -> pa.Table:
    e = [str(x) for x in t.column("episode_index").to_pylist()]
    return set_column("episode_index", lambda _t: pa.array(e))(t)


def _ep_index_other(t: pa.Table) -> pa.Table:
    return set_column("episode_index", lambda _t: pa.array([7] * _t.num_rows, pa.int64()))(t)


def _epoch_clock(t: pa.Table) -> pa.Table:
    ts = np.full(t.num_rows, 1.7e9, dtype=np.float32)
    return set_column("timestamp", lambda _t: pa.array(ts))(t)


def _ts_reversed(t: pa.Table) -> pa.Table:
    ts = np.asarray(t.column("timestamp").to_pylist(), dtype=np.float32)[::-1].copy()
    return set_column("timestamp", lambda _t: pa.array(ts))(t)


def _zero_quats(t: pa.Table) -> pa.Table:
    s = state_np(t).astype(np.float32)
    s[:5, 3:7] = 0
    return set_column(
        "observation.state", lambda _t: pa.array(list(s), type=pa.list_(pa.float32(), 16))
    )(t)


def _scaled_quats(t: pa.Table) -> pa.Table:
    s = state_np(t).astype(np.float32)
    s[:, 3:7] *= 2
    return set_column(
        "observation.state", lambda _t: pa.array(list(s), type=pa.list_(pa.float32(), 16))
    )(t)


def _nan_positions(t: pa.Table) -> pa.Table:
    s = state_np(t).astype(np.float32)
    s[2:4, 0] = np.nan
    return set_column(
        "observation.state", lambda _t: pa.array(list(s), type=pa.list_(pa.float32(), 16))
    )(t)


def _singleton_ts(t: pa.Table) -> pa.Table:
    ts = [[x] for x in t.column("timestamp").to_pylist()]
    return set_column("timestamp", lambda _t: pa.array(ts, type=pa.list_(pa.float32())))(t)


def _zero_rows(t: pa.Table) -> pa.Table:
    return t.slice(0, 0)


def _drop_half_rows(t: pa.Table) -> pa.Table:
    return t.slice(0, t.num_rows // 2)


def _remove(pick: Callable[[Path, str], Path]) -> Corrupt:
    def go(leaf: Path, v: str) -> None:
        p = pick(leaf, v)
        shutil.rmtree(p) if p.is_dir() else p.unlink()

    return go


def _empty_episodes(leaf: Path, v: str) -> None:
    p = episodes_file(leaf, v)
    if v == "v2.1":
        p.write_text("")
    else:
        t = pq.read_table(p)
        pq.write_table(t.slice(0, 0), p)


def _duplicate_episode(leaf: Path, v: str) -> None:
    p = episodes_file(leaf, v)
    if v == "v2.1":
        edit_jsonl(p, lambda r: [*r, r[0]])
    else:
        t = pq.read_table(p)
        pq.write_table(pa.concat_tables([t, t.slice(0, 1)]), p)


def _length_too_long(leaf: Path, v: str) -> None:
    p = episodes_file(leaf, v)
    if v == "v2.1":

        def fn(r: list[dict[str, Any]]) -> list[dict[str, Any]]:
            r[1]["length"] += 5
            return r

        edit_jsonl(p, fn)
    else:
        t = pq.read_table(p)
        ln = t.column("length").to_pylist()
        ln[1] += 5
        i = t.column_names.index("length")
        pq.write_table(t.set_column(i, "length", pa.array(ln, pa.int64())), p)


def _range_outside(leaf: Path, v: str) -> None:
    p = episodes_file(leaf, v)
    t = pq.read_table(p)
    to = t.column("dataset_to_index").to_pylist()
    to[2] += 500
    i = t.column_names.index("dataset_to_index")
    pq.write_table(t.set_column(i, "dataset_to_index", pa.array(to, pa.int64())), p)


def _episodes_table_missing_and_data_truncated(leaf: Path, v: str) -> None:
    p = episodes_file(leaf, v)
    if v == "v2.1":
        p.unlink()
        (leaf / "meta/episodes_stats.jsonl").unlink()
    else:
        shutil.rmtree(leaf / "meta/episodes")
    truncate(data_file(leaf, v))


def _stats_not_utf8(leaf: Path, v: str) -> None:
    episodes_file(leaf, v).unlink()
    not_utf8_text(leaf / "meta/episodes_stats.jsonl")


def _ep_index_str_in_table(leaf: Path, v: str) -> None:
    p = episodes_file(leaf, v)
    if v == "v2.1":

        def fn(r: list[dict[str, Any]]) -> list[dict[str, Any]]:
            r[1]["episode_index"] = "one"
            return r

        edit_jsonl(p, fn)
    else:
        t = pq.read_table(p)
        e = [str(x) for x in t.column("episode_index").to_pylist()]
        e[1] = "one"
        i = t.column_names.index("episode_index")
        pq.write_table(t.set_column(i, "episode_index", pa.array(e)), p)


def _drop_meta_ep_col(leaf: Path, v: str) -> None:
    p = episodes_file(leaf, v)
    if v == "v2.1":

        def fn(r: list[dict[str, Any]]) -> list[dict[str, Any]]:
            del r[1]["episode_index"]
            return r

        edit_jsonl(p, fn)
    else:
        t = pq.read_table(p)
        pq.write_table(t.drop_columns(["episode_index"]), p)


def _tasks_bad_index(leaf: Path, v: str) -> None:
    p = tasks_file(leaf, v)
    if v == "v2.1":
        p.write_text('{"task_index": "zero", "task": "clipping"}\n')
    else:
        pq.write_table(pa.table({"task_index": ["zero"], "task": ["clipping"]}), p)


def _splits_bad(leaf: Path, v: str) -> None:
    info(leaf, lambda o: o.update(splits={"train": "zero:three"}))


def _splits_oob(leaf: Path, v: str) -> None:
    info(leaf, lambda o: o.update(splits={"train": "0:50"}))


def _modality_garbage_json(leaf: Path, v: str) -> None:
    (leaf / MODALITY).write_text("{ not json")


def _data_path_bad_spec(leaf: Path, v: str) -> None:
    def fn(o: dict[str, Any]) -> None:
        o["data_path"] = o["data_path"].replace(":03d", ":03q", 1)

    info(leaf, fn)


def _data_path_unbalanced(leaf: Path, v: str) -> None:
    def fn(o: dict[str, Any]) -> None:
        o["data_path"] = o["data_path"].replace("}", "", 1)

    info(leaf, fn)


def _video_path_bad_spec(leaf: Path, v: str) -> None:
    def fn(o: dict[str, Any]) -> None:
        o["video_path"] = o["video_path"].replace(":03d", ":03q", 1)

    info(leaf, fn)


def _feature_no_dtype(leaf: Path, v: str) -> None:
    def fn(o: dict[str, Any]) -> None:
        del o["features"]["observation.state"]["dtype"]

    info(leaf, fn)


def _feature_names_not_list(leaf: Path, v: str) -> None:
    def fn(o: dict[str, Any]) -> None:
        o["features"]["observation.state"]["names"] = 5

    info(leaf, fn)


def _info_huge_int(leaf: Path, v: str) -> None:
    text = (leaf / INFO).read_text()
    (leaf / INFO).write_text(text.replace('"fps": 30', '"fps": 1' + "0" * 308, 1))


def _info_deep(leaf: Path, v: str) -> None:
    (leaf / INFO).write_text("[" * 100000 + "]" * 100000)


def _info_utf16(leaf: Path, v: str) -> None:
    (leaf / INFO).write_bytes((leaf / INFO).read_text().encode("utf-16"))


def _leaf_video_images(leaf: Path, v: str) -> None:
    """The converter's last partial batch: no mp4, PNG frames under images/ (v2.1 only)."""
    from PIL import Image

    p = video_file(leaf, v, 2)
    p.unlink()
    folder = leaf / "images" / CAM / "episode_000002"
    folder.mkdir(parents=True)
    from factories import synthetic_frames

    for i, fr in enumerate(synthetic_frames(36, (32, 48), seed=2)):
        Image.fromarray(fr).save(folder / f"frame_{i:06d}.png")


CASES: list[Case] = [
    # ---- class 1: file access --------------------------------------------------------------
    Case(
        "info_not_utf8",
        1,
        on_file(lambda p, v: p / INFO, not_utf8_text),
        same(Unreadable(FormatError, r"info\.json.*UTF-8")),
    ),
    Case(
        "info_truncated",
        1,
        on_file(lambda p, v: p / INFO, truncate),
        same(Unreadable(FormatError, r"info\.json is not valid JSON")),
    ),
    Case(
        "info_garbage",
        1,
        on_file(lambda p, v: p / INFO, garbage),
        same(Unreadable(FormatError, r"info\.json")),
    ),
    Case(
        "info_self_loop",
        4,
        on_file(lambda p, v: p / INFO, self_loop),
        same(Unreadable(DatasetNotFoundError, r"info\.json.*symbolic link")),
    ),
    Case(
        "info_dangling",
        4,
        on_file(lambda p, v: p / INFO, dangling),
        same(Unreadable(DatasetNotFoundError, r"info\.json.*symbolic link")),
    ),
    Case(
        "info_directory",
        1,
        on_file(lambda p, v: p / INFO, directory),
        same(Unreadable(FormatError, r"info\.json.*folder")),
    ),
    Case(
        "info_array",
        1,
        lambda p, v: (p / INFO).write_text("[1, 2]"),
        same(Unreadable(FormatError, r"expected a JSON object")),
    ),
    Case("info_deeply_nested", 1, _info_deep, same(Unreadable(FormatError, r"info\.json"))),
    Case("info_utf16", 1, _info_utf16, same(Unreadable(FormatError, r"info\.json.*UTF-8"))),
    Case(
        "episodes_not_utf8",
        1,
        on_file(episodes_file, not_utf8_text),
        {
            "v2.1": (Unreadable(FormatError, r"episodes\.jsonl.*UTF-8"),),
            "v3.0": (Unreadable(FormatError, r"meta/episodes.*parquet"),),
        },
    ),
    Case(
        "episodes_truncated",
        1,
        on_file(episodes_file, truncate),
        {
            "v2.1": (Unreadable(FormatError, r"episodes\.jsonl.*invalid JSON"),),
            "v3.0": (Unreadable(FormatError, r"meta/episodes.*parquet"),),
        },
    ),
    Case(
        "episodes_garbage",
        1,
        on_file(episodes_file, garbage),
        same(Unreadable(FormatError, r"episodes")),
    ),
    Case(
        "episodes_self_loop",
        1,
        on_file(episodes_file, self_loop),
        same(Unreadable(DatasetNotFoundError, r"episodes.*symbolic link")),
    ),
    Case(
        "episodes_directory",
        1,
        on_file(episodes_file, directory),
        same(Unreadable(FormatError, r"episodes.*folder")),
    ),
    Case(
        "tasks_not_utf8",
        1,
        on_file(tasks_file, not_utf8_text),
        same(Unreadable(FormatError, r"tasks\.(jsonl|parquet)")),
    ),
    Case(
        "tasks_garbage",
        1,
        on_file(tasks_file, garbage),
        same(Unreadable(FormatError, r"tasks\.(jsonl|parquet)")),
    ),
    Case(
        "tasks_truncated",
        1,
        on_file(tasks_file, truncate),
        same(Unreadable(FormatError, r"tasks\.(jsonl|parquet)")),
    ),
    Case(
        "tasks_self_loop",
        1,
        on_file(tasks_file, self_loop),
        same(Unreadable(DatasetNotFoundError, r"tasks.*symbolic link")),
    ),
    Case(
        "tasks_directory",
        1,
        on_file(tasks_file, directory),
        same(Unreadable(FormatError, r"tasks.*folder")),
    ),
    Case(
        "tasks_bad_index",
        2,
        _tasks_bad_index,
        same(Unreadable(FormatError, r"tasks.*task_index.*'zero'")),
    ),
    Case(
        "modality_not_utf8",
        1,
        on_file(lambda p, v: p / MODALITY, not_utf8_text),
        same(Unreadable(FormatError, r"modality\.json.*UTF-8")),
    ),
    Case(
        "modality_bad_json",
        1,
        _modality_garbage_json,
        same(Unreadable(FormatError, r"modality\.json.*not valid JSON")),
    ),
    Case(
        "modality_self_loop",
        1,
        on_file(lambda p, v: p / MODALITY, self_loop),
        same(Unreadable(FormatError, r"modality\.json.*symbolic link")),
    ),
    Case(
        "modality_directory",
        1,
        on_file(lambda p, v: p / MODALITY, directory),
        same(Unreadable(FormatError, r"modality\.json.*folder")),
    ),
    Case(
        "data_truncated", 1, on_file(data_file, truncate), same(Rejected(r"parquet")), splits=True
    ),
    Case("data_garbage", 1, on_file(data_file, garbage), same(Rejected(r"parquet")), splits=True),
    Case(
        "data_empty_file",
        1,
        on_file(data_file, lambda p: p.write_bytes(b"")),
        same(Rejected(r"parquet")),
        splits=True,
    ),
    Case(
        "data_self_loop",
        1,
        on_file(data_file, self_loop),
        same(Rejected(r"symbolic link")),
        splits=True,
    ),
    Case(
        "data_dangling",
        1,
        on_file(data_file, dangling),
        same(Rejected(r"symbolic link")),
        splits=True,
    ),
    Case(
        "data_directory", 1, on_file(data_file, directory), same(Rejected(r"folder")), splits=True
    ),
    Case("data_missing", 4, _remove(data_file), same(Rejected(r"data file missing")), splits=True),
    Case(
        "length_missing_and_data_truncated",
        1,
        both(episodes_edit(drop_length, drop_length_v3), on_file(data_file, truncate)),
        same(Rejected(r"parquet")),
        splits=True,
    ),
    Case(
        "table_missing_and_data_truncated",
        1,
        _episodes_table_missing_and_data_truncated,
        {
            "v2.1": (Repaired("episodes_table_missing"), Rejected(r"parquet")),
            "v3.0": (Unreadable(FormatError, r"file-000\.parquet"),),
        },
    ),
    Case(
        "stats_not_utf8",
        1,
        _stats_not_utf8,
        only("v2.1", Unreadable(FormatError, r"episodes_stats\.jsonl.*UTF-8")),
    ),
    Case(
        "video_truncated",
        1,
        on_file(video_file, truncate),
        same(VideoMismatch(r"cannot be read|unreadable")),
    ),
    Case(
        "video_garbage",
        1,
        on_file(video_file, garbage),
        same(VideoMismatch(r"cannot be read|unreadable")),
    ),
    Case(
        "video_empty",
        1,
        on_file(video_file, lambda p: p.write_bytes(b"")),
        same(VideoMismatch(r"cannot be read|unreadable")),
    ),
    Case(
        "video_self_loop",
        1,
        on_file(video_file, self_loop),
        same(Flagged(r"missing_video"), Noted(r"video files? .*symbolic link")),
    ),
    Case(
        "video_directory",
        1,
        on_file(video_file, directory),
        same(Flagged(r"missing_video"), Noted(r"video files? .*folder")),
    ),
    Case("video_missing", 4, _remove(video_file), same(Flagged(r"missing_video"))),
    # the converter's missing_video variant: PNG frames under images/ instead of the mp4
    Case("video_as_images", 4, _to_images(), only("v2.1", Flagged(r"video_from_images:"))),
    Case(
        "video_as_images_fewer",
        4,
        _to_images(lambda fs: [f.unlink() for f in fs[-3:]]),
        only("v2.1", Flagged(r"video_from_images:"), VideoMismatch(r"PNG frames .* parquet rows")),
    ),
    Case(
        "video_as_images_hole",
        4,
        _to_images(lambda fs: fs[2].unlink()),
        only("v2.1", Flagged(r"video_from_images:"), VideoMismatch(r"frames 2 have no file")),
    ),
    Case(
        "video_as_images_garbage",
        1,
        _to_images(lambda fs: garbage(fs[0])),
        only("v2.1", Flagged(r"video_from_images:"), VideoMismatch(r"images unreadable.*PNG")),
    ),
    Case(
        "video_as_images_empty_folder",
        4,
        _to_images(lambda fs: [f.unlink() for f in fs]),
        only("v2.1", Flagged(r"missing_video:")),
    ),
    # ---- class 2: values against info.json -------------------------------------------------
    Case(
        "state_strings",
        2,
        rows(_state_strings),
        same(Rejected(r"observation\.state.*string")),
        splits=True,
    ),
    Case(
        "state_narrower",
        2,
        rows(_state_narrow),
        same(Rejected(r"observation\.state.*12.*16")),
        splits=True,
    ),
    Case(
        "state_int64_declared_float32",
        4,
        rows(_state_int64),
        same(Rejected(r"observation\.state.*int64.*float32")),
        splits=True,
    ),
    Case(
        "state_shape_32_names_16",
        6,
        _state_shape_32,
        same(ArmsNotFound(r"shape \[32\] but 16 names")),
    ),
    Case(
        "data_path_bad_spec",
        2,
        _data_path_bad_spec,
        same(Unreadable(FormatError, r"data_path.*format")),
    ),
    Case(
        "data_path_unbalanced",
        2,
        _data_path_unbalanced,
        same(Unreadable(FormatError, r"data_path")),
    ),
    Case(
        "data_path_unknown_field",
        2,
        set_info(data_path="data/{nope}.parquet"),
        same(Unreadable(FormatError, r"unknown fields")),
    ),
    Case(
        "data_path_not_string",
        2,
        set_info(data_path=5),
        same(Unreadable(FormatError, r"data_path")),
    ),
    Case(
        "video_path_bad_spec",
        2,
        _video_path_bad_spec,
        same(Unreadable(FormatError, r"video_path.*format")),
    ),
    Case(
        "video_path_null",
        2,
        set_info(video_path=None),
        same(Unreadable(FormatError, r"video_path is null")),
    ),
    Case("fps_1e308", 2, set_info(fps=1e308), same(Unreadable(FormatError, r"fps.*1e\+308"))),
    Case(
        "fps_309_digits",
        2,
        _info_huge_int,
        same(Unreadable(FormatError, r"fps .*digits|fps must be")),
    ),
    Case("fps_zero", 2, set_info(fps=0), same(Unreadable(FormatError, r"fps"))),
    Case("fps_negative", 2, set_info(fps=-30), same(Unreadable(FormatError, r"fps"))),
    Case("fps_string", 2, set_info(fps="30"), same(Unreadable(FormatError, r"fps"))),
    Case("fps_nan", 2, set_info(fps=float("nan")), same(Unreadable(FormatError, r"fps"))),
    Case("fps_infinite", 2, set_info(fps=float("inf")), same(Unreadable(FormatError, r"fps"))),
    Case("fps_non_integer", 2, set_info(fps=29.97), same(Repaired("fps_non_integer"))),
    Case("fps_wrong_60", 6, set_info(fps=60), same(VideoMismatch(r"fps|duration"))),
    Case(
        "codebase_unsupported",
        2,
        set_info(codebase_version="v1.6"),
        same(Unreadable(FormatError, r"codebase_version")),
    ),
    Case(
        "codebase_not_string",
        2,
        set_info(codebase_version=3),
        same(Unreadable(FormatError, r"codebase_version")),
    ),
    Case(
        "version_swapped",
        6,
        _info_v30_on_v21,
        {
            "v2.1": (Unreadable(FormatError, r"v3\.0.*v2\.1 layout|episodes\.jsonl"),),
            "v3.0": (Unreadable(FormatError, r"v2\.1.*v3\.0 layout|meta/episodes"),),
        },
    ),
    Case(
        "features_missing",
        2,
        lambda p, v: info(p, lambda o: o.pop("features")),
        same(Unreadable(FormatError, r"features")),
    ),
    Case("feature_no_dtype", 2, _feature_no_dtype, same(Unreadable(FormatError, r"dtype"))),
    Case(
        "feature_names_not_list",
        2,
        _feature_names_not_list,
        same(Unreadable(FormatError, r"names")),
    ),
    Case(
        "chunks_size_zero",
        4,
        set_info(chunks_size=0),
        same(Unreadable(FormatError, r"chunks_size.*0")),
    ),
    Case(
        "chunks_size_negative",
        2,
        set_info(chunks_size=-5),
        same(Unreadable(FormatError, r"chunks_size")),
    ),
    Case(
        "chunks_size_string",
        2,
        set_info(chunks_size="1000"),
        same(Unreadable(FormatError, r"chunks_size")),
    ),
    Case(
        "total_episodes_wrong", 2, set_info(total_episodes=9), same(Noted(r"declares 9 episodes"))
    ),
    Case(
        "total_frames_string",
        2,
        set_info(total_frames="90"),
        same(Unreadable(FormatError, r"total_frames")),
    ),
    Case("splits_unparsed", 2, _splits_bad, same(Repaired("splits_unparsed"))),
    Case("splits_out_of_range", 2, _splits_oob, same(Repaired("splits_out_of_range"))),
    Case("splits_not_object", 2, set_info(splits=[1]), same(Unreadable(FormatError, r"splits"))),
    # ---- class 4: silently wrong data ------------------------------------------------------
    Case(
        "frame_index_fractional",
        4,
        rows(_frac_frame_index),
        same(Rejected(r"frame_index.*not whole|fractional")),
        splits=True,
    ),
    Case(
        "frame_index_null",
        4,
        rows(_null_frame_index),
        same(Rejected(r"frame_index.*null")),
        splits=True,
    ),
    Case(
        "frame_index_missing",
        4,
        rows(drop_column("frame_index")),
        same(Repaired("frame_index_missing")),
        splits=True,
    ),
    Case(
        "timestamp_null",
        4,
        rows(_null_timestamp),
        same(Repaired("timestamps_broken", r"non-finite")),
        splits=True,
    ),
    Case(
        "timestamp_missing",
        4,
        rows(drop_column("timestamp")),
        same(Repaired("timestamps_missing")),
        splits=True,
    ),
    Case("timestamp_reversed", 4, rows(_ts_reversed), same(Repaired("timestamps_broken"))),
    Case(
        "timestamp_float32_epoch",
        4,
        rows(_epoch_clock),
        same(Repaired("timestamps_broken", r"gaps could not be detected")),
    ),
    Case(
        "episode_index_strings",
        6,
        rows(_ep_index_strings),
        same(Rejected(r"episode_index.*strings")),
        splits=True,
    ),
    Case(
        "episode_index_other",
        4,
        rows(_ep_index_other),
        same(Rejected(r"episode_index values \[7\]")),
        splits=True,
    ),
    Case(
        "episode_index_column_missing",
        4,
        rows(drop_column("episode_index")),
        same(Repaired("episode_index_missing")),
        splits=True,
    ),
    Case(
        "rows_zero",
        4,
        rows(_zero_rows),
        {
            "v2.1": (Rejected(r"no rows"),),
            "v3.0": (Rejected(r"episode_index values \[2\], not 1"), Rejected(r"lie outside")),
        },
        splits=True,
    ),
    Case(
        "rows_fewer_than_declared",
        4,
        rows(_drop_half_rows),
        {
            "v2.1": (Repaired("length_mismatch"),),
            "v3.0": (Rejected(r"episode_index values \[2\], not 1"),),
        },
    ),
    Case("length_declared_longer", 4, _length_too_long, same(Repaired("length_mismatch"))),
    Case(
        "length_missing_in_table",
        4,
        episodes_edit(drop_length, drop_length_v3),
        same(Repaired("length_missing")),
    ),
    Case("episodes_empty", 4, _empty_episodes, same(Repaired("episodes_table_missing", r"empty"))),
    Case(
        "episodes_table_removed",
        4,
        _remove(lambda p, v: episodes_file(p, v) if v == "v2.1" else p / "meta/episodes"),
        same(Repaired("episodes_table_missing")),
    ),
    Case("episode_listed_twice", 4, _duplicate_episode, same(Repaired("duplicate_episode"))),
    Case(
        "episodes_row_index_string",
        6,
        _ep_index_str_in_table,
        same(Unreadable(FormatError, r"episode_index.*(string|'one')")),
    ),
    Case(
        "episodes_row_index_missing",
        4,
        _drop_meta_ep_col,
        same(Unreadable(FormatError, r"episode_index")),
    ),
    Case("quaternion_zero", 4, rows(_zero_quats), same(Repaired("quaternion_invalid"))),
    Case("quaternion_scaled", 4, rows(_scaled_quats), same(Repaired("quaternion_renormalized"))),
    Case("position_nan", 4, rows(_nan_positions), same(Repaired("state_non_finite"))),
    Case(
        "timestamp_singleton_lists", 4, rows(_singleton_ts), same(Repaired("singleton_list_column"))
    ),
    Case("rows_outside_file", 4, _range_outside, only("v3.0", Rejected(r"lie outside"))),
    # ---- class 6: messages -----------------------------------------------------------------
    Case(
        "video_fewer_frames",
        6,
        _video_fewer_frames,
        same(VideoMismatch(r"10 frames")),
        marks=("video",),
    ),
]

UNREADABLE_CLASSES = (FormatError, DatasetNotFoundError)
