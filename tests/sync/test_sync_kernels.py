"""The compiled passes of the estimator against the numpy formulations they replaced."""

from __future__ import annotations

import numpy as np
import pytest
from sync_factories import make_clip

from openh_kin.episode import ARMS, ArmStates, Episode
from openh_kin.sync import SyncParams, apply_offsets
from openh_kin.sync import _kernels as kern
from openh_kin.sync.estimate import (
    _row_ok,
    _StatePairing,
    arm_features,
    detection_outliers,
    landmark_targets,
    subframe_step,
)
from openh_kin.sync.ridge import (
    _ABS_JITTER,
    _JITTER,
    _inner_design,
    _outer_sse,
    block_ids,
    block_stats,
    mask_groups,
    select_penalties,
)


def _problem(seed: int, k: int = 5, n: int = 97, p: int = 8, d: int = 7, folds: int = 9):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(k, n, p))
    x[:, :, 0] = 1.0
    y = x[k // 2] @ rng.normal(size=(p, d)) + 0.2 * rng.normal(size=(n, d))
    m = rng.random((n, d)) > 0.2
    m[:, 1] = m[:, 0]  # two targets share one availability group
    m[:, 3] = False  # a target never available
    yz = np.where(m, y, 0.0)
    groups = mask_groups(m)
    gcols = np.full((len(groups), max(g.size for g in groups)), -1, dtype=np.int64)
    gmask = np.zeros((len(groups), n), dtype=np.uint8)
    for gi, cols in enumerate(groups):
        gcols[gi, : cols.size] = cols
        gmask[gi] = m[:, cols[0]]
    return x, y, m, yz, gcols, gmask, folds


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_block_sums_select_and_outer_equal_the_numpy_formulation(seed: int) -> None:
    x, _, m, yz, gcols, gmask, folds = _problem(seed)
    st = block_stats(x, yz, m, folds)
    gram, cross, ss, cnt = kern.block_sums(x, yz, gmask, gcols, block_ids(x.shape[1], folds), folds)
    np.testing.assert_allclose(gram, st.gram, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(cross, st.cross, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(ss, st.ss, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(cnt, st.count)

    lam = np.array([1e-4, 1e-2, 1.0])
    outs, tests, owner = _inner_design(folds, 3)
    n = float(x.shape[1])
    for k in range(x.shape[0]):
        want = select_penalties(st, k, tuple(lam), 3)[0]
        got = kern.select(
            gram, cross, ss, gcols, k, lam, n, _JITTER, _ABS_JITTER, outs, tests, owner
        )
        np.testing.assert_array_equal(got, want)

    rng = np.random.default_rng(seed)
    chosen = rng.integers(0, lam.size, size=(x.shape[0], folds))
    scored = np.ones(folds)
    scored[[0, folds - 1]] = 0.0
    ref = _outer_sse(st, np.arange(x.shape[0]), lam[chosen]) * scored[None, None, :, None]
    got = kern.outer_sse(
        gram, cross, ss, gcols, m.shape[1], lam, chosen, n, _JITTER, _ABS_JITTER, scored
    )
    want = np.zeros_like(got)
    for gi, cols in enumerate(st.groups):
        want[:, cols, :] = ref[:, gi, :, : cols.size].transpose(0, 2, 1)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-10)


def test_pivoting_solve_matches_lapack_on_ill_conditioned_systems() -> None:
    rng = np.random.default_rng(5)
    for cond in (1e2, 1e8, 1e12):
        u, _ = np.linalg.qr(rng.normal(size=(8, 8)))
        a = u @ np.diag(np.geomspace(1.0, 1.0 / cond, 8)) @ u.T
        a[[0, 5]] = a[[5, 0]]  # not symmetric: the pivots matter
        rhs = rng.normal(size=(8, 3))
        beta = np.empty((8, 3))
        kern._solve(a.copy(), rhs.copy(), 3, beta)
        want = np.linalg.solve(a, rhs)
        assert np.linalg.norm(a @ beta - rhs) <= 1e-9 * np.linalg.norm(a) * np.linalg.norm(want)


def _detection_outliers_numpy(xk, y, mask, z, penalty=1e-3):  # type: ignore[no-untyped-def]
    """The numpy formulation the compiled pass replaced."""
    _, n, p = xk.shape
    out = np.ones(y.shape, dtype=bool)
    yz = np.where(mask, y, 0.0)
    reg = penalty * n * np.eye(p)
    reg[0, 0] = 1e-9 * n
    for cols in mask_groups(mask):
        rows = mask[:, cols[0]]
        if rows.sum() <= p:
            out[:, cols] = False
            continue
        xs = xk[:, rows]
        ys = yz[np.ix_(rows, cols)]
        beta = np.linalg.solve(
            np.einsum("knp,knq->kpq", xs, xs) + reg, np.einsum("knp,nd->kpd", xs, ys)
        )
        r = np.abs(ys[None] - np.einsum("knp,kpd->knd", xs, beta))
        u = r / np.maximum(1.4826 * np.median(r, axis=1, keepdims=True), 1e-12)
        flag = np.zeros((n, cols.size), dtype=bool)
        flag[rows] = np.all(u > z, axis=0)
        out[:, cols] = flag
    return out & mask


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_detection_outliers_equal_the_numpy_formulation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, p, k = 110, 6, 9
    base = np.cumsum(rng.normal(size=(n + k, p - 1)), axis=0)
    xk = np.stack([np.concatenate([np.ones((n, 1)), base[j : j + n]], 1) for j in range(k)])
    y = xk[4] @ rng.normal(size=(p, 5)) + 0.05 * rng.normal(size=(n, 5))
    bad = rng.random(y.shape) < 0.03
    y[bad] += rng.choice([-1.0, 1.0], size=int(bad.sum())) * rng.uniform(20, 80, int(bad.sum()))
    m = rng.random(y.shape) > 0.15
    m[:, 2] = m[:, 1]
    m[: n - 4, 4] = False  # a group with too few frames
    for z in (2.0, 4.0):
        want = _detection_outliers_numpy(xk, y, m, z)
        got = detection_outliers(xk, y, m, z)
        np.testing.assert_array_equal(got, want)
    assert got.any()


def _subframe_step_numpy(episode, landmarks, v, p, h=0.5):  # type: ignore[no-untyped-def]
    """The step computed through apply_offsets and numpy solves (the replaced formulation)."""
    from openh_kin.sync.estimate import targets_per_arm

    y_all, m_all = landmark_targets(landmarks, p.grippers)
    als = [apply_offsets(episode, v + d) for d in (0.0, -h, h)]
    common = np.intersect1d(np.intersect1d(als[0].rows, als[1].rows), als[2].rows)
    feats = []
    for al in als:
        sel = np.searchsorted(al.rows, common)
        f = arm_features(
            al.episode.position_m, al.episode.quat_xyzw, al.episode.jaw_rad, p.features
        )
        feats.append(([x[sel] for x in f], _row_ok(al.episode)[sel]))
    ok = feats[0][1] & feats[1][1] & feats[2][1]
    rows = common[ok]
    if rows.size < p.min_frames:
        return 0.0
    per_arm = targets_per_arm(p.grippers)
    num = den = 0.0
    for a in range(len(ARMS)):
        f0, fm, fp = (fs[0][a][ok] for fs in feats)
        mean, sd = f0.mean(axis=0), f0.std(axis=0)
        if not np.any(sd > 1e-9):
            continue

        def z(f, mean=mean, sd=sd):  # type: ignore[no-untyped-def]
            out = (f - mean) / np.where(sd > 1e-9, sd, 1.0)
            out[:, sd <= 1e-9] = 0.0
            return np.concatenate([np.ones((f.shape[0], 1)), out], axis=1)

        x0, xm, xp = z(f0), z(fm), z(fp)
        cols = np.arange(a * per_arm, (a + 1) * per_arm)
        y, m = y_all[np.ix_(rows, cols)], m_all[np.ix_(rows, cols)]
        n, q = x0.shape
        reg = min(p.penalties) * n * np.eye(q)
        reg[0, 0] = 1e-9 * n
        for d in range(cols.size):
            md = m[:, d]
            if md.sum() <= q + 2:
                continue
            b = np.linalg.solve(x0[md].T @ x0[md] + reg, x0[md].T @ y[md, d])
            r = y[md, d] - x0[md] @ b
            dv = (xp[md] - xm[md]) @ b / (2.0 * h)
            s2 = max(float(np.mean(r * r)), 1e-18)
            num += float(np.sum(r * dv)) / s2
            den += float(np.sum(dv * dv)) / s2
    return 0.0 if den <= 0 else float(np.clip(num / den, -1.0, 1.0))


def _with_invalid_rows(ep: Episode) -> Episode:
    arms = {}
    for i, arm in enumerate(ARMS):
        st = ep.arms[arm]
        valid = st.valid.copy()
        valid[10 + 7 * i : 14 + 7 * i] = False
        q = st.quat_xyzw.copy()
        q[12 + 7 * i] = np.nan  # an invalid row may hold anything
        arms[arm] = ArmStates(st.position_m, q, st.jaw_rad, valid)
    from dataclasses import replace

    return replace(ep, arms=arms)


@pytest.mark.parametrize("encoding", ["frame_index", "timestamp"])
@pytest.mark.parametrize("features", ["axis", "pose"])
def test_state_pairing_equals_apply_offsets(encoding: str, features: str) -> None:
    ep, _ = make_clip(140, 3.3, seed=4, gaps=((50, 3), (90, 1)), encoding=encoding)
    ep = _with_invalid_rows(ep)
    pair = _StatePairing(ep, features)
    for v in (0.0, 2.0, -3.0, 3.3, -2.75, 0.5, 4.999, 1e-12):
        rows, feats, ok = pair.at(v)
        al = apply_offsets(ep, v)
        np.testing.assert_array_equal(rows, al.rows)
        np.testing.assert_array_equal(ok, _row_ok(al.episode))
        want = arm_features(
            al.episode.position_m, al.episode.quat_xyzw, al.episode.jaw_rad, features
        )
        for a in range(len(ARMS)):
            np.testing.assert_allclose(feats[a][ok], want[a][ok], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("v", [3.2, -1.6])
def test_subframe_step_equals_the_apply_offsets_formulation(seed: int, v: float) -> None:
    ep, lm = make_clip(150, v + 0.3, seed=seed, gaps=((70, 2),), noise_px=2.0)
    ep = _with_invalid_rows(ep)
    for p in (SyncParams(), SyncParams(features="pose"), SyncParams(grippers="midpoint")):
        want = _subframe_step_numpy(ep, lm, v, p)
        got = subframe_step(ep, lm, v, p)
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12)
        assert got != 0.0
