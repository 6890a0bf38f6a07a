"""Inject the defects of real Open-H leaves into written synthetic leaves, on demand.

Each quirk of ``reference/OPENH_FORMAT.md`` ("Known problems") is made by post-processing files
that :class:`~openh_kin.io.lerobot.LeafWriter` wrote, and each change is returned as a record
(leaf, files, episodes, what was done) for the manifest, so a reader can be checked to report
exactly these defects:

* ``float32_epoch``: every ``timestamp`` of the leaf becomes ``float32(epoch0 + timestamp)``
  with ``epoch0`` near 1.7e9 s (Unix epoch seconds; float32 resolution there is 128 s, so most
  frames share one value), as Open-H's converter stores wall-clock nanoseconds. Problem 1. Where
  gaps show only in ``timestamp`` (the default gap encoding) they are lost with the clock.
* ``singleton_lists``: the scalar columns ``timestamp`` and ``frame_index`` become one-element
  lists (``list<item>``). Problem 5.
* ``missing_video``: one episode's video file is deleted (v2.1; in v3.0 the one concatenated
  mp4 of the camera goes, so every episode loses its video). Problem 2.
* ``missing_video_batch``: the converter's variant of ``missing_video`` (v2.1 only). Open-H's
  dVRK converter encodes videos in batches of :data:`VIDEO_BATCH` episodes and leaves the last
  partial batch without an mp4, its frames left as PNG files under
  ``images/<video_key>/episode_<index:06d>/frame_<n:06d>.png`` while ``total_videos`` still
  counts them (cautery: 22 episodes, 12 videos). Episodes ``12 * (N // 12)`` to ``N - 1`` get
  their mp4 decoded to such PNGs and deleted; a leaf whose episode count is a multiple of 12
  is left alone (recorded as such). The folder layout is our assumption (lerobot's image
  writer), not documented in the format reference.
* ``stale_splits``: ``info.json`` ``splits`` becomes ``{"train": "0:M"}`` with ``M`` below
  ``total_episodes``. Problem 4.
* ``missing_episodes_jsonl``: ``meta/episodes.jsonl`` is deleted (v2.1 only). Problem 3.

Each requested quirk is applied to every leaf of the cohort; which episode loses its video is
drawn from the cohort seed.

Quirks live in a registry (:func:`register_quirk`): each is a function of a
:class:`QuirkContext` returning its manifest record, with the formats it applies to. The
generator (:mod:`openh_kin.synth.generate`) validates names with :func:`check_quirks` and runs
them with :func:`apply_quirks`; this module never imports the generator.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from openh_kin.errors import ArgumentError, FormatError
from openh_kin.files import atomic_path, atomic_write_text

if TYPE_CHECKING:
    import pyarrow as pa

__all__ = [
    "Quirk",
    "QuirkContext",
    "apply_quirks",
    "check_quirks",
    "get_quirk",
    "quirk_names",
    "register_quirk",
    "unregister_quirk",
]

EPOCH0_RANGE_S = (1.70e9, 1.75e9)
VIDEO_BATCH = 12
"""Episodes per video-encoding batch of Open-H's dVRK converter."""
IMAGES_DIR = "images/{video_key}/episode_{episode_index:06d}"
FRAME_FILE = "frame_{frame_index:06d}.png"
VERSIONS: tuple[str, ...] = ("v2.1", "v3.0")


@dataclass(frozen=True)
class QuirkContext:
    """What a quirk function sees of one written leaf.

    Attributes:
        leaf: The leaf folder.
        record: The leaf's manifest record (``path``, ``fps``, ``episodes``, ...).
        info: ``meta/info.json`` as read before the quirk (a quirk may edit and rewrite it).
        rng: Generator seeded from the cohort seed, the quirk and the leaf path.
    """

    leaf: Path
    record: Mapping[str, Any]
    info: dict[str, Any]
    rng: np.random.Generator


QuirkFn = Callable[[QuirkContext], dict[str, Any]]
"""A quirk: edits the leaf's files and returns ``{"files", "detail", ...}`` for the manifest."""


@dataclass(frozen=True)
class Quirk:
    """A registered quirk: its name, function, the formats it applies to, one line on it."""

    name: str
    apply: QuirkFn
    versions: tuple[str, ...]
    description: str


_REGISTRY: dict[str, Quirk] = {}


def register_quirk(
    name: str,
    *,
    versions: Sequence[str] = VERSIONS,
    description: str = "",
    replace: bool = False,
) -> Callable[[QuirkFn], QuirkFn]:
    """Decorator registering ``fn(ctx: QuirkContext) -> record`` as quirk ``name``.

    Raises:
        ArgumentError: ``name`` is taken (and ``replace`` is false) or a version is unknown.
    """
    bad = [v for v in versions if v not in VERSIONS]
    if bad:
        raise ArgumentError(f"quirk {name!r}: versions {bad} are not among {list(VERSIONS)}")
    if name in _REGISTRY and not replace:
        raise ArgumentError(f"quirk {name!r} is already registered; pass replace=True")

    def deco(fn: QuirkFn) -> QuirkFn:
        _REGISTRY[name] = Quirk(name, fn, tuple(versions), description)
        return fn

    return deco


def unregister_quirk(name: str) -> None:
    """Forget a registered quirk (no error when it is not registered)."""
    _REGISTRY.pop(name, None)


def quirk_names() -> tuple[str, ...]:
    """Registered quirk names, in registration order (the built-in ones first)."""
    return tuple(_REGISTRY)


def get_quirk(name: str) -> Quirk:
    """The registered quirk ``name``.

    Raises:
        FormatError: no such quirk (the message lists the known ones).
    """
    check_quirks([name], None)
    return _REGISTRY[name]


def check_quirks(names: Sequence[str], version: str | None) -> None:
    """Raise when a name is not a registered quirk or the quirk does not apply to ``version``.

    Raises:
        FormatError: unknown quirks (all named, with the known ones), or a quirk that exists
            only for other formats.
    """
    bad = [q for q in names if q not in _REGISTRY]
    if bad:
        raise FormatError(f"unknown quirks {bad}; known: {', '.join(_REGISTRY)}")
    if version is not None:
        for q in names:
            versions = _REGISTRY[q].versions
            if version not in versions:
                raise FormatError(f"quirk {q} exists only for {', '.join(versions)} leaves")


def _data_files(leaf: Path) -> list[Path]:
    return sorted((leaf / "data").rglob("*.parquet"))


def _rewrite(path: Path, table: pa.Table) -> None:
    import pyarrow.parquet as pq

    with atomic_path(path, force=True) as tmp:
        pq.write_table(table, tmp, compression="snappy")


@register_quirk("float32_epoch", description="timestamps as float32 Unix epoch seconds")
def _float32_epoch(ctx: QuirkContext) -> dict[str, Any]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    leaf, fps = ctx.leaf, float(ctx.record["fps"])
    epoch0 = float(ctx.rng.uniform(*EPOCH0_RANGE_S))
    files = _data_files(leaf)
    n = 0
    for f in files:
        tbl = pq.read_table(f)
        ts0 = np.asarray(tbl.column("timestamp").to_numpy(), dtype=np.float64)
        ts = (epoch0 + ts0).astype(np.float32)
        i = tbl.schema.get_field_index("timestamp")
        tbl = tbl.set_column(i, pa.field("timestamp", pa.float32()), pa.array(ts))
        _rewrite(f, tbl)
        n += int(ts.size)
    return {
        "files": [p.relative_to(leaf).as_posix() for p in files],
        "detail": (
            f"timestamp = float32({epoch0:.3f} + timestamp) in every data file ({n} rows, "
            f"{fps:g} fps)"
        ),
        "epoch0_s": epoch0,
        "rows": n,
    }


@register_quirk("singleton_lists", description="timestamp and frame_index as one-element lists")
def _singleton_lists(ctx: QuirkContext) -> dict[str, Any]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    leaf = ctx.leaf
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


@register_quirk("missing_video", description="one episode's video file deleted")
def _missing_video(ctx: QuirkContext) -> dict[str, Any]:
    leaf, info, rng = ctx.leaf, ctx.info, ctx.rng
    episodes: Sequence[Mapping[str, Any]] = ctx.record["episodes"]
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


@register_quirk("stale_splits", description="info.json splits cover fewer episodes than exist")
def _stale_splits(ctx: QuirkContext) -> dict[str, Any]:
    leaf, info = ctx.leaf, ctx.info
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


@register_quirk(
    "missing_episodes_jsonl", versions=("v2.1",), description="meta/episodes.jsonl deleted"
)
def _missing_episodes_jsonl(ctx: QuirkContext) -> dict[str, Any]:
    p = ctx.leaf / "meta" / "episodes.jsonl"
    if not p.is_file():
        raise FormatError(f"{p} does not exist; quirk missing_episodes_jsonl needs a v2.1 leaf")
    p.unlink()
    return {"files": ["meta/episodes.jsonl"], "detail": "deleted meta/episodes.jsonl"}


def _encode_png(rgb: np.ndarray) -> bytes:
    """One ``(H, W, 3)`` uint8 RGB frame as PNG bytes (PyAV's PNG encoder, lossless)."""
    import av

    ctx = av.CodecContext.create("png", "w")
    ctx.width, ctx.height, ctx.pix_fmt = int(rgb.shape[1]), int(rgb.shape[0]), "rgb24"
    frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
    data = b"".join(bytes(p) for p in ctx.encode(frame))
    data += b"".join(bytes(p) for p in ctx.encode(None))
    return data


@register_quirk(
    "missing_video_batch",
    versions=("v2.1",),
    description="last partial batch of 12 episodes left as PNG frames under images/, no mp4",
)
def _missing_video_batch(ctx: QuirkContext) -> dict[str, Any]:
    from openh_kin.files import atomic_write_bytes
    from openh_kin.io.video import VideoReader

    leaf, info = ctx.leaf, ctx.info
    n = len(ctx.record["episodes"])
    first = VIDEO_BATCH * (n // VIDEO_BATCH)
    affected = list(range(first, n))
    files: list[str] = []
    frames = 0
    video_keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    for e in affected:
        for key in video_keys:
            rel = str(info["video_path"]).format(
                episode_chunk=e // int(info["chunks_size"]), episode_index=e, video_key=key
            )
            mp4 = leaf / rel
            if not mp4.is_file():
                raise FormatError(f"{leaf}: episode {e} has no video {rel} to turn into images")
            folder = leaf / IMAGES_DIR.format(video_key=key, episode_index=e)
            folder.mkdir(parents=True, exist_ok=True)
            with VideoReader(mp4, fps=float(ctx.record["fps"])) as vr:
                for i, rgb in enumerate(vr):
                    atomic_write_bytes(
                        folder / FRAME_FILE.format(frame_index=i), _encode_png(rgb), force=True
                    )
                    frames += 1
            mp4.unlink()
            files += [rel, folder.relative_to(leaf).as_posix()]
    detail = (
        f"episodes {first}..{n - 1} (the last partial batch of {VIDEO_BATCH}) left as "
        f"{frames} PNG frames under images/, their mp4 deleted; total_videos unchanged"
        if affected
        else f"{n} episodes fill whole batches of {VIDEO_BATCH}: every episode keeps its mp4"
    )
    return {"files": files, "episodes": affected, "png_frames": frames, "detail": detail}


def apply_quirks(
    root: Path, leaves: Sequence[Mapping[str, Any]], *, quirks: Sequence[str], seed: int
) -> list[dict[str, Any]]:
    """Apply ``quirks`` (registered names, in order) to every leaf in ``leaves`` under ``root``.

    Args:
        root: The output root the leaves were written under.
        leaves: The manifest's leaf records (``path``, ``fps``, ``episodes``, ...).
        quirks: Quirk names (:func:`quirk_names`).
        seed: The cohort seed; each (quirk, leaf) draws from its own generator.

    Returns:
        One record per (quirk, leaf): ``{"quirk", "leaf", "files", "detail", ...}``.

    Raises:
        FormatError: an unknown quirk, or a leaf the quirk cannot apply to.
    """
    check_quirks(quirks, None)
    out: list[dict[str, Any]] = []
    for quirk in quirks:
        for lf in leaves:
            leaf = root / str(lf["path"])
            info = json.loads((leaf / "meta" / "info.json").read_text(encoding="utf-8"))
            key = zlib.crc32(f"{quirk}:{lf['path']}".encode()) & 0xFFFFFFFF
            rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(key,)))
            rec = _REGISTRY[quirk].apply(QuirkContext(leaf, lf, info, rng))
            out.append({"quirk": quirk, "leaf": lf["path"], **rec})
    return out
