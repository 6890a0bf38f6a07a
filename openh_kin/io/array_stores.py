"""HDF5 stores of per-frame arrays keyed by episode: backbone features and stage-1 visual outputs.

Two stores on the generic base :mod:`openh_kin.io.h5_store` (shared with the landmark store,
:mod:`openh_kin.io.stores`; :class:`ArrayStore` and :class:`ArrayStoreWriter` are re-exported
here): one HDF5 file, root attributes = the provenance header
(:meth:`openh_kin.files.Schema.h5_attrs`), one group per episode key (``<leaf>/episode_NNNNNN``)
with attributes ``frames`` (``T``) and ``complete`` (true once every dataset is written and
flushed), datasets with Fletcher-32 checksums, the file created atomically and episodes added in
place, so a crash leaves every finished episode readable and a resumed writer redoes only the
unfinished one.

``openh_kin.stores.features`` version 1 (:class:`FeatureStore`, written by
``openh-kin features``), per episode:

============ ===================== ==========================================================
dataset      shape, dtype          content
============ ===================== ==========================================================
``features`` (T, h, w, 128) f2     frozen backbone patch grid after the fixed Gaussian
                                   projection (row ``i`` of the grid is the image's ``i``-th
                                   band from the top, column ``j`` from the left)
============ ===================== ==========================================================

Root ``parameters`` hold ``backbone``, ``weights_id``, ``weights_hash``, ``projection_seed``,
``projection_dim``, ``image_size`` ``[H, W]`` (pixels fed to the backbone), ``patch_size``,
``grid`` ``[h, w]`` and ``compute_dtype``.

``openh_kin.stores.visual`` version 1 (:class:`VisualStore`, written by stage-1 training,
:mod:`openh_kin.train.stage1`), per episode and arm (``psm1``, ``psm2``):

====================== ============== ======================================================
dataset                shape, dtype   content
====================== ============== ======================================================
``x_app``              (T, 2, 128) f4 appearance descriptor ``x^app`` of the visual network
``quat_xyzw``          (T, 2, 4) f4   orientation estimate ``q^v`` (unit, scalar last)
``jaw_rad``            (T, 2) f4      jaw estimate ``a^v`` in radians
``position_centered_m`` (T, 2, 3) f4  position estimate in metres, relative to the episode's
                                      mean position (the regressors predict centred targets)
====================== ============== ======================================================
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from openh_kin.errors import FormatError
from openh_kin.files import Schema
from openh_kin.io.h5_store import ArrayStore, ArrayStoreWriter

__all__ = [
    "FEATURES_SCHEMA",
    "VISUAL_SCHEMA",
    "ArrayStore",
    "ArrayStoreWriter",
    "FeatureStore",
    "FeatureStoreWriter",
    "VisualStore",
    "VisualStoreWriter",
]

FEATURES_SCHEMA = Schema("openh_kin.stores.features", 1)
"""Schema of the backbone feature store."""

VISUAL_SCHEMA = Schema("openh_kin.stores.visual", 1)
"""Schema of the stage-1 visual store (``x^app``, ``q^v``, ``a^v``)."""


def _grid(parameters: Mapping[str, Any], where: str) -> tuple[int, int, int]:
    try:
        h, w = (int(v) for v in parameters["grid"])
        d = int(parameters["projection_dim"])
    except (KeyError, TypeError, ValueError):
        raise FormatError(
            f"{where}: parameters lack 'grid' [h, w] and 'projection_dim'; not a features store "
            "written by openh-kin features"
        ) from None
    return h, w, d


class FeatureStore(ArrayStore):
    """Backbone features (``openh_kin.stores.features`` v1): ``episode(key)["features"]``.

    ``features`` is ``(T, h, w, 128)`` float16 (see the module docstring); :attr:`grid` is
    ``(h, w)``.
    """

    schema = FEATURES_SCHEMA
    arrays = ("features",)
    dtypes: ClassVar[Mapping[str, np.dtype[Any]]] = {"features": np.dtype(np.float16)}
    tool = "`openh-kin features`"

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(path)
        self._shape = _grid(self.parameters, str(self.path))

    @property
    def grid(self) -> tuple[int, int]:
        """``(h, w)`` patch rows and columns."""
        return self._shape[0], self._shape[1]

    @property
    def dim(self) -> int:
        """Feature channels after the projection (128)."""
        return self._shape[2]

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:  # noqa: D102
        return {"features": self._shape}


class FeatureStoreWriter(ArrayStoreWriter):
    """Writer of :class:`FeatureStore` files.

    ``parameters`` must hold ``grid`` ``[h, w]`` and ``projection_dim``.
    """

    reader = FeatureStore

    def __init__(self, path: str | os.PathLike[str], **kw: Any) -> None:
        self._shape = _grid(kw.get("parameters", {}), str(path))
        super().__init__(path, **kw)

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:  # noqa: D102
        return {"features": self._shape}


_VISUAL_TRAILING: dict[str, tuple[int, ...]] = {
    "x_app": (2, 128),
    "quat_xyzw": (2, 4),
    "jaw_rad": (2,),
    "position_centered_m": (2, 3),
}


class VisualStore(ArrayStore):
    """Stage-1 outputs (``openh_kin.stores.visual`` v1), each ``(T, 2, ...)`` float32.

    ``x_app`` (128), ``quat_xyzw`` (``q^v``), ``jaw_rad`` (``a^v``), ``position_centered_m``.
    """

    schema = VISUAL_SCHEMA
    arrays = tuple(_VISUAL_TRAILING)
    dtypes: ClassVar[Mapping[str, np.dtype[Any]]] = {
        k: np.dtype(np.float32) for k in _VISUAL_TRAILING
    }
    tool = "openh_kin.train.stage1.train_stage1"

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:  # noqa: D102
        return dict(_VISUAL_TRAILING)


class VisualStoreWriter(ArrayStoreWriter):
    """Writer of :class:`VisualStore` files."""

    reader = VisualStore

    def trailing_shapes(self) -> dict[str, tuple[int, ...]]:  # noqa: D102
        return dict(_VISUAL_TRAILING)


def keys_digest(keys: Sequence[str]) -> str:
    """``sha256:`` of the sorted keys, one per line (shard bookkeeping)."""
    import hashlib

    h = hashlib.sha256()
    for k in sorted(keys):
        h.update(k.encode("utf-8") + b"\n")
    return "sha256:" + h.hexdigest()
