"""Arrow columns to numpy without Python loops.

Fixed-size and variable lists become 2-D ``(T, D)`` arrays through ``flatten()`` and a reshape
(nested lists become ``(T, D1 * D2 ...)``); strings become object arrays. A one-element list
column whose feature is a scalar (``shape [1]``) is unwrapped to ``(T,)``: that is the
``singleton_list_column`` repair.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from openh_kin.episode import Repair
from openh_kin.errors import FormatError

__all__ = ["check_declared", "to_numpy"]


def _is_list(t: pa.DataType) -> bool:
    return bool(pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t))


def to_numpy(
    column: pa.ChunkedArray | pa.Array, name: str, *, scalar: bool, where: str
) -> tuple[NDArray[Any], Repair | None]:
    """Convert one column of ``T`` rows.

    Args:
        column: The arrow column.
        name: Column name (for messages and repairs).
        scalar: Whether the feature is declared a scalar (``shape [1]``).
        where: File (and episode) for messages.

    Returns:
        ``(T,)`` for scalars, ``(T, D)`` for vectors, and the repair made, if any.

    Raises:
        FormatError: ragged list rows (rows of different lengths).
    """
    arr: pa.Array
    if isinstance(column, pa.ChunkedArray):
        arr = column.chunk(0) if column.num_chunks == 1 else column.combine_chunks()
        if column.num_chunks == 0:
            arr = pa.array([], type=column.type)
    else:
        arr = column
    n = len(arr)
    width = 1
    if _is_list(arr.type) and arr.null_count:
        raise FormatError(
            f"{where}: column {name!r} has {arr.null_count} null list rows; every row needs "
            "its values"
        )
    while _is_list(arr.type):
        if pa.types.is_fixed_size_list(arr.type):
            d = int(arr.type.list_size)
        else:
            offsets = arr.offsets.to_numpy(zero_copy_only=False)
            lengths = np.diff(offsets)
            if lengths.size and np.any(lengths != lengths[0]):
                raise FormatError(
                    f"{where}: column {name!r} has list rows of different lengths "
                    f"({int(lengths.min())} to {int(lengths.max())}); expected a fixed width"
                )
            d = int(lengths[0]) if lengths.size else 0
        if d == 0 and n:
            raise FormatError(f"{where}: column {name!r} holds empty lists; expected values")
        width *= d
        arr = arr.flatten()
    if pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type):
        values: NDArray[Any] = np.asarray(arr.to_numpy(zero_copy_only=False), dtype=object)
    else:
        values = arr.to_numpy(zero_copy_only=False)
    if values.shape[0] != n * width:
        raise FormatError(
            f"{where}: column {name!r} holds {values.shape[0]} values for {n} rows of width "
            f"{width} (null list rows?)"
        )
    if not _is_list(column.type):
        return values, None
    if width == 1 and scalar:
        return values.reshape(n), Repair(
            "singleton_list_column",
            f"{where}: column {name!r} stores each scalar as a one-element list; unwrapped",
        )
    return values.reshape(n, width), None


_INDEX_COLUMNS = frozenset({"frame_index", "episode_index", "index", "task_index"})


def _leaf_type(t: pa.DataType) -> pa.DataType:
    while _is_list(t):
        t = t.value_type
    return t


def check_declared(
    column: pa.ChunkedArray | pa.Array,
    values: NDArray[Any],
    name: str,
    *,
    dtype: str | None,
    width: int | None,
    where: str,
) -> None:
    """Check one converted column against its ``info.json`` declaration.

    Args:
        column: The arrow column as stored.
        values: Its numpy conversion (``(T,)`` or ``(T, D)``, :func:`to_numpy`).
        name: The column.
        dtype: The declared dtype (``"float32"``, ``"int64"``...), ``None`` when undeclared.
        width: The declared number of values per row (product of ``shape``), or ``None``.
        where: File and episode, for the message.

    Raises:
        FormatError: strings where numbers are declared; integers where floats are declared
            (the unit cannot be known: millimetres stored as integers are not metres); a row
            narrower or wider than declared; null or fractional values in an index column
            (``frame_index``, ``episode_index``, ``index``, ``task_index``).
    """
    leaf = _leaf_type(column.type)
    is_str = pa.types.is_string(leaf) or pa.types.is_large_string(leaf)
    declared_numeric = dtype is not None and (
        dtype.startswith("float") or dtype.startswith("int") or dtype.startswith("uint")
    )
    if is_str and (declared_numeric or name in _INDEX_COLUMNS):
        sample = next((v for v in values.reshape(-1)[:50] if v is not None), None)
        raise FormatError(
            f"{where}: column {name!r} holds strings (e.g. {sample!r}) where info.json declares "
            f"{dtype or 'int64'}; rewrite the column as numbers"
        )
    if (
        dtype is not None
        and dtype.startswith("float")
        and (pa.types.is_integer(leaf) or pa.types.is_boolean(leaf))
    ):
        raise FormatError(
            f"{where}: column {name!r} holds {leaf} values where info.json declares {dtype}; "
            "the unit cannot be trusted (integers often mean millimetres or raw encoder "
            "counts), so the episode is not read: rewrite the column as floats in SI units"
        )
    if width is not None and values.ndim == 2 and values.shape[1] != width and width > 1:
        raise FormatError(
            f"{where}: column {name!r} holds {values.shape[1]} values per row where info.json "
            f"declares shape [{width}]; the columns cannot be located, rewrite the column or fix "
            "info.json"
        )
    if name in _INDEX_COLUMNS and not is_str:
        nulls = column.null_count
        if nulls:
            raise FormatError(
                f"{where}: column {name!r} has {nulls} null values; every row needs an integer "
                f"{name}"
            )
        if pa.types.is_floating(leaf):
            v = np.asarray(values, dtype=np.float64).reshape(-1)
            frac = ~np.isfinite(v) | (v != np.round(v))
            if np.any(frac):
                i = int(np.flatnonzero(frac)[0])
                raise FormatError(
                    f"{where}: column {name!r} holds non-integer values (first {v[i]!r} at row "
                    f"{i}, {int(frac.sum())} in all); {name} must be whole numbers, fractional "
                    "values are not rounded"
                )
