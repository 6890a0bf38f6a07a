"""Argument errors of :mod:`openh_kin.io` that keep the class they had before the error policy.

Bad arguments raise :class:`~openh_kin.errors.ArgumentError` everywhere in openh-kin. Some io
functions raised :class:`~openh_kin.errors.VideoError` or :class:`~openh_kin.errors.FormatError`
for them before; their errors are these subclasses of both, so an ``except VideoError`` or
``except FormatError`` written against the old behaviour still catches them (for one minor
version; catch ``ArgumentError``).
"""

from __future__ import annotations

from openh_kin.errors import ArgumentError, FormatError, VideoError

__all__ = ["LeafArgumentError", "VideoArgumentError"]


class VideoArgumentError(ArgumentError, VideoError):
    """A bad argument to a video function (also a ``VideoError``, as it was before)."""


class LeafArgumentError(ArgumentError, FormatError):
    """A bad argument to the leaf writer or metadata helpers (also a ``FormatError``, as before)."""
