"""``download``: fetch a plan's files in parallel, resumably, recording them in the manifest.

Part of :mod:`openh_kin.hub` (the conventions are stated there).
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import os
import shutil
import threading
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from openh_kin.errors import (
    ArgumentError,
    DatasetNotFoundError,
    FormatError,
    OpenHError,
    OutputError,
)
from openh_kin.hub.client import _endpoint, _fetch, _offline, list_remote_files, resolve_commit
from openh_kin.hub.integrity import (
    _write_manifest,
    file_complete,
    local_hash,
    manifest_path,
    read_manifest,
)
from openh_kin.hub.plan import (
    _COMMIT_RE,
    DEFAULT_JOBS,
    REPO_ID,
    DownloadPlan,
    RemoteFile,
    _is_pattern,
    _leaf_of,
    _pattern_prefix,
    expand_leaves,
    parse_episodes,
    plan_download,
)

if TYPE_CHECKING:
    from openh_kin.cohorts import Cohort


# --------------------------------------------------------------------------------- download


@dataclass(frozen=True)
class DownloadResult:
    """What :func:`download` did.

    Attributes:
        plan: The plan it followed.
        root: The Open-H root.
        manifest: The manifest written (``None`` for a dry run).
        fetched: Paths fetched in this run.
        skipped: Paths already complete.
        bytes_fetched: Bytes of ``fetched``.
        bytes_to_fetch: For a dry run, bytes still to fetch (sizes checked, not hashes).
        free_bytes: Free space on the root's file system.
        dry_run: Nothing was fetched.
        leaf_paths: The planned leaves' folders under ``root``.
    """

    plan: DownloadPlan
    root: Path
    manifest: Path | None
    fetched: tuple[str, ...] = ()
    skipped: tuple[str, ...] = ()
    bytes_fetched: int = 0
    bytes_to_fetch: int = 0
    free_bytes: int = 0
    dry_run: bool = False
    leaf_paths: tuple[Path, ...] = field(default=())


def _free_bytes(root: Path) -> int:
    p = root
    while not p.exists() and p != p.parent:
        p = p.parent
    return int(shutil.disk_usage(p).free)


def _cohort_leaves(
    cohort: str | Cohort | None, leaves: Sequence[str] | None
) -> tuple[str, list[str]]:
    """``(manifest name, leaf specs)`` from a cohort and an optional narrowing."""
    if cohort is None:
        if not leaves:
            raise ArgumentError("give a cohort (--cohort) or leaf paths (--leaves)")
        return "leaves", [str(x).strip("/") for x in leaves]
    from openh_kin.cohorts import get_cohort

    c = get_cohort(cohort) if isinstance(cohort, str) else cohort
    specs = [str(getattr(s, "path", s)) for s in c.leaves]
    if not specs:
        if not leaves:
            raise ArgumentError(
                f"cohort {c.name!r} lists no leaves (its episodes are not identified in the "
                "release); give the leaves to fetch with --leaves"
            )
        return c.name, [str(x).strip("/") for x in leaves]
    if leaves:
        wanted = [str(x).strip("/") for x in leaves]
        bad = [
            w
            for w in wanted
            if not any(w == s or fnmatch.fnmatchcase(w, s) or w.startswith(s + "/") for s in specs)
        ]
        if bad:
            raise ArgumentError(
                f"--leaves {', '.join(bad)} not in cohort {c.name!r}; its leaves are "
                f"{', '.join(specs)}"
            )
        return c.name, wanted
    return c.name, specs


def _read_infos(root: Path, leaves: Sequence[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for leaf in leaves:
        p = root / leaf / "meta" / "info.json"
        try:
            obj = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise FormatError(f"{p} cannot be read: {exc}") from exc
        if not isinstance(obj, dict):
            raise FormatError(f"{p}: expected a JSON object")
        out[leaf] = obj
    return out


def download(
    root: str | os.PathLike[str],
    cohort: str | Cohort | None = None,
    *,
    leaves: Sequence[str] | None = None,
    meta_only: bool = False,
    episodes: Sequence[int] | str | None = None,
    revision: str | None = None,
    jobs: int = DEFAULT_JOBS,
    dry_run: bool = False,
    force: bool = False,
    repo_id: str = REPO_ID,
    endpoint: str | None = None,
    token: str | bool | None = None,
    progress: bool = True,
    on_file: Callable[[str, int], None] | None = None,
) -> DownloadResult:
    """Fetch a cohort's leaves (or some of them, their ``meta/``, or a few episodes) into ``root``.

    Files land at ``root/<repo path>`` (``root/Surgical/jhu/...``): ``root`` is the Open-H root
    the reader, ``openh-split`` and ``OpenHKinematics`` take. See the module docstring for
    commits, completeness and resuming.

    Args:
        root: The Open-H root (created if needed).
        cohort: Cohort name or :class:`~openh_kin.cohorts.Cohort`; ``None`` with ``leaves``.
        leaves: Narrow to these leaf paths (of the cohort, when one is given).
        meta_only: Fetch only ``meta/`` of each leaf.
        episodes: Fetch only these episodes (``"0-9,15"`` or indices) plus ``meta/``.
        revision: Branch, tag or commit; default: the manifest's commit, else ``"main"``.
        jobs: Files fetched at once (threads).
        dry_run: Plan only: nothing is fetched or written.
        force: Allow a commit other than the manifest's (changed files are fetched again).
        repo_id: The dataset repository.
        endpoint: Hub endpoint; default ``HF_ENDPOINT``, else huggingface_hub's.
        token: Hub token; default huggingface_hub's (``HF_TOKEN``, then the saved login).
        progress: Show a byte progress bar (on a terminal).
        on_file: Called with ``(path, size)`` after each file is fetched.

    Returns:
        A :class:`DownloadResult`.

    Raises:
        ArgumentError: bad ``jobs``, ``episodes`` or ``leaves``; another commit than the
            manifest's without ``force``.
        MissingDependencyError: huggingface_hub is not installed (``pip install
            'openh-kin[hub]'``).
        DatasetNotFoundError: offline (``HF_HUB_OFFLINE``) with files missing; a leaf,
            repository or revision not found.
        OutputError: the disk lacks space, or files failed (the message lists them; run the
            same command again to resume).
    """
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ArgumentError(f"jobs={jobs!r} must be a positive integer")
    base = Path(root).expanduser()
    name, specs = _cohort_leaves(cohort, leaves)
    cohort_name = None if cohort is None else name
    mpath = manifest_path(base, name)
    old = read_manifest(mpath)
    records: dict[str, dict[str, Any]] = dict(old["files"]) if old else {}
    if old is not None and old.get("repo_id") != repo_id:
        raise ArgumentError(
            f"{mpath} records repository {old.get('repo_id')!r}, not {repo_id!r}; use another "
            "root or remove the manifest"
        )
    if _offline():
        return _offline_check(base, name, specs, old, mpath, meta_only, episodes)
    ep_list = parse_episodes(episodes) if episodes is not None else None
    asked = revision or (old["commit"] if old else "main")
    commit = (
        asked
        if _COMMIT_RE.match(asked)
        else resolve_commit(asked, repo_id=repo_id, endpoint=endpoint, token=token)
    )
    if old is not None and old["commit"] != commit and not force:
        raise ArgumentError(
            f"{mpath} pins commit {old['commit'][:12]} (revision {old.get('revision')!r}); "
            f"revision {asked!r} is commit {commit[:12]}. Pass --force to move the cohort on disk "
            "to it (changed files are fetched again), or use another root"
        )
    prefixes = []
    for spec in specs:
        pre = _pattern_prefix(spec) if _is_pattern(spec) else spec
        prefixes.append(f"{pre}/meta" if (meta_only and not _is_pattern(spec)) else pre)
    tree = list_remote_files(
        prefixes, commit=commit, repo_id=repo_id, endpoint=endpoint, token=token
    )
    infos: dict[str, dict[str, Any]] | None = None
    if ep_list is not None:
        meta_plan = plan_download(
            tree, specs, commit=commit, revision=asked, repo_id=repo_id, meta_only=True
        )
        if not dry_run:
            try:
                *_, meta_failures = _run_fetch(
                    base, meta_plan, records, jobs, endpoint, token, progress=False, on_file=on_file
                )
            finally:
                _write_manifest(mpath, meta_plan, records, old)
            if meta_failures:
                raise _failed(meta_failures, len(meta_plan.files), mpath)
        infos = _remote_infos(base, meta_plan, records, endpoint, token, dry_run)
    plan = plan_download(
        tree,
        specs,
        commit=commit,
        revision=asked,
        repo_id=repo_id,
        cohort=cohort_name,
        meta_only=meta_only,
        episodes=ep_list,
        infos=infos,
    )
    free = _free_bytes(base)
    leaf_paths = tuple(base / leaf for leaf in plan.leaves)
    if dry_run:
        todo = [
            f
            for f in plan.files
            if not file_complete(base / f.path, f, records.get(f.path), hash_check=False)
        ]
        return DownloadResult(
            plan=plan,
            root=base,
            manifest=None,
            skipped=tuple(f.path for f in plan.files if f not in todo),
            bytes_to_fetch=sum(f.size for f in todo),
            free_bytes=free,
            dry_run=True,
            leaf_paths=leaf_paths,
        )
    try:
        fetched, skipped, nbytes, failures = _run_fetch(
            base,
            plan,
            records,
            jobs,
            endpoint,
            token,
            progress=progress,
            on_file=on_file,
            free=free,
        )
    finally:  # also after a failure or Ctrl-C: the files completed so far are recorded
        mp = _write_manifest(mpath, replace(plan, revision=asked), records, old)
    if failures:
        raise _failed(failures, len(plan.files), mp)
    return DownloadResult(
        plan=plan,
        root=base,
        manifest=mp,
        fetched=tuple(fetched),
        skipped=tuple(skipped),
        bytes_fetched=nbytes,
        free_bytes=free,
        leaf_paths=leaf_paths,
    )


def _failed(failures: Sequence[tuple[str, str]], n_files: int, manifest: Path) -> OutputError:
    shown = "; ".join(f"{p}: {m}" for p, m in failures[:3])
    more = f" (and {len(failures) - 3} more)" if len(failures) > 3 else ""
    return OutputError(
        f"{len(failures)} of {n_files} files failed: {shown}{more}. The complete ones are "
        f"recorded in {manifest}; run the same command again to resume"
    )


def _remote_infos(
    base: Path,
    meta_plan: DownloadPlan,
    records: Mapping[str, Any],
    endpoint: str | None,
    token: str | bool | None,
    dry_run: bool,
) -> dict[str, dict[str, Any]]:
    """Each leaf's ``info.json``: from disk when complete, else (dry run) fetched to a temp dir."""
    by_path = {f.path: f for f in meta_plan.files}
    out: dict[str, dict[str, Any]] = {}
    for leaf in meta_plan.leaves:
        rel = f"{leaf}/meta/info.json"
        remote = by_path[rel]
        if file_complete(base / rel, remote, records.get(rel), hash_check=not dry_run):
            out.update(_read_infos(base, [leaf]))
            continue
        import tempfile

        with tempfile.TemporaryDirectory(prefix="openh-kin-info-") as tmp:
            _fetch(
                remote,
                root=Path(tmp),
                commit=meta_plan.commit,
                repo_id=meta_plan.repo_id,
                endpoint=_endpoint(endpoint),
                token=token,
                force=False,
            )
            out.update(_read_infos(Path(tmp), [leaf]))
    return out


def _run_fetch(
    base: Path,
    plan: DownloadPlan,
    records: dict[str, dict[str, Any]],
    jobs: int,
    endpoint: str | None,
    token: str | bool | None,
    *,
    progress: bool,
    on_file: Callable[[str, int], None] | None,
    free: int | None = None,
) -> tuple[list[str], list[str], int, list[tuple[str, str]]]:
    """Fetch the plan's incomplete files; update ``records``; return what happened."""
    todo: list[RemoteFile] = []
    skipped: list[str] = []
    for f in plan.files:
        target = base / f.path
        if file_complete(target, f, records.get(f.path)):
            skipped.append(f.path)
            records[f.path] = _record(target, f)
        else:
            todo.append(f)
    need = sum(f.size for f in todo)
    if free is not None and need > free:
        raise OutputError(
            f"{base}: {need:,} bytes to fetch but {free:,} bytes free; free space or choose "
            "another root (--dry-run shows the plan)"
        )
    fetched: list[str] = []
    failures: list[tuple[str, str]] = []
    nbytes = 0
    if not todo:
        return fetched, skipped, nbytes, failures
    lock = threading.Lock()
    ep = _endpoint(endpoint)
    bar = _bar(need, progress)

    def one(f: RemoteFile) -> None:
        target = base / f.path
        _fetch(
            f,
            root=base,
            commit=plan.commit,
            repo_id=plan.repo_id,
            endpoint=ep,
            token=token,
            force=target.exists(),
        )
        got = local_hash(target, f)
        size = target.stat().st_size
        if size != f.size or got != f.hash:
            with contextlib.suppress(OSError):
                target.unlink()
            raise FormatError(
                f"fetched {f.path} has size {size} and hash {got}, the tree says {f.size} and "
                f"{f.hash}; it was removed (run again; report it if it persists)"
            )

    try:
        with ThreadPoolExecutor(max_workers=min(jobs, len(todo))) as pool:
            futures = {pool.submit(one, f): f for f in todo}
            try:
                for fut in as_completed(futures):
                    f = futures[fut]
                    exc = fut.exception()
                    with lock:
                        if exc is None:
                            records[f.path] = _record(base / f.path, f)
                            fetched.append(f.path)
                            nbytes += f.size
                            if bar is not None:
                                bar.update(f.size)
                        else:
                            if not isinstance(exc, Exception):
                                raise exc
                            msg = str(exc) if isinstance(exc, OpenHError) else f"{exc}"
                            failures.append((f.path, msg.splitlines()[0] if msg else repr(exc)))
                    if exc is None and on_file is not None:
                        on_file(f.path, f.size)
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
    finally:
        if bar is not None:
            bar.close()
    failures.sort()
    return sorted(fetched), skipped, nbytes, failures


def _record(path: Path, f: RemoteFile) -> dict[str, Any]:
    st = path.stat()
    return {
        "size": f.size,
        "hash": f.hash,
        "oid": f.oid,
        "mtime_ns": st.st_mtime_ns,
    }


def _bar(total: int, enabled: bool) -> Any:
    import sys

    from tqdm import tqdm

    if not enabled or not sys.stderr.isatty():
        return None
    return tqdm(total=total, unit="B", unit_scale=True, desc="download", leave=False)


def _offline_check(
    base: Path,
    name: str,
    specs: Sequence[str],
    old: Mapping[str, Any] | None,
    mpath: Path,
    meta_only: bool,
    episodes: Sequence[int] | str | None,
) -> DownloadResult:
    """``HF_HUB_OFFLINE``: verify the files the manifest lists; fetch nothing."""
    if old is None:
        raise DatasetNotFoundError(
            f"HF_HUB_OFFLINE is set and {mpath} does not exist, so the files of {name} cannot "
            "be listed; unset HF_HUB_OFFLINE to download them"
        )
    files = [
        RemoteFile(path=p, size=int(r["size"]), oid=str(r.get("oid", "")),
                   sha256=str(r["hash"])[7:] if str(r["hash"]).startswith("sha256:") else None)
        for p, r in old["files"].items()
    ]  # fmt: skip
    leaves = expand_leaves(specs, [f.path for f in files])
    wanted = [f for f in files if _leaf_of(f.path, leaves)]
    if meta_only:
        wanted = [f for f in wanted if "/meta/" in f.path[len(_leaf_of(f.path, leaves)) :]]
    missing = [f.path for f in wanted if not file_complete(base / f.path, f, old["files"][f.path])]
    if missing:
        raise DatasetNotFoundError(
            f"HF_HUB_OFFLINE is set and {len(missing)} files recorded in {mpath} are missing or "
            f"incomplete (first: {missing[0]}); unset HF_HUB_OFFLINE and run the download again"
        )
    plan = DownloadPlan(
        repo_id=str(old["repo_id"]),
        revision=str(old.get("revision") or old["commit"]),
        commit=str(old["commit"]),
        cohort=old.get("cohort"),
        leaves=tuple(leaves),
        patterns=(),
        files=tuple(wanted),
        meta_only=meta_only,
        episodes=parse_episodes(episodes) if episodes is not None else None,
    )
    return DownloadResult(
        plan=plan,
        root=base,
        manifest=mpath,
        skipped=tuple(f.path for f in wanted),
        free_bytes=_free_bytes(base),
        leaf_paths=tuple(base / leaf for leaf in leaves),
    )
