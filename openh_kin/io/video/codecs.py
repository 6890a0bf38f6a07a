"""Encoders, containers and frame rates: what a video is coded with, checked once.

:func:`resolve_encoder` picks the encoder this PyAV build has for a codec name (SVT-AV1, else
libaom; x264, else OpenH264); :func:`exact_rate` turns a frame rate into the exact
:class:`~fractions.Fraction` the writer uses as its time base; the argument checks here raise
:class:`~openh_kin.errors.ArgumentError` (also a ``VideoError``, as before).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
from av.codec import Codec

from openh_kin.errors import VideoError
from openh_kin.io._errors import VideoArgumentError

__all__ = [
    "CONTAINER_FORMATS",
    "DEFAULT_CODEC",
    "DEFAULT_GOP",
    "DEFAULT_PRESET",
    "DEFAULT_QUALITY",
    "FF_QP2LAMBDA",
    "check_fps",
    "container_format",
    "exact_rate",
    "positive_int",
    "resolve_encoder",
]

DEFAULT_CODEC = "libsvtav1"
"""What lerobot 0.3.3 writes (AV1 via SVT-AV1); Open-H leaves are AV1 unless stated otherwise."""

_AV1_ENCODERS = ("libsvtav1", "libaom-av1")
_H264_ENCODERS = ("libx264", "libopenh264", "h264")
_FAMILIES: Mapping[str, tuple[str, ...]] = {
    "libsvtav1": _AV1_ENCODERS,
    "av1": _AV1_ENCODERS,
    "libaom-av1": ("libaom-av1", "libsvtav1"),
    "h264": _H264_ENCODERS,
    "libx264": _H264_ENCODERS,
    "libopenh264": ("libopenh264", "libx264", "h264"),
    "mpeg4": ("mpeg4",),
}
CONTAINER_FORMATS: Mapping[str, str] = {".mp4": "mp4", ".mov": "mov", ".mkv": "matroska"}
"""Muxer per file suffix."""

#: Default quality per encoder: CRF for SVT-AV1 / libaom / x264, qscale (2 best .. 31) for mpeg4.
DEFAULT_QUALITY: Mapping[str, int] = {
    "libsvtav1": 30,
    "libaom-av1": 30,
    "libx264": 23,
    "libopenh264": 23,
    "h264": 23,
    "mpeg4": 5,
}
#: Default speed preset per encoder (SVT-AV1 preset, libaom ``cpu-used``, x264 preset).
DEFAULT_PRESET: Mapping[str, int | str] = {
    "libsvtav1": 12,
    "libaom-av1": 8,
    "libx264": "ultrafast",
    "h264": "ultrafast",
}
FF_QP2LAMBDA = 118
"""FFmpeg's ``FF_QP2LAMBDA``: ``global_quality`` is the quantiser times this."""
DEFAULT_GOP = 2
"""Keyframe interval lerobot 0.3.3 uses: random access never decodes more than 2 frames."""


def _encoder_exists(name: str) -> bool:
    try:
        Codec(name, "w")
    except Exception:  # PyAV raises UnknownCodecError (a ValueError) or FFmpegError
        return False
    return True


def resolve_encoder(codec: str) -> str:
    """The encoder this PyAV build will use for ``codec``.

    ``"libsvtav1"`` and ``"av1"`` give ``libsvtav1`` (SVT-AV1, what lerobot writes), falling
    back to ``libaom-av1`` when the wheel has no SVT-AV1 (``libdav1d`` only decodes AV1, so it
    cannot stand in). ``"h264"`` gives ``libx264``, else ``libopenh264``, else whatever FFmpeg
    registers as the h264 encoder. ``"mpeg4"`` is FFmpeg's native MPEG-4 part 2 encoder (no
    external library; the cheapest option).

    Raises:
        ArgumentError: ``codec`` is not one of those names (also a ``VideoError``, as before).
        VideoError: No encoder of its family exists in this PyAV build (the message lists what
            is available).
    """
    family = _FAMILIES.get(codec)
    if family is None:
        raise VideoArgumentError(
            f"unsupported video codec {codec!r}; use one of {sorted(_FAMILIES)} "
            "(AV1: 'libsvtav1', H.264: 'h264', MPEG-4 part 2: 'mpeg4')"
        )
    for name in family:
        if _encoder_exists(name):
            return Codec(name, "w").name if name == "h264" else name
    have = sorted(n for n in _FAMILIES if _encoder_exists(n))
    raise VideoError(
        f"this PyAV build (av {av.__version__}) has no encoder for {codec!r} (tried "
        f"{', '.join(family)}); encoders available here: {have}. Install a PyAV wheel built "
        "with SVT-AV1 / x264 (the PyPI wheels are), or pick another codec"
    )


def exact_rate(fps: float | Fraction, where: str) -> Fraction:
    """``fps`` as an exact small Fraction (30.0 -> 30, 29.97002997 -> 30000/1001).

    Args:
        fps: Frames per second (int, float or Fraction), positive and finite.
        where: Names the caller in messages, e.g. ``"VideoWriter(out.mp4)"``.

    Raises:
        ArgumentError: ``fps`` is not a positive finite number, or has no rational form with a
            denominator up to 10^7 (also a ``VideoError``, as before).
    """
    if isinstance(fps, bool) or not isinstance(fps, (int, float, Fraction)):
        raise VideoArgumentError(f"{where}: fps must be a number, got {fps!r}")
    if not math.isfinite(float(fps)) or fps <= 0:
        raise VideoArgumentError(f"{where}: fps must be a positive finite number, got {fps!r}")
    if isinstance(fps, Fraction):
        return fps
    # Small denominators keep the mp4 time scale small; 1e-10 relative error keeps frame
    # 10^6 within 1e-4 s / 300 of i / fps.
    for limit in (100_000, 10_000_000):
        rate = Fraction(fps).limit_denominator(limit)
        if abs(float(rate) - float(fps)) <= 1e-10 * float(fps):
            return rate
    raise VideoArgumentError(
        f"{where}: fps={fps!r} has no exact rational form with a denominator up to 10^7; "
        "round it (e.g. 30.0, 29.97 as 30000/1001)"
    )


def check_fps(fps: float, where: str) -> float:
    """``fps`` as a float after checking it is a positive finite number.

    Raises:
        ArgumentError: it is not (also a ``VideoError``, as before).
    """
    if isinstance(fps, bool) or not isinstance(fps, (int, float, Fraction)):
        raise VideoArgumentError(f"{where}: fps must be a number, got {fps!r}")
    value = float(fps)
    if not math.isfinite(value) or value <= 0:
        raise VideoArgumentError(f"{where}: fps must be a positive finite number, got {fps!r}")
    return value


def positive_int(value: Any, name: str, where: str) -> int:
    """``value`` as an int after checking it is a positive integer (not a bool).

    Raises:
        ArgumentError: it is not (also a ``VideoError``, as before).
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise VideoArgumentError(f"{where}: {name} must be a positive integer, got {value!r}")
    return int(value)


def container_format(path: Path, where: str) -> str:
    """The FFmpeg muxer for ``path``'s suffix (``.mp4`` -> ``"mp4"``).

    Raises:
        ArgumentError: the suffix is not ``.mp4``, ``.mov`` or ``.mkv`` (also a ``VideoError``).
    """
    fmt_name = CONTAINER_FORMATS.get(path.suffix.lower())
    if fmt_name is None:
        raise VideoArgumentError(
            f"{where}: unsupported file suffix {path.suffix!r}; use one of "
            f"{sorted(CONTAINER_FORMATS)} (LeRobot uses .mp4)"
        )
    return fmt_name
