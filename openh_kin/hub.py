"""Fetch a cohort's Open-H leaves from the Hugging Face Hub onto disk (``openh-kin download``).

Open-H is one Hugging Face dataset repository (:data:`REPO_ID`, leaves under ``Surgical/...``,
terabytes in all); a cohort needs only its leaves. :func:`plan_download` turns the repository
tree (listed with ``huggingface_hub.HfApi.list_repo_tree``) into the list of files a cohort, a
leaf, its ``meta/`` folder only (``meta_only``) or a few episodes (``episodes``, paths built from
the leaf's ``info.json`` templates) need; :func:`download` fetches them with
``huggingface_hub.hf_hub_download(local_dir=root)`` in parallel, so they land at the paths the
reader expects (``root/Surgical/...``) and every Hugging Face setting applies: ``HF_TOKEN``,
``HF_ENDPOINT``, ``HF_HUB_OFFLINE`` and the hub's local-folder metadata
(``root/.cache/huggingface/``). :func:`ensure_cohort` is what ``download=True`` calls.

Conventions (stated once here, tested in ``tests/test_hub.py``):

* Every run pins one commit: ``revision`` (a branch, tag or commit) is resolved to the commit
  hash first and every file is fetched at that commit. The download manifest
  (``root/downloads/<cohort>.download.json``, schema :data:`DOWNLOAD_MANIFEST`) records the
  repository, the revision asked for, the commit, and each file's size and hash; a later run
  without ``revision`` stays on the recorded commit, and a run asking for another commit
  needs ``force=True``.
* A file is *complete* when its size and hash equal the tree's: ``sha256:<hex>`` for LFS files
  (the tree's ``lfs.oid``), ``gitsha1:<hex>`` (the git blob id) for the others. Complete files
  are never fetched again; a file whose size and modification time equal its manifest record
  is trusted without hashing it again. Files of the wrong size or hash are fetched again.
* An interrupted run (failure, Ctrl-C, killed process) is resumed by running the same command:
  the manifest is written after every run, also a failed one, listing the files completed.
"""

from __future__ import annotations

import contextlib
import fnmatch
import hashlib
import json
import os
import re
import shutil
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any

from openh_kin.errors import (
    ArgumentError,
    DatasetNotFoundError,
    FormatError,
    MissingDependencyError,
    OpenHError,
    OutputError,
)
from openh_kin.files import Schema, dumps_json

if TYPE_CHECKING:
    from openh_kin.cohorts import Cohort

__all__ = [
    "DOWNLOAD_MANIFEST",
    "REPO_ID",
    "REPO_TYPE",
    "DownloadPlan",
    "DownloadResult",
    "RemoteFile",
    "download",
    "download_command",
    "ensure_cohort",
    "episode_files",
    "expand_leaves",
    "file_complete",
    "git_blob_sha1",
    "list_remote_files",
    "local_hash",
    "manifest_path",
    "parse_episodes",
    "plan_download",
    "plan_to_text",
    "read_manifest",
    "remote_files_from_tree",
    "resolve_commit",
]

REPO_ID = "nvidia/PhysicalAI-Robotics-Open-H-Embodiment"
"""The Hugging Face dataset repository of Open-H-Embodiment."""
REPO_TYPE = "dataset"
DOWNLOAD_MANIFEST = Schema("openh_kin.download_manifest", 1)
"""Schema of ``root/downloads/<cohort>.download.json``."""
DEFAULT_JOBS = 8
_COMMIT_RE = re.compile(r"^[0-9a-f]{40}$")
_HASH_CHUNK = 1 << 22


# --------------------------------------------------------------------------------- the tree


@dataclass(frozen=True)
class RemoteFile:
    """One file of the repository tree.

    Attributes:
        path: POSIX path in the repository (``Surgical/jhu/.../meta/info.json``), which is also
            its path under the Open-H root on disk.
        size: Size in bytes.
        oid: The git blob id (hex sha1 of ``"blob <size>"``, a NUL byte and the content for
            regular files; of the LFS pointer for LFS files).
        sha256: The content's sha256 (hex) for LFS files, else ``None``.
    """

    path: str
    size: int
    oid: str
    sha256: str | None = None

    @property
    def hash(self) -> str:
        """``"sha256:<hex>"`` (LFS) or ``"gitsha1:<hex>"``: what a complete local copy hashes to."""
        return f"sha256:{self.sha256}" if self.sha256 else f"gitsha1:{self.oid}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (the manifest's file record without local fields)."""
        return {"path": self.path, "size": self.size, "oid": self.oid, "sha256": self.sha256}


def remote_files_from_tree(entries: Iterable[Any]) -> list[RemoteFile]:
    """:class:`RemoteFile` objects from a tree listing, folders dropped, sorted by path.

    Accepts :class:`RemoteFile` objects, the Hub's JSON entries (``{"type": "file", "path",
    "size", "oid", "lfs": {"oid", "size"}}``, as ``GET /api/datasets/<repo>/tree/<rev>``
    returns them and as the test fixture stores them) or ``huggingface_hub``
    ``RepoFile``/``RepoFolder`` objects.

    Raises:
        FormatError: an entry lacks a path, size or oid.
    """
    out: dict[str, RemoteFile] = {}
    for e in entries:
        if isinstance(e, RemoteFile):
            out[e.path] = e
            continue
        if isinstance(e, Mapping):
            if e.get("type", "file") != "file":
                continue
            lfs = e.get("lfs") or None
            path, size, oid = e.get("path"), e.get("size"), e.get("oid")
            sha = lfs.get("oid") or lfs.get("sha256") if isinstance(lfs, Mapping) else None
        else:
            if not hasattr(e, "blob_id"):  # RepoFolder
                continue
            path, size, oid = getattr(e, "path", None), getattr(e, "size", None), e.blob_id
            lfs = getattr(e, "lfs", None)
            sha = getattr(lfs, "sha256", None) if lfs is not None else None
            if sha is None and isinstance(lfs, Mapping):
                sha = lfs.get("sha256")
        if not isinstance(path, str) or not isinstance(size, int) or not isinstance(oid, str):
            raise FormatError(
                f"tree entry {e!r} lacks a path, an integer size or an oid; is the listing "
                "from the Hub's tree API?"
            )
        out[path] = RemoteFile(path=path, size=int(size), oid=oid, sha256=sha)
    return [out[k] for k in sorted(out)]


# --------------------------------------------------------------------------------- planning


def parse_episodes(text: str | Iterable[int]) -> tuple[int, ...]:
    """Episode indices from ``"0-9,15,20-22"`` (ranges end-inclusive), sorted and unique.

    Raises:
        ArgumentError: a part is not ``N`` or ``A-B`` with ``0 <= A <= B``.
    """
    if not isinstance(text, str):
        vals = [int(v) for v in text]
        if any(v < 0 for v in vals):
            raise ArgumentError(f"episodes={vals!r}: episode indices must be >= 0")
        return tuple(sorted(set(vals)))
    out: set[int] = set()
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        m = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", part)
        if m is None or (m.group(2) is not None and int(m.group(2)) < int(m.group(1))):
            raise ArgumentError(
                f"--episodes {text!r}: {part!r} is not an index or an A-B range (A <= B), "
                "e.g. --episodes 0-9,15"
            )
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        out.update(range(a, b + 1))
    if not out:
        raise ArgumentError(f"--episodes {text!r} names no episode; e.g. --episodes 0-9,15")
    return tuple(sorted(out))


@dataclass(frozen=True)
class DownloadPlan:
    """The files one download needs.

    Attributes:
        repo_id: The dataset repository.
        revision: The revision asked for (branch, tag or commit).
        commit: The commit hash it resolved to (every file is fetched at it).
        cohort: Cohort name (``None`` when leaves were given directly).
        leaves: Leaf paths (relative to the root), sorted.
        patterns: fnmatch patterns (``*`` crosses ``/``) that chose the files.
        files: The files, sorted by path.
        meta_only: Only ``meta/`` folders were asked for.
        episodes: The episode indices asked for, or ``None`` for all.
        absent: Files the leaf's templates name for the asked episodes that the tree lacks
            (released data misses them, e.g. videos of ``cautery``), sorted.
    """

    repo_id: str
    revision: str
    commit: str
    cohort: str | None
    leaves: tuple[str, ...]
    patterns: tuple[str, ...]
    files: tuple[RemoteFile, ...]
    meta_only: bool = False
    episodes: tuple[int, ...] | None = None
    absent: tuple[str, ...] = ()

    @property
    def total_bytes(self) -> int:
        """Bytes of all planned files."""
        return sum(f.size for f in self.files)

    def bytes_by_leaf(self) -> dict[str, int]:
        """``{leaf: bytes}`` of the planned files."""
        out = dict.fromkeys(self.leaves, 0)
        for f in self.files:
            out[_leaf_of(f.path, self.leaves)] += f.size
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``openh-kin download --dry-run --json``)."""
        return {
            "repo_id": self.repo_id,
            "revision": self.revision,
            "commit": self.commit,
            "cohort": self.cohort,
            "leaves": list(self.leaves),
            "patterns": list(self.patterns),
            "meta_only": self.meta_only,
            "episodes": list(self.episodes) if self.episodes is not None else None,
            "n_files": len(self.files),
            "total_bytes": self.total_bytes,
            "bytes_by_leaf": self.bytes_by_leaf(),
            "absent": list(self.absent),
            "files": [f.to_dict() for f in self.files],
        }


def _leaf_of(path: str, leaves: Sequence[str]) -> str:
    best = ""
    for leaf in leaves:
        if path.startswith(leaf + "/") and len(leaf) > len(best):
            best = leaf
    return best


def _is_pattern(path: str) -> bool:
    return any(c in path for c in "*?[")


def _pattern_prefix(path: str) -> str:
    """The folder before the first wildcard segment (what to list for a wildcard leaf)."""
    parts: list[str] = []
    for seg in PurePosixPath(path).parts:
        if _is_pattern(seg):
            break
        parts.append(seg)
    return "/".join(parts)


def expand_leaves(specs: Sequence[str], paths: Iterable[str]) -> list[str]:
    """Concrete leaves for leaf paths that may hold wildcards, from a list of repo file paths.

    A leaf is a folder holding ``meta/info.json``. A wildcard segment matches one path segment;
    a matched folder that is not itself a leaf contributes the leaves below it.

    Raises:
        DatasetNotFoundError: a concrete leaf has no ``meta/info.json`` in ``paths``, or a
            pattern matches no leaf.
    """
    found = sorted({p[: -len("/meta/info.json")] for p in paths if p.endswith("/meta/info.json")})
    out: list[str] = []
    for spec in specs:
        if not _is_pattern(spec):
            if spec not in found:
                raise DatasetNotFoundError(
                    f"leaf {spec} is not in the repository tree (no {spec}/meta/info.json); "
                    "check the leaf path, the revision, or the repository"
                )
            out.append(spec)
            continue
        depth = len(PurePosixPath(spec).parts)
        hits = [
            leaf
            for leaf in found
            if len(PurePosixPath(leaf).parts) >= depth
            and fnmatch.fnmatchcase("/".join(PurePosixPath(leaf).parts[:depth]), spec)
        ]
        if not hits:
            raise DatasetNotFoundError(f"no leaf of the repository tree matches {spec!r}")
        out.extend(hits)
    return sorted(dict.fromkeys(out))


def _format_path(template: str, **fields: Any) -> str:
    try:
        return template.format(**fields)
    except (KeyError, IndexError, ValueError) as exc:
        raise FormatError(
            f"info.json path template {template!r} cannot be filled with {sorted(fields)}: {exc}"
        ) from exc


def episode_files(
    info: Mapping[str, Any], episodes: Sequence[int], *, where: str
) -> list[tuple[int, str, str | None]]:
    """The data and video files (relative to the leaf) of ``episodes`` in a v2.1 leaf.

    Paths come from ``data_path``/``video_path`` with ``episode_chunk = episode_index //
    chunks_size`` and one video per ``dtype: "video"`` feature.

    Returns:
        ``(episode_index, relative path, video key or None for the data file)`` triples, by
        episode, data file first.

    Raises:
        ArgumentError: the leaf is LeRobot v3.0 (episodes share files; fetch the whole leaf).
        FormatError: ``info.json`` lacks the templates or ``chunks_size``.
    """
    version = str(info.get("codebase_version", ""))
    if version.startswith("v3"):
        raise ArgumentError(
            f"{where}: --episodes selects per-episode files of LeRobot v2.1 leaves; this leaf is "
            f"{version} (episodes share files): download the whole leaf instead"
        )
    data_path = info.get("data_path")
    chunks = info.get("chunks_size", 1000)
    if not isinstance(data_path, str) or not isinstance(chunks, int) or chunks < 1:
        raise FormatError(
            f"{where}/meta/info.json: needs a data_path template and a positive chunks_size "
            f"(found data_path={data_path!r}, chunks_size={chunks!r})"
        )
    video_path = info.get("video_path")
    features = info.get("features") or {}
    video_keys = sorted(
        k for k, v in features.items() if isinstance(v, Mapping) and v.get("dtype") == "video"
    )
    out: list[tuple[int, str, str | None]] = []
    for e in episodes:
        chunk = int(e) // chunks
        fields = {"episode_chunk": chunk, "episode_index": int(e), "chunk_index": chunk}
        out.append((int(e), _format_path(data_path, **fields, file_index=0), None))
        if isinstance(video_path, str):
            for key in video_keys:
                rel = _format_path(video_path, **fields, video_key=key, file_index=0)
                out.append((int(e), rel, key))
    return out


def plan_download(
    tree: Iterable[Any],
    leaves: Sequence[str],
    *,
    commit: str,
    revision: str | None = None,
    repo_id: str = REPO_ID,
    cohort: str | None = None,
    meta_only: bool = False,
    episodes: Sequence[int] | str | None = None,
    infos: Mapping[str, Mapping[str, Any]] | None = None,
) -> DownloadPlan:
    """The files to fetch for ``leaves`` from a repository tree listing (no network).

    Args:
        tree: The tree listing (see :func:`remote_files_from_tree`); it must cover ``leaves``.
        leaves: Leaf paths relative to the root; ``*`` wildcards expand against the tree.
        commit: The commit the listing is of.
        revision: The revision asked for (default ``commit``).
        repo_id: The repository.
        cohort: Cohort name recorded in the plan.
        meta_only: Only each leaf's ``meta/`` files (enough for ``inspect``, ``openh-split
            make`` and planning).
        episodes: Only these episodes' data and video files (plus ``meta/``); needs ``infos``.
        infos: ``{leaf: info.json object}`` of the leaves (for ``episodes``).

    Raises:
        ArgumentError: both ``meta_only`` and ``episodes``; ``episodes`` without ``infos`` for a
            leaf; an asked episode whose data file the tree lacks; a v3.0 leaf with episodes.
        DatasetNotFoundError: a leaf is not in the tree.
    """
    if meta_only and episodes is not None:
        raise ArgumentError("meta_only and episodes exclude each other: choose one")
    files = remote_files_from_tree(tree)
    by_path = {f.path: f for f in files}
    concrete = expand_leaves(list(leaves), by_path)
    eps = parse_episodes(episodes) if episodes is not None else None
    patterns: list[str] = []
    chosen: dict[str, RemoteFile] = {}
    absent: list[str] = []
    for leaf in concrete:
        pats = [f"{leaf}/meta/*"] if meta_only or eps is not None else [f"{leaf}/*"]
        for p in pats:
            for f in files:
                if fnmatch.fnmatchcase(f.path, p) and _leaf_of(f.path, concrete) == leaf:
                    chosen[f.path] = f
        patterns.extend(pats)
        if eps is None:
            continue
        info = (infos or {}).get(leaf)
        if info is None:
            raise ArgumentError(
                f"{leaf}: episodes need the leaf's meta/info.json to build file names; fetch "
                "meta/ first (the download does this itself)"
            )
        data_path = str(info.get("data_path"))
        for e, rel, key in episode_files(info, eps, where=leaf):
            full = f"{leaf}/{rel}"
            patterns.append(full)
            if full in by_path:
                chosen[full] = by_path[full]
            elif key is None:
                have = _episodes_in_tree(leaf, data_path, by_path)
                raise ArgumentError(
                    f"{leaf}: episode {e} has no data file {rel} in the repository tree at "
                    f"{commit[:12]} (the leaf has {len(have)} episodes"
                    + (f", indices {have[0]}..{have[-1]}" if have else "")
                    + ")"
                )
            else:
                absent.append(full)
    return DownloadPlan(
        repo_id=repo_id,
        revision=revision or commit,
        commit=commit,
        cohort=cohort,
        leaves=tuple(concrete),
        patterns=tuple(patterns),
        files=tuple(chosen[k] for k in sorted(chosen)),
        meta_only=meta_only,
        episodes=eps,
        absent=tuple(sorted(absent)),
    )


def _episodes_in_tree(leaf: str, data_path: str, by_path: Mapping[str, RemoteFile]) -> list[int]:
    pat = re.escape(data_path)
    pat = re.sub(r"\\\{episode_index[^}]*\\\}", r"(?P<e>\\d+)", pat)
    pat = re.sub(r"\\\{[a-z_]+[^}]*\\\}", r"\\d+", pat)
    rx = re.compile("^" + re.escape(leaf + "/") + pat + "$")
    out = []
    for p in by_path:
        m = rx.match(p)
        if m is not None and "e" in m.groupdict():
            out.append(int(m.group("e")))
    return sorted(out)


# --------------------------------------------------------------------------------- hashing


def git_blob_sha1(path: str | os.PathLike[str]) -> str:
    """The git blob id (hex) of a file: sha1 of ``b"blob <size>"``, a NUL byte, its bytes."""
    p = Path(path)
    h = hashlib.sha1(f"blob {p.stat().st_size}\0".encode(), usedforsecurity=False)
    with open(p, "rb") as fh:
        while chunk := fh.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def local_hash(path: str | os.PathLike[str], remote: RemoteFile) -> str:
    """The local file's hash in the remote file's scheme (``sha256:`` or ``gitsha1:``)."""
    p = Path(path)
    return f"sha256:{_sha256(p)}" if remote.sha256 else f"gitsha1:{git_blob_sha1(p)}"


def file_complete(
    path: str | os.PathLike[str],
    remote: RemoteFile,
    record: Mapping[str, Any] | None = None,
    *,
    hash_check: bool = True,
) -> bool:
    """Whether ``path`` is a complete copy of ``remote`` (size, then hash).

    A manifest ``record`` of the same size, hash and modification time (ns) is trusted without
    hashing again. ``hash_check=False`` compares sizes (and the record) only (dry runs).
    """
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return False
    if not p.is_file() or st.st_size != remote.size:
        return False
    if (
        record is not None
        and record.get("hash") == remote.hash
        and record.get("size") == remote.size
        and record.get("mtime_ns") == st.st_mtime_ns
    ):
        return True
    if not hash_check:
        return False
    return local_hash(p, remote) == remote.hash


# --------------------------------------------------------------------------------- manifest


def manifest_path(root: str | os.PathLike[str], name: str) -> Path:
    """``root/downloads/<name>.download.json`` (``name``: the cohort, or ``leaves``)."""
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", name)
    return Path(root).expanduser() / "downloads" / f"{safe}.download.json"


def read_manifest(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The download manifest at ``path``, or ``None`` when there is none.

    Raises:
        FormatError: the file is not a download manifest this version reads.
    """
    p = Path(path)
    if not p.is_file():
        return None
    obj = DOWNLOAD_MANIFEST.read_json(p)
    if not isinstance(obj.get("files"), dict) or not isinstance(obj.get("commit"), str):
        raise FormatError(f"{p}: a download manifest needs 'commit' and a 'files' object")
    return obj


def _write_manifest(
    path: Path,
    plan: DownloadPlan,
    records: Mapping[str, Mapping[str, Any]],
    old: Mapping[str, Any] | None,
) -> Path:
    leaves = sorted(set(plan.leaves) | set((old or {}).get("leaves", [])))
    payload = {
        "repo_id": plan.repo_id,
        "repo_type": REPO_TYPE,
        "revision": plan.revision,
        "commit": plan.commit,
        "cohort": plan.cohort,
        "leaves": leaves,
        "n_files": len(records),
        "total_bytes": sum(int(r["size"]) for r in records.values()),
        "files": {k: dict(records[k]) for k in sorted(records)},
    }
    params = {
        "meta_only": plan.meta_only,
        "episodes": list(plan.episodes) if plan.episodes is not None else None,
        "patterns": list(plan.patterns),
    }
    return DOWNLOAD_MANIFEST.write_json(path, payload, parameters=params, force=True)


# --------------------------------------------------------------------------------- the hub


def _hub() -> Any:
    try:
        import huggingface_hub
    except ImportError:
        raise MissingDependencyError.for_extra(
            "huggingface_hub", "hub", "downloading Open-H (openh-kin download, download=True)"
        ) from None
    return huggingface_hub


def _offline() -> bool:
    """``HF_HUB_OFFLINE`` (read now, not only at huggingface_hub's import), or the hub's flag."""
    value = os.environ.get("HF_HUB_OFFLINE") or os.environ.get("TRANSFORMERS_OFFLINE") or ""
    if value.strip().upper() in {"1", "ON", "YES", "TRUE"}:
        return True
    _hub()
    from huggingface_hub import constants

    return bool(getattr(constants, "HF_HUB_OFFLINE", False))


def _endpoint(endpoint: str | None) -> str | None:
    """``endpoint``, else ``HF_ENDPOINT`` read now, else ``None`` (huggingface_hub's default)."""
    value = endpoint or os.environ.get("HF_ENDPOINT") or ""
    return value.rstrip("/") or None


def _hub_error(exc: Exception, what: str) -> OpenHError:
    import importlib

    _hub()
    try:
        errors: Any = importlib.import_module("huggingface_hub.errors")
    except ImportError:  # huggingface_hub before the errors module
        errors = importlib.import_module("huggingface_hub.utils")
    name = type(exc).__name__
    if isinstance(exc, getattr(errors, "RepositoryNotFoundError", ())):
        return DatasetNotFoundError(
            f"{what}: repository not found or not accessible ({exc}); check the repository id, "
            "and log in (hf auth login) or set HF_TOKEN if it is gated"
        )
    if isinstance(exc, getattr(errors, "RevisionNotFoundError", ())):
        return DatasetNotFoundError(f"{what}: revision not found ({exc}); check --revision")
    if isinstance(exc, getattr(errors, "EntryNotFoundError", ())):
        return DatasetNotFoundError(f"{what}: not in the repository ({exc})")
    return OutputError(f"{what}: {name}: {exc} (run the same command again to resume)")


def resolve_commit(
    revision: str | None = None,
    *,
    repo_id: str = REPO_ID,
    endpoint: str | None = None,
    token: str | bool | None = None,
) -> str:
    """The commit hash ``revision`` (default ``"main"``) points to in the repository.

    Raises:
        MissingDependencyError: huggingface_hub is not installed.
        DatasetNotFoundError: no such repository or revision (or no access).
        OutputError: the Hub cannot be reached.
    """
    hub = _hub()
    api = hub.HfApi(endpoint=_endpoint(endpoint), token=token)
    try:
        info = api.dataset_info(repo_id, revision=revision or "main")
    except Exception as exc:
        raise _hub_error(exc, f"{repo_id}@{revision or 'main'}") from exc
    sha = getattr(info, "sha", None)
    if not isinstance(sha, str) or not _COMMIT_RE.match(sha):
        raise FormatError(f"{repo_id}@{revision}: the Hub returned no commit hash ({sha!r})")
    return sha


def list_remote_files(
    prefixes: Sequence[str],
    *,
    commit: str,
    repo_id: str = REPO_ID,
    endpoint: str | None = None,
    token: str | bool | None = None,
) -> list[RemoteFile]:
    """The files under each folder ``prefixes`` at ``commit`` (``HfApi.list_repo_tree``).

    Raises:
        DatasetNotFoundError: a folder is not in the repository.
        OutputError: the Hub cannot be reached.
    """
    hub = _hub()
    api = hub.HfApi(endpoint=_endpoint(endpoint), token=token)
    entries: list[Any] = []
    for prefix in dict.fromkeys(prefixes):
        try:
            entries.extend(
                api.list_repo_tree(
                    repo_id,
                    path_in_repo=prefix or None,
                    recursive=True,
                    revision=commit,
                    repo_type=REPO_TYPE,
                )
            )
        except Exception as exc:
            raise _hub_error(exc, f"{repo_id}@{commit[:12]}:{prefix}") from exc
    return remote_files_from_tree(entries)


def _fetch(
    remote: RemoteFile,
    *,
    root: Path,
    commit: str,
    repo_id: str,
    endpoint: str | None,
    token: str | bool | None,
    force: bool,
) -> None:
    hub = _hub()
    hub.hf_hub_download(
        repo_id,
        remote.path,
        repo_type=REPO_TYPE,
        revision=commit,
        local_dir=root,
        endpoint=endpoint,
        token=token,
        force_download=force,
        tqdm_class=_silent_tqdm(),
    )


_SILENT: list[type] = []


def _silent_tqdm() -> type:
    """A tqdm class that shows nothing (our own bar counts bytes for all files together)."""
    if not _SILENT:
        from tqdm.auto import tqdm

        class _Silent(tqdm):  # type: ignore[misc]
            def __init__(self, *args: Any, **kwargs: Any) -> None:
                kwargs["disable"] = True
                super().__init__(*args, **kwargs)

        _SILENT.append(_Silent)
    return _SILENT[0]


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


# --------------------------------------------------------------------------------- ensure


def download_command(
    root: str | os.PathLike[str],
    cohort: str | None,
    *,
    leaves: Sequence[str] | None = None,
    meta_only: bool = False,
) -> str:
    """The ``openh-kin download ...`` command line that fetches what :func:`ensure_cohort` needs."""
    import shlex

    parts = ["openh-kin", "download"]
    if cohort is not None:
        parts += ["--cohort", cohort]
    parts += ["--root", str(root)]
    if leaves:
        parts += ["--leaves", *leaves]
    if meta_only:
        parts.append("--meta-only")
    return " ".join(shlex.quote(p) for p in parts)


def _leaf_present(path: Path, meta_only: bool) -> bool:
    if not (path / "meta" / "info.json").is_file():
        return False
    if meta_only:
        return True
    data = path / "data"
    return data.is_dir() and any(data.rglob("*.parquet"))


def _local_leaves(base: Path, spec: str) -> list[Path]:
    if not _is_pattern(spec):
        return [base / spec]
    out: list[Path] = []
    for m in sorted(base.glob(spec)):
        if (m / "meta" / "info.json").is_file():
            out.append(m)
        elif m.is_dir():
            out.extend(sorted(i.parent.parent for i in m.rglob("meta/info.json")))
    return out


def ensure_cohort(
    root: str | os.PathLike[str],
    cohort: str | Cohort,
    *,
    download: bool = False,
    leaves: Sequence[str] | None = None,
    meta_only: bool = False,
    **kwargs: Any,
) -> list[Path]:
    """Make sure a cohort's leaves are on disk under ``root``; return their folders.

    A leaf is present when it has ``meta/info.json`` and (unless ``meta_only``) at least one
    parquet file under ``data/``. Missing leaves are fetched with :func:`download` when
    ``download`` is true; otherwise the error names the ``openh-kin download`` command.

    Args:
        root: The Open-H root.
        cohort: Cohort name or :class:`~openh_kin.cohorts.Cohort`.
        download: Fetch what is missing (``OpenHKinematics(..., download=True)``).
        leaves: Only these leaves of the cohort.
        meta_only: Only ``meta/`` is needed.
        **kwargs: Passed to :func:`download` (``revision``, ``jobs``, ``endpoint``, ``token``,
            ``progress``).

    Returns:
        The leaf folders, sorted (wildcard leaves expanded).

    Raises:
        DatasetNotFoundError: a leaf is missing and ``download`` is false (the message holds
            the command to run), or it is still missing after the download.
        ArgumentError, MissingDependencyError, OutputError: see :func:`download`.
    """
    base = Path(root).expanduser()
    name, specs = _cohort_leaves(cohort, leaves)
    cname = None if name == "leaves" else name
    missing = []
    found: list[Path] = []
    for spec in specs:
        paths = _local_leaves(base, spec)
        ok = [p for p in paths if _leaf_present(p, meta_only)]
        if not ok or len(ok) != len(paths):
            missing.append(spec)
        found.extend(ok)
    if not missing:
        return sorted(found)
    if not download:
        cmd = download_command(
            base, cname, leaves=missing if len(missing) < len(specs) or leaves else None,
            meta_only=meta_only,
        )  # fmt: skip
        what = "meta/info.json" if meta_only else "meta/info.json or data/*.parquet"
        raise DatasetNotFoundError(
            f"cohort {name!r}: {len(missing)} of {len(specs)} leaves are not under {base} "
            f"(no {what}: {', '.join(missing)}); fetch them with: {cmd} "
            "(or pass download=True)"
        )
    result = globals()["download"](
        base,
        cohort if cname is not None else None,
        leaves=missing if (leaves or len(missing) < len(specs)) else None,
        meta_only=meta_only,
        **kwargs,
    )
    still = [p for p in result.leaf_paths if not _leaf_present(p, meta_only)]
    if still:
        raise DatasetNotFoundError(
            f"cohort {name!r}: after the download {', '.join(map(str, still))} still lack "
            "their files; the repository may not hold them at this revision"
        )
    return ensure_cohort(base, cohort, download=False, leaves=leaves, meta_only=meta_only)


def plan_to_text(result: DownloadResult) -> list[str]:
    """Human-readable lines of a dry run (files, bytes, free space)."""
    plan = result.plan
    lines = [
        f"{plan.repo_id}@{plan.revision} (commit {plan.commit[:12]}): {len(plan.files):,} files, "
        f"{_human(plan.total_bytes)} ({plan.total_bytes:,} bytes) in {len(plan.leaves)} leaves",
    ]
    for leaf, n in plan.bytes_by_leaf().items():
        lines.append(f"  {leaf}: {_human(n)}")
    if plan.absent:
        lines.append(f"  {len(plan.absent)} files the templates name are absent from the tree")
    lines.append(
        f"to fetch: {_human(result.bytes_to_fetch)} ({len(plan.files) - len(result.skipped):,} "
        f"files; {len(result.skipped):,} already complete by size); free on "
        f"{result.root}: {_human(result.free_bytes)}"
    )
    if result.bytes_to_fetch > result.free_bytes:
        lines.append("NOT ENOUGH FREE SPACE for this download")
    return lines


def _human(n: int) -> str:
    x = float(n)
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if x < 1000 or unit == "TB":
            return f"{x:.0f} {unit}" if unit == "B" else f"{x:.1f} {unit}"
        x /= 1000
    return f"{n} B"


def dumps_plan(plan: DownloadPlan) -> str:
    """The plan as deterministic JSON text."""
    return dumps_json(plan.to_dict())
