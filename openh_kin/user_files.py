"""One guarded layer for reading files the user gave us: every failure is one openh-kin error.

Everything openh-kin reads from a dataset or a user-named file (``info.json``, JSONL tables,
parquet data and metadata, mp4 headers, HDF5, splits, manifests and cohort files) goes
through these functions, so a symbolic link that loops or dangles, a folder where a file should
be, a permission error, bytes that are not UTF-8 or a parquet file pyarrow cannot parse becomes
a :class:`~openh_kin.errors.FormatError` (or :class:`~openh_kin.errors.DatasetNotFoundError`
when nothing is there) whose message names the file, the episode when there is one, the reason
and the fix, never a traceback:

* :func:`why_unusable` says why a path cannot be read as a file (``None`` when it can);
* :func:`read_user_file` / :func:`read_user_text` / :func:`read_user_json` /
  :func:`read_user_jsonl` read bytes, UTF-8 text, JSON and JSON lines;
* :func:`guarded` wraps any other read (pyarrow, PyAV, h5py) in the same translation;
* :func:`open_parquet`, :func:`read_parquet_metadata` and :func:`read_parquet_table` are the
  parquet reads.

pyarrow is imported only by the parquet functions.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from openh_kin.errors import DatasetNotFoundError, FormatError

if TYPE_CHECKING:
    import pyarrow as pa
    import pyarrow.parquet as pq

__all__ = [
    "decode_json",
    "guarded",
    "is_present",
    "open_parquet",
    "read_parquet_metadata",
    "read_parquet_table",
    "read_user_file",
    "read_user_json",
    "read_user_jsonl",
    "read_user_text",
    "why_unusable",
]

PathLike = str | os.PathLike[str]


def _label(what: str, path: PathLike, episode: int | None) -> str:
    ep = f" (episode {episode})" if episode is not None else ""
    return f"{what} {path}{ep}" if what else f"{path}{ep}"


def is_present(path: PathLike) -> bool:
    """Whether anything is at ``path``: a file, a folder, or a symbolic link (even broken)."""
    return os.path.lexists(path)


def why_unusable(path: PathLike) -> str | None:
    """Why ``path`` cannot be read as a file, or ``None`` when it is a regular file.

    Returns one of ``"does not exist"``, ``"is a dangling or looping symbolic link"``,
    ``"is a folder, not a file"``, ``"is not a regular file"`` or ``"cannot be accessed: ..."``.
    """
    p = Path(path)
    try:
        if p.is_file():
            return None
        if p.is_symlink():
            return "is a dangling or looping symbolic link"
        if p.is_dir():
            return "is a folder, not a file"
        if not os.path.lexists(p):
            return "does not exist"
    except OSError as exc:  # a path component that cannot be searched
        return f"cannot be accessed: {exc.strerror or exc}"
    return "is not a regular file"


def _fix(reason: str) -> str:
    if "symbolic link" in reason:
        return "; point the link at the real file or restore the file"
    if "folder" in reason:
        return "; a file is expected here, restore it from the dataset source"
    return ""


def _check(path: PathLike, what: str, episode: int | None, hint: str) -> None:
    reason = why_unusable(path)
    if reason is None:
        return
    label = _label(what, path, episode)
    if reason == "does not exist":
        raise DatasetNotFoundError(f"{label} does not exist{hint}")
    if "symbolic link" in reason:
        raise DatasetNotFoundError(f"{label} {reason}{_fix(reason)}")
    raise FormatError(f"{label} {reason}{_fix(reason)}")


@contextmanager
def guarded(path: PathLike, *, what: str, episode: int | None = None) -> Iterator[None]:
    """Translate file-access failures inside the block into openh-kin errors naming ``path``.

    ``FileNotFoundError`` becomes :class:`DatasetNotFoundError`; any other ``OSError``
    (permissions, a loop of symbolic links, a folder in the way, an I/O error),
    ``UnicodeDecodeError``, pyarrow's ``ArrowException`` and ``EOFError`` become
    :class:`FormatError`. openh-kin errors raised inside pass through unchanged.
    """
    label = _label(what, path, episode)
    try:
        yield
    except (DatasetNotFoundError, FormatError):
        raise
    except FileNotFoundError as exc:
        raise DatasetNotFoundError(f"{label} does not exist") from exc
    except UnicodeDecodeError as exc:
        raise FormatError(
            f"{label} is not UTF-8 text ({exc.reason} at byte {exc.start}); restore it from "
            "the dataset source"
        ) from exc
    except (OSError, EOFError) as exc:
        reason = why_unusable(path)
        if reason is not None and reason != "does not exist":
            raise FormatError(f"{label} {reason}{_fix(reason)}") from exc
        text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        raise FormatError(f"{label} cannot be read: {text}") from exc
    except Exception as exc:
        if _is_arrow_error(exc):
            raise FormatError(
                f"{label} is not a readable parquet file ({exc}); restore it from the dataset "
                "source (re-download it)"
            ) from exc
        raise


def _is_arrow_error(exc: BaseException) -> bool:
    mod = type(exc).__module__ or ""
    return mod.startswith("pyarrow")


def read_user_file(
    path: PathLike, *, what: str, hint: str = "", episode: int | None = None
) -> bytes:
    """The bytes of a user file; every failure is one openh-kin error.

    Args:
        path: The file.
        what: What it is, for the message (``"splits file"``, ``"episode manifest"``); ``""``
            names the path alone.
        hint: Appended to the "does not exist" message (how to make the file).
        episode: The episode the file belongs to, named in the message.

    Raises:
        DatasetNotFoundError: nothing at ``path``, or a dangling or looping symbolic link.
        FormatError: a folder, or unreadable
            (permissions, I/O error); the reason is quoted.
    """
    _check(path, what, episode, hint)
    with guarded(path, what=what, episode=episode):
        return Path(path).read_bytes()


def read_user_text(path: PathLike, *, what: str, episode: int | None = None) -> str:
    """The UTF-8 text of a user file (a byte-order mark is accepted); see :func:`read_user_file`.

    Raises:
        FormatError: also when the bytes are not UTF-8 (the message gives the byte offset).
    """
    data = read_user_file(path, what=what, episode=episode)
    with guarded(path, what=what, episode=episode):
        return data.decode("utf-8-sig")


def decode_json(data: bytes | str, *, what: str, path: PathLike) -> Any:
    """Parse UTF-8 JSON bytes (or text); a decoding or syntax error is a :class:`FormatError`."""
    if isinstance(data, bytes):
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise FormatError(
                f"{_label(what, path, None)} is not UTF-8 text ({exc.reason} at byte "
                f"{exc.start}); restore it from its source"
            ) from exc
    else:
        text = data
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise FormatError(f"{_label(what, path, None)} is not valid JSON: {_short(exc)}") from exc


def _short(exc: BaseException) -> str:
    if isinstance(exc, RecursionError):
        return "nested too deeply"
    text = str(exc)
    return text if len(text) <= 200 else text[:200] + "..."


def read_user_json(path: PathLike, *, what: str, hint: str = "") -> Any:
    """The JSON value in a user file (:func:`read_user_file` then :func:`decode_json`)."""
    return decode_json(read_user_file(path, what=what, hint=hint), what=what, path=path)


def read_user_jsonl(path: PathLike, *, what: str) -> list[dict[str, Any]]:
    """The objects of a JSON-lines file, one per non-blank line.

    Raises:
        FormatError: unreadable, not UTF-8, a line that is not JSON or not an object (the
            message names ``path:line``).
    """
    text = read_user_text(path, what=what)
    rows: list[dict[str, Any]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except (ValueError, RecursionError) as exc:
            raise FormatError(f"{what} {path}:{lineno}: invalid JSON line: {_short(exc)}") from exc
        if not isinstance(obj, dict):
            raise FormatError(
                f"{what} {path}:{lineno}: expected an object, found {_short_repr(obj)}"
            )
        rows.append(obj)
    return rows


def _short_repr(obj: Any) -> str:
    text = repr(obj)
    return text if len(text) <= 80 else text[:80] + "..."


def open_parquet(
    path: PathLike, *, what: str, episode: int | None = None, memory_map: bool = False
) -> pq.ParquetFile:
    """Open a parquet file (its footer is read); see :func:`guarded` for the errors."""
    import pyarrow.parquet as pq

    _check(path, what, episode, "")
    with guarded(path, what=what, episode=episode):
        return pq.ParquetFile(path, memory_map=memory_map)


def read_parquet_metadata(
    path: PathLike, *, what: str, episode: int | None = None
) -> pq.FileMetaData:
    """The footer of a parquet file; see :func:`guarded` for the errors."""
    import pyarrow.parquet as pq

    _check(path, what, episode, "")
    with guarded(path, what=what, episode=episode):
        return pq.read_metadata(path)


def read_parquet_table(
    path: PathLike,
    *,
    what: str,
    columns: list[str] | None = None,
    episode: int | None = None,
) -> pa.Table:
    """A whole parquet file as a table (only ``columns`` when given); see :func:`guarded`."""
    pf = open_parquet(path, what=what, episode=episode)
    try:
        with guarded(path, what=what, episode=episode):
            return pf.read(columns=columns)
    finally:
        pf.close()
