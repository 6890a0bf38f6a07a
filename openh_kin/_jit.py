"""``numba.njit`` as the library's compiled kernels use it.

Used by :mod:`openh_kin._wls_kernels` and :mod:`openh_kin.sync._kernels`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

_F = TypeVar("_F", bound=Callable[..., Any])


def jit(func: _F) -> _F:
    """``numba.njit`` with an on-disk cache.

    fastmath ``contract`` (fused multiply-adds) and ``arcp`` (``x / y`` may become
    ``x * (1 / y)``) only: no assumption about NaN or infinity (callers check pivots).
    """
    return cast(_F, numba.njit(cache=True, nogil=True, fastmath={"contract", "arcp"})(func))
