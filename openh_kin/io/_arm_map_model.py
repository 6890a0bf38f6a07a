"""The pydantic model of the arm-map JSON form (see :meth:`openh_kin.io.arm_map.ArmMap.from_dict`).

Kept apart so that ``import openh_kin.io.lerobot`` does not import pydantic: it is imported
only when an arm map is parsed.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StrictInt,
    StrictStr,
    field_validator,
    model_validator,
)

from openh_kin.io.arm_map import FieldRef

__all__ = ["ArmMapModel", "ArmModel", "FieldModel"]


_Element = Annotated[StrictInt, Field(ge=0)]
"""An element number of a vector column (an int, not a bool or float)."""


class FieldModel(BaseModel):
    """One field of the arm-map JSON (exactly one of column+index, columns, elements)."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    column: StrictStr | None = None
    index: list[_Element] | None = None
    columns: list[StrictStr] | None = None
    elements: list[tuple[StrictStr, int | None]] | None = None
    scale: Annotated[float, Strict(), Field(allow_inf_nan=False)] = 1.0
    order: StrictStr | None = None

    @field_validator("index", mode="before")
    @classmethod
    def _one_index(cls, value: Any) -> Any:
        return [value] if isinstance(value, int) and not isinstance(value, bool) else value

    @model_validator(mode="after")
    def _one_form(self) -> FieldModel:
        given = [
            name
            for name, present in (
                ("column+index", self.column is not None),
                ("columns", self.columns is not None),
                ("elements", self.elements is not None),
            )
            if present
        ]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of column+index, columns, or elements"
                + (f" (found {' and '.join(given)})" if given else "")
            )
        if self.column is not None and self.index is None:
            raise ValueError("column needs index: a list of element numbers")
        return self

    def to_ref(self) -> FieldRef:
        """The :class:`FieldRef` this field describes."""
        elements: list[tuple[str, int | None]]
        if self.column is not None:
            elements = [(self.column, int(i)) for i in self.index or []]
        elif self.columns is not None:
            elements = [(c, None) for c in self.columns]
        else:
            elements = [(c, None if e is None else int(e)) for c, e in self.elements or []]
        return FieldRef(tuple(elements), float(self.scale))


class ArmModel(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    position: FieldModel
    quaternion: FieldModel
    jaw: FieldModel


class ArmMapModel(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    psm1: ArmModel
    psm2: ArmModel
    source: StrictStr = "override"
