"""Completeness of local files (size and hash against the tree) and the download manifest.

Part of :mod:`openh_kin.hub` (the conventions are stated there).
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from openh_kin.errors import (
    FormatError,
)
from openh_kin.hub.plan import _HASH_CHUNK, DOWNLOAD_MANIFEST, REPO_TYPE, DownloadPlan, RemoteFile

if TYPE_CHECKING:
    pass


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
