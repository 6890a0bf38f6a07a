"""Download planning: the repository tree and the files a cohort, leaf, meta/ or episodes need.

Part of :mod:`openh_kin.hub` (the conventions are stated there).
"""

from __future__ import annotations

import fnmatch
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import PurePosixPath
from typing import TYPE_CHECKING, Any

from openh_kin.errors import (
    ArgumentError,
    DatasetNotFoundError,
    FormatError,
)
from openh_kin.files import Schema

if TYPE_CHECKING:
    pass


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
