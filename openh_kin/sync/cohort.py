"""Whole cohorts: the offsets file and the retained-interval manifest of a cohort.

:func:`estimate_cohort` writes the offsets file, :func:`review_cohort` the retained-interval
manifest, both with a process pool and a progress bar. ``estimate_cohort`` runs two passes: every
clip on its own (:func:`~openh_kin.sync.estimate.estimate_offset`), then every clip again with the
state-to-image map learned from the other clips of its group (:mod:`openh_kin.sync.pooled`),
which replaces the first estimate where the map holds for the group and fits the clip.

One bad episode never stops a run: an episode the reader rejects, or whose estimation raises,
gets status ``rejected`` with the error as its reason; the summary counts every status and
reason. Cohorts whose registry entry keeps the released pairing (``pairing: "released"``: CAO,
Hamlyn) get ``released`` with reason ``released_pairing_cohort`` unless ``all_cohorts``.
"""

from __future__ import annotations

import atexit
import os
from collections import Counter
from collections.abc import Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from openh_kin.errors import ArgumentError
from openh_kin.files import dumps_json, hash_bytes, hash_file
from openh_kin.sync.estimate import ClipEstimate, SyncParams, estimate_offset
from openh_kin.sync.pooled import (
    PooledEstimate,
    PoolStats,
    combine_pooled,
    group_test,
    pool_groups,
    pool_stats,
    pooled_estimate,
)
from openh_kin.sync.records import (
    DroppedRange,
    OffsetRecord,
    load_offsets,
    write_retained,
)
from openh_kin.sync.review import ReviewParams, review_episode

__all__ = ["cohort_episodes", "estimate_cohort", "review_cohort", "store_digest"]

_HASH_LIMIT = 1 << 29
"""Stores larger than this (512 MiB) are identified by their header and keys, not their bytes."""


@dataclass(frozen=True)
class _Leaf:
    path: str
    root: str
    cohort: str
    indices: tuple[int, ...]


def cohort_episodes(root: str | os.PathLike[str], cohort: str) -> tuple[Any, list[_Leaf], int]:
    """The cohort, its leaves with the episodes to process, and the episode count.

    A cohort ``episode_manifest`` narrows the episodes to its keys.
    """
    from openh_kin.cohorts import resolve_cohort
    from openh_kin.inventory import resolve_leaves
    from openh_kin.io.lerobot import LeafReader
    from openh_kin.manifests import load_manifest

    c = resolve_cohort(cohort)
    man = load_manifest(c.episode_manifest) if c.episode_manifest else None
    base = Path(root).expanduser()
    wanted = set(man.keys) if man is not None else None
    leaves, total = [], 0
    for _, path in resolve_leaves(base, c, man):
        reader = LeafReader(path, root=base, cohort=c.name)
        idx = [
            m.episode_index
            for m in reader.episodes
            if wanted is None or reader.episode_key(m.episode_index) in wanted
        ]
        idx.extend(i for i in reader.rejected if i not in idx)
        leaves.append(_Leaf(str(path), str(base), c.name, tuple(sorted(idx))))
        total += len(idx)
    return c, leaves, total


def store_digest(path: str | os.PathLike[str]) -> str:
    """``sha256:`` of a landmark store (its bytes, or its header and keys when very large)."""
    p = Path(path)
    if p.stat().st_size <= _HASH_LIMIT:
        return hash_file(p)
    from openh_kin.io.stores import LandmarkStore

    with LandmarkStore(p) as st:
        return hash_bytes(dumps_json({"attrs": st.attrs, "keys": st.keys()}).encode("utf-8"))


_STORES: dict[tuple[str, int, int], Any] = {}
"""Landmark stores opened by this process (opening one reads every episode's flags), by path,
modification time and size, so a rewritten store is opened afresh."""


_SYNC_ARRAYS = ("landmarks", "available")
"""The landmark-store arrays the estimator and the review read."""

_READERS: dict[tuple[str, str, str], Any] = {}
"""Leaf readers of this process (opening one reads the leaf's whole episode table, while a chunk
of work holds a few of its episodes), for the length of one run: cleared with the stores."""


def _close_stores() -> None:
    while _STORES:
        _STORES.popitem()[1].close()
    _READERS.clear()


def _reader(job: _Leaf) -> Any:
    """The process's :class:`~openh_kin.io.lerobot.LeafReader` of ``job``'s leaf."""
    from openh_kin.io.lerobot import LeafReader

    key = (job.path, job.root, job.cohort)
    if key not in _READERS:
        _READERS[key] = LeafReader(job.path, root=job.root, cohort=job.cohort)
    return _READERS[key]


atexit.register(_close_stores)


def _store(path: str) -> Any:
    from openh_kin.io.stores import LandmarkStore

    st = os.stat(path)
    key = (path, st.st_mtime_ns, st.st_size)
    if key not in _STORES:
        for old in [k for k in _STORES if k[0] == path]:
            _STORES.pop(old).close()
        _STORES[key] = LandmarkStore(path)
    return _STORES[key]


def _limit_threads() -> None:
    """One BLAS thread per process: the solves are small, and threads only contend."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


def _chunks(leaves: list[_Leaf], size: int) -> Iterator[_Leaf]:
    for lf in leaves:
        for i in range(0, len(lf.indices), size):
            yield _Leaf(lf.path, lf.root, lf.cohort, lf.indices[i : i + size])


def _rejected(reason: str) -> OffsetRecord:
    return OffsetRecord(0, 0.0, 0.0, "rejected", reason, None, None, 0)


def _estimate_chunk(
    job: _Leaf, store_path: str, params: SyncParams
) -> tuple[list[tuple[str, dict[str, Any]]], dict[str, PoolStats]]:
    """First pass over one chunk: the records and the chunk's pooled statistics per group.

    Every estimated clip adds its :class:`~openh_kin.sync.pooled.PoolStats` at its offset
    (unless ``params.pool`` is ``"none"``).
    """
    out: list[tuple[str, dict[str, Any]]] = []
    totals: dict[str, PoolStats] = {}
    reader = _reader(job)
    store = _store(store_path)
    for i in job.indices:
        key = reader.episode_key(i)
        if i in reader.rejected:
            out.append(
                (key, _rejected(f"reader rejected the episode: {reader.rejected[i]}").to_dict())
            )
            continue
        try:
            ep = reader.read_episode(i)
            lm = store.episode(key, _SYNC_ARRAYS) if key in store else None
            ce: ClipEstimate = estimate_offset(ep, lm, params)
            out.append((key, {**ce.record.to_dict(), **ce.extra(), "fps": ep.fps}))
        except Exception as exc:  # one bad episode never stops the run
            msg = str(exc).splitlines()[0] if str(exc) else ""
            out.append((key, _rejected(f"{type(exc).__name__}: {msg}").to_dict()))
            continue
        if params.pool != "none" and lm is not None and ce.record.status == "estimated":
            try:
                st = pool_stats(ep, lm, ce.record.offset_frames, params)
            except Exception:  # the clip keeps its record and stays out of the pooled map
                continue
            for g in pool_groups(key, params.pool):
                totals[g] = totals[g] + st if g in totals else st
            out[-1][1]["pooled_contributed"] = True
    return out, totals


def _pooled_chunk(
    job: _Leaf,
    store_path: str,
    params: SyncParams,
    totals: Mapping[str, PoolStats],
    entries: Mapping[str, Mapping[str, Any]],
    level: int,
) -> list[tuple[str, tuple[str, PooledEstimate] | str]]:
    """Second pass over one chunk: each clip with the map of the other clips of a group.

    The group is the clip's ``level``-th of :func:`~openh_kin.sync.pooled.pool_groups` (clips
    whose group is not in ``totals`` are skipped); :func:`~openh_kin.sync.pooled.pooled_estimate`.

    Returns ``(key, (group, estimate))``, or ``(key, error message)`` when it failed (the first
    pass's record then stands).
    """
    out: list[tuple[str, tuple[str, PooledEstimate] | str]] = []
    reader = _reader(job)
    store = _store(store_path)
    for i in job.indices:
        key = reader.episode_key(i)
        entry = entries.get(key)
        groups = pool_groups(key, params.pool)
        if entry is None or entry["status"] == "rejected" or key not in store:
            continue
        if level >= len(groups) or groups[level] not in totals:
            continue
        g = groups[level]
        try:
            ep = reader.read_episode(i)
            lm = store.episode(key, _SYNC_ARRAYS)
            own = int(entry["offset_frames"]) if entry.get("pooled_contributed") else None
            out.append((key, (g, pooled_estimate(ep, lm, totals[g], own, params))))
        except Exception as exc:  # the first pass's record stands
            msg = str(exc).splitlines()[0] if str(exc) else ""
            out.append((key, f"{type(exc).__name__}: {msg}"))
    return out


def _second_pass(
    results: dict[str, Any],
    chunks: list[_Leaf],
    keys_of_job: Mapping[int, list[str]],
    totals: Mapping[str, PoolStats],
    store_path: str,
    p: SyncParams,
    jobs: int,
    progress: bool,
    desc: str,
) -> None:
    """The pooled pass over the first pass's ``results`` (updated in place).

    Level by level (a clip's leaf, then the cohort under ``pool="auto"``): the clips not yet
    settled are estimated with their group of that level, the groups are tested
    (:func:`~openh_kin.sync.pooled.group_test`), and the clips of a passing group are settled.
    """
    groups = {g: st for g, st in totals.items() if st.clips >= p.pool_min_clips}
    if p.pool == "auto" and sum(g.startswith("leaf:") for g in totals) <= 1:
        groups.pop("cohort", None)  # one leaf: the cohort map is the leaf's
    pending = {k for k, e in results.items() if e["status"] != "rejected"}
    settled: dict[str, tuple[str, PooledEstimate]] = {}
    medians: dict[str, float] = {}
    failed: dict[str, str] = {}
    scored: set[str] = set()
    for level in range(2):
        todo = []
        for j, job in enumerate(chunks):
            ent = {
                k: results[k]
                for k in keys_of_job.get(j, ())
                if k in pending
                and level < len(pool_groups(k, p.pool))
                and pool_groups(k, p.pool)[level] in groups
            }
            if ent:
                todo.append((job, ent))
        if not todo:
            continue

        def args(j: int, job: _Leaf, todo: list[Any] = todo, level: int = level) -> tuple[Any, ...]:
            ent = todo[j][1]
            need = {pool_groups(k, p.pool)[level] for k in ent}
            return (store_path, p, {g: groups[g] for g in need}, ent, level)

        found = _run(
            _pooled_chunk,
            [job for job, _ in todo],
            args,
            jobs,
            sum(len(ent) for _, ent in todo),
            progress,
            f"{desc}, level {level + 1}",
        )
        ests = {k: v for k, v in found.items() if not isinstance(v, str)}
        failed.update({k: v for k, v in found.items() if isinstance(v, str)})
        passing, med = group_test(ests, p.pool_max_group_misfit)
        medians.update(med)
        scored |= set(ests)
        for k, (g, e) in ests.items():
            if g in passing:
                settled[k] = (g, e)
                pending.discard(k)
        pending -= set(failed)
    for key in scored | set(failed):
        entry = results[key]
        if key in failed and key not in settled:
            results[key] = {**entry, "pooled": {"accepted": False, "reason": failed[key]}}
            continue
        mine = {g: medians[g] for g in pool_groups(key, p.pool) if g in medians}
        pick = settled.get(key)
        results[key] = combine_pooled(
            entry,
            pick[1] if pick else None,
            float(entry["fps"]),
            pick[0] if pick else None,
            mine,
        )


def _summary(entries: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    status = Counter(e["status"] for e in entries.values())
    reason = Counter(f"{e['status']}:{e['reason']}" for e in entries.values())
    hist = Counter(int(e["offset_frames"]) for e in entries.values() if e["status"] == "estimated")
    return {
        "episodes": len(entries),
        "by_status": dict(sorted(status.items())),
        "by_reason": dict(sorted(reason.items())),
        "offset_histogram": {str(k): v for k, v in sorted(hist.items())},
    }


def _run(
    fn: Any,
    jobs_list: list[_Leaf],
    extra_args: tuple[Any, ...] | Any,
    jobs: int,
    total: int,
    progress: bool,
    desc: str,
    collect: Any = None,
    keys_of_job: dict[int, list[str]] | None = None,
) -> dict[str, Any]:
    """Run ``fn(job, *args)`` over the jobs and gather the ``(key, value)`` pairs it returns.

    ``extra_args`` is the tuple of further arguments, or a function of ``(job number, job)``
    giving them. With ``collect``, ``fn`` returns ``(pairs, extra)`` and ``collect(extra)`` is
    called per job; ``keys_of_job`` (when given) receives each job's keys.
    """
    from tqdm import tqdm

    results: dict[str, Any] = {}

    def args(j: int, job: _Leaf) -> tuple[Any, ...]:
        return tuple(extra_args(j, job)) if callable(extra_args) else tuple(extra_args)

    def take(j: int, res: Any) -> None:
        if collect is not None:
            res, extra = res
            collect(extra)
        for key, val in res:
            results[key] = val
        if keys_of_job is not None:
            keys_of_job[j] = [key for key, _ in res]

    with tqdm(total=total, disable=not progress, desc=desc, unit="episode") as bar:
        if jobs <= 1:
            _limit_threads()
            try:
                for j, job in enumerate(jobs_list):
                    take(j, fn(job, *args(j, job)))
                    bar.update(len(job.indices))
            finally:  # leave no store open in the caller's process
                _close_stores()
        else:
            with ProcessPoolExecutor(max_workers=jobs, initializer=_limit_threads) as pool:
                futures = [
                    (pool.submit(fn, job, *args(j, job)), j, job) for j, job in enumerate(jobs_list)
                ]
                for fut, j, job in futures:
                    take(j, fut.result())
                    bar.update(len(job.indices))
    return results


def estimate_cohort(
    root: str | os.PathLike[str],
    cohort: str,
    landmarks: str | os.PathLike[str] | Any,
    out: str | os.PathLike[str],
    *,
    jobs: int = 1,
    all_cohorts: bool = False,
    force: bool = False,
    progress: bool = True,
    **params: Any,
) -> Path:
    """Estimate the offset of every episode of a cohort and write the offsets file.

    Args:
        root: The Open-H root.
        cohort: Cohort name or cohort JSON file (:func:`openh_kin.cohorts.resolve_cohort`).
        landmarks: The landmark store (path or :class:`~openh_kin.io.stores.LandmarkStore`).
        out: The offsets file to write (schema ``openh_kin.sync.offsets``).
        jobs: Worker processes (1: this process).
        all_cohorts: Estimate also for cohorts that keep the released pairing.
        force: Replace an existing ``out``.
        progress: Show a progress bar.
        **params: :class:`~openh_kin.sync.estimate.SyncParams` fields (``pool="none"``: the
            first pass alone). Without ``grippers``, the store's segmenter picks it
            (:func:`~openh_kin.sync.estimate.grippers_for`); the file records the value used.

    Returns:
        ``out``.

    Raises:
        OutputExistsError: ``out`` exists and ``force`` is false (checked before any work).
        ArgumentError: ``jobs < 1`` or an unknown parameter.
    """
    from openh_kin.files import check_output

    if jobs < 1:
        raise ArgumentError(f"jobs={jobs} must be >= 1")
    check_output(out, force)
    store_path = str(getattr(landmarks, "path", landmarks))
    if "grippers" not in params:  # by what made the landmarks (ground truth knows each jaw)
        from openh_kin.io.stores import LandmarkStore
        from openh_kin.sync.estimate import grippers_for

        if hasattr(landmarks, "segmenter"):
            segmenter = str(landmarks.segmenter)
        else:
            with LandmarkStore(store_path) as st:
                segmenter = st.segmenter
        params = {**params, "grippers": grippers_for(segmenter)}
    p = SyncParams.from_kwargs(**params)
    c, leaves, total = cohort_episodes(root, cohort)
    if c.pairing == "released" and not all_cohorts:
        results: dict[str, Any] = {}
        from openh_kin.io.lerobot import LeafReader

        for lf in leaves:
            reader = LeafReader(lf.path, root=lf.root, cohort=lf.cohort)
            for i in lf.indices:
                rec = OffsetRecord(
                    0, 0.0, 0.0, "released", "released_pairing_cohort", None, None, 0
                )
                results[reader.episode_key(i)] = rec.to_dict()
    else:
        size = max(1, min(16, total // max(4 * jobs, 1) or 1))
        chunks = list(_chunks(leaves, size))
        totals: dict[str, PoolStats] = {}
        keys_of_job: dict[int, list[str]] = {}

        def add(part: Mapping[str, PoolStats]) -> None:
            for g, st in part.items():
                totals[g] = totals[g] + st if g in totals else st

        results = _run(
            _estimate_chunk,
            chunks,
            (store_path, p),
            jobs,
            total,
            progress,
            f"openh-sync estimate {c.name}",
            collect=add,
            keys_of_job=keys_of_job,
        )
        _second_pass(
            results,
            chunks,
            keys_of_job,
            totals,
            store_path,
            p,
            jobs,
            progress,
            f"openh-sync estimate {c.name} (pooled)",
        )
    summary = _summary(results)
    parameters = {"cohort": c.name, "all_cohorts": all_cohorts, "pairing": c.pairing, **p.to_dict()}
    inputs = {"landmarks": store_digest(store_path), "cohort_definition": c.definition_hash()}
    return _write_entries(out, results, parameters, inputs, summary, force)


def _write_entries(
    out: str | os.PathLike[str],
    entries: Mapping[str, Mapping[str, Any]],
    parameters: Mapping[str, Any],
    inputs: Mapping[str, Any],
    summary: Mapping[str, Any],
    force: bool,
) -> Path:
    from openh_kin.sync.records import OFFSETS_SCHEMA

    payload = {"summary": dict(summary), "episodes": {k: dict(entries[k]) for k in sorted(entries)}}
    return OFFSETS_SCHEMA.write_json(
        out, payload, parameters=parameters, inputs=inputs, force=force
    )


def _review_chunk(
    job: _Leaf,
    store_path: str,
    offsets: Mapping[str, tuple[str, float]],
    params: ReviewParams,
    sync_params: SyncParams,
) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    reader = _reader(job)
    store = _store(store_path)
    for i in job.indices:
        key = reader.episode_key(i)
        status, offset = offsets.get(key, ("missing", 0.0))
        try:
            ep = reader.read_episode(i)
        except Exception as exc:
            out.append((key, ((), (DroppedRange(0, 0, f"unreadable: {exc}"),), 0, offset)))
            continue
        if status in ("rejected", "missing"):
            reason = "offset_rejected" if status == "rejected" else "no_offset"
            out.append((key, ((), (DroppedRange(0, ep.n_frames, reason),), ep.n_frames, offset)))
            continue
        try:
            lm = store.episode(key, _SYNC_ARRAYS) if key in store else None
            res = review_episode(ep, lm, offset, params, sync_params)
            out.append((key, (res.retained, res.dropped, ep.n_frames, offset)))
        except Exception as exc:  # one bad episode never stops the run
            msg = str(exc).splitlines()[0] if str(exc) else ""
            drop = DroppedRange(0, ep.n_frames, f"review_failed: {type(exc).__name__}: {msg}")
            out.append((key, ((), (drop,), ep.n_frames, offset)))
    return out


def review_cohort(
    root: str | os.PathLike[str],
    cohort: str,
    landmarks: str | os.PathLike[str] | Any,
    offsets: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    force: bool = False,
    progress: bool = True,
    jobs: int = 1,
    **thresholds: Any,
) -> Path:
    """Review every episode of a cohort at its offset and write the retained-interval manifest.

    Args:
        root: The Open-H root.
        cohort: Cohort name or file.
        landmarks: The landmark store (path or store).
        offsets: The offsets file (``openh-sync estimate``); episodes missing from it are
            dropped with reason ``no_offset``, rejected ones with ``offset_rejected``.
        out: The manifest to write (schema ``openh_kin.sync.retained``).
        force: Replace an existing ``out``.
        progress: Show a progress bar.
        jobs: Worker processes.
        **thresholds: :class:`~openh_kin.sync.review.ReviewParams` fields.

    Returns:
        ``out``.
    """
    from openh_kin.files import check_output

    if jobs < 1:
        raise ArgumentError(f"jobs={jobs} must be >= 1")
    check_output(out, force)
    known = set(ReviewParams.__dataclass_fields__)
    bad = sorted(set(thresholds) - known)
    if bad:
        raise ArgumentError(f"unknown review thresholds {bad}; known: {sorted(known)}")
    rp = ReviewParams(**thresholds)
    recs = load_offsets(offsets)
    from openh_kin.files import read_json

    header = read_json(offsets)
    sp_fields = set(SyncParams.__dataclass_fields__)
    sp = SyncParams.from_kwargs(
        **{k: v for k, v in header.get("parameters", {}).items() if k in sp_fields}
    )
    offs = {k: (r.status, r.applied_offset) for k, r in recs.items()}
    store_path = str(getattr(landmarks, "path", landmarks))
    c, leaves, total = cohort_episodes(root, cohort)
    results = _run(
        _review_chunk,
        list(_chunks(leaves, 8)),
        (store_path, offs, rp, sp),
        jobs,
        total,
        progress,
        f"openh-sync review {c.name}",
    )
    retained = {k: v[0] for k, v in results.items()}
    dropped = {k: v[1] for k, v in results.items()}
    offsets_used = {k: float(v[3]) for k, v in results.items()}
    frames = sum(int(v[2]) for v in results.values())
    kept = sum(b - a for v in retained.values() for a, b in v)
    by_reason: Counter[str] = Counter()
    for v in dropped.values():
        for d in v:
            by_reason[d.reason.split(":")[0]] += d.stop - d.start
    summary = {
        "episodes": len(results),
        "episodes_retained": sum(1 for v in retained.values() if v),
        "frames": frames,
        "frames_retained": kept,
        "frames_dropped_by_reason": dict(sorted(by_reason.items())),
    }
    return write_retained(
        out,
        retained,
        dropped=dropped,
        offsets=offsets_used,
        parameters={"cohort": c.name, **rp.to_dict()},
        inputs={"offsets": hash_file(offsets), "landmarks": store_digest(store_path)},
        summary=summary,
        force=force,
    )
