"""The layouts :class:`~openh_kin.io.leaf_writer.LeafWriter` writes: names, templates, tables.

Feature names of the JHU layout (``observation.state`` float32[16] with nested ``names``
``psm1_pose.position.x`` ... ``psm2_jaw``) and the Hamlyn layout (``left_arm_cartesian`` = PSM2
and ``right_arm_cartesian`` = PSM1, float32[8]); the v2.1 and v3.0 path templates; and the
metadata tables built from the episode records: GR00T-style ``modality.json``, the v3.0
``meta/episodes`` and ``meta/tasks.parquet`` tables. Pure functions: the writer owns the files.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import pyarrow as pa

from openh_kin.episode import ARMS

__all__ = [
    "CODEC_NAMES",
    "HAMLYN_LEFT",
    "HAMLYN_RIGHT",
    "JHU_CAMERAS",
    "TASK_COLUMN",
    "TOOL_COLUMNS",
    "V21_DATA_PATH",
    "V21_VIDEO_PATH",
    "V30_DATA_PATH",
    "V30_VIDEO_PATH",
    "default_features",
    "episodes_jsonl",
    "episodes_stats_jsonl",
    "episodes_table_v3",
    "hamlyn_names",
    "jhu_state_names",
    "modality_json",
    "state_features",
    "tasks_jsonl",
    "tasks_table_v3",
    "video_feature",
]

V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
JHU_CAMERAS = {
    "observation.images.endoscope.left": (540, 960),
    "observation.images.endoscope.right": (540, 960),
    "observation.images.wrist.left": (480, 640),
    "observation.images.wrist.right": (480, 640),
}
HAMLYN_LEFT = "observation.state.left_arm_cartesian"
HAMLYN_RIGHT = "observation.state.right_arm_cartesian"
CODEC_NAMES: Mapping[str, str] = {
    "libsvtav1": "av1",
    "libaom-av1": "av1",
    "libdav1d": "av1",
    "libx264": "h264",
}
"""The ``video.codec`` name of an encoder, as ffprobe and lerobot spell it."""
TOOL_COLUMNS = {"psm1": "observation.meta.tool.psm1", "psm2": "observation.meta.tool.psm2"}
"""The JHU columns naming each arm's instrument (one string per row)."""
TASK_COLUMN = "instruction.text"
"""The column holding the task string of each row."""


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


def state_features(layout: str, quat_order: str, *, has_action: bool) -> dict[str, dict[str, Any]]:
    """The state (and action) features of a layout, as ``info.json`` ``features`` entries.

    JHU: ``observation.state`` and ``action`` float32[16] with nested ``names``; Hamlyn:
    ``left_arm_cartesian`` (PSM2) and ``right_arm_cartesian`` (PSM1) float32[8], and ``action``
    float32[16] when ``has_action``.
    """
    f: dict[str, dict[str, Any]] = {}
    if layout == "jhu":
        f["observation.state"] = {
            "dtype": "float32",
            "shape": [16],
            "names": [jhu_state_names(quat_order)],
        }
        f["action"] = {
            "dtype": "float32",
            "shape": [16],
            "names": [jhu_state_names(quat_order, action=True)],
        }
    else:
        for key in (HAMLYN_LEFT, HAMLYN_RIGHT):
            f[key] = {"dtype": "float32", "shape": [8], "names": hamlyn_names(quat_order)}
        if has_action:
            f["action"] = {"dtype": "float32", "shape": [16], "names": None}
    return f


def video_feature(height: int, width: int) -> dict[str, Any]:
    """The ``features`` entry of a camera (its ``info`` block is filled in at close)."""
    return {
        "dtype": "video",
        "shape": [height, width, 3],
        "names": ["height", "width", "channels"],
        "info": None,
    }


def default_features() -> dict[str, dict[str, Any]]:
    """The columns every LeRobot leaf ends with: ``timestamp`` float32, indices int64."""
    f: dict[str, dict[str, Any]] = {"timestamp": {"dtype": "float32", "shape": [1], "names": None}}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        f[k] = {"dtype": "int64", "shape": [1], "names": None}
    return f


def modality_json(layout: str, cameras: Iterable[str]) -> dict[str, Any]:
    """GR00T-style ``meta/modality.json`` of a leaf: state (and action) slices, videos, task.

    JHU: ``psmN_pose`` (7 values: position, quaternion) and ``psmN_gripper`` slices of
    ``observation.state`` and ``action``; Hamlyn: the two 8-value arm columns.
    """
    state: dict[str, Any] = {}
    action: dict[str, Any] = {}
    if layout == "jhu":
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
        for key in cameras
    }
    out["annotation"] = {"human.task_description": {"original_key": "task_index"}}
    return out


def episodes_jsonl(episodes: Sequence[Mapping[str, Any]]) -> str:
    """The v2.1 ``meta/episodes.jsonl``: ``episode_index``, ``tasks``, ``length`` per line."""
    return "".join(
        json.dumps(
            {"episode_index": e["episode_index"], "tasks": e["tasks"], "length": e["length"]},
            ensure_ascii=False,
        )
        + "\n"
        for e in episodes
    )


def tasks_jsonl(tasks_sorted: Sequence[tuple[str, int]]) -> str:
    """The v2.1 ``meta/tasks.jsonl``: ``task_index`` and ``task`` per line, by index."""
    return "".join(
        json.dumps({"task_index": i, "task": t}, ensure_ascii=False) + "\n" for t, i in tasks_sorted
    )


def episodes_stats_jsonl(episodes: Sequence[Mapping[str, Any]]) -> str:
    """The v2.1 ``meta/episodes_stats.jsonl``: ``episode_index`` and ``stats`` per line."""
    return "".join(
        json.dumps({"episode_index": e["episode_index"], "stats": e["stats"]}) + "\n"
        for e in episodes
    )


def episodes_table_v3(episodes: Sequence[Mapping[str, Any]]) -> pa.Table:
    """The v3.0 ``meta/episodes`` table: one row per episode record, stats flattened.

    Each record holds the episode's columns (``episode_index``, ``tasks``, ``length``, the
    ``data/*`` and ``videos/*`` locations) and ``stats`` (``{feature: {stat: value}}``), which
    becomes the ``stats/<feature>/<stat>`` columns.
    """
    rows = []
    for e in episodes:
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
    return pa.Table.from_arrays(arrays, names=names)


def tasks_table_v3(tasks_sorted: Sequence[tuple[str, int]]) -> pa.Table:
    """The v3.0 ``meta/tasks.parquet`` table: column ``task_index`` and the pandas index ``task``.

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
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
