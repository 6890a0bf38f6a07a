"""The two files of the sync stage, with their readers and writers.

Offsets (``openh_kin.sync.offsets``) and retained intervals (``openh_kin.sync.retained``).

Offsets file (JSON, provenance header, then)::

    {"summary": {...},
     "episodes": {key: {"offset_frames": int, "offset_subframe": float, "offset_s": float,
                        "status": "estimated" | "released" | "rejected", "reason": str,
                        "cv_error_at_offset": float | null, "cv_error_at_zero": float | null,
                        "frames_used": int,
                        "curve": {"offsets": [...], "cv_error": [... | null]}}}}

Retained file (JSON, provenance header, then)::

    {"summary": {...},
     "retained": {key: [[start, stop], ...]},       # half-open video-frame rows kept
     "dropped": {key: [{"start", "stop", "reason"}, ...]},
     "offsets": {key: float}}                       # the offset the review was made at

``retained`` is exactly the "retained intervals" form of an episode manifest
(:func:`openh_kin.cohorts.load_manifest`), so the file can be passed as a cohort's
``episode_manifest`` and splits count frames from the retained rows.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from openh_kin.errors import FormatError
from openh_kin.files import Schema, validate_model

__all__ = [
    "OFFSETS_SCHEMA",
    "RETAINED_SCHEMA",
    "STATUSES",
    "DroppedRange",
    "OffsetRecord",
    "RetainedFile",
    "load_offsets",
    "load_retained",
    "read_retained",
    "write_offsets",
    "write_retained",
]

OFFSETS_SCHEMA = Schema("openh_kin.sync.offsets", 1)
"""Schema of the offsets file written by ``openh-sync estimate``."""
RETAINED_SCHEMA = Schema("openh_kin.sync.retained", 1)
"""Schema of the retained-interval manifest written by ``openh-sync review``."""

STATUSES: tuple[str, ...] = ("estimated", "released", "rejected")
"""``estimated``: the offset passed the confidence test; ``released``: the released pairing
(offset 0) is kept, with the reason; ``rejected``: the episode could not be read or scored."""


def _none_if_nan(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


@dataclass(frozen=True)
class OffsetRecord:
    """One episode's entry of the offsets file.

    Attributes:
        offset_frames: Integer offset (frames; the argmin of the CV curve when estimated, 0
            otherwise).
        offset_subframe: Sub-frame refinement of the offset (frames; ``offset_frames`` plus the
            parabola vertex through the neighbours; equal to ``offset_frames`` when not refined).
        offset_s: ``offset_subframe / fps`` in seconds.
        status: ``"estimated"``, ``"released"`` or ``"rejected"``.
        reason: Why: the confidence test passed or which test failed (``"too_few_frames"``,
            ``"flat_curve"``, ``"boundary_minimum"``, ``"ambiguous_minimum"``...), a cohort
            using released pairings, or the error that stopped the episode.
        cv_error_at_offset: Blocked-CV error (mean squared normalised-image error) at
            ``offset_frames``, ``None`` when not scored.
        cv_error_at_zero: The same at offset 0, ``None`` when not scored.
        frames_used: Landmark frames scored (the same set for every candidate offset).
        curve_offsets: Candidate offsets scored (frames).
        curve_cv_error: CV error at each candidate (NaN where none could be computed).
    """

    offset_frames: int
    offset_subframe: float
    offset_s: float
    status: str
    reason: str
    cv_error_at_offset: float | None
    cv_error_at_zero: float | None
    frames_used: int
    curve_offsets: tuple[float, ...] = ()
    curve_cv_error: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise FormatError(f"offset status {self.status!r} is not one of {STATUSES}")
        if len(self.curve_offsets) != len(self.curve_cv_error):
            raise FormatError(
                f"curve has {len(self.curve_offsets)} offsets but {len(self.curve_cv_error)} errors"
            )

    @property
    def applied_offset(self) -> float:
        """The offset :func:`~openh_kin.sync.apply_offsets` should use.

        ``offset_subframe`` when estimated, else ``0.0`` (the released pairing).
        """
        return float(self.offset_subframe) if self.status == "estimated" else 0.0

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (non-finite numbers as ``null``)."""
        return {
            "offset_frames": int(self.offset_frames),
            "offset_subframe": float(self.offset_subframe),
            "offset_s": float(self.offset_s),
            "status": self.status,
            "reason": self.reason,
            "cv_error_at_offset": _none_if_nan(self.cv_error_at_offset),
            "cv_error_at_zero": _none_if_nan(self.cv_error_at_zero),
            "frames_used": int(self.frames_used),
            "curve": {
                "offsets": [float(x) for x in self.curve_offsets],
                "cv_error": [_none_if_nan(x) for x in self.curve_cv_error],
            },
        }


class _Curve(BaseModel):
    model_config = ConfigDict(extra="forbid")
    offsets: list[float]
    cv_error: list[float | None]


class _OffsetEntry(BaseModel):
    model_config = ConfigDict(extra="allow")
    offset_frames: int
    offset_subframe: float
    offset_s: float
    status: Literal["estimated", "released", "rejected"]
    reason: str
    cv_error_at_offset: float | None
    cv_error_at_zero: float | None
    frames_used: int = Field(ge=0)
    curve: _Curve


class _OffsetsFile(BaseModel):
    model_config = ConfigDict(extra="allow")
    episodes: dict[str, _OffsetEntry]


def load_offsets(path: str | os.PathLike[str]) -> dict[str, OffsetRecord]:
    """Read an offsets file: ``{episode_key: OffsetRecord}``.

    Raises:
        DatasetNotFoundError: The file does not exist.
        FormatError: Wrong schema or version, or an entry that does not validate (the message
            names the key and field).
    """
    obj = OFFSETS_SCHEMA.read_json(path)
    model = validate_model(_OffsetsFile, obj, where=str(path))
    out: dict[str, OffsetRecord] = {}
    for key, e in model.episodes.items():
        if len(e.curve.offsets) != len(e.curve.cv_error):
            raise FormatError(
                f"{path}: episode {key}: curve has {len(e.curve.offsets)} offsets and "
                f"{len(e.curve.cv_error)} errors; regenerate it with openh-sync estimate"
            )
        out[key] = OffsetRecord(
            offset_frames=e.offset_frames,
            offset_subframe=e.offset_subframe,
            offset_s=e.offset_s,
            status=e.status,
            reason=e.reason,
            cv_error_at_offset=e.cv_error_at_offset,
            cv_error_at_zero=e.cv_error_at_zero,
            frames_used=e.frames_used,
            curve_offsets=tuple(e.curve.offsets),
            curve_cv_error=tuple(math.nan if x is None else x for x in e.curve.cv_error),
        )
    return out


def write_offsets(
    path: str | os.PathLike[str],
    records: Mapping[str, OffsetRecord],
    *,
    parameters: Mapping[str, Any] | None = None,
    inputs: Mapping[str, Any] | None = None,
    summary: Mapping[str, Any] | None = None,
    force: bool = False,
) -> Path:
    """Write an offsets file atomically (keys sorted; never over a file unless ``force``)."""
    payload = {
        "summary": dict(summary or {}),
        "episodes": {k: records[k].to_dict() for k in sorted(records)},
    }
    return OFFSETS_SCHEMA.write_json(
        path, payload, parameters=parameters, inputs=inputs, force=force
    )


@dataclass(frozen=True)
class DroppedRange:
    """A dropped ``[start, stop)`` range of video-frame rows and why it was dropped."""

    start: int
    stop: int
    reason: str

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        return {"start": int(self.start), "stop": int(self.stop), "reason": self.reason}


class _Dropped(BaseModel):
    model_config = ConfigDict(extra="forbid")
    start: int = Field(ge=0)
    stop: int = Field(ge=0)
    reason: str


class _RetainedFile(BaseModel):
    model_config = ConfigDict(extra="allow")
    retained: dict[str, list[tuple[int, int]]]
    dropped: dict[str, list[_Dropped]] = Field(default_factory=dict)
    offsets: dict[str, float] = Field(default_factory=dict)


@dataclass(frozen=True)
class RetainedFile:
    """A retained-interval manifest as read (:func:`read_retained`).

    Attributes:
        retained: ``{key: ((start, stop), ...)}`` half-open video-frame rows kept.
        dropped: ``{key: (DroppedRange, ...)}``.
        offsets: ``{key: offset}`` the review was made at.
        header: The provenance header and summary (``parameters``, ``inputs``, ``summary``).
    """

    retained: dict[str, tuple[tuple[int, int], ...]]
    dropped: dict[str, tuple[DroppedRange, ...]]
    offsets: dict[str, float]
    header: dict[str, Any]


def read_retained(path: str | os.PathLike[str]) -> RetainedFile:
    """Read a retained-interval manifest with its dropped ranges and reasons.

    Raises:
        DatasetNotFoundError: The file does not exist.
        FormatError: Wrong schema, a range that is not ``0 <= start < stop``, or overlapping
            ranges (the message names the key).
    """
    obj = RETAINED_SCHEMA.read_json(path)
    model = validate_model(_RetainedFile, obj, where=str(path))
    retained: dict[str, tuple[tuple[int, int], ...]] = {}
    for key, runs in model.retained.items():
        ordered = sorted((int(a), int(b)) for a, b in runs)
        for a, b in ordered:
            if not 0 <= a < b:
                raise FormatError(
                    f"{path}: episode {key}: retained range [{a}, {b}) is not 0 <= start < stop"
                )
        for (_, b), (c, _) in itertools.pairwise(ordered):
            if c < b:
                raise FormatError(f"{path}: episode {key}: retained ranges {ordered} overlap")
        retained[key] = tuple(ordered)
    dropped = {
        k: tuple(DroppedRange(d.start, d.stop, d.reason) for d in v)
        for k, v in model.dropped.items()
    }
    header = {k: obj.get(k) for k in ("parameters", "inputs", "summary", "openh_kin_version")}
    return RetainedFile(retained, dropped, dict(model.offsets), header)


def load_retained(path: str | os.PathLike[str]) -> dict[str, tuple[tuple[int, int], ...]]:
    """Read a retained-interval manifest: ``{key: ((start, stop), ...)}`` video-frame rows.

    An episode with nothing retained maps to ``()``.
    """
    return read_retained(path).retained


def write_retained(
    path: str | os.PathLike[str],
    retained: Mapping[str, tuple[tuple[int, int], ...]],
    *,
    dropped: Mapping[str, tuple[DroppedRange, ...]] | None = None,
    offsets: Mapping[str, float] | None = None,
    parameters: Mapping[str, Any] | None = None,
    inputs: Mapping[str, Any] | None = None,
    summary: Mapping[str, Any] | None = None,
    force: bool = False,
) -> Path:
    """Write a retained-interval manifest atomically (see the module docstring)."""
    dropped = dropped or {}
    offsets = offsets or {}
    payload = {
        "summary": dict(summary or {}),
        "retained": {k: [[int(a), int(b)] for a, b in retained[k]] for k in sorted(retained)},
        "dropped": {k: [d.to_dict() for d in dropped[k]] for k in sorted(dropped)},
        "offsets": {k: float(offsets[k]) for k in sorted(offsets)},
    }
    return RETAINED_SCHEMA.write_json(
        path, payload, parameters=parameters, inputs=inputs, force=force
    )
