"""Exceptions raised by openh-kin.

Every error is an :class:`OpenHError` and also subclasses the builtin a caller would
naturally catch (``FileNotFoundError``, ``ValueError``, ...). Messages name the file, the
episode, the value found and what to do about it. The CLI turns an ``OpenHError`` into one
line on stderr and exit status 1.
"""

from __future__ import annotations

__all__ = [
    "DatasetNotFoundError",
    "FormatError",
    "OpenHError",
    "OutputExistsError",
    "RepairError",
    "SolverError",
    "SplitError",
    "SyncError",
    "VideoError",
]


class OpenHError(Exception):
    """Base class of every error openh-kin raises on purpose."""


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
