"""Compiled passes of the offset estimator's ridge regressions (numba).

Private to :mod:`openh_kin.sync.ridge` and :mod:`openh_kin.sync.estimate`. The designs have few
columns (``p`` = 8 with the default features), so the numpy formulation spent most of its time
in per-call overhead of batched 8 x 8 solves and ``einsum`` contractions; these passes do the
same arithmetic in loops: block sums, the inner penalty selection, the outer held-out fits, and
the in-sample fits of :func:`~openh_kin.sync.estimate.detection_outliers`. The numpy code they
replaced is the oracle of the tests (``tests/sync/test_sync_kernels.py``) together with
:func:`~openh_kin.sync.ridge.cv_curve_naive`.

Every system is ``(G + lam * N * P + eps * I) beta = C`` with ``P`` the identity except a tiny
``1e-9`` on the intercept (column 0), solved by Gaussian elimination with partial pivoting (the
systems are symmetric positive definite; pivoting keeps a nearly singular training Gram as
accurate as LAPACK's ``gesv``, which the numpy code used).

Layouts: candidates ``K``, frames ``N``, design columns ``p``, availability groups ``G`` (target
columns with one availability pattern), ``Dm`` target slots per group (``gcols`` padded with
-1), blocks ``B``, penalties ``L``; inner fits ``J`` given as 0/1 masks over blocks.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from openh_kin._jit import jit

Array = np.ndarray[Any, Any]


@jit
def _solve(a: Array, rhs: Array, nd: int, beta: Array) -> None:
    """``beta[:, :nd] = a^-1 rhs[:, :nd]`` in place (``a`` and ``rhs`` are overwritten)."""
    p = a.shape[0]
    for c in range(p):
        piv = c
        big = abs(a[c, c])
        for r in range(c + 1, p):
            v = abs(a[r, c])
            if v > big:
                big = v
                piv = r
        if piv != c:
            for j in range(p):
                t = a[c, j]
                a[c, j] = a[piv, j]
                a[piv, j] = t
            for j in range(nd):
                t = rhs[c, j]
                rhs[c, j] = rhs[piv, j]
                rhs[piv, j] = t
        inv = 1.0 / a[c, c]
        for r in range(c + 1, p):
            f = a[r, c] * inv
            if f != 0.0:
                for j in range(c + 1, p):
                    a[r, j] -= f * a[c, j]
                for j in range(nd):
                    rhs[r, j] -= f * rhs[c, j]
    for c in range(p - 1, -1, -1):  # by columns: the inner loops run over independent targets
        inv = 1.0 / a[c, c]
        for j in range(nd):
            beta[c, j] = rhs[c, j] * inv
        for r in range(c):
            f = a[r, c]
            if f != 0.0:
                for j in range(nd):
                    rhs[r, j] -= f * beta[c, j]


@jit
def _sse(beta: Array, g: Array, c: Array, s: Array, nd: int, out: Array) -> None:
    """``out[d] = s[d] - 2 <beta_d, c_d> + beta_d^T g beta_d`` for the first ``nd`` targets."""
    p = g.shape[0]
    for d in range(nd):
        out[d] = s[d]
    for i in range(p):
        for d in range(nd):
            out[d] -= 2.0 * beta[i, d] * c[i, d]
        for j in range(p):
            gij = g[i, j]
            for d in range(nd):
                out[d] += beta[i, d] * gij * beta[j, d]


@jit
def block_sums(
    xk: Array, yz: Array, gmask: Array, gcols: Array, blk: Array, folds: int
) -> tuple[Array, Array, Array, Array]:
    """Per-block sums of every candidate design and availability group.

    Args:
        xk: ``(K, N, p)`` designs.
        yz: ``(N, D)`` targets (0 where unavailable).
        gmask: ``(G, N)`` uint8, the frames where group ``g`` is available.
        gcols: ``(G, Dm)`` target columns of each group (-1 pads).
        blk: ``(N,)`` block of each frame.
        folds: ``B``.

    Returns:
        ``gram`` ``(K, G, B, p, p)``, ``cross`` ``(K, G, B, p, Dm)``, ``ss`` ``(G, B, Dm)``,
        ``count`` ``(G, B)`` (as :class:`~openh_kin.sync.ridge.BlockStats`).
    """
    k_all, n, p = xk.shape
    n_g, dm = gcols.shape
    gram = np.zeros((k_all, n_g, folds, p, p))
    cross = np.zeros((k_all, n_g, folds, p, dm))
    ss = np.zeros((n_g, folds, dm))
    cnt = np.zeros((n_g, folds))
    ys = np.zeros(dm)
    for g in range(n_g):
        nd = 0
        while nd < dm and gcols[g, nd] >= 0:
            nd += 1
        for t in range(n):
            if gmask[g, t] == 0:
                continue
            b = blk[t]
            cnt[g, b] += 1.0
            for d in range(nd):
                ys[d] = yz[t, gcols[g, d]]
                ss[g, b, d] += ys[d] * ys[d]
            for k in range(k_all):
                for i in range(p):
                    xi = xk[k, t, i]
                    for j in range(i + 1):
                        gram[k, g, b, i, j] += xi * xk[k, t, j]
                    for d in range(nd):
                        cross[k, g, b, i, d] += xi * ys[d]
    for k in range(k_all):
        for g in range(n_g):
            for b in range(folds):
                for i in range(p):
                    for j in range(i):
                        gram[k, g, b, j, i] = gram[k, g, b, i, j]
    return gram, cross, ss, cnt


@jit
def _n_targets(gcols: Array, g: int) -> int:
    nd = 0
    while nd < gcols.shape[1] and gcols[g, nd] >= 0:
        nd += 1
    return nd


@jit
def select(
    gram: Array,
    cross: Array,
    ss: Array,
    gcols: Array,
    k: int,
    lam: Array,
    scale: float,
    jitter: float,
    abs_jitter: float,
    outs: Array,
    tests: Array,
    owner: Array,
) -> Array:
    """Penalty index per outer fold ``(B,)`` by the inner CV at candidate ``k``.

    Inner fit ``j`` leaves out the blocks ``outs[j] == 1`` and scores ``tests[j] == 1``; its
    summed squared error over every group and target is added to its outer fold
    ``owner[j]``; each fold takes the penalty of least summed error (the first on a tie).
    """
    _, n_g, folds, p, _ = gram.shape
    dm = gcols.shape[1]
    n_l = lam.size
    err = np.zeros((folds, n_l))
    g_tr = np.empty((p, p))
    c_tr = np.empty((p, dm))
    g_te = np.empty((p, p))
    c_te = np.empty((p, dm))
    s_te = np.empty(dm)
    a = np.empty((p, p))
    rhs = np.empty((p, dm))
    beta = np.empty((p, dm))
    sse = np.empty(dm)
    t_g = np.zeros((n_g, p, p))
    t_c = np.zeros((n_g, p, dm))
    for g in range(n_g):
        for b in range(folds):
            for i in range(p):
                for q in range(p):
                    t_g[g, i, q] += gram[k, g, b, i, q]
                for d in range(dm):
                    t_c[g, i, d] += cross[k, g, b, i, d]
    for j in range(outs.shape[0]):
        f = owner[j]
        for g in range(n_g):
            nd = _n_targets(gcols, g)
            for i in range(p):
                for q in range(p):
                    g_tr[i, q] = t_g[g, i, q]
                    g_te[i, q] = 0.0
                for d in range(nd):
                    c_tr[i, d] = t_c[g, i, d]
                    c_te[i, d] = 0.0
            for d in range(nd):
                s_te[d] = 0.0
            for b in range(folds):
                if outs[j, b] != 0:
                    for i in range(p):
                        for q in range(p):
                            g_tr[i, q] -= gram[k, g, b, i, q]
                        for d in range(nd):
                            c_tr[i, d] -= cross[k, g, b, i, d]
                if tests[j, b] != 0:
                    for i in range(p):
                        for q in range(p):
                            g_te[i, q] += gram[k, g, b, i, q]
                        for d in range(nd):
                            c_te[i, d] += cross[k, g, b, i, d]
                    for d in range(nd):
                        s_te[d] += ss[g, b, d]
            for li in range(n_l):
                r = lam[li] * scale
                for i in range(p):
                    for q in range(p):
                        a[i, q] = g_tr[i, q]
                    a[i, i] += (jitter * r if i == 0 else r) + abs_jitter
                    for d in range(nd):
                        rhs[i, d] = c_tr[i, d]
                _solve(a, rhs, nd, beta)
                _sse(beta, g_te, c_te, s_te, nd, sse)
                for d in range(nd):
                    err[f, li] += sse[d]
    best = np.zeros(folds, dtype=np.int64)
    for f in range(folds):
        for li in range(1, n_l):
            if err[f, li] < err[f, best[f]]:
                best[f] = li
    return best


@jit
def outer_sse(
    gram: Array,
    cross: Array,
    ss: Array,
    gcols: Array,
    n_targets: int,
    lam: Array,
    chosen: Array,
    scale: float,
    jitter: float,
    abs_jitter: float,
    scored: Array,
) -> Array:
    """Held-out SSE ``(K, D, B)`` of the outer fits.

    Fit ``(k, g, b)`` uses every block but ``b`` with penalty ``lam[chosen[k, b]]`` and is
    scored on block ``b`` (times ``scored[b]``); written to the group's target columns.
    """
    k_all, n_g, folds, p, _ = gram.shape
    dm = gcols.shape[1]
    out = np.zeros((k_all, n_targets, folds))
    t_g = np.empty((p, p))
    t_c = np.empty((p, dm))
    a = np.empty((p, p))
    rhs = np.empty((p, dm))
    beta = np.empty((p, dm))
    sse = np.empty(dm)
    for k in range(k_all):
        for g in range(n_g):
            nd = _n_targets(gcols, g)
            t_g[:] = 0.0
            t_c[:] = 0.0
            for b in range(folds):
                t_g += gram[k, g, b]
                t_c += cross[k, g, b]
            for b in range(folds):
                if scored[b] == 0.0:
                    continue
                r = lam[chosen[k, b]] * scale
                for i in range(p):
                    for q in range(p):
                        a[i, q] = t_g[i, q] - gram[k, g, b, i, q]
                    a[i, i] += (jitter * r if i == 0 else r) + abs_jitter
                    for d in range(nd):
                        rhs[i, d] = t_c[i, d] - cross[k, g, b, i, d]
                _solve(a, rhs, nd, beta)
                _sse(beta, gram[k, g, b], cross[k, g, b], ss[g, b], nd, sse)
                for d in range(nd):
                    out[k, gcols[g, d], b] = sse[d] * scored[b]
    return out


@jit
def outlier_flags(
    xk: Array, yz: Array, rows: Array, cols: Array, penalty: float, jitter: float, z: float
) -> Array:
    """``(n', d)`` values whose robust residual exceeds ``z`` at every candidate design.

    For each candidate ``k`` of ``xk`` ``(K, N, p)``, the targets ``yz[rows][:, cols]`` (one
    availability pattern) are fitted in sample on ``xk[k, rows]`` with the ridge ``penalty *
    N`` (``jitter * N`` on the intercept); a value's standardised residual is its absolute
    residual over ``1.4826`` times the median absolute residual of its target at that
    candidate (floored at ``1e-12``).
    """
    k_all, n, p = xk.shape
    nr = rows.size
    nd = cols.size
    flag = np.ones((nr, nd), dtype=np.bool_)
    g = np.empty((p, p))
    c = np.empty((p, nd))
    beta = np.empty((p, nd))
    res = np.empty((nd, nr))
    left = nr * nd  # values still flagged: once none is, no later candidate can flag one
    for k in range(k_all):
        if left == 0:
            break
        g[:] = 0.0
        c[:] = 0.0
        for t in range(nr):
            tt = rows[t]
            for i in range(p):
                xi = xk[k, tt, i]
                for j in range(i + 1):
                    g[i, j] += xi * xk[k, tt, j]
                for d in range(nd):
                    c[i, d] += xi * yz[tt, cols[d]]
        for i in range(p):
            for j in range(i):
                g[j, i] = g[i, j]
            g[i, i] += (jitter if i == 0 else penalty) * n
        _solve(g, c, nd, beta)
        for t in range(nr):
            tt = rows[t]
            for d in range(nd):
                s = yz[tt, cols[d]]
                for i in range(p):
                    s -= xk[k, tt, i] * beta[i, d]
                res[d, t] = abs(s)
        for d in range(nd):
            scale = max(1.4826 * np.median(res[d]), 1e-12)
            for t in range(nr):
                if flag[t, d] and not res[d, t] / scale > z:
                    flag[t, d] = False
                    left -= 1
    return flag


@jit
def gauss_newton_terms(
    x0: Array, xm: Array, xp: Array, y: Array, m: Array, penalty: float, jitter: float, h: float
) -> tuple[float, float]:
    """Numerator and denominator of one arm's sub-frame Gauss-Newton step.

    For each target ``d`` of ``y`` ``(n, D)`` with more than ``p + 2`` available frames
    (``m``), the in-sample ridge fit ``b`` on ``x0`` ``(n, p)`` (``penalty * n``, ``jitter * n``
    on the intercept), its residual ``r`` and the derivative ``dv = (xp - xm) b / (2 h)`` add
    ``sum(r dv) / s2`` and ``sum(dv dv) / s2`` (``s2 = max(mean(r^2), 1e-18)``).
    """
    n, p = x0.shape
    g = np.empty((p, p))
    c = np.empty((p, 1))
    beta = np.empty((p, 1))
    num = 0.0
    den = 0.0
    for d in range(y.shape[1]):
        cnt = 0
        for t in range(n):
            if m[t, d]:
                cnt += 1
        if cnt <= p + 2:
            continue
        g[:] = 0.0
        c[:] = 0.0
        for t in range(n):
            if not m[t, d]:
                continue
            for i in range(p):
                xi = x0[t, i]
                for j in range(i + 1):
                    g[i, j] += xi * x0[t, j]
                c[i, 0] += xi * y[t, d]
        for i in range(p):
            for j in range(i):
                g[j, i] = g[i, j]
            g[i, i] += (jitter if i == 0 else penalty) * n
        _solve(g, c, 1, beta)
        rr = 0.0
        rd = 0.0
        dd = 0.0
        for t in range(n):
            if not m[t, d]:
                continue
            r = y[t, d]
            dv = 0.0
            for i in range(p):
                r -= x0[t, i] * beta[i, 0]
                dv += (xp[t, i] - xm[t, i]) * beta[i, 0]
            dv /= 2.0 * h
            rr += r * r
            rd += r * dv
            dd += dv * dv
        s2 = max(rr / cnt, 1e-18)
        num += rd / s2
        den += dd / s2
    return num, den


@jit
def paired_axis_features(
    lo: Array,
    hi: Array,
    frac: float,
    pos: Array,
    quat: Array,
    jaw: Array,
    valid: Array,
    rel: Array,
    zero_norm: float,
) -> tuple[Array, Array]:
    """The ``axis`` features of states paired at a fractional offset, and their usability.

    Frame ``i`` pairs with rows ``lo[i]`` (weight ``1 - frac``) and ``hi[i]`` (``frac``):
    position and jaw blend linearly; the rotation is the slerp ``q0 ⊗ exp(frac r)`` with ``r``
    ``rel[a, lo]`` (the rotation vector from ``lo`` to ``hi``), in ``q0``'s hemisphere, where both
    partners are valid, else ``quat[a, lo]``; ``frac = 0`` takes row ``lo`` as it is.

    Args:
        lo: ``(N,)`` lower partner rows.
        hi: ``(N,)`` upper partner rows.
        frac: Weight of ``hi``, in ``[0, 1)``.
        pos: ``(A, T, 3)`` positions.
        quat: ``(A, T, 4)`` xyzw rotations.
        jaw: ``(A, T)`` jaw angles.
        valid: ``(A, T)`` validity.
        rel: ``(A, T, 3)`` rotation vector from each row to its successor.
        zero_norm: A rotation of norm at most this is unusable.

    Returns:
        ``(A, N, 7)`` features (position, tool axis = the rotation matrix's third column of the
        normalised quaternion, jaw) and ``(N,)`` whether every arm's paired state is valid and
        finite with a usable rotation.
    """
    n_a = pos.shape[0]
    n = lo.size
    out = np.empty((n_a, n, 7))
    ok = np.ones(n, dtype=np.bool_)
    q = np.empty(4)
    for a in range(n_a):
        for i in range(n):
            lo_i = lo[i]
            hi_i = hi[i]
            if frac == 0.0:
                for c in range(3):
                    out[a, i, c] = pos[a, lo_i, c]
                jw = jaw[a, lo_i]
                v = valid[a, lo_i]
                for c in range(4):
                    q[c] = quat[a, lo_i, c]
            else:
                for c in range(3):
                    out[a, i, c] = (1.0 - frac) * pos[a, lo_i, c] + frac * pos[a, hi_i, c]
                jw = (1.0 - frac) * jaw[a, lo_i] + frac * jaw[a, hi_i]
                v = valid[a, lo_i] and valid[a, hi_i]
                for c in range(4):
                    q[c] = quat[a, lo_i, c]
                if v:
                    nq = max(math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2), 1e-12)
                    x1, y1, z1, w1 = q[0] / nq, q[1] / nq, q[2] / nq, q[3] / nq
                    rx, ry, rz = (
                        rel[a, lo_i, 0] * frac,
                        rel[a, lo_i, 1] * frac,
                        rel[a, lo_i, 2] * frac,
                    )
                    theta = math.sqrt(rx * rx + ry * ry + rz * rz)
                    u = math.pi * (theta / (2.0 * math.pi) if theta != 0.0 else 1e-20)
                    k = 0.5 * (math.sin(u) / u)
                    x2, y2, z2, w2 = rx * k, ry * k, rz * k, math.cos(0.5 * theta)
                    q[0] = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
                    q[1] = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
                    q[2] = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
                    q[3] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
                    if q[0] * x1 + q[1] * y1 + q[2] * z1 + q[3] * w1 < 0:
                        for c in range(4):
                            q[c] = -q[c]
            nq = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
            fin = math.isfinite(jw) and math.isfinite(nq)
            for c in range(3):
                fin = fin and math.isfinite(out[a, i, c])
            if not (v and fin and nq > zero_norm):
                ok[i] = False
            s = max(nq, 1e-12)
            x, y, z, w = q[0] / s, q[1] / s, q[2] / s, q[3] / s
            out[a, i, 3] = 2 * (x * z + y * w)
            out[a, i, 4] = 2 * (y * z - x * w)
            out[a, i, 5] = 1 - 2 * (x * x + y * y)
            out[a, i, 6] = jw
    return out, ok
