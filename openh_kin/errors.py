"""Exceptions raised by openh-kin.

Every error is an :class:`OpenHError` and also subclasses the builtin a caller would
naturally catch (``FileNotFoundError``, ``ValueError``, ...). Messages name the file, the
episode, the value found and what to do about it. The CLI turns an ``OpenHError`` into one
line on stderr and exit status 1.
"""

from __future__ import annotations

__all__ = [
    "ArgumentError",
    "DatasetNotFoundError",
    "FormatError",
    "MissingDependencyError",
    "OpenHError",
    "OutputError",
    "OutputExistsError",
    "RepairError",
    "SolverError",
    "SplitError",
    "SyncError",
    "VideoError",
]


class OpenHError(Exception):
    """Base class of every error openh-kin raises on purpose."""


class ArgumentError(OpenHError, ValueError):
    """An argument given by the caller (a function argument or a CLI option) is not usable.

    File content that is wrong is a :class:`FormatError` instead; this class is for values the
    caller passed, so the message names the argument, the value and the accepted range.
    """


class MissingDependencyError(OpenHError, ImportError):
    """An optional dependency is not installed; the message names the extra that brings it.

    Build it with :meth:`for_extra` so every message reads the same.
    """

    @classmethod
    def for_extra(cls, package: str, extra: str, purpose: str) -> MissingDependencyError:
        """``MissingDependencyError`` for ``package`` (installed by ``openh-kin[extra]``)."""
        return cls(
            f"{purpose} needs the optional package {package!r}, which is not installed; "
            f"install it with: pip install 'openh-kin[{extra}]'"
        )


class DatasetNotFoundError(OpenHError, FileNotFoundError):
    """A leaf, file or episode the caller asked for does not exist on disk."""


class FormatError(OpenHError, ValueError):
    """A file exists but its content does not follow the format we read."""


class RepairError(FormatError):
    """A defect that the reader could repair, raised because ``strict=True`` was given."""


class VideoError(OpenHError, ValueError):
    """A video cannot be decoded, or its frames do not match the episode's rows."""


class SyncError(OpenHError, ValueError):
    """Video-to-kinematics offsets cannot be estimated or do not fit the data."""


class SplitError(OpenHError, ValueError):
    """Folds cannot be made, or a splits file does not match the data or its checksum."""


class SolverError(OpenHError, ValueError):
    """A linear system is not positive definite (or otherwise cannot be solved)."""


class OutputExistsError(OpenHError, FileExistsError):
    """An output file already exists and ``force`` was not given."""


class OutputError(OpenHError, OSError):
    """An output cannot be written: a read-only folder, a directory in the way, a full disk."""
