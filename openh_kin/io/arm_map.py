"""Where each arm's position, quaternion and jaw live in a leaf's columns.

An :class:`ArmMap` names, for ``psm1`` and ``psm2``, the column and element of every
component. The reader finds it from the leaf's feature names or ``meta/modality.json``
(:func:`openh_kin.io.arm_locate.locate_arms`); where they say nothing it is passed explicitly,
as a dict or an arm-map JSON file (:meth:`ArmMap.from_json`, validated by a pydantic model so an
error names the file, the field and the value; a file written by :meth:`ArmMap.to_json` carries
the ``openh_kin.arm_map`` provenance header, a hand-written one needs none).

Convention: a quaternion field lists its elements *as stored*; ``order`` says which component
each stored element is (``"xyzw"`` or ``"wxyz"``, any permutation of those letters is
accepted). Readers convert to scalar-last ``xyzw``. ``scale`` converts stored units to SI
(metres, radians); JHU leaves are SI already (scale 1).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.episode import ARMS
from openh_kin.errors import FormatError
from openh_kin.files import Schema, validate_model
from openh_kin.io.leaf_meta import FeatureSpec

__all__ = ["ARM_MAP_SCHEMA", "OVERRIDE_HINT", "ArmMap", "ArmSource", "FieldRef"]

ARM_MAP_SCHEMA = Schema("openh_kin.arm_map", 1)
"""The arm-map file written by :meth:`ArmMap.to_json`; hand-written files need no header."""
ARM_MAP_FORMAT_HINT = "the arm-map format is in docs/formats.md 'ArmMap override'"

OVERRIDE_HINT = (
    "pass quat_order='xyzw' or 'wxyz' to LeafReader (or --quat-order to openh-kin inspect) when "
    "only the quaternion order is unknown, or a full mapping with "
    "arm_map=ArmMap.from_json('arm_map.json') (--arm-map), format in docs/formats.md "
    "'ArmMap override'"
)


@dataclass(frozen=True)
class FieldRef:
    """The stored elements of one arm quantity.

    Attributes:
        elements: ``((column, element), ...)`` in stored order; ``element`` is the position in
            the column's flattened vector, or ``None`` for a scalar column.
        scale: Multiplier from stored units to SI (metres or radians).
    """

    elements: tuple[tuple[str, int | None], ...]
    scale: float = 1.0

    @property
    def columns(self) -> tuple[str, ...]:
        """Distinct columns used, in first-use order."""
        return tuple(dict.fromkeys(c for c, _ in self.elements))

    def describe(self) -> str:
        """Short text such as ``observation.state[0:3]`` or ``a, b, c``."""
        cols = self.columns
        if len(cols) == 1 and all(e is not None for _, e in self.elements):
            idx = [int(e) for _, e in self.elements if e is not None]
            if idx == list(range(idx[0], idx[0] + len(idx))):
                body = f"{idx[0]}" if len(idx) == 1 else f"{idx[0]}:{idx[-1] + 1}"
            else:
                body = ",".join(str(i) for i in idx)
            text = f"{cols[0]}[{body}]"
        else:
            text = ", ".join(c if e is None else f"{c}[{e}]" for c, e in self.elements)
        return text if self.scale == 1.0 else f"{text} x{self.scale:g}"

    def to_dict(self) -> dict[str, Any]:
        """JSON form (see :meth:`ArmMap.from_dict`)."""
        out: dict[str, Any]
        cols = self.columns
        if len(cols) == 1 and all(e is not None for _, e in self.elements):
            out = {"column": cols[0], "index": [e for _, e in self.elements]}
        elif all(e is None for _, e in self.elements):
            out = {"columns": [c for c, _ in self.elements]}
        else:
            out = {"elements": [[c, e] for c, e in self.elements]}
        if self.scale != 1.0:
            out["scale"] = self.scale
        return out

    def gather(self, columns: Mapping[str, NDArray[Any]]) -> NDArray[np.float64]:
        """``(T, K)`` float64 of the elements from already-read 2-D column arrays, scaled."""
        parts = []
        for col, e in self.elements:
            a = columns[col]
            parts.append(a if a.ndim == 1 else a[:, 0 if e is None else e])
        out = np.stack(parts, axis=1).astype(np.float64)
        if self.scale != 1.0:
            out *= self.scale
        return out


@dataclass(frozen=True)
class ArmSource:
    """Where one arm's state is stored.

    Attributes:
        position: 3 elements in ``x, y, z`` order.
        quaternion: 4 elements in stored order.
        quat_order: The component of each stored quaternion element, e.g. ``"xyzw"``.
        jaw: 1 element (jaw angle or gripper opening).
    """

    position: FieldRef
    quaternion: FieldRef
    quat_order: str
    jaw: FieldRef

    def __post_init__(self) -> None:
        if len(self.position.elements) != 3:
            raise FormatError(f"position needs 3 elements, got {self.position.elements}")
        if len(self.quaternion.elements) != 4:
            raise FormatError(f"quaternion needs 4 elements, got {self.quaternion.elements}")
        if len(self.jaw.elements) != 1:
            raise FormatError(f"jaw needs 1 element, got {self.jaw.elements}")
        if sorted(self.quat_order) != sorted("wxyz"):
            raise FormatError(
                f"quaternion order {self.quat_order!r} must be a permutation of 'xyzw' "
                "(e.g. 'xyzw' scalar-last or 'wxyz' scalar-first)"
            )

    @property
    def to_xyzw(self) -> tuple[int, int, int, int]:
        """Stored-element positions of ``x, y, z, w``."""
        o = self.quat_order
        return (o.index("x"), o.index("y"), o.index("z"), o.index("w"))

    @property
    def columns(self) -> tuple[str, ...]:
        """Columns this arm reads."""
        return tuple(
            dict.fromkeys((*self.position.columns, *self.quaternion.columns, *self.jaw.columns))
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        q = self.quaternion.to_dict()
        q["order"] = self.quat_order
        return {"position": self.position.to_dict(), "quaternion": q, "jaw": self.jaw.to_dict()}


@dataclass(frozen=True)
class ArmMap:
    """Column mapping of both arms (``psm1``, ``psm2``).

    Attributes:
        psm1: Where PSM1's state is.
        psm2: Where PSM2's state is.
        source: ``"names"``, ``"modality.json"``, ``"layout"`` (known layout, order given) or
            ``"override"``.
    """

    psm1: ArmSource
    psm2: ArmSource
    source: str = "override"

    @property
    def arms(self) -> dict[str, ArmSource]:
        """``{"psm1": ..., "psm2": ...}``."""
        return {"psm1": self.psm1, "psm2": self.psm2}

    @property
    def columns(self) -> tuple[str, ...]:
        """Every column the map reads."""
        return tuple(dict.fromkeys((*self.psm1.columns, *self.psm2.columns)))

    @property
    def quat_order(self) -> dict[str, str]:
        """Stored quaternion order per arm."""
        return {"psm1": self.psm1.quat_order, "psm2": self.psm2.quat_order}

    def to_dict(self) -> dict[str, Any]:
        """JSON form, loadable by :meth:`from_dict`."""
        return {"psm1": self.psm1.to_dict(), "psm2": self.psm2.to_dict(), "source": self.source}

    def describe(self) -> dict[str, str]:
        """One line per arm, e.g. ``pos observation.state[0:3], quat ...[3:7] xyzw, jaw ...``."""
        return {
            arm: (
                f"position {s.position.describe()}, quaternion {s.quaternion.describe()} "
                f"({s.quat_order}), jaw {s.jaw.describe()}"
            )
            for arm, s in self.arms.items()
        }

    # -- loading and saving ---------------------------------------------------------------
    @classmethod
    def from_dict(cls, obj: Mapping[str, Any], *, where: str = "arm map") -> ArmMap:
        """Build from the JSON form.

        Format (one object per arm; ``scale`` optional, default 1)::

            {"psm1": {"position":   {"column": "observation.state", "index": [0, 1, 2]},
                      "quaternion": {"column": "observation.state", "index": [3, 4, 5, 6],
                                     "order": "xyzw"},
                      "jaw":        {"column": "observation.state", "index": [7], "scale": 1.0}},
             "psm2": {...}}

        A field may instead name one scalar column per element, ``{"columns": ["x", "y", "z"]}``,
        or mixed ``{"elements": [["col", 0], ["other", null]]}``. The provenance header of a
        file written by :meth:`to_json` (``schema``, ``schema_version``, ...) is allowed and
        checked; other extra keys are ignored.

        Raises:
            FormatError: a missing arm or field, a bad index, scale or order, or a header of
                another schema or a newer version; the message names ``where``, the field
                (e.g. ``psm1.quaternion.order``) and the value found.
        """
        from openh_kin.io._arm_map_model import ArmMapModel  # pydantic, imported when used

        if isinstance(obj, Mapping) and "schema" in obj:
            ARM_MAP_SCHEMA.check(obj.get("schema"), obj.get("schema_version"), where=where)
        try:
            model = validate_model(ArmMapModel, obj, where=where)
        except FormatError as exc:
            raise FormatError(f"{exc}; {ARM_MAP_FORMAT_HINT}") from None
        arms = {}
        for arm in ARMS:
            spec = model.psm1 if arm == "psm1" else model.psm2
            order = spec.quaternion.order
            if order is None:
                raise FormatError(
                    f"{where}: {arm}.quaternion.order is missing: it must be 'xyzw' or 'wxyz'; "
                    f"{ARM_MAP_FORMAT_HINT}"
                )
            try:
                arms[arm] = ArmSource(
                    spec.position.to_ref(),
                    spec.quaternion.to_ref(),
                    order.lower(),
                    spec.jaw.to_ref(),
                )
            except FormatError as exc:
                raise FormatError(f"{where}: {arm}: {exc}") from exc
        return cls(arms["psm1"], arms["psm2"], model.source)

    @classmethod
    def from_json(cls, path: str | os.PathLike[str]) -> ArmMap:
        """Load the JSON form from a file (see :meth:`from_dict`); its source is ``"override"``.

        A hand-written file (no header) and one written by :meth:`to_json` (with the
        ``openh_kin.arm_map`` provenance header) are both read.

        Raises:
            DatasetNotFoundError: ``path`` does not exist.
            FormatError: invalid JSON or an invalid map (see :meth:`from_dict`).
        """
        from openh_kin.user_files import read_user_json

        p = Path(path)
        obj = read_user_json(p, what="arm map")
        out = cls.from_dict(obj, where=str(p))
        return cls(out.psm1, out.psm2, "override")

    def to_json(self, path: str | os.PathLike[str], *, force: bool = False) -> Path:
        """Write the JSON form under the ``openh_kin.arm_map`` provenance header, atomically.

        :meth:`from_json` reads it back (as an ``"override"``). The file is a starting point
        for an override of a leaf whose names say nothing.

        Raises:
            OutputExistsError: ``path`` exists and ``force`` is false.
        """
        return ARM_MAP_SCHEMA.write_json(path, self.to_dict(), force=force)

    def check(self, features: Mapping[str, FeatureSpec], leaf: str) -> None:
        """Raise :class:`FormatError` when a column is not a feature or an index is too big."""
        for arm, s in self.arms.items():
            for fname, f in (
                ("position", s.position),
                ("quaternion", s.quaternion),
                ("jaw", s.jaw),
            ):
                for col, e in f.elements:
                    spec = features.get(col)
                    if spec is None:
                        raise FormatError(
                            f"{leaf}: arm map {arm}.{fname} names column {col!r}, which is not a "
                            f"feature of the leaf (features: {sorted(features)})"
                        )
                    if e is not None and not 0 <= e < spec.size:
                        raise FormatError(
                            f"{leaf}: arm map {arm}.{fname} uses element {e} of {col!r}, which "
                            f"has {spec.size} elements"
                        )
