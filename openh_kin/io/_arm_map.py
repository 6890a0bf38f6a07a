"""Deprecated: ``openh_kin.io._arm_map`` moved to public modules; import from those.

The names now live in openh_kin.io.arm_map (ArmMap, ArmSource, FieldRef) and
openh_kin.io.arm_locate (locate_arms). This shim re-exports them with a
:class:`DeprecationWarning` and will be removed in openh-kin 0.2.
"""

from __future__ import annotations

import warnings

warnings.warn(
    (
        "openh_kin.io._arm_map is deprecated and will be removed in openh-kin 0.2; import from "
        "openh_kin.io.arm_map (ArmMap, ArmSource, FieldRef) and openh_kin.io.arm_locate "
        "(locate_arms)"
    ),
    DeprecationWarning,
    stacklevel=2,
)

from openh_kin.io.arm_locate import (  # noqa: E402
    locate_arms,
)
from openh_kin.io.arm_map import (  # noqa: E402
    OVERRIDE_HINT,
    ArmMap,
    ArmSource,
    FieldRef,
)

__all__ = [
    "OVERRIDE_HINT",
    "ArmMap",
    "ArmSource",
    "FieldRef",
    "locate_arms",
]
