"""Cohort runs: video -> instances -> arms -> landmarks and descriptors -> landmark store.

:func:`run_landmarks` walks a cohort's episodes (sorted by key; a shard takes every ``n``-th),
decodes each episode's video once with the sequential iterator of
:class:`openh_kin.io.video.VideoReader` (only when the segmenter or the depth source needs
frames), segments batches of frames, computes geometry, assigns arms
(:class:`~openh_kin.perception.tracking.ArmTracker`), builds both descriptors and adds the
episode to a :class:`~openh_kin.io.stores.LandmarkStoreWriter`. Runs are resumable: episodes
already complete in the store are skipped. :func:`merge_stores` joins shard stores after
checking that they cover the cohort exactly once.
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import (
    ArgumentError,
    DatasetNotFoundError,
    FormatError,
    OutputExistsError,
    VideoError,
)
from openh_kin.files import hash_files
from openh_kin.io.stores import LandmarkStore, LandmarkStoreWriter, episode_array_shapes
from openh_kin.perception.depth import DepthSource, make_depth_source
from openh_kin.perception.descriptors import (
    DEPTH_RADIUS_FRAC,
    depth_descriptor,
    frame_depth,
    mask_descriptor,
)
from openh_kin.perception.geometry import InstanceGeometry, instance_geometry
from openh_kin.perception.segmenters import EpisodeRef, Instance, Segmenter, make_segmenter
from openh_kin.perception.tracking import ArmTracker, TrackerConfig, entry_side

__all__ = [
    "BATCH_FRAMES",
    "CohortEpisode",
    "EpisodeAccumulator",
    "cohort_episodes",
    "merge_stores",
    "run_landmarks",
    "shard_from_env",
    "shard_path",
]

BATCH_FRAMES = 16
"""Frames segmented per call of ``segment_batch``."""

_INPUT_ERRORS = (FormatError, DatasetNotFoundError, VideoError)
"""Errors of an episode's input files, which ``keep_going`` skips (bad arguments still stop)."""


class EpisodeAccumulator:
    """Per-frame landmarks and descriptors of one episode, from segmenter instances.

    Args:
        n_frames: Video frames ``T``.
        tracker: Tracking configuration.
        depth_radius_frac: Landmark depth neighbourhood (fraction of the diagonal).
    """

    def __init__(
        self,
        n_frames: int,
        tracker: TrackerConfig | None = None,
        depth_radius_frac: float = DEPTH_RADIUS_FRAC,
    ) -> None:
        self.n_frames = int(n_frames)
        self.tracker = ArmTracker(tracker)
        self.depth_radius_frac = float(depth_radius_frac)
        shapes = episode_array_shapes(self.n_frames)
        self.landmarks = np.full(shapes["landmarks"], np.nan, np.float32)
        self.available = np.zeros(shapes["available"], bool)
        self.mask_desc = np.full(shapes["mask_desc"], np.nan, np.float32)
        self.depth_desc = np.full(shapes["depth_desc"], np.nan, np.float32)
        self.score = np.zeros(shapes["score"], np.float32)
        self.n_instances = np.zeros(shapes["n_instances"], np.uint8)
        self._filled = np.zeros(self.n_frames, bool)

    def add(
        self,
        t: int,
        instances: Sequence[Instance],
        depth: NDArray[np.floating] | None = None,
    ) -> list[InstanceGeometry | None]:
        """Process frame ``t``: geometry, assignment, landmarks, descriptors.

        Returns:
            The assigned geometry per arm (``None`` where no instrument is assigned).
        """
        geoms = [instance_geometry(i.mask, i.parts, i.score) for i in instances]
        assigned = self.tracker.update(t, geoms)
        union = None
        if depth is not None and instances:
            union = np.zeros(instances[0].mask.shape, bool)
            for inst in instances:
                union |= inst.mask
        fd = frame_depth(depth, union)
        n = len(instances)
        self.n_instances[t] = min(n, 255)
        out: list[InstanceGeometry | None] = []
        for a in range(2):
            idx = assigned[a]
            g = geoms[idx] if idx is not None else None
            out.append(g)
            if g is not None:
                u, ok = g.landmarks()
                self.landmarks[t, a] = u
                self.available[t, a] = ok
                self.score[t, a] = g.score
            self.mask_desc[t, a] = mask_descriptor(g, n)
            self.depth_desc[t, a] = depth_descriptor(
                g,
                fd,
                radius_frac=self.depth_radius_frac,
                mask=None if idx is None else np.asarray(instances[idx].mask, dtype=bool),
            )
        self._filled[t] = True
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The six store arrays (every frame must have been added)."""
        if not self._filled.all():
            missing = np.flatnonzero(~self._filled)
            raise ArgumentError(f"frames {missing[:5].tolist()} were never added")
        return {
            "landmarks": self.landmarks,
            "available": self.available,
            "mask_desc": self.mask_desc,
            "depth_desc": self.depth_desc,
            "score": self.score,
            "n_instances": self.n_instances,
        }


@dataclass(frozen=True)
class CohortEpisode:
    """One episode of a cohort run."""

    key: str
    leaf: str
    leaf_dir: Path
    episode_index: int
    camera_key: str | None


def cohort_episodes(
    root: str | os.PathLike[str], cohort: str
) -> tuple[list[CohortEpisode], dict[str, str]]:
    """The cohort's readable episodes under ``root`` sorted by key, and per-leaf input hashes.

    Leaves come from the cohort registry (``openh_kin.cohorts``, resolved on disk by
    ``openh_kin.inventory.resolve_leaves``); episodes the leaf reader rejects are left out.
    The hash of a leaf covers its ``meta/`` files.
    """
    from openh_kin.cohorts import resolve_cohort
    from openh_kin.inventory import resolve_leaves
    from openh_kin.io.lerobot import LeafReader

    c = resolve_cohort(cohort)
    base = Path(root).expanduser()
    eps: list[CohortEpisode] = []
    hashes: dict[str, str] = {}
    for spec, path in resolve_leaves(base, c):
        reader = LeafReader(path, root=base, cohort=c.name)
        cam = spec.camera_key or c.camera_of(spec.path) or reader.default_camera()
        meta_files = [p for p in sorted((path / "meta").rglob("*")) if p.is_file()]
        hashes[spec.path] = hash_files(meta_files, root=path)
        rejected = reader.rejected
        for m in reader.episodes:
            if m.episode_index in rejected:
                continue
            eps.append(
                CohortEpisode(
                    key=reader.episode_key(m.episode_index),
                    leaf=reader.leaf,
                    leaf_dir=path,
                    episode_index=m.episode_index,
                    camera_key=cam,
                )
            )
    eps.sort(key=lambda e: e.key)
    return eps, hashes


def _keys_hash(keys: Sequence[str]) -> str:
    h = hashlib.sha256()
    for k in sorted(keys):
        h.update(k.encode("utf-8") + b"\n")
    return "sha256:" + h.hexdigest()


def shard_path(out: str | os.PathLike[str], index: int, count: int) -> Path:
    """``<stem>.shard-III-of-NNN<suffix>`` next to ``out`` (the file shard ``index`` writes)."""
    p = Path(out)
    return p.with_name(f"{p.stem}.shard-{index:03d}-of-{count:03d}{p.suffix or '.h5'}")


def shard_from_env() -> tuple[int, int] | None:
    """``(RANK, WORLD_SIZE)`` under ``torchrun`` when the world has more than one rank."""
    try:
        rank = int(os.environ["RANK"])
        world = int(os.environ["WORLD_SIZE"])
    except (KeyError, ValueError):
        return None
    return (rank, world) if world > 1 else None


def _check_shard(shard: tuple[int, int]) -> tuple[int, int]:
    i, n = (int(v) for v in shard)
    if n < 1 or not 0 <= i < n:
        raise ArgumentError(f"shard {i}/{n}: need 0 <= i < n (e.g. --shard 0/4)")
    return i, n


def _frames(
    reader: Any, n: int, needed: bool
) -> Iterator[tuple[list[int], list[NDArray[np.uint8] | None]]]:
    """Batches of (indices, frames) over the episode; frames decoded once, in order."""
    if needed:
        it = iter(reader)
        for start in range(0, n, BATCH_FRAMES):
            idx = list(range(start, min(start + BATCH_FRAMES, n)))
            frames: list[NDArray[np.uint8] | None] = [next(it) for _ in idx]
            yield idx, frames
    else:
        for start in range(0, n, BATCH_FRAMES):
            idx = list(range(start, min(start + BATCH_FRAMES, n)))
            yield idx, [None] * len(idx)


def process_episode(
    ep: CohortEpisode,
    segmenter: Segmenter,
    depth: DepthSource,
    tracker: TrackerConfig,
    *,
    depth_radius_frac: float = DEPTH_RADIUS_FRAC,
    reader: Any = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Landmark arrays and group attributes of one episode (``reader``: its leaf's reader)."""
    from openh_kin.io.lerobot import LeafReader

    if reader is None:
        reader = LeafReader(ep.leaf_dir)
    video = reader.open_video(ep.episode_index, ep.camera_key)
    try:
        n = len(video)
        h, w = video.shape[:2]
        ref = EpisodeRef(ep.key, ep.leaf, ep.leaf_dir, ep.episode_index, n, (w, h))
        segmenter.begin_episode(ref)
        depth.begin_episode(ref)
        acc = EpisodeAccumulator(n, tracker, depth_radius_frac)
        need = bool(segmenter.needs_frames or depth.needs_frames)
        for idx, frames in _frames(video, n, need):
            batch = segmenter.segment_batch(frames, idx)
            dmaps = depth.depth_batch(frames, idx)
            for j, t in enumerate(idx):
                acc.add(t, batch[j], None if dmaps is None else dmaps[j])
    finally:
        video.close()
    events = acc.tracker.events
    attrs = {
        "tracking_events": events,
        "event_counts": ArmTracker.summarise(events),
        "camera_key": ep.camera_key or "",
        "width": int(w),
        "height": int(h),
    }
    return acc.arrays(), attrs


def run_landmarks(
    root: str | os.PathLike[str],
    cohort: str,
    out: str | os.PathLike[str],
    *,
    segmenter: str = "classical",
    depth: str = "gt",
    masks: str | os.PathLike[str] | None = None,
    shard: tuple[int, int] | None = None,
    force: bool = False,
    resume: bool = True,
    progress: bool = True,
    sides: Mapping[str, str] | None = None,
    sam3_weights: str | None = None,
    depth_weights: str | None = None,
    device: str = "cpu",
    tracker: TrackerConfig | None = None,
    segmenter_options: Mapping[str, Any] | None = None,
    depth_options: Mapping[str, Any] | None = None,
    check_sides: bool = False,
    keep_going: bool = False,
) -> Path:
    """Write the landmark store of one cohort (or one shard of it).

    Args:
        root: Open-H root (or a synthetic leaf set).
        cohort: Cohort name in the registry.
        out: Store path. With a shard, the shard writes :func:`shard_path` of it.
        segmenter: ``gt``, ``classical``, ``masks`` or ``sam3``.
        depth: ``gt``, ``depth-anything`` or ``none``.
        masks: Label maps for ``segmenter="masks"``.
        shard: ``(i, n)``: episodes ``i, i + n, ...`` of the key-sorted cohort; default: from
            ``torchrun``'s ``RANK``/``WORLD_SIZE`` when there are several ranks.
        force: Start the store over.
        resume: Continue an existing store (complete episodes are skipped); with neither this
            nor ``force`` an existing store is an error.
        progress: Show a progress bar (stderr).
        sides: Side convention (default :func:`~openh_kin.perception.tracking.entry_side`).
        sam3_weights: Weights of the ``sam3`` segmenter.
        depth_weights: Weights of the ``depth-anything`` source.
        device: Torch device of the model-based sources.
        tracker: Tracking parameters (``sides`` overrides its sides).
        segmenter_options: More keyword arguments of the segmenter.
        depth_options: More keyword arguments of the depth source.
        check_sides: Also check each episode's assignment against its recorded kinematics
            (:func:`~openh_kin.perception.tracking.side_check`); the verdict goes to the
            episode attribute ``side_check`` and disagreements to ``tracking_events``.
        keep_going: Skip an episode whose inputs cannot be read (a corrupt or missing video
            or mask file: ``FormatError``, ``DatasetNotFoundError``, ``VideoError``; bad
            arguments still stop the run) and go on with the next;
            each skipped episode is written to stderr as one line and recorded in the store's
            root attribute ``failures`` (``LandmarkStore.failures``: ``[{"key", "error",
            "kind"}]``), which a later run replaces. Without it the first such error stops
            the run (the episodes finished before stay in the store).

    Returns:
        The path written.

    Raises:
        ArgumentError: bad names or shard; a store written with other settings.
        OutputExistsError: the store exists and neither ``force`` nor ``resume``.
        DatasetNotFoundError, FormatError, VideoError: unreadable inputs (the message names
            the file and the episode; episodes finished before stay in the store).
    """
    from tqdm import tqdm

    if shard is None:
        shard = shard_from_env()
    if shard is not None:
        shard = _check_shard(shard)
    seg = make_segmenter(
        segmenter, masks=masks, weights=sam3_weights, device=device, **dict(segmenter_options or {})
    )
    dep = make_depth_source(
        depth, weights=depth_weights, device=device, **dict(depth_options or {})
    )
    cfg = tracker or TrackerConfig(sides=entry_side(cohort))
    if sides is not None:
        cfg = TrackerConfig(**{**cfg.to_dict(), "sides": dict(sides)})
    episodes, leaf_hashes = cohort_episodes(root, cohort)
    all_keys = [e.key for e in episodes]
    if shard is not None:
        episodes = episodes[shard[0] :: shard[1]]
    target = shard_path(out, *shard) if shard is not None else Path(out)
    parameters: dict[str, Any] = {
        "cohort": cohort,
        "segmenter": segmenter,
        "segmenter_parameters": seg.parameters(),
        "depth": depth,
        "depth_parameters": dep.parameters(),
        "tracker": cfg.to_dict(),
        "depth_radius_frac": DEPTH_RADIUS_FRAC,
        "shard": list(shard) if shard is not None else None,
        "check_sides": bool(check_sides),
    }
    inputs: dict[str, Any] = {
        "leaves": leaf_hashes,
        "episodes": {"n": len(all_keys), "sha256": _keys_hash(all_keys)},
        "shard_episodes": {
            "n": len(episodes),
            "sha256": _keys_hash([e.key for e in episodes]),
        },
    }
    if segmenter == "masks":
        inputs["masks"] = seg.input_hash()  # type: ignore[attr-defined]
    if target.exists() and not (force or resume):
        raise OutputExistsError(f"{target} already exists; pass --force to overwrite it")
    writer = LandmarkStoreWriter(
        target,
        parameters=parameters,
        inputs=inputs,
        segmenter=segmenter,
        force=force,
        resume=resume and not force,
    )
    failures: list[dict[str, str]] = []
    try:
        todo = [e for e in episodes if e.key not in writer.done]
        bar = tqdm(
            todo,
            desc=f"landmarks {cohort}",
            unit="ep",
            disable=None if progress else True,
            leave=False,
        )
        readers: dict[Path, Any] = {}
        for ep in bar:
            if ep.leaf_dir not in readers:
                from openh_kin.io.lerobot import LeafReader

                readers.clear()  # leaves come in key order: one reader open at a time
                readers[ep.leaf_dir] = LeafReader(ep.leaf_dir)
            try:
                arrays, attrs = process_episode(ep, seg, dep, cfg, reader=readers[ep.leaf_dir])
                if check_sides:
                    attrs["side_check"] = _side_check(readers[ep.leaf_dir], ep, arrays)
            except _INPUT_ERRORS as exc:
                if not keep_going:
                    raise
                failures.append({"key": ep.key, "error": str(exc), "kind": type(exc).__name__})
                writer.set_failures(failures)
                tqdm.write(f"skipped {ep.key}: {exc}", file=sys.stderr)
                continue
            if check_sides and attrs["side_check"]["agree"] is False:
                attrs["tracking_events"].append({"frame": -1, "event": "side_disagreement"})
            writer.add_episode(ep.key, arrays, attrs)
        writer.set_failures(failures)
    finally:
        writer.close()
        for src in (seg, dep):
            close = getattr(src, "close", None)
            if callable(close):
                close()
    return target


def _side_check(reader: Any, ep: CohortEpisode, arrays: Mapping[str, np.ndarray]) -> Any:
    """:func:`side_check` of one episode against its recorded positions."""
    from openh_kin.io.landmark_layout import ARMS
    from openh_kin.perception.tracking import side_check

    episode = reader.read_episode(ep.episode_index)
    pos = [episode.arms[a].position_m for a in ARMS]
    valid = [episode.arms[a].valid for a in ARMS]
    return side_check(arrays["landmarks"], arrays["available"], pos, valid)


def merge_stores(
    shards: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    root: str | os.PathLike[str] | None = None,
    cohort: str | None = None,
    force: bool = False,
    progress: bool = True,
) -> Path:
    """Join shard stores into one, checking that they cover the cohort exactly once.

    Checks: every shard has the same parameters apart from ``shard`` and the same cohort
    episode list (its hash); the shards are ``0..n-1`` of one ``n``, each exactly once; each
    shard holds exactly the episodes assigned to it (no missing, no extra); no episode is in
    two shards; with ``root`` and ``cohort`` the union also equals the cohort's episodes on
    disk now.

    Raises:
        FormatError: the shards do not cover the cohort exactly once (the message says which
            shard or episodes).
        OutputExistsError: ``out`` exists and ``force`` is false.
    """
    from tqdm import tqdm

    if not shards:
        raise ArgumentError("merge needs at least one shard store")
    stores = [LandmarkStore(p) for p in shards]
    ref = stores[0]
    ref_params = {k: v for k, v in ref.attrs["parameters"].items() if k != "shard"}
    ref_eps = ref.attrs["inputs"].get("episodes")
    seen: dict[int, str] = {}
    count = None
    owner: dict[str, str] = {}
    for s in stores:
        params = s.attrs["parameters"]
        sh = params.get("shard")
        if not (isinstance(sh, list) and len(sh) == 2):
            raise FormatError(f"{s.path}: not a shard store (parameters.shard is {sh!r})")
        i, n = int(sh[0]), int(sh[1])
        if count is None:
            count = n
        if n != count:
            raise FormatError(f"{s.path}: shard {i}/{n} but {ref.path} is of {count} shards")
        if i in seen:
            raise FormatError(f"{s.path} and {seen[i]} are both shard {i}/{n}")
        seen[i] = str(s.path)
        if {k: v for k, v in params.items() if k != "shard"} != ref_params:
            raise FormatError(f"{s.path}: parameters differ from {ref.path}'s; shards must match")
        if s.attrs["inputs"].get("episodes") != ref_eps:
            raise FormatError(f"{s.path}: its cohort episode list differs from {ref.path}'s")
        want = s.attrs["inputs"].get("shard_episodes", {})
        keys = s.keys()
        if len(keys) != want.get("n") or _keys_hash(keys) != want.get("sha256"):
            raise FormatError(
                f"{s.path}: shard {i}/{n} holds {len(keys)} complete episodes, expected "
                f"{want.get('n')} (incomplete: {len(s.incomplete)}); finish it by re-running "
                f"`openh-kin landmarks --shard {i}/{n}`"
            )
        for k in keys:
            if k in owner:
                raise FormatError(f"episode {k} is in both {owner[k]} and {s.path}")
            owner[k] = str(s.path)
    assert count is not None
    absent = sorted(set(range(count)) - set(seen))
    if absent:
        raise FormatError(f"shards {absent} of {count} are missing (have {sorted(seen)})")
    all_keys = sorted(owner)
    if (
        ref_eps is None
        or len(all_keys) != ref_eps.get("n")
        or _keys_hash(all_keys) != ref_eps.get("sha256")
    ):
        raise FormatError(
            f"the shards hold {len(all_keys)} episodes but the cohort has "
            f"{None if ref_eps is None else ref_eps.get('n')}"
        )
    if root is not None and cohort is not None:
        now = [e.key for e in cohort_episodes(root, cohort)[0]]
        if sorted(now) != all_keys:
            extra = sorted(set(all_keys) - set(now))[:3]
            miss = sorted(set(now) - set(all_keys))[:3]
            raise FormatError(
                f"the shards do not match cohort {cohort!r} under {root}: missing {miss}, "
                f"extra {extra}"
            )
    target = Path(out)
    if target.exists() and not force:
        raise OutputExistsError(f"{target} already exists; pass --force to overwrite it")
    inputs = {k: v for k, v in ref.attrs["inputs"].items() if k != "shard_episodes"}
    inputs["shards"] = [{"path": Path(seen[i]).name, "index": i} for i in range(count)]
    params = {**ref_params, "shard": None}
    with LandmarkStoreWriter(
        target, parameters=params, inputs=inputs, segmenter=ref.segmenter, force=force
    ) as w:
        for k in tqdm(
            all_keys, desc="merge", unit="ep", disable=None if progress else True, leave=False
        ):
            s = next(x for x in stores if str(x.path) == owner[k])
            attrs = s.episode_attrs(k)
            kept = {a: v for a, v in attrs.items() if a not in ("frames", "complete")}
            w.add_episode(k, s.episode(k), kept)
    for s in stores:
        s.close()
    return target
