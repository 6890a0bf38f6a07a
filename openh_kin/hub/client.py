"""The huggingface_hub calls: client, offline mode, endpoint, errors, commits, tree, one fetch.

Part of :mod:`openh_kin.hub` (the conventions are stated there).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from openh_kin.errors import (
    DatasetNotFoundError,
    FormatError,
    MissingDependencyError,
    OpenHError,
    OutputError,
)
from openh_kin.hub.plan import _COMMIT_RE, REPO_ID, REPO_TYPE, RemoteFile, remote_files_from_tree

if TYPE_CHECKING:
    pass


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
