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
import re
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from openh_kin.errors import (
    ArgumentError,
    FormatError,
    OpenHError,
    OutputError,
    OutputExistsError,
)

if TYPE_CHECKING:
    from pydantic import BaseModel

__all__ = [
    "Schema",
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
    "validate_model",
    "write_json",
]

ModelT = TypeVar("ModelT", bound="BaseModel")


def package_version() -> str:
    """The installed openh-kin version."""
    from openh_kin._version import __version__

    return __version__


def current_umask() -> int:
    """The process umask (read without changing it for longer than one call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def check_output(path: str | os.PathLike[str], force: bool) -> Path:
    """Raise :class:`OutputExistsError` when ``path`` exists and ``force`` is false."""
    p = Path(path).expanduser()
    if p.exists() and not force:
        raise OutputExistsError(f"{p} already exists; pass --force (force=True) to overwrite it")
    return p


def _stale_temps(target: Path) -> list[Path]:
    return sorted(target.parent.glob(f".{glob_escape(target.name)}.*.tmp"))


def glob_escape(name: str) -> str:
    """``name`` with glob metacharacters escaped (``[``, ``*``, ``?``)."""
    return re.sub(r"([\[\]*?])", r"[\1]", name)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, force: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    Use for writers that need a file name (h5py, pyarrow, PyAV). On an exception the temporary
    file is removed and ``path`` is untouched. Temporary files that a killed earlier write of
    the same ``path`` left behind (``.<name>.*.tmp``) are removed first. The file gets the mode
    a plain ``open()`` would give (``0666`` less the umask).

    Raises:
        OutputExistsError: ``path`` exists and ``force`` is false.
        OutputError: ``path`` is a directory, or its folder cannot be created or written
            (read-only, permissions, a file in the way, disk full).
    """
    target = check_output(path, force)
    if target.is_dir():
        raise OutputError(f"{target} is a directory; give the path of a file to write")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        for stale in _stale_temps(target):
            with contextlib.suppress(OSError):
                stale.unlink()
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise OutputError(
            f"cannot write {target}: {exc.strerror or exc} (choose a writable folder)"
        ) from None
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates 0600; a file we publish gets the mode a plain open() would give (0666 less
    # the umask), so a group-shared folder can read it.
    os.chmod(tmp_path, 0o666 & ~current_umask())
    try:
        yield tmp_path
        os.replace(tmp_path, target)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if isinstance(exc, OSError) and not isinstance(exc, OpenHError):
            raise OutputError(
                f"cannot write {target}: {exc.strerror or exc} (check the folder and free space)"
            ) from exc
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


_SCHEMA_ID = re.compile(r"^openh_kin\.[a-z0-9_]+(\.[a-z0-9_]+)*$")


@dataclass(frozen=True)
class Schema:
    """The identity and version of one file format we write and read (JSON or HDF5).

    One object per format, defined next to the code that owns the format, e.g.
    ``SPLITS = Schema("openh_kin.splits", 2, oldest=1)``. Writers stamp ``id`` and ``version``
    (with the provenance header); readers call :meth:`check` (or :meth:`read_json`), which
    accepts every version from ``oldest`` to ``version`` and refuses newer files with an upgrade
    hint and older ones with a regenerate hint.

    Attributes:
        id: ``"openh_kin.<name>"`` (lower case, dot-separated).
        version: The version this code writes (and the newest it reads), >= 1.
        oldest: The oldest version this code still reads, ``1 <= oldest <= version``.
    """

    id: str
    version: int
    oldest: int = 1

    def __post_init__(self) -> None:
        if not _SCHEMA_ID.match(self.id):
            raise ArgumentError(f"schema id {self.id!r} must look like 'openh_kin.<name>'")
        if not (1 <= self.oldest <= self.version):
            raise ArgumentError(
                f"schema {self.id}: need 1 <= oldest ({self.oldest}) <= version ({self.version})"
            )

    def header(
        self,
        parameters: Mapping[str, Any] | None = None,
        inputs: Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """The provenance header: schema, version, package version, parameters, inputs."""
        return {
            "schema": self.id,
            "schema_version": self.version,
            "openh_kin_version": package_version(),
            "parameters": dict(parameters or {}),
            "inputs": dict(inputs or {}),
        }

    def check(self, found_id: object, found_version: object, *, where: str) -> int:
        """Return ``found_version`` if this code reads it, else raise :class:`FormatError`.

        Args:
            found_id: The ``schema`` value found in the file.
            found_version: The ``schema_version`` value found.
            where: The file (and group) named in the message.
        """
        if isinstance(found_id, bytes):
            found_id = found_id.decode("utf-8", "replace")
        if found_id != self.id:
            raise FormatError(
                f"{where}: schema is {found_id!r}, expected {self.id!r}; this is not a file of "
                "that kind (check the path)"
            )
        if isinstance(found_version, np.integer):
            found_version = int(found_version)
        if not isinstance(found_version, int) or isinstance(found_version, bool):
            raise FormatError(f"{where}: schema_version {found_version!r} is not an integer")
        ver: int = found_version
        if ver > self.version:
            raise FormatError(
                f"{where}: {self.id} version {ver} was written by a newer openh-kin (this one "
                f"reads versions {self.oldest}..{self.version}); upgrade openh-kin"
            )
        if ver < self.oldest:
            raise FormatError(
                f"{where}: {self.id} version {ver} is too old (this openh-kin reads versions "
                f"{self.oldest}..{self.version}); regenerate the file with this openh-kin"
            )
        return ver

    def write_json(
        self,
        path: str | os.PathLike[str],
        payload: Mapping[str, Any],
        *,
        parameters: Mapping[str, Any] | None = None,
        inputs: Mapping[str, Any] | None = None,
        force: bool = False,
    ) -> Path:
        """Write ``payload`` under this schema's provenance header, atomically."""
        return write_json(
            path,
            payload,
            schema=self.id,
            schema_version=self.version,
            parameters=parameters,
            inputs=inputs,
            force=force,
        )

    def read_json(self, path: str | os.PathLike[str]) -> dict[str, Any]:
        """Read a JSON file of this schema (any readable version); the whole object."""
        obj = read_json(path)
        self.check(obj.get("schema"), obj.get("schema_version"), where=str(path))
        return obj

    def h5_attrs(
        self,
        parameters: Mapping[str, Any] | None = None,
        inputs: Mapping[str, Any] | None = None,
    ) -> dict[str, str | int]:
        """The header as HDF5 attributes (``parameters`` and ``inputs`` as JSON text)."""
        h = self.header(parameters, inputs)
        return {
            "schema": h["schema"],
            "schema_version": h["schema_version"],
            "openh_kin_version": h["openh_kin_version"],
            "parameters": dumps_json(h["parameters"]).strip(),
            "inputs": dumps_json(h["inputs"]).strip(),
        }

    def check_h5(self, attrs: Mapping[str, Any], *, where: str) -> int:
        """:meth:`check` on an HDF5 object's attributes (``h5py.File(...).attrs``)."""
        if "schema" not in attrs:
            raise FormatError(
                f"{where}: no 'schema' attribute; expected an {self.id} file written by openh-kin"
            )
        return self.check(attrs.get("schema"), attrs.get("schema_version"), where=where)


def validate_model(model: type[ModelT], obj: Any, *, where: str) -> ModelT:
    """Validate ``obj`` against a pydantic model; a failure is one :class:`FormatError`.

    The message names ``where`` (the file), each failing field by its dotted location, the value
    found and pydantic's reason, e.g. ``splits.json: folds.0.train.3: value 'x': Input should be
    a valid string``.
    """
    from pydantic import ValidationError

    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        parts = []
        for err in exc.errors()[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ())) or "(top level)"
            value = err.get("input")
            shown = repr(value)
            if len(shown) > 60:
                shown = shown[:57] + "..."
            parts.append(f"{loc}: value {shown}: {err.get('msg', 'invalid')}")
        more = f" (and {exc.error_count() - 5} more)" if exc.error_count() > 5 else ""
        raise FormatError(f"{where}: " + "; ".join(parts) + more) from None
