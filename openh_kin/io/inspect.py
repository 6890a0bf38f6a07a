"""The inspect report: what a leaf holds and what had to be repaired (``openh-kin inspect``).

:func:`summarize_leaf` reads one leaf through a :class:`~openh_kin.io.lerobot.LeafReader` and
returns the report as JSON-ready data (format version, episodes, frames, fps, duration,
cameras and codecs, the arm fields and their quaternion order, recording gaps, repairs by kind,
rejected and flagged episodes, splits, and optionally video frame counts against parquet rows);
:func:`inspect_path` does it for every leaf under a folder, reporting a leaf that cannot be read
instead of stopping; :func:`format_summary` renders one report as the text the CLI prints. The
fields are listed in ``docs/formats.md`` ("Inspect output").
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Protocol, TypeVar

from openh_kin.episode import DEFAULT_GAP_FACTOR, check_gap_factor
from openh_kin.errors import DatasetNotFoundError, OpenHError, RepairError
from openh_kin.io._text import index_runs
from openh_kin.io.episode_table import EpisodeMeta
from openh_kin.io.leaf_meta import find_leaves
from openh_kin.io.lerobot import LeafReader
from openh_kin.io.parquet_rows import EpisodeRejectedError

__all__ = [
    "ProgressBar",
    "format_summary",
    "inspect_path",
    "summarize_leaf",
    "synthetic_incomplete",
]

T = TypeVar("T")


class ProgressBar(Protocol):
    """Wraps an iterable in a progress bar: ``bar(items, total=n, desc="leaves")``."""

    def __call__(self, items: Iterable[T], *, total: int, desc: str) -> Iterable[T]:
        """Yield ``items`` (``total`` of them) while showing a bar named ``desc``."""
        ...


def summarize_leaf(
    reader: LeafReader,
    *,
    check_videos: bool = False,
    read_data: bool = True,
    progress: Callable[[Iterable[EpisodeMeta]], Iterable[EpisodeMeta]] | None = None,
) -> dict[str, Any]:
    """The inspect report of one leaf, as JSON-ready data.

    Episodes are read with :meth:`~openh_kin.io.lerobot.LeafReader.read_episode`, or, when the
    arms cannot be located, with :meth:`~openh_kin.io.lerobot.LeafReader.read_clock`, so frames,
    gaps and repair counts do not depend on finding the arms. Episodes found unreadable are
    recorded in ``reader.rejected`` (and reported), never dropped silently.

    Args:
        reader: The leaf.
        check_videos: Also compare video frame counts with parquet rows (decodes headers).
        read_data: Read every episode (repairs, gaps, rejections); else metadata only.
        progress: Wraps the episode iterable (e.g. a progress bar); used for the data
            pass and again for the video check.

    Returns:
        A dict with ``leaf``, ``path``, ``format_version``, ``robot_type``, ``fps``,
        ``episodes``, ``declared_episodes``, ``episode_table``, ``frames``,
        ``declared_frames``, ``duration_s``, ``cameras``, ``arms``, ``gaps``, ``repairs``
        (``{kind: count}``), ``repaired_episodes``, ``leaf_repairs``, ``notes``, ``rejected``,
        ``flagged``, ``splits``, ``splits_inclusive``, ``read_data`` and, with
        ``check_videos``, ``video_mismatches``, ``videos_checked`` (episode-camera files
        present in episodes not rejected) and ``videos_missing`` (episode-camera pairs with no
        file, in episodes not rejected).

    Raises:
        RepairError: the reader is ``strict`` and an episode needed a repair.
    """
    info = reader.info
    cameras = {}
    for k in info.video_keys:
        vi = info.features[k].info or {}
        shape = info.features[k].shape
        cameras[k] = {
            "codec": vi.get("video.codec"),
            "height": vi.get("video.height", shape[0] if len(shape) == 3 else None),
            "width": vi.get("video.width", shape[1] if len(shape) == 3 else None),
            "pix_fmt": vi.get("video.pix_fmt"),
            "fps": vi.get("video.fps"),
            "files_present": sum(1 for m in reader.episodes if k in m.videos),
        }
    arms: dict[str, Any]
    arm_error = reader.arm_map_error
    if arm_error is None:
        amap = reader.arm_map
        arms = {"source": amap.source, "quat_order": amap.quat_order, "fields": amap.describe()}
    else:
        arms = {"error": str(arm_error)}
    repair_counts: dict[str, int] = {}
    for r in reader.repairs:
        repair_counts[r.kind] = repair_counts.get(r.kind, 0) + r.count
    repaired_episodes: dict[str, int] = {}
    frames = 0
    gaps = 0
    with_gaps = 0
    metas: Iterable[EpisodeMeta] = reader.episodes
    if progress is not None and read_data:
        metas = progress(metas)
    if read_data:
        for meta in metas:
            if meta.episode_index in reader.rejected:
                continue
            try:
                if arm_error is None:
                    ep = reader.read_episode(meta.episode_index)
                    n, g, reps = ep.n_frames, ep.intervals.n_gaps, list(ep.repairs)
                else:
                    clock = reader.read_clock(meta.episode_index)
                    n, g, reps = clock.n_frames, clock.intervals.n_gaps, list(clock.repairs)
            except EpisodeRejectedError:
                continue  # the reader recorded it in reader.rejected
            frames += n
            gaps += g
            with_gaps += int(g > 0)
            for kind in {r.kind for r in reps}:
                repaired_episodes[kind] = repaired_episodes.get(kind, 0) + 1
            for r in reps:
                repair_counts[r.kind] = repair_counts.get(r.kind, 0) + r.count
    else:
        frames = sum(m.length for m in reader.episodes if m.episode_index not in reader.rejected)
    out: dict[str, Any] = {
        "leaf": reader.leaf,
        "path": str(reader.path),
        "format_version": info.codebase_version,
        "robot_type": info.robot_type,
        "fps": info.fps,
        "episodes": len(reader.episodes),
        "declared_episodes": info.total_episodes,
        "episode_table": reader.episode_table_source,
        "frames": frames,
        "declared_frames": info.total_frames,
        "duration_s": frames / info.fps,
        "cameras": cameras,
        "arms": arms,
        "gaps": {"total": gaps, "episodes_with_gaps": with_gaps} if read_data else None,
        "repairs": repair_counts,
        "repaired_episodes": repaired_episodes,
        "leaf_repairs": [r.to_dict() for r in reader.repairs],
        "notes": list(reader.notes),
        "rejected": {int(k): v for k, v in sorted(reader.rejected.items())},
        "flagged": {m.episode_index: list(m.flags) for m in reader.episodes if m.flags},
        "splits": {k: list(v) for k, v in reader.split_ranges.items()},
        "splits_inclusive": {k: list(v) for k, v in reader.split_ranges_inclusive.items()},
        "read_data": read_data,
    }
    if check_videos:
        out["video_mismatches"] = reader.check_videos(progress=progress)
        live = [m for m in reader.episodes if m.episode_index not in reader.rejected]
        out["videos_checked"] = sum(len(m.videos) for m in live)
        out["videos_missing"] = sum(1 for m in live for k in info.video_keys if k not in m.videos)
    return out


def inspect_path(
    path: str | os.PathLike[str],
    *,
    check_videos: bool = False,
    strict: bool = False,
    read_data: bool = True,
    gap_factor: float = DEFAULT_GAP_FACTOR,
    quat_order: str | None = None,
    arm_map: str | os.PathLike[str] | None = None,
    progress: ProgressBar | None = None,
) -> list[dict[str, Any]]:
    """Reports (:func:`summarize_leaf`) of every leaf under ``path``, sorted by path.

    A leaf whose reading raises an :class:`~openh_kin.errors.OpenHError` (other than the
    :class:`~openh_kin.errors.RepairError` of ``strict``) gives ``{"leaf": name, "path": str,
    "error": message}`` in its place; the other leaves are still read. A synthetic leaf whose
    cohort manifest is missing gets ``"incomplete"`` (:func:`synthetic_incomplete`).

    Args:
        path: A leaf, or a folder holding leaves (searched with
            :func:`~openh_kin.io.leaf_meta.find_leaves`).
        check_videos: Also compare every video's frame count with its episode's rows.
        strict: Treat any repair as an error (stops at that leaf).
        read_data: Read every episode; else metadata only.
        gap_factor: A timestamp step above this many frame periods is a recording gap.
        quat_order: Stored quaternion order where names locate but do not order it.
        arm_map: An arm-map JSON file for leaves whose names say nothing.
        progress: Progress bars, called as ``progress(items, total=n, desc=name)`` over the
            leaves (``desc="leaves"``) and over each leaf's episodes (``desc`` the leaf name);
            ``None``: no bar.

    Raises:
        ArgumentError: ``gap_factor`` is not a finite number > 1 (before any leaf is read).
        DatasetNotFoundError: ``path`` does not exist or holds no leaf.
        RepairError: ``strict`` and a leaf needs a repair (the message names the leaf).
    """
    root = Path(path).expanduser()
    check_gap_factor(gap_factor)
    leaves = find_leaves(root)
    if not leaves:
        raise DatasetNotFoundError(
            f"{root} holds no LeRobot leaf: a leaf is a folder with meta/info.json (for Open-H, "
            "e.g. Surgical/jhu/lcsr/arcade/cholecystectomy); check the path"
        )
    bar = progress or _no_bar
    out: list[dict[str, Any]] = []
    for leaf in bar(leaves, total=len(leaves), desc="leaves"):
        try:
            with LeafReader(
                leaf,
                strict=strict,
                gap_factor=gap_factor,
                root=root,
                quat_order=quat_order,
                arm_map=arm_map,
            ) as reader:
                summary = summarize_leaf(
                    reader,
                    check_videos=check_videos,
                    read_data=read_data,
                    progress=_episode_bar(bar, reader.leaf, len(reader.episodes)),
                )
                incomplete = synthetic_incomplete(leaf)
                if incomplete is not None:
                    summary["incomplete"] = incomplete
                out.append(summary)
        except RepairError as exc:
            if strict:
                label = _leaf_label(leaf, root)
                raise RepairError(f"leaf {label}: {exc}") from exc
            out.append(_unreadable(leaf, root, exc))
        except OpenHError as exc:
            out.append(_unreadable(leaf, root, exc))
    return out


def synthetic_incomplete(leaf: str | os.PathLike[str]) -> str | None:
    """Why a synthetic leaf's cohort is incomplete, or ``None`` (also for leaves not synthetic).

    A leaf written by ``openh-kin synth`` has ``synth/ground_truth.h5``; its cohort is complete
    only once ``<root>/synth/<cohort>.manifest.json`` names it (the manifest is written last,
    so a run killed before the end leaves none).
    """
    from openh_kin.io.lerobot import open_h_root

    p = Path(leaf).resolve()
    if not (p / "synth" / "ground_truth.h5").exists():
        return None
    root = open_h_root(p)
    if root is None:
        return None
    rel = p.relative_to(root).as_posix()
    for m in sorted((root / "synth").glob("*.manifest.json")):
        try:
            if f'"{rel}"' in m.read_text(encoding="utf-8"):
                return None
        except (OSError, UnicodeDecodeError):
            continue
    return (
        f"synthetic leaf without a cohort manifest: no {root / 'synth'}/<cohort>.manifest.json "
        f"names {rel} (the synth run was stopped before it finished); rerun openh-kin synth "
        "with --force"
    )


def _no_bar(items: Iterable[T], *, total: int, desc: str) -> Iterable[T]:
    return items


def _episode_bar(
    bar: ProgressBar, name: str, total: int
) -> Callable[[Iterable[EpisodeMeta]], Iterable[EpisodeMeta]]:
    def wrap(items: Iterable[EpisodeMeta]) -> Iterable[EpisodeMeta]:
        return bar(items, total=total, desc=name)

    return wrap


def _leaf_label(leaf: Path, root: Path) -> str:
    try:
        rel = leaf.resolve().relative_to(root.resolve())
    except ValueError:
        rel = None
    return rel.as_posix() if rel is not None and rel.parts else leaf.resolve().name


def _unreadable(leaf: Path, root: Path, exc: Exception) -> dict[str, Any]:
    return {"leaf": _leaf_label(leaf, root), "path": str(leaf), "error": str(exc)}


def _duration(seconds: float) -> str:
    s = round(seconds)
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else f"{m}m{sec:02d}s"


def plural(n: int, word: str, many: str | None = None) -> str:
    """``"1 episode"``, ``"2 episodes"`` (``many`` for irregular plurals)."""
    return f"{n} {word if n == 1 else (many or word + 's')}"


ARM_SOURCES: dict[str, str] = {
    "names": "located from the feature names in info.json",
    "modality.json": "located from the slices in meta/modality.json",
    "layout": "a known layout whose quaternion order was given (--quat-order)",
    "override": "given by an arm map (--arm-map)",
}
"""What the ``(source)`` marker of the ``arms`` lines means, per :attr:`ArmMap.source`."""


def format_summary(s: Mapping[str, Any]) -> str:
    """The text block ``openh-kin inspect`` prints for one leaf summary.

    An unreadable leaf (``{"leaf", "path", "error"}``) prints as ``LEAF  unreadable: reason``.
    """
    if "error" in s:
        return f"{s['leaf']}  unreadable: {s['error']}"
    lines = [f"{s['leaf']}  [LeRobot {s['format_version']}, robot {s['robot_type']}]  {s['path']}"]
    if s.get("incomplete"):
        lines.append(f"  INCOMPLETE {s['incomplete']}")
    fps = s["fps"]
    fps_text = f"{int(fps)}" if float(fps).is_integer() else f"{fps:g}"
    lines.append(
        f"  episodes  {s['episodes']} (declared {s['declared_episodes']}; table "
        f"{s['episode_table']}), {plural(s['frames'], 'frame')}, {fps_text} fps, "
        f"{_duration(s['duration_s'])}"
    )
    cams = s["cameras"]
    if cams:
        for i, (key, c) in enumerate(cams.items()):
            head = "  cameras   " if i == 0 else "            "
            lines.append(
                f"{head}{key}: {c['codec'] or '?'} {c['width']}x{c['height']} "
                f"{c['pix_fmt'] or ''}, {c['files_present']}/{plural(s['episodes'], 'episode')} "
                "with a file"
            )
    else:
        lines.append("  cameras   none")
    arms = s["arms"]
    if "error" in arms:
        lines.append(f"  arms      NOT FOUND: {arms['error']}")
    else:
        marker = f"({arms['source']}) "
        for i, (arm, text) in enumerate(arms["fields"].items()):
            head = "  arms      " + (marker if i == 0 else " " * len(marker))
            lines.append(f"{head}{arm}: {text}")
        meaning = ARM_SOURCES.get(str(arms["source"]), "where the arm fields were found")
        lines.append(f"            {marker.strip()}: {meaning}")
    if s["gaps"] is None:
        lines.append("  gaps      not read (--metadata-only)")
    else:
        g = s["gaps"]
        lines.append(
            f"  gaps      {plural(g['total'], 'gap')} in "
            f"{plural(g['episodes_with_gaps'], 'episode')}"
        )
    reps = s["repairs"]  # counts are in each kind's own unit (rows, columns, quaternions)
    if reps:
        per_ep = s.get("repaired_episodes", {})
        parts = [
            f"{k}: {v}" + (f" in {plural(per_ep[k], 'episode')}" if k in per_ep else " (leaf)")
            for k, v in sorted(reps.items())
        ]
        lines.append("  repairs   " + "; ".join(parts))
    else:
        lines.append("  repairs   none")
    for r in s["leaf_repairs"]:
        lines.append(f"    leaf    {r['kind']}: {r['detail']}")
    for note in s["notes"]:
        lines.append(f"  note      {note}")
    rej = s["rejected"]
    lines.append(f"  rejected  {len(rej)}" + (":" if rej else ""))
    for idx, reason in list(rej.items())[:10]:
        lines.append(f"    episode {idx}: {reason}")
    if len(rej) > 10:
        lines.append(f"    ... and {len(rej) - 10} more (see --json)")
    flagged = s["flagged"]
    by_flag: dict[str, list[int]] = {}
    for idx, flags in flagged.items():
        for f in flags:
            by_flag.setdefault(f, []).append(int(idx))
    lines.append(f"  flagged   {len(flagged)}" + (":" if flagged else ""))
    for f, idxs in sorted(by_flag.items()):
        lines.append(f"    {f}: {plural(len(idxs), 'episode')} ({index_runs(idxs)})")
    if "video_mismatches" in s:
        vm = s["video_mismatches"]
        if not cams:
            lines.append("  videos    no camera to check")
        elif not vm:
            checked, missing = s.get("videos_checked", 0), s.get("videos_missing", 0)
            if checked == 0:
                lines.append(f"  videos    no video file to check ({missing} without a file)")
            else:
                lines.append(
                    f"  videos    every video present matches its parquet rows ({checked} "
                    f"checked, {missing} without a file)"
                )
        else:
            n = sum(len(v) for v in vm.values())
            lines.append(
                f"  videos    {plural(n, 'frame-count mismatch', 'frame-count mismatches')} in "
                f"{plural(len(vm), 'episode')}:"
            )
            for idx, cams_bad in list(vm.items())[:10]:
                for cam, d in cams_bad.items():
                    if d.get("unreadable") or d["video_frames"] == -1:
                        detail = d["message"].split(": ", 1)[-1]
                        lines.append(f"    episode {idx} {cam}: unreadable ({detail})")
                    elif d["video_frames"] == d["rows"]:
                        lines.append(
                            f"    episode {idx} {cam}: {d['video_frames']} frames and "
                            f"{d['rows']} rows, but {d['message'].split('; ', 1)[-1]}"
                        )
                    else:
                        lines.append(
                            f"    episode {idx} {cam}: {d['video_frames']} frames, {d['rows']} rows"
                        )
    return "\n".join(lines)
