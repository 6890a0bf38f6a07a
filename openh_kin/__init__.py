"""openh-kin: Open-H-Embodiment surgical-robot kinematics for research.

Parse Open-H leaves (LeRobot v2.1 and v3.0) into gap-aware episodes of both dVRK arms,
generate synthetic leaves with ground truth, and evaluate reconstructions with the paper's
metrics. See README.md and docs/ for the user guide.
"""

from __future__ import annotations

from openh_kin._version import __version__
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

_LAZY = {
    "LeafReader": "openh_kin.io.lerobot",
    "LeafWriter": "openh_kin.io.lerobot",
    "find_leaves": "openh_kin.io.lerobot",
    "solve_tridiagonal": "openh_kin.reconstruct",
    "euclidean_wls": "openh_kin.reconstruct",
    "quaternion_wls": "openh_kin.reconstruct",
    "cv_rts_smooth": "openh_kin.smoothing",
    "select_rts_params": "openh_kin.smoothing",
    "get_cohort": "openh_kin.cohorts",
    "load_splits": "openh_kin.splits",
    "make_splits": "openh_kin.splits",
    "OpenHKinematics": "openh_kin.dataset",
    "Prediction": "openh_kin.predictions",
    "read_predictions": "openh_kin.predictions",
    "write_predictions": "openh_kin.predictions",
    "evaluate_fold": "openh_kin.evaluate",
}
"""Public names imported on first use, so ``import openh_kin`` stays fast and torch-free."""


def __getattr__(name: str) -> object:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'openh_kin' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(module), name)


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
    *_LAZY,
]
