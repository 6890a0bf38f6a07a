"""Inject the defects of real Open-H leaves into written synthetic leaves, on demand.

Each quirk of ``reference/OPENH_FORMAT.md`` ("Known problems") is made by post-processing files
that :class:`~openh_kin.io.lerobot.LeafWriter` wrote, and each change is returned as a record
(leaf, files, episodes, what was done) for the manifest, so a reader can be checked to report
exactly these defects:

* ``float32_epoch``: every ``timestamp`` of the leaf becomes ``float32(epoch0 + frame_index /
  fps)`` with ``epoch0`` near 1.7e9 s (Unix epoch seconds; float32 resolution there is 128 s, so
  most frames share one value). Problem 1.
* ``singleton_lists``: the scalar columns ``timestamp`` and ``frame_index`` become one-element
  lists (``list<item>``). Problem 5.
* ``missing_video``: one episode's video file is deleted (v2.1; in v3.0 the one concatenated
  mp4 of the camera goes, so every episode loses its video). Problem 2.
* ``stale_splits``: ``info.json`` ``splits`` becomes ``{"train": "0:M"}`` with ``M`` below
  ``total_episodes``. Problem 4.
* ``missing_episodes_jsonl``: ``meta/episodes.jsonl`` is deleted (v2.1 only). Problem 3.

Each requested quirk is applied to every leaf of the cohort; which episode loses its video is
drawn from the cohort seed.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from openh_kin.errors import FormatError
from openh_kin.files import atomic_path, atomic_write_text

if TYPE_CHECKING:
    from openh_kin.synth.generate import SynthConfig

__all__ = ["apply_quirks"]

EPOCH0_RANGE_S = (1.70e9, 1.75e9)


def _data_files(leaf: Path) -> list[Path]:
    return sorted((leaf / "data").rglob("*.parquet"))


def _rewrite(path: Path, table: pa.Table) -> None:
    with atomic_path(path, force=True) as tmp:
        pq.write_table(table, tmp, compression="snappy")


def _float32_epoch(leaf: Path, fps: float, rng: np.random.Generator) -> dict[str, Any]:
    epoch0 = float(rng.uniform(*EPOCH0_RANGE_S))
    files = _data_files(leaf)
    n = 0
    for f in files:
        tbl = pq.read_table(f)
        fi = np.asarray(tbl.column("frame_index").to_numpy(), dtype=np.float64)
        ts = (epoch0 + fi / fps).astype(np.float32)
        i = tbl.schema.get_field_index("timestamp")
        tbl = tbl.set_column(i, pa.field("timestamp", pa.float32()), pa.array(ts))
        _rewrite(f, tbl)
        n += int(ts.size)
    return {
        "files": [p.relative_to(leaf).as_posix() for p in files],
        "detail": (
            f"timestamp = float32({epoch0:.3f} + frame_index / {fps:g}) in every data file "
            f"({n} rows)"
        ),
        "epoch0_s": epoch0,
        "rows": n,
    }


def _singleton_lists(leaf: Path) -> dict[str, Any]:
    files = _data_files(leaf)
    cols = ("timestamp", "frame_index")
    for f in files:
        tbl = pq.read_table(f)
        for name in cols:
            i = tbl.schema.get_field_index(name)
            col = tbl.column(name).combine_chunks()
            offsets = pa.array(np.arange(len(col) + 1, dtype=np.int32))
            wrapped = pa.ListArray.from_arrays(offsets, col)
            tbl = tbl.set_column(i, pa.field(name, wrapped.type), wrapped)
        _rewrite(f, tbl)
    return {
        "files": [p.relative_to(leaf).as_posix() for p in files],
        "columns": list(cols),
        "detail": "columns timestamp and frame_index stored as one-element lists",
    }


def _missing_video(
    leaf: Path,
    info: Mapping[str, Any],
    episodes: Sequence[Mapping[str, Any]],
    rng: np.random.Generator,
) -> dict[str, Any]:
    videos = sorted((leaf / "videos").rglob("*.mp4"))
    if not videos:
        raise FormatError(f"{leaf}: no video to delete for quirk missing_video")
    if info.get("codebase_version") == "v3.0":
        victim = videos[0]
        affected = [int(e["episode_index"]) for e in episodes]
    else:
        ep = int(rng.integers(0, len(episodes)))
        name = f"episode_{ep:06d}.mp4"
        matches = [v for v in videos if v.name == name]
        if not matches:
            raise FormatError(f"{leaf}: episode {ep} has no video file {name}")
        victim = matches[0]
        affected = [ep]
    victim.unlink()
    return {
        "files": [victim.relative_to(leaf).as_posix()],
        "episodes": affected,
        "detail": f"deleted {victim.relative_to(leaf).as_posix()}",
    }


def _stale_splits(leaf: Path, info: dict[str, Any]) -> dict[str, Any]:
    total = int(info["total_episodes"])
    stop = max(0, total - max(1, total // 10))
    before = dict(info.get("splits") or {})
    info["splits"] = {"train": f"0:{stop}"}
    atomic_write_text(leaf / "meta" / "info.json", json.dumps(info, indent=4) + "\n", force=True)
    return {
        "files": ["meta/info.json"],
        "splits_before": before,
        "splits_after": dict(info["splits"]),
        "uncovered_episodes": list(range(stop, total)),
        "detail": f"splits set to train 0:{stop} while total_episodes is {total}",
    }


def _missing_episodes_jsonl(leaf: Path) -> dict[str, Any]:
    p = leaf / "meta" / "episodes.jsonl"
    if not p.is_file():
        raise FormatError(f"{p} does not exist; quirk missing_episodes_jsonl needs a v2.1 leaf")
    p.unlink()
    return {"files": ["meta/episodes.jsonl"], "detail": "deleted meta/episodes.jsonl"}


def apply_quirks(
    root: Path, leaves: Sequence[Mapping[str, Any]], config: SynthConfig
) -> list[dict[str, Any]]:
    """Apply ``config.quirks`` to every leaf in ``leaves`` (manifest records) under ``root``.

    Returns:
        One record per (quirk, leaf): ``{"quirk", "leaf", "files", "detail", ...}``.
    """
    out: list[dict[str, Any]] = []
    for quirk in config.quirks:
        for lf in leaves:
            leaf = root / str(lf["path"])
            info = json.loads((leaf / "meta" / "info.json").read_text(encoding="utf-8"))
            key = zlib.crc32(f"{quirk}:{lf['path']}".encode()) & 0xFFFFFFFF
            rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(key,)))
            if quirk == "float32_epoch":
                rec = _float32_epoch(leaf, float(lf["fps"]), rng)
            elif quirk == "singleton_lists":
                rec = _singleton_lists(leaf)
            elif quirk == "missing_video":
                rec = _missing_video(leaf, info, lf["episodes"], rng)
            elif quirk == "stale_splits":
                rec = _stale_splits(leaf, info)
            elif quirk == "missing_episodes_jsonl":
                rec = _missing_episodes_jsonl(leaf)
            else:  # validated earlier; kept for safety
                raise FormatError(f"unknown quirk {quirk!r}")
            out.append({"quirk": quirk, "leaf": lf["path"], **rec})
    return out
