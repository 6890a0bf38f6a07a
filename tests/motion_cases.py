"""Two-arm phase kinematics for the motion-class, segmentation and evaluation tests.

Built on :func:`openh_kin.synth.kinematics.simulate_arm`, the generator behind the synthetic
leaves (idle phases, minimum-jerk moves, jaw closing and opening, smooth tremor), so the tests
classify the same motion the synthetic data holds. Import with
``from motion_cases import phase_trajectory`` (``tests/`` is on ``sys.path``).
"""

from __future__ import annotations

import numpy as np

from openh_kin.synth.camera import PinholeCamera
from openh_kin.synth.kinematics import simulate_trajectory
from openh_kin.trajectory import Trajectory

CAMERA = PinholeCamera.from_fov(320, 180, 60.0)


def phase_trajectory(
    g: np.random.Generator, key: str, n: int = 150, fps: float = 30.0, gap_at: int | None = None
) -> Trajectory:
    """Both arms of ``n`` frames of synthetic phase motion; a 0.4 s gap before ``gap_at``."""
    return simulate_trajectory(g, key, n, fps, gap_at=gap_at, gap_s=0.4, camera=CAMERA)
