"""Tests of openh_kin.smoothing against a textbook Kalman filter + RTS and a dense MAP solve."""

from __future__ import annotations

import numpy as np
import pytest

from openh_kin import quaternion as quat
from openh_kin.episode import Intervals
from openh_kin.smoothing import (
    cv_rts_smooth,
    cv_rts_smooth_quaternion,
    select_rts_params,
)

KAPPA = 1e4


def model(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    f = np.array([[1.0, dt], [0.0, 1.0]])
    qm = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    return f, qm


def prior(ts: np.ndarray, z0: float, r: float) -> tuple[np.ndarray, np.ndarray]:
    med = float(np.median(np.diff(ts))) if ts.size > 1 else 1.0
    return np.array([z0, 0.0]), np.diag([KAPPA * r, KAPPA * r / med**2])


def textbook_rts(z: np.ndarray, ts: np.ndarray, q: float, r: float) -> np.ndarray:
    """Kalman filter + RTS smoother with full matrices, one scalar series (no gaps)."""
    h = np.array([[1.0, 0.0]])
    x, p = prior(ts, z[0], r)
    xs, ps, xp, pp = [], [], [], []
    for t in range(z.size):
        if t > 0:
            f, qm = model(ts[t] - ts[t - 1], q)
            x, p = f @ x, f @ p @ f.T + qm
        xp.append(x)
        pp.append(p)
        s = h @ p @ h.T + r
        k = p @ h.T @ np.linalg.inv(s)
        x = x + (k @ (z[t] - h @ x)).ravel()
        p = (np.eye(2) - k @ h) @ p
        xs.append(x)
        ps.append(p)
    sm = [xs[-1]]
    for t in range(z.size - 2, -1, -1):
        f, _ = model(ts[t + 1] - ts[t], q)
        g = ps[t] @ f.T @ np.linalg.inv(pp[t + 1])
        sm.append(xs[t] + g @ (sm[-1] - xp[t + 1]))
    return np.array([s[0] for s in sm[::-1]])


def dense_map(z: np.ndarray, ts: np.ndarray, q: float, r: float) -> np.ndarray:
    """Posterior mean as the minimiser of the joint negative log density (information form)."""
    n = z.size
    x0, p0 = prior(ts, z[0], r)
    info = np.zeros((2 * n, 2 * n))
    vec = np.zeros(2 * n)
    info[:2, :2] += np.linalg.inv(p0)
    vec[:2] += np.linalg.inv(p0) @ x0
    for t in range(n):
        info[2 * t, 2 * t] += 1.0 / r
        vec[2 * t] += z[t] / r
    for t in range(1, n):
        f, qm = model(ts[t] - ts[t - 1], q)
        qi = np.linalg.inv(qm)
        a = np.zeros((2, 2 * n))  # residual x_t - F x_{t-1}
        a[:, 2 * t : 2 * t + 2] = np.eye(2)
        a[:, 2 * t - 2 : 2 * t] = -f
        info += a.T @ qi @ a
    return np.linalg.solve(info, vec)[::2]


def series(seed: int, t: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    ts = np.cumsum(rng.uniform(0.02, 0.06, size=t))  # non-uniform steps
    truth = np.stack([np.sin(2 * ts), np.cos(3 * ts), 0.5 * ts], axis=1)
    return ts, truth, truth + 0.05 * rng.normal(size=truth.shape)


def test_matches_textbook_and_dense_map() -> None:
    ts, _, z = series(0)
    q, r = 3.0, 0.05**2
    out = cv_rts_smooth(z, ts, process_noise=q, measurement_noise=r)
    assert out.shape == z.shape
    for c in range(3):
        np.testing.assert_allclose(out[:, c], textbook_rts(z[:, c], ts, q, r), rtol=0, atol=1e-8)
    head = cv_rts_smooth(z[:40, 0], ts[:40], process_noise=q, measurement_noise=r)
    np.testing.assert_allclose(head, dense_map(z[:40, 0], ts[:40], q, r), rtol=0, atol=1e-8)


def test_gaps_restart_the_filter_and_shapes() -> None:
    ts, _, z = series(1, t=50)
    ts[30:] += 5.0  # a recording gap
    pm = np.ones(49, dtype=bool)
    pm[[29, 40]] = False  # pieces [0, 30), [30, 41), [41, 50)
    q, r = 1.0, 1e-3
    both = np.stack([z, 2 * z])  # (A, T, K)
    out = cv_rts_smooth(both, ts, process_noise=q, measurement_noise=r, intervals=pm)
    assert out.shape == (2, 50, 3)
    for a, b in [(0, 30), (30, 41), (41, 50)]:
        for c in range(3):
            ref = textbook_rts(z[a:b, c], ts[a:b], q, r)
            np.testing.assert_allclose(out[0, a:b, c], ref, atol=1e-8)
            np.testing.assert_allclose(out[1, a:b, c], 2 * ref, atol=1e-8)
    same = cv_rts_smooth(
        z[:, 1], ts, process_noise=q, measurement_noise=r, intervals=Intervals.from_pair_mask(pm)
    )
    np.testing.assert_allclose(same, out[0, :, 1], atol=1e-12)
    one = cv_rts_smooth(z[:1], ts[:1], process_noise=q, measurement_noise=r)
    np.testing.assert_allclose(one, z[:1])


def test_reduces_noise() -> None:
    ts, truth, z = series(2, t=300)
    out = cv_rts_smooth(z, ts, process_noise=1.0, measurement_noise=0.05**2)
    assert np.mean(np.abs(out - truth)) < 0.6 * np.mean(np.abs(z - truth))


def test_quaternion_smoothing() -> None:
    rng = np.random.default_rng(3)
    t = 200
    ts = np.arange(t) / 30.0
    rv = np.stack([0.5 * np.sin(ts), 0.3 * ts, 0.2 * np.cos(2 * ts)], axis=1)
    truth = quat.from_rotvec(rv)
    noisy = quat.multiply(quat.from_rotvec(0.05 * rng.normal(size=(t, 3))), truth)
    noisy = noisy * rng.choice([-1.0, 1.0], size=(t, 1))
    out = cv_rts_smooth_quaternion(noisy, ts, process_noise=0.5, measurement_noise=0.02**2)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)
    assert (np.sum(out[1:] * out[:-1], axis=1) > 0).all()  # sign-continuous
    err_out = quat.geodesic_angle(out, truth).mean()
    assert err_out < 0.6 * quat.geodesic_angle(noisy, truth).mean()
    # Equals component-wise smoothing of the hemisphere-aligned sequence, renormalised.
    aligned = quat.align_hemisphere(noisy)
    ref = np.stack([textbook_rts(aligned[:, c], ts, 0.5, 0.02**2) for c in range(4)], axis=1)
    np.testing.assert_allclose(out, ref / np.linalg.norm(ref, axis=1, keepdims=True), atol=1e-8)


def test_grid_search_selects_the_best_setting() -> None:
    eps = [series(10 + i, t=40 + 10 * i) for i in range(3)]
    preds = [e[2] for e in eps]
    refs = [e[1] for e in eps]
    tss = [e[0] for e in eps]
    qg, rg = [0.01, 1.0, 100.0], [1e-4, 2.5e-3, 1e-1]
    sel = select_rts_params(preds, refs, tss, process_noise_grid=qg, measurement_noise_grid=rg)
    assert sel.table.shape == (9, 3) and sel.per_episode.shape == (9, 3)
    # The vectorised pass agrees with separate calls, setting by setting.
    for row, (q, r, score) in enumerate(sel.table):
        direct = [
            np.mean(np.abs(cv_rts_smooth(p, t, process_noise=q, measurement_noise=r) - ref))
            for p, ref, t in zip(preds, refs, tss, strict=True)
        ]
        np.testing.assert_allclose(sel.per_episode[row], direct, atol=1e-12)
        np.testing.assert_allclose(score, np.mean(direct), atol=1e-12)
    best = int(np.argmin(sel.table[:, 2]))
    assert (sel.process_noise, sel.measurement_noise) == tuple(sel.table[best, :2])
    assert sel.score == sel.table[:, 2].min()
    assert sel.measurement_noise != 1e-4  # trusting the noisy data completely is worse
    # A custom criterion is used as given (here: prefer the smoothest output).
    calls = []

    def roughness(sm: np.ndarray, ref: np.ndarray, i: int) -> float:
        calls.append(i)
        return float(np.abs(np.diff(sm, 2, axis=0)).mean())

    sel2 = select_rts_params(
        preds, refs, tss, process_noise_grid=qg, measurement_noise_grid=rg, score=roughness
    )
    assert sorted(set(calls)) == [0, 1, 2] and len(calls) == 27
    assert (sel2.process_noise, sel2.measurement_noise) == (0.01, 1e-1)
    assert sel2.criterion == "roughness"


def test_grid_search_quaternion() -> None:
    rng = np.random.default_rng(4)
    t = 120
    ts = np.arange(t) / 30.0
    truth = quat.from_rotvec(np.stack([np.sin(ts), 0.2 * ts, 0 * ts], axis=1))
    noisy = quat.multiply(quat.from_rotvec(0.05 * rng.normal(size=(t, 3))), truth)
    sel = select_rts_params(
        [noisy],
        [truth],
        [ts],
        process_noise_grid=[0.1, 10.0],
        measurement_noise_grid=[1e-6, 1e-3],
        quaternion=True,
    )
    assert sel.criterion.startswith("mean geodesic angle")
    direct = quat.geodesic_angle(
        cv_rts_smooth_quaternion(
            noisy, ts, process_noise=sel.process_noise, measurement_noise=sel.measurement_noise
        ),
        truth,
    ).mean()
    np.testing.assert_allclose(sel.score, direct, atol=1e-12)
    assert sel.score < quat.geodesic_angle(noisy, truth).mean()


def test_errors() -> None:
    ts, _, z = series(5, t=10)
    with pytest.raises(ValueError, match="process_noise"):
        cv_rts_smooth(z, ts, process_noise=0.0, measurement_noise=1.0)
    with pytest.raises(ValueError, match="measurement_noise"):
        cv_rts_smooth(z, ts, process_noise=1.0, measurement_noise=-1.0)
    bad = ts.copy()
    bad[4] = bad[2]
    with pytest.raises(ValueError, match="non-decreasing"):
        cv_rts_smooth(z, bad, process_noise=1.0, measurement_noise=1.0)
    pm = np.ones(9, dtype=bool)
    pm[3] = False  # a clock jump backwards across a gap is allowed
    bad2 = ts.copy()
    bad2[4:] -= 10.0
    cv_rts_smooth(z, bad2, process_noise=1.0, measurement_noise=1.0, intervals=pm)
    zn = z.copy()
    zn[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        cv_rts_smooth(zn, ts, process_noise=1.0, measurement_noise=1.0)
    with pytest.raises(ValueError, match="timestamp_s"):
        cv_rts_smooth(z, ts[:-1], process_noise=1.0, measurement_noise=1.0)
    with pytest.raises(ValueError, match="pair_mask"):
        cv_rts_smooth(z, ts, process_noise=1.0, measurement_noise=1.0, intervals=pm[:-1])
    with pytest.raises(ValueError, match="references"):
        select_rts_params([z], [], [ts], process_noise_grid=[1.0], measurement_noise_grid=[1.0])
    with pytest.raises(ValueError, match="shape"):
        select_rts_params(
            [z], [z[:, :2]], [ts], process_noise_grid=[1.0], measurement_noise_grid=[1.0]
        )
    with pytest.raises(ValueError, match="xyzw"):
        cv_rts_smooth_quaternion(z, ts, process_noise=1.0, measurement_noise=1.0)
