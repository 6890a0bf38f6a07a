"""Closed-form clips for sync tests: states and the landmarks a pinhole camera sees.

``make_clip`` builds one episode of two arms whose tool tips and orientations are smooth
functions of the recording clock ``c`` (frame periods), and the landmark-store arrays of the six
landmarks of each arm (rigid points of the tool, the gripper ones opening with the jaw) projected
by a pinhole camera at clock ``c_t + offset`` (any real offset). States can be expressed in a
rotated, translated base frame; runs of rows can be made idle (the state held) or hidden (no
landmarks).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from openh_kin.episode import ARMS, ArmStates, Episode, Intervals
from openh_kin.quaternion import from_matrix, from_rotvec, multiply, to_matrix

FPS = 30.0
SIZE = (320, 180)
FX = 277.0

# body offsets of the six landmarks in the tool frame (m); grippers get +-x * jaw
_BODY = np.array(
    [
        [0.0, 0.0, -0.015],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, -0.03],
        [0.0, 0.0, -0.01],
        [0.0, 0.0, -0.004],
        [0.0, 0.0, -0.004],
    ]
)


_SUB = 8  # grid points per frame period of the underlying smooth signals


def _signals(rng: np.random.Generator, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Broadband smooth random signals (7 per arm) on a fine clock grid from -50."""
    from scipy.ndimage import gaussian_filter1d

    grid = np.arange(-50.0, length + 50.0, 1.0 / _SUB)
    raw = rng.normal(size=(grid.size, 7))
    sig = gaussian_filter1d(raw, sigma=5.0 * _SUB, axis=0)
    sig /= sig.std(axis=0)
    return grid, sig


def _arm_motion(
    c: np.ndarray, grid: np.ndarray, sig: np.ndarray, arm: int
) -> tuple[np.ndarray, ...]:
    side = 1.0 if arm == 0 else -1.0
    v = np.stack([np.interp(c, grid, sig[:, j]) for j in range(7)], axis=1)
    p = np.stack([side * 0.025 + 0.012 * v[:, 0], 0.012 * v[:, 1], 0.11 + 0.006 * v[:, 2]], axis=1)
    rv = np.stack([0.3 * side + 0.15 * v[:, 3], 0.15 * v[:, 4], 0.1 * v[:, 5]], axis=1)
    jaw = 0.5 + 0.35 * v[:, 6]
    return p, from_rotvec(rv), jaw


def make_clip(
    n: int = 150,
    offset: float = 4.0,
    *,
    seed: int = 0,
    gaps: Sequence[tuple[int, int]] = (),
    encoding: str = "frame_index",
    base: bool = False,
    noise_px: float = 0.0,
    idle: dict[int, tuple[int, int]] | None = None,
    hidden: dict[int, tuple[int, int]] | None = None,
    shift_rows: int = 0,
) -> tuple[Episode, dict[str, np.ndarray]]:
    """One clip: ``(episode, landmark arrays)``.

    Args:
        n: Rows (= video frames).
        offset: True offset ``k`` (frames, real): video frame ``t`` shows clock ``c_t + k``.
        seed: Motion and noise seed.
        gaps: ``(after_row, dropped)`` recording gaps.
        encoding: ``"frame_index"`` (frame index jumps) or ``"timestamp"`` (0..n-1).
        base: States in a rotated (0.5 rad), translated (8 cm) base frame.
        noise_px: Landmark noise, pixels of a 320x180 image.
        idle: ``{arm: (start_clock, stop_clock)}`` the arm holds its state (the recording and
            what the video shows).
        hidden: ``{arm: (start_row, stop_row)}`` video frames without that arm's landmarks.
        shift_rows: The recorded states are those of ``shift_rows`` rows later (a clip whose
            kinematics were shifted by ``j`` rows; its offset becomes ``offset - j``).
    """
    rng = np.random.default_rng(seed)
    steps = np.ones(max(n - 1, 0), dtype=np.int64)
    for after, dropped in gaps:
        steps[after] += dropped
    clock = np.concatenate([[0], np.cumsum(steps)]).astype(np.float64)
    signals = [_signals(rng, float(clock[-1]) + 60.0) for _ in range(2)]  # |offset|, |shift| < 50

    def held(c: np.ndarray, arm: int) -> np.ndarray:
        if idle and arm in idle:
            a, b = idle[arm]
            return np.where((c >= a) & (c < b), float(a), c)
        return c

    def motion(c: np.ndarray, arm: int) -> tuple[np.ndarray, ...]:
        return _arm_motion(held(c, arm), *signals[arm], arm)

    if base:
        rb = to_matrix(from_rotvec(np.array([0.5, -0.2, 0.3])))
        tb = np.array([0.08, -0.03, 0.05])
    else:
        rb, tb = np.eye(3), np.zeros(3)
    qb = from_matrix(rb)
    arms = {}
    lm = np.full((n, 2, 6, 2), np.nan, dtype=np.float32)
    av = np.zeros((n, 2, 6), dtype=bool)
    for a, arm in enumerate(ARMS):
        p, q, jaw = motion(clock + shift_rows, a)
        arms[arm] = ArmStates(
            p @ rb.T + tb, multiply(np.broadcast_to(qb, q.shape), q), jaw, np.ones(n, dtype=bool)
        )
        pv, qv, jv = motion(clock + offset, a)
        r = to_matrix(qv)
        body = np.broadcast_to(_BODY, (n, 6, 3)).copy()
        body[:, 4, 0] += 0.004 * jv
        body[:, 5, 0] -= 0.004 * jv
        pts = pv[:, None, :] + np.einsum("tij,tlj->tli", r, body)
        u = FX * pts[..., 0] / pts[..., 2] + SIZE[0] / 2
        v = FX * pts[..., 1] / pts[..., 2] + SIZE[1] / 2
        uv = np.stack([u, v], axis=-1)
        uv = uv + rng.normal(0.0, noise_px, uv.shape) if noise_px else uv
        norm = (uv + 0.5) / np.array(SIZE)
        ok = np.all((norm > 0) & (norm < 1), axis=-1)
        if hidden and a in hidden:
            s0, s1 = hidden[a]
            ok[s0:s1] = False
        lm[:, a] = np.where(ok[..., None], norm, np.nan)
        av[:, a] = ok
    ts = clock / FPS
    fi = clock.astype(np.int64) if encoding == "frame_index" else np.arange(n, dtype=np.int64)
    ep = Episode(
        key="Surgical/test/leaf/episode_000000",
        leaf="Surgical/test/leaf",
        episode_index=0,
        fps=FPS,
        timestamp_s=ts,
        frame_index=fi,
        arms=arms,
        intervals=Intervals.from_timestamps(ts, FPS, frame_index=fi),
    )
    t = n
    store = {
        "landmarks": lm,
        "available": av,
        "mask_desc": np.full((t, 2, 46), np.nan, dtype=np.float32),
        "depth_desc": np.full((t, 2, 41), np.nan, dtype=np.float32),
        "score": av.any(axis=2).astype(np.float32),
        "n_instances": av.any(axis=2).sum(axis=1).astype(np.uint8),
    }
    return ep, store
