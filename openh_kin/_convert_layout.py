"""What :mod:`openh_kin.convert` writes of a leaf: its layout, its columns, its episodes' clocks.

The arm layout (JHU or Hamlyn) and quaternion order of a source leaf, the columns that are
copied and the features that are dropped, the :class:`~openh_kin.io.lerobot.LeafWriter` of
the output, and each episode rewritten on the video clock with gap-marking frame indices
(:func:`gap_frame_index`, the conventions of :mod:`openh_kin.convert`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import FormatError

if TYPE_CHECKING:
    from openh_kin.episode import Episode, Repair
    from openh_kin.io.lerobot import LeafReader, LeafWriter

__all__ = [
    "DEFAULT_COLUMNS",
    "HAMLYN_LEFT",
    "HAMLYN_RIGHT",
    "TASK_COLUMN",
    "TOOL_COLUMNS",
    "arm_layout",
    "extra_features",
    "gap_frame_index",
    "own_columns",
    "quat_order",
    "repair_dict",
    "video_clock_episode",
    "writer_for",
]

HAMLYN_LEFT = "observation.state.left_arm_cartesian"
HAMLYN_RIGHT = "observation.state.right_arm_cartesian"
TOOL_COLUMNS = ("observation.meta.tool.psm1", "observation.meta.tool.psm2")
TASK_COLUMN = "instruction.text"
DEFAULT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def arm_layout(reader: LeafReader) -> str:
    """``"jhu"`` or ``"hamlyn"``: the arm layout of ``reader``'s leaf (else a FormatError)."""
    cols = set(reader.arm_map.columns)
    if cols == {"observation.state"}:
        return "jhu"
    if cols == {HAMLYN_LEFT, HAMLYN_RIGHT}:
        return "hamlyn"
    raise FormatError(
        f"{reader.path}: arms are read from {sorted(cols)}; the converter writes the JHU layout "
        "(observation.state) and the Hamlyn layout (left/right_arm_cartesian) only"
    )


def quat_order(reader: LeafReader) -> str:
    """The source's stored quaternion order when both arms share one, else ``"xyzw"``."""
    orders = set(reader.arm_map.quat_order.values())
    return orders.pop() if len(orders) == 1 else "xyzw"


def own_columns(layout: str) -> set[str]:
    """The columns the writer fills itself for ``layout`` (states, action, tools, task)."""
    if layout == "jhu":
        return {"observation.state", "action", *TOOL_COLUMNS, TASK_COLUMN}
    return {HAMLYN_LEFT, HAMLYN_RIGHT, "action", TASK_COLUMN}


def extra_features(reader: LeafReader, layout: str) -> tuple[list[str], list[str]]:
    """``(copied extra columns, dropped features with a reason)``."""
    own = own_columns(layout) | set(DEFAULT_COLUMNS)
    keep, dropped = [], []
    for name, spec in reader.info.features.items():
        if name in own or spec.is_video:
            continue
        if spec.dtype in ("image", "video") or len(spec.shape) > 1:
            dropped.append(f"{name} ({spec.dtype} {list(spec.shape)}): not copied")
            continue
        keep.append(name)
    return keep, dropped


def gap_frame_index(episode: Episode) -> NDArray[np.int64]:
    """``(T,)`` frame indices that step by one inside intervals and jump at every gap.

    At a gap between rows ``t`` and ``t + 1`` the step is the largest of 2, the source's step
    and ``round((timestamp[t+1] - timestamp[t]) * fps)``; equal to the source's frame indices
    whenever those already mark every gap with such a jump.
    """
    fi: NDArray[np.int64] = np.array(episode.frame_index, dtype=np.int64)
    if fi.size < 2:
        return fi
    joined = episode.intervals.pair_mask
    src = np.diff(fi)
    clock = np.rint(np.diff(episode.timestamp_s) * episode.fps).astype(np.int64)
    step = np.where(joined, 1, np.maximum(2, np.maximum(src, clock)))
    out: NDArray[np.int64] = np.concatenate([fi[:1], fi[0] + np.cumsum(step)]).astype(np.int64)
    return out


def video_clock_episode(episode: Episode) -> tuple[Episode, list[dict[str, Any]]]:
    """The episode with ``timestamp = row / fps`` and gap-marking frame indices; notes."""
    t = episode.n_frames
    ts = np.arange(t, dtype=np.float64) / float(episode.fps)
    fi = gap_frame_index(episode)
    notes: list[dict[str, Any]] = []
    dev = float(np.max(np.abs(episode.timestamp_s - ts))) if t else 0.0
    if dev > 0.5e-4:
        notes.append(
            {
                "kind": "timestamp_on_video_clock",
                "detail": (
                    f"timestamp written as row/fps (the video clock lerobot serves frames by); "
                    f"the repaired recording clock differed by up to {dev:.6g} s "
                    f"({episode.intervals.n_gaps} recording gaps)"
                ),
                "count": int(np.count_nonzero(np.abs(episode.timestamp_s - ts) > 0.5e-4)),
            }
        )
    changed = int(np.count_nonzero(fi != episode.frame_index))
    if changed:
        notes.append(
            {
                "kind": "frame_index_marks_gaps",
                "detail": (
                    f"frame_index rewritten so that each of the {episode.intervals.n_gaps} "
                    "recording gaps shows as a jump (the source marked them only in timestamps)"
                ),
                "count": changed,
            }
        )
    out = replace(episode, timestamp_s=ts, frame_index=fi)
    return out, notes


def repair_dict(r: Repair) -> dict[str, Any]:
    """A repair as the conversion record lists it."""
    return {"kind": r.kind, "detail": r.detail, "count": int(r.count)}


def writer_for(
    reader: LeafReader,
    target: Path,
    *,
    to: str,
    layout: str,
    cameras: Sequence[str],
    force: bool,
) -> LeafWriter:
    """The :class:`~openh_kin.io.lerobot.LeafWriter` of the converted leaf (stream copy)."""
    from openh_kin.io.lerobot import LeafWriter

    cams = {}
    for key in cameras:
        shape = reader.info.features[key].shape
        cams[key] = (int(shape[0]), int(shape[1]))
    info = reader.info
    kwargs: dict[str, Any] = {}
    if to == "v2.1" and not info.is_v3:
        kwargs["chunks_size"] = info.chunks_size
    return LeafWriter(
        target,
        fps=info.fps,
        version=to,
        robot_type=info.robot_type or "dvrk",
        layout=layout,
        cameras=cams or None,
        codec="copy",
        force=force,
        with_modality=reader.modality is not None,
        quat_order=quat_order(reader),
        **kwargs,
    )
