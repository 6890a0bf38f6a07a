"""``ensure_cohort`` (what ``download=True`` calls), the command that fetches a cohort, plan texts.

Part of :mod:`openh_kin.hub` (the conventions are stated there).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from openh_kin.errors import (
    DatasetNotFoundError,
)
from openh_kin.files import dumps_json
from openh_kin.hub.fetch import DownloadResult, _cohort_leaves
from openh_kin.hub.fetch import download as _download
from openh_kin.hub.plan import DownloadPlan, _is_pattern

if TYPE_CHECKING:
    from openh_kin.cohorts import Cohort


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
    result = _download(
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
