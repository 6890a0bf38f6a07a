"""Two-arm phase kinematics for the motion-class, segmentation and evaluation tests.

Built on :func:`openh_kin.synth.kinematics.simulate_arm`, the generator behind the synthetic
leaves (idle phases, minimum-jerk moves, jaw closing and opening, smooth tremor), so the tests
classify the same motion the synthetic data holds. Import with
``from motion_cases import phase_trajectory`` (``tests/`` is on ``sys.path``).
"""

from __future__ import annotations

import numpy as np

from openh_kin.episode import Intervals
from openh_kin.synth.camera import PinholeCamera
from openh_kin.synth.kinematics import InstrumentModel, MotionStats, Workspace, simulate_arm
from openh_kin.trajectory import Trajectory

CAMERA = PinholeCamera.from_fov(320, 180, 60.0)


def phase_trajectory(
    g: np.random.Generator, key: str, n: int = 150, fps: float = 30.0, gap_at: int | None = None
) -> Trajectory:
    """Both arms of ``n`` frames of synthetic phase motion; a 0.4 s gap before ``gap_at``."""
    t = np.arange(n) / fps
    if gap_at is not None:
        t[gap_at:] += 0.4
    arms = [
        simulate_arm(
            g,
            n,
            fps,
            arm=a,
            camera=CAMERA,
            workspace=Workspace(),
            stats=MotionStats(),
            instrument=InstrumentModel(),
        )
        for a in range(2)
    ]
    return Trajectory(
        key,
        t,
        np.stack([a.tip_m for a in arms]),
        np.stack([a.quat_xyzw for a in arms]),
        np.stack([a.jaw_rad for a in arms]),
        Intervals.from_timestamps(t, fps).interval_id,
    )
