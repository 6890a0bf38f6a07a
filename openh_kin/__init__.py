"""openh-kin: Open-H-Embodiment surgical-robot kinematics for research.

Parse Open-H leaves (LeRobot v2.1 and v3.0) into gap-aware episodes of both dVRK arms,
generate synthetic leaves with ground truth, and evaluate reconstructions with the paper's
metrics. See README.md and docs/ for the user guide.
"""

from __future__ import annotations

__version__ = "0.1.0"

from openh_kin.episode import ARMS, ArmStates, Episode, Intervals, Repair
from openh_kin.errors import (
    DatasetNotFoundError,
    FormatError,
    OpenHError,
    OutputExistsError,
    RepairError,
    SolverError,
    SplitError,
    SyncError,
    VideoError,
)

__all__ = [
    "ARMS",
    "ArmStates",
    "DatasetNotFoundError",
    "Episode",
    "FormatError",
    "Intervals",
    "OpenHError",
    "OutputExistsError",
    "Repair",
    "RepairError",
    "SolverError",
    "SplitError",
    "SyncError",
    "VideoError",
    "__version__",
]
