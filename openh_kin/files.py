"""Atomic, provenance-carrying output files.

Every file openh-kin writes goes through here: it is written to a temporary file in the target
folder and renamed into place (so a crash never leaves half a file), an existing output is never
replaced unless ``force=True``, and JSON outputs carry a header with ``schema``,
``schema_version``, the package version, the parameters and hashes of the inputs. No wall-clock
time is recorded, so the same inputs give byte-identical files.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from openh_kin.errors import FormatError, OutputExistsError

__all__ = [
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output",
    "dumps_json",
    "hash_bytes",
    "hash_file",
    "hash_files",
    "package_version",
    "read_json",
    "write_json",
]


def package_version() -> str:
    """The installed openh-kin version."""
    from openh_kin import __version__

    return __version__


def check_output(path: str | os.PathLike[str], force: bool) -> Path:
    """Raise :class:`OutputExistsError` when ``path`` exists and ``force`` is false."""
    p = Path(path)
    if p.exists() and not force:
        raise OutputExistsError(f"{p} already exists; pass --force (force=True) to overwrite it")
    return p


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, force: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    Use for writers that need a file name (h5py, pyarrow, PyAV). On an exception the temporary
    file is removed and ``path`` is untouched.
    """
    target = check_output(path, force)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, *, force: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically; never replace a file unless ``force``."""
    with atomic_path(path, force=force) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str, *, force: bool = False) -> Path:
    """Write UTF-8 ``text`` atomically (see :func:`atomic_write_bytes`)."""
    return atomic_write_bytes(path, text.encode("utf-8"), force=force)


def hash_bytes(data: bytes) -> str:
    """``"sha256:<hex>"`` of ``data``."""
    return "sha256:" + hashlib.sha256(data).hexdigest()


def hash_file(path: str | os.PathLike[str], chunk_size: int = 1 << 20) -> str:
    """``"sha256:<hex>"`` of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(chunk_size):
            h.update(chunk)
    return "sha256:" + h.hexdigest()


def hash_files(
    paths: Iterable[str | os.PathLike[str]], root: str | os.PathLike[str] | None = None
) -> str:
    """One hash over several files: their relative names and contents, in sorted order."""
    h = hashlib.sha256()
    base = Path(root) if root is not None else None
    for p in sorted(Path(x) for x in paths):
        name = str(p.relative_to(base)) if base is not None else str(p)
        h.update(name.encode("utf-8") + b"\0")
        h.update(hash_file(p).encode("ascii") + b"\0")
    return "sha256:" + h.hexdigest()


def dumps_json(obj: Any) -> str:
    """Deterministic JSON text: sorted keys, two-space indent, trailing newline."""
    return json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=False, allow_nan=False) + "\n"


def write_json(
    path: str | os.PathLike[str],
    payload: Mapping[str, Any],
    *,
    schema: str,
    schema_version: int,
    parameters: Mapping[str, Any] | None = None,
    inputs: Mapping[str, Any] | None = None,
    force: bool = False,
) -> Path:
    """Write ``payload`` as JSON under a provenance header, atomically.

    The file holds ``{"schema", "schema_version", "openh_kin_version", "parameters", "inputs",
    **payload}``; ``payload`` must not use those keys.
    """
    header = {
        "schema": schema,
        "schema_version": schema_version,
        "openh_kin_version": package_version(),
        "parameters": dict(parameters or {}),
        "inputs": dict(inputs or {}),
    }
    clash = set(header) & set(payload)
    if clash:
        raise ValueError(f"payload uses reserved keys {sorted(clash)}")
    return atomic_write_text(path, dumps_json({**header, **payload}), force=force)


def read_json(
    path: str | os.PathLike[str], *, schema: str | None = None, max_version: int | None = None
) -> dict[str, Any]:
    """Read a JSON file, checking ``schema`` and that ``schema_version <= max_version``."""
    from openh_kin.errors import DatasetNotFoundError

    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"{p} does not exist")
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FormatError(f"{p} is not valid JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise FormatError(f"{p}: expected a JSON object, found {type(obj).__name__}")
    if schema is not None:
        if obj.get("schema") != schema:
            raise FormatError(f"{p}: schema is {obj.get('schema')!r}, expected {schema!r}")
        ver = obj.get("schema_version")
        if not isinstance(ver, int) or (max_version is not None and ver > max_version):
            raise FormatError(
                f"{p}: schema_version {ver!r} is not supported (this openh-kin reads up to "
                f"{max_version}); upgrade openh-kin"
            )
    return obj
