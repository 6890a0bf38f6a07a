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

__all__ = ["to_numpy"]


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
