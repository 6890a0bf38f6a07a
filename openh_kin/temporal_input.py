"""The temporal network's input ``x_t = [x^app; x^mask; x^depth]`` in R^215, per arm and frame.

The paper (Method, "Monocular depth"): appearance (128, stage-1 visual store), mask geometry (46)
and depth (41, both from the landmark store) form the temporal input; missing entries are
imputed and features normalised with training statistics.

:class:`~openh_kin.dataset.OpenHKinematics` built with ``stores=[landmarks.h5, visual.h5]``
already imputes (training mean) and standardises (training mean and standard deviation, fitted
on the fold's training partition only) every store feature into its ``features`` field
``(2, T, F)`` with ``features_available``; :func:`temporal_input` selects the 215 entries of
``x`` from it by name, in the paper's order:

* ``app.000`` ... ``app.127`` (``x^app``),
* ``mask.<name>`` for ``perception.MASK_DESC_NAMES`` (``x^mask``, 46),
* ``depth.<name>`` for ``perception.DEPTH_DESC_NAMES`` (``x^depth``, 41).

Use :func:`with_temporal_input` to make a dataset's samples carry ``x`` ``(2, T, 215)`` and
``x_available`` ``(2, T, 215)`` bool (false where the entry was imputed), and
:func:`collate_temporal` to batch them (padding like the dataset's ``collate``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from openh_kin.errors import ArgumentError

__all__ = [
    "ARM_TIME_FIELDS",
    "X_DIM",
    "TemporalInput",
    "collate_temporal",
    "temporal_input",
    "with_temporal_input",
    "x_feature_names",
    "x_indices",
]

X_DIM = 215
"""Entries of ``x_t``: 128 appearance + 46 mask + 41 depth."""

ARM_TIME_FIELDS: tuple[str, ...] = ("x", "x_available", "x_app", "q_v", "a_v")
"""Fields ``(2, T, ...)`` this module and the visual store kind add (padded by
:func:`collate_temporal`; the dataset's ``collate`` does not know them yet)."""


def x_feature_names() -> tuple[str, ...]:
    """The 215 feature names of ``x`` in order (module docstring)."""
    from openh_kin.io.landmark_layout import DEPTH_DESC_NAMES, MASK_DESC_NAMES

    return (
        tuple(f"app.{i:03d}" for i in range(128))
        + tuple(f"mask.{n}" for n in MASK_DESC_NAMES)
        + tuple(f"depth.{n}" for n in DEPTH_DESC_NAMES)
    )


def x_indices(feature_names: Sequence[str]) -> np.ndarray:
    """``(215,)`` positions of ``x``'s entries in a dataset's ``feature_names``.

    Raises:
        ArgumentError: a name is missing (the dataset lacks the landmark or the visual store).
    """
    where = {n: i for i, n in enumerate(feature_names)}
    names = x_feature_names()
    missing = [n for n in names if n not in where]
    if missing:
        need = sorted(
            {
                "visual store (stage 1)" if n.startswith("app.") else "landmark store"
                for n in missing
            }
        )
        raise ArgumentError(
            f"the 215-d input needs {len(missing)} features the dataset does not have (e.g. "
            f"{missing[0]!r}); pass stores=[landmarks.h5, visual.h5] (missing: {', '.join(need)})"
        )
    return np.array([where[n] for n in names], dtype=np.int64)


def temporal_input(
    features: Any, features_available: Any, feature_names: Sequence[str]
) -> tuple[Any, Any]:
    """``(x (..., 215), x_available (..., 215))`` from standardised ``features (..., F)``.

    Works on numpy arrays and torch tensors (samples ``(2, T, F)`` or batches ``(B, 2, T, F)``).
    """
    idx = x_indices(feature_names)
    if isinstance(features, torch.Tensor):
        t = torch.from_numpy(idx).to(features.device)
        return features.index_select(-1, t), features_available.index_select(-1, t)
    return np.take(features, idx, axis=-1), np.take(features_available, idx, axis=-1)


class TemporalInput:
    """Sample transform adding ``x`` and ``x_available`` (picklable; DataLoader workers).

    Args:
        feature_names: The dataset's ``feature_names``.
        inner: A transform to run afterwards (the dataset's previous one).
    """

    def __init__(
        self,
        feature_names: Sequence[str],
        inner: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    ) -> None:
        self.feature_names = tuple(feature_names)
        self.indices = x_indices(self.feature_names)
        self.inner = inner

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        """``sample`` with ``x`` ``(2, T, 215)`` and ``x_available`` ``(2, T, 215)``."""
        if "features" not in sample:
            raise ArgumentError(
                "the 215-d input needs standardised features: build the dataset with "
                "normalize=True and stores=[landmarks.h5, visual.h5]"
            )
        t = torch.from_numpy(self.indices)
        sample["x"] = sample["features"].index_select(-1, t)
        sample["x_available"] = sample["features_available"].index_select(-1, t)
        return self.inner(sample) if self.inner is not None else sample


def with_temporal_input(ds: Any) -> Any:
    """Make ``ds`` (an ``OpenHKinematics``) add ``x`` and ``x_available`` to every sample.

    The dataset's own transform (if any) runs after. Returns ``ds``.
    """
    if not isinstance(ds.transform, TemporalInput):
        ds.transform = TemporalInput(ds.feature_names, ds.transform)
    return ds


def collate_temporal(batch: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``OpenHKinematics.collate`` for samples with ``x`` and the visual store's fields.

    Pads the :data:`ARM_TIME_FIELDS` along time to ``(B, 2, T_max, ...)`` with 0 (false for
    ``x_available``), like the dataset's own arm fields, and collates the rest with the
    dataset's ``collate`` (``pad_mask`` true = real frame).
    """
    from openh_kin.dataset import collate

    rest = [{k: v for k, v in s.items() if k not in ARM_TIME_FIELDS} for s in batch]
    out = collate(rest)
    t_max = int(out["pad_mask"].shape[1])
    for name in ARM_TIME_FIELDS:
        if name not in batch[0]:
            continue
        vals = [s[name] for s in batch]
        pad = torch.zeros(
            (len(vals), vals[0].shape[0], t_max, *vals[0].shape[2:]), dtype=vals[0].dtype
        )
        for i, v in enumerate(vals):
            pad[i, :, : v.shape[1]] = v
        out[name] = pad
    return out
