"""Deprecated: ``openh_kin.io._columns`` moved to public modules; import from those.

The names now live in openh_kin.io.columns (to_numpy). This shim re-exports them with a
:class:`DeprecationWarning` and will be removed in openh-kin 0.2.
"""

from __future__ import annotations

import warnings

warnings.warn(
    (
        "openh_kin.io._columns is deprecated and will be removed in openh-kin 0.2; import from "
        "openh_kin.io.columns (to_numpy)"
    ),
    DeprecationWarning,
    stacklevel=2,
)

from openh_kin.io.columns import (  # noqa: E402
    to_numpy,
)

__all__ = [
    "to_numpy",
]
