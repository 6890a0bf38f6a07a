"""One registry of the reconstruction models that ``openh-kin train`` / ``predict`` build.

Every model follows one contract: ``forward(x, timestamp_s, pair_mask, pad_mask, quat_v, jaw_v)``
(shapes of :meth:`openh_kin.models.reference.ReferenceNetwork.forward`) returns an object with
``.position`` ``(B, A, T, 3)`` standardised, ``.quat_xyzw`` ``(B, A, T, 4)`` unit and ``.jaw``
``(B, A, T)`` standardised; the proposed network's output
(:class:`~openh_kin.models.reference.ReferenceOutput`) also carries its heads.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from torch import nn

from openh_kin.errors import ArgumentError
from openh_kin.models.reference import ReferenceConfig, ReferenceNetwork, ReferenceStats

__all__ = ["MODEL_NAMES", "build_model"]

MODEL_NAMES: tuple[str, ...] = ("proposed",)
"""Names ``build_model`` accepts (``--model``)."""


def build_model(
    name: str, stats: ReferenceStats, config_overrides: dict[str, Any] | None = None
) -> nn.Module:
    """The model ``name`` with training statistics ``stats``.

    Args:
        name: One of :data:`MODEL_NAMES`.
        stats: Training statistics.
        config_overrides: :class:`~openh_kin.models.reference.ReferenceConfig` fields to change
            (e.g. smaller sizes in tests).

    Raises:
        ArgumentError: an unknown name or configuration field.
    """
    if name not in MODEL_NAMES:
        raise ArgumentError(f"unknown model {name!r}; choose one of {', '.join(MODEL_NAMES)}")
    over = dict(config_overrides or {})
    known = {f.name for f in fields(ReferenceConfig)}
    bad = sorted(set(over) - known)
    if bad:
        raise ArgumentError(
            f"model {name!r}: unknown configuration fields {bad}; known: {sorted(known)}"
        )
    for k, v in over.items():
        if isinstance(v, list):
            over[k] = tuple(v)
    return ReferenceNetwork(stats, ReferenceConfig(**over))
