"""Compiled CPU passes of :func:`openh_kin.reconstruct.quaternion_wls` (numba).

Private to :mod:`openh_kin.reconstruct`, imported lazily on the first CPU orientation
reconstruction (importing numba costs about half a second). Each function is one pass over
``N`` sequences of ``T`` frames and replaces the dozens of full-size tensor operations of the
torch path (``_QuaternionWLS``): the change of variables of ``eq:quaternion`` before the
solve, ``N(Z* ⊗ C)`` after it, and the two passes of the adjoint around the second solve.
The tridiagonal factorisation and solves stay with LAPACK (``?pttrf/?pttrs``), exactly as
for the raw :func:`openh_kin.reconstruct.solve_tridiagonal`.

Layouts: quaternions are scalar-last ``xyzw``, element-major ``(N, T, 4)`` (the caller's
layout: one quaternion per 32 or 16 bytes, few memory streams per pass), except the right-hand
sides and solutions of the solves, named ``*_cm``: component-major ``(4, N, T)``, the layout the
joined LAPACK call reads and writes without a copy. Masks are ``uint8``. Only the cumulative
rotations ``C``, the solution ``Z`` and per-frame scalars are kept for the backward pass; the
normalised inputs and transformed observations are recomputed there (cheaper than storing).
The formulas are those of ``_QuaternionWLS`` (``docs/reconstruction.md``), which is the oracle
of the tests.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from openh_kin._jit import jit as _jit


@_jit
def _qmul(
    x1: float, y1: float, z1: float, w1: float, x2: float, y2: float, z2: float, w2: float
) -> tuple[float, float, float, float]:
    """Hamilton product ``p ⊗ q`` (xyzw)."""
    return (
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    )


@_jit
def forward_pre(
    obs: np.ndarray[Any, Any],
    incr: np.ndarray[Any, Any],
    wq: np.ndarray[Any, Any],
    vq: np.ndarray[Any, Any],
    fm: np.ndarray[Any, Any],
    pm: np.ndarray[Any, Any],
    zero_tol: Any,
    tiny: Any,
    one: Any,
    ino: np.ndarray[Any, Any],
    ind: np.ndarray[Any, Any],
    c: np.ndarray[Any, Any],
    eps: np.ndarray[Any, Any],
    rhs_cm: np.ndarray[Any, Any],
    diag: np.ndarray[Any, Any],
    off: np.ndarray[Any, Any],
) -> int:
    """Normalisation, cumulative rotations (reset at every interval start), ``õ = ε o ⊗ C⁻¹``.

    Writes ``C`` into ``c``, the right-hand side ``wq·õ`` into ``rhs_cm``, the inverse norms
    ``ino = 1 / |o|``, ``ind = 1 / |d|`` (norms clamped below at ``tiny``; ``ino = 0`` at padding,
    ``ind = 1`` off pairs), the signs ``eps``, the matrix diagonal
    ``diag = wq + vq_{t-1} + vq_t`` and ``off (N, T)``: ``-vq_t`` with a zero in the last
    column (the joined system's coupling, read by LAPACK as ``off.ravel()[:-1]``). ``zero_tol``,
    ``tiny`` and ``one`` are scalars of the arrays' dtype, so float32 inputs are computed in
    float32 throughout (no conversions). Returns the flat index ``n·T + t`` of the first real
    frame whose observation has norm below ``zero_tol``, or ``-1``.
    """
    n_seq, t_len = wq.shape
    zero = one - one
    bad = -1
    for n in range(n_seq):
        cx, cy, cz, cw = zero, zero, zero, one
        rx, ry, rz, rw = zero, zero, zero, one
        for t in range(t_len):
            start = t == 0
            if t > 0:
                p = t - 1
                if pm[n, p]:
                    dx, dy, dz, dw = incr[n, p, 0], incr[n, p, 1], incr[n, p, 2], incr[n, p, 3]
                    nrm = max(math.sqrt(dx * dx + dy * dy + dz * dz + dw * dw), tiny)
                    inv = one / nrm
                    dx, dy, dz, dw = dx * inv, dy * inv, dz * inv, dw * inv
                    cx, cy, cz, cw = _qmul(cx, cy, cz, cw, dx, dy, dz, dw)
                else:
                    inv = one
                    cx, cy, cz, cw = zero, zero, zero, one
                    start = True
                ind[n, p] = inv
            c[n, t, 0], c[n, t, 1], c[n, t, 2], c[n, t, 3] = cx, cy, cz, cw
            w_t = wq[n, t]
            d_t = w_t
            if t > 0:
                d_t += vq[n, t - 1]
            if t < t_len - 1:
                d_t += vq[n, t]
                off[n, t] = -vq[n, t]
            else:
                off[n, t] = zero
            diag[n, t] = d_t
            if fm[n, t]:
                ox, oy, oz, ow = obs[n, t, 0], obs[n, t, 1], obs[n, t, 2], obs[n, t, 3]
                nrm = math.sqrt(ox * ox + oy * oy + oz * oz + ow * ow)
                if nrm < zero_tol and bad < 0:
                    bad = n * t_len + t
                inv = one / max(nrm, tiny)
                ox, oy, oz, ow = ox * inv, oy * inv, oz * inv, ow * inv
            else:
                inv = zero
                ox, oy, oz, ow = zero, zero, zero, zero
            ino[n, t] = inv
            ax, ay, az, aw = _qmul(ox, oy, oz, ow, -cx, -cy, -cz, cw)  # o ⊗ C⁻¹
            if start:
                rx, ry, rz, rw = ax, ay, az, aw
            e = -one if ax * rx + ay * ry + az * rz + aw * rw < zero else one
            eps[n, t] = e
            s = e * w_t
            rhs_cm[0, n, t], rhs_cm[1, n, t] = s * ax, s * ay
            rhs_cm[2, n, t], rhs_cm[3, n, t] = s * az, s * aw
    return bad


@_jit
def forward_post(
    z_cm: np.ndarray[Any, Any],
    c: np.ndarray[Any, Any],
    fm: np.ndarray[Any, Any],
    tiny: Any,
    one: Any,
    qh: np.ndarray[Any, Any],
    iny: np.ndarray[Any, Any],
) -> None:
    """``q̂ = N(Z ⊗ C)`` into ``qh``, ``1 / |Z ⊗ C|`` into ``iny`` (both zero at padding)."""
    n_seq, t_len = iny.shape
    zero = one - one
    for n in range(n_seq):
        for t in range(t_len):
            yx, yy, yz, yw = _qmul(
                z_cm[0, n, t], z_cm[1, n, t], z_cm[2, n, t], z_cm[3, n, t],
                c[n, t, 0], c[n, t, 1], c[n, t, 2], c[n, t, 3],
            )  # fmt: skip
            nrm = max(math.sqrt(yx * yx + yy * yy + yz * yz + yw * yw), tiny)
            inv = one / nrm if fm[n, t] else zero
            iny[n, t] = inv
            qh[n, t, 0], qh[n, t, 1], qh[n, t, 2], qh[n, t, 3] = (
                yx * inv, yy * inv, yz * inv, yw * inv
            )  # fmt: skip


@_jit
def backward_pre(
    grad: np.ndarray[Any, Any],
    qh: np.ndarray[Any, Any],
    iny: np.ndarray[Any, Any],
    c: np.ndarray[Any, Any],
    fm: np.ndarray[Any, Any],
    one: Any,
    gz_cm: np.ndarray[Any, Any],
    rhs_cm: np.ndarray[Any, Any],
) -> None:
    """``∂Z = ((∂q̂ - q̂ <q̂, ∂q̂>) / |y|) ⊗ C⁻¹`` (zero at padding) into ``gz_cm`` and ``rhs_cm``.

    ``rhs_cm`` is the copy the adjoint solve overwrites with ``λ`` (``gz_cm`` is read again
    after it).
    """
    n_seq, t_len = iny.shape
    zero = one - one
    for n in range(n_seq):
        for t in range(t_len):
            if fm[n, t]:
                gx, gy, gzz, gw = grad[n, t, 0], grad[n, t, 1], grad[n, t, 2], grad[n, t, 3]
                qx, qy, qz, qw = qh[n, t, 0], qh[n, t, 1], qh[n, t, 2], qh[n, t, 3]
                dot = qx * gx + qy * gy + qz * gzz + qw * gw
                inv = iny[n, t]
                gx, gy = (gx - qx * dot) * inv, (gy - qy * dot) * inv
                gzz, gw = (gzz - qz * dot) * inv, (gw - qw * dot) * inv
                ax, ay, az, aw = _qmul(
                    gx, gy, gzz, gw, -c[n, t, 0], -c[n, t, 1], -c[n, t, 2], c[n, t, 3]
                )
            else:
                ax, ay, az, aw = zero, zero, zero, zero
            gz_cm[0, n, t], gz_cm[1, n, t], gz_cm[2, n, t], gz_cm[3, n, t] = ax, ay, az, aw
            rhs_cm[0, n, t], rhs_cm[1, n, t], rhs_cm[2, n, t], rhs_cm[3, n, t] = ax, ay, az, aw


@_jit
def backward_post(
    lam_cm: np.ndarray[Any, Any],
    gz_cm: np.ndarray[Any, Any],
    z_cm: np.ndarray[Any, Any],
    obs: np.ndarray[Any, Any],
    incr: np.ndarray[Any, Any],
    ino: np.ndarray[Any, Any],
    ind: np.ndarray[Any, Any],
    c: np.ndarray[Any, Any],
    eps: np.ndarray[Any, Any],
    w: np.ndarray[Any, Any],
    v: np.ndarray[Any, Any],
    a: np.ndarray[Any, Any],
    b: np.ndarray[Any, Any],
    wq: np.ndarray[Any, Any],
    vq: np.ndarray[Any, Any],
    mean: np.ndarray[Any, Any],
    fm: np.ndarray[Any, Any],
    pm: np.ndarray[Any, Any],
    normalize: bool,
    w_min: Any,
    w_max: Any,
    v_min: Any,
    v_max: Any,
    one: Any,
    g_w: np.ndarray[Any, Any],
    g_v: np.ndarray[Any, Any],
    g_a: np.ndarray[Any, Any],
    g_b: np.ndarray[Any, Any],
    g_obs: np.ndarray[Any, Any],
    g_incr: np.ndarray[Any, Any],
) -> None:
    """All input gradients from ``λ = A⁻¹ ∂Z``: one reverse pass per sequence, then its weights.

    ``∂wq = <λ, õ - Z>``; ``∂vq_t = -<Δλ_t, ΔZ_t>``; ``∂raw = ε wq λ``; ``∂o`` through
    ``raw = o ⊗ C⁻¹`` and the normalisation; ``∂d_t = C_t⁻¹ ⊗ R_{t+1} ⊗ C_{t+1}`` projected
    through the normalisation of ``d_t``, with ``R_t = Σ_{s>=t in t's interval} (Z_s* ⊗ ∂Z_s +
    ∂raw_s* ⊗ raw_s)`` a running sum restarted at every gap (zero off pairs and at padding).
    ``∂wq`` and ``∂vq`` are held in ``g_w``, ``g_v`` while the sequence is in cache and turned
    into the gradients of the raw ``w, v, a, b`` there, as :func:`weights_backward` does.
    Scalars (bounds, ``one``) are of the arrays' dtype; the two per-sequence sums are float64.
    """
    n_seq, t_len = wq.shape
    zero = one - one
    share_t = np.empty(1, dtype=g_w.dtype)
    for n in range(n_seq):
        sx, sy, sz, sw = zero, zero, zero, zero
        acc_w = 0.0
        acc_v = 0.0
        count = 0
        for t in range(t_len - 1, -1, -1):
            lx, ly, lz, lw = lam_cm[0, n, t], lam_cm[1, n, t], lam_cm[2, n, t], lam_cm[3, n, t]
            zx, zy, zz, zw = z_cm[0, n, t], z_cm[1, n, t], z_cm[2, n, t], z_cm[3, n, t]
            cx, cy, cz, cw = c[n, t, 0], c[n, t, 1], c[n, t, 2], c[n, t, 3]
            e = eps[n, t]
            real = fm[n, t]
            if real:
                inv = ino[n, t]
                ox, oy, oz, ow = (
                    obs[n, t, 0] * inv,
                    obs[n, t, 1] * inv,
                    obs[n, t, 2] * inv,
                    obs[n, t, 3] * inv,
                )
            else:
                inv = zero
                ox, oy, oz, ow = zero, zero, zero, zero
            ax, ay, az, aw = _qmul(ox, oy, oz, ow, -cx, -cy, -cz, cw)  # raw = o ⊗ C⁻¹
            gwq = lx * (e * ax - zx) + ly * (e * ay - zy) + lz * (e * az - zz) + lw * (e * aw - zw)
            g_w[n, t] = gwq
            if real:
                acc_w += gwq * wq[n, t]
                count += 1
            if t < t_len - 1:
                gvq = -(
                    (lam_cm[0, n, t + 1] - lx) * (z_cm[0, n, t + 1] - zx)
                    + (lam_cm[1, n, t + 1] - ly) * (z_cm[1, n, t + 1] - zy)
                    + (lam_cm[2, n, t + 1] - lz) * (z_cm[2, n, t + 1] - zz)
                    + (lam_cm[3, n, t + 1] - lw) * (z_cm[3, n, t + 1] - zw)
                )
                g_v[n, t] = gvq
                acc_v += gvq * vq[n, t]  # vq is zero off pairs
            s = wq[n, t] * e
            rx, ry, rz, rw = lx * s, ly * s, lz * s, lw * s  # ∂raw
            bx, by, bz, bw = _qmul(rx, ry, rz, rw, cx, cy, cz, cw)  # ∂on = ∂raw ⊗ C
            dot = ox * bx + oy * by + oz * bz + ow * bw
            g_obs[n, t, 0], g_obs[n, t, 1] = (bx - ox * dot) * inv, (by - oy * dot) * inv
            g_obs[n, t, 2], g_obs[n, t, 3] = (bz - oz * dot) * inv, (bw - ow * dot) * inv
            if t_len < 2:
                continue
            # H_t = Z* ⊗ ∂Z + ∂raw* ⊗ raw
            hx, hy, hz, hw = _qmul(
                -zx, -zy, -zz, zw, gz_cm[0, n, t], gz_cm[1, n, t], gz_cm[2, n, t], gz_cm[3, n, t]
            )
            bx, by, bz, bw = _qmul(-rx, -ry, -rz, rw, ax, ay, az, aw)
            if t == t_len - 1 or not pm[n, t]:
                sx, sy, sz, sw = hx + bx, hy + by, hz + bz, hw + bw
            else:
                sx, sy, sz, sw = sx + hx + bx, sy + hy + by, sz + hz + bz, sw + hw + bw
            if t == 0:
                continue
            p = t - 1
            if not pm[n, p]:
                g_incr[n, p, 0], g_incr[n, p, 1] = zero, zero
                g_incr[n, p, 2], g_incr[n, p, 3] = zero, zero
                continue
            ax, ay, az, aw = _qmul(sx, sy, sz, sw, cx, cy, cz, cw)  # R_t ⊗ C_t
            ax, ay, az, aw = _qmul(
                -c[n, p, 0], -c[n, p, 1], -c[n, p, 2], c[n, p, 3], ax, ay, az, aw
            )  # C_{t-1}⁻¹ ⊗ R_t ⊗ C_t
            inv = ind[n, p]
            ex, ey, ez, ew = (
                incr[n, p, 0] * inv,
                incr[n, p, 1] * inv,
                incr[n, p, 2] * inv,
                incr[n, p, 3] * inv,
            )
            dot = ex * ax + ey * ay + ez * az + ew * aw
            g_incr[n, p, 0], g_incr[n, p, 1] = (ax - ex * dot) * inv, (ay - ey * dot) * inv
            g_incr[n, p, 2], g_incr[n, p, 3] = (az - ez * dot) * inv, (aw - ew * dot) * inv
        # the weights' adjoint (weights_backward) on this sequence's ∂wq (g_w), ∂vq (g_v)
        m = mean[n]
        sa = a[n] / m
        sb = b[n] / m
        g_a[n] = acc_w / a[n] if a[n] != 0.0 else 0.0
        g_b[n] = acc_v / b[n] if b[n] != 0.0 else 0.0
        g_m = -(acc_w + acc_v) / m if (normalize and count > 0) else 0.0
        share_t[0] = g_m / count if count > 0 else 0.0
        share = share_t[0]
        for t in range(t_len):
            x = w[n, t]
            inside = (not normalize) or (w_min <= x <= w_max)
            g_w[n, t] = sa * g_w[n, t] + share if (fm[n, t] and inside) else zero
        for t in range(t_len - 1):
            y = v[n, t]
            inside = (not normalize) or (v_min <= y <= v_max)
            g_v[n, t] = sb * g_v[n, t] if (pm[n, t] and inside) else zero


@_jit
def weights_forward(
    w: np.ndarray[Any, Any],
    v: np.ndarray[Any, Any],
    a: np.ndarray[Any, Any],
    b: np.ndarray[Any, Any],
    fm: np.ndarray[Any, Any],
    pm: np.ndarray[Any, Any],
    normalize: bool,
    w_min: float,
    w_max: float,
    v_min: float,
    v_max: float,
    wq: np.ndarray[Any, Any],
    vq: np.ndarray[Any, Any],
    mean: np.ndarray[Any, Any],
) -> None:
    """``wq = a w_n``, ``vq = b v_n`` with ``normalize_weights``' bound and real-frame mean.

    ``normalize=False``: no bound and ``mean = 1``. Off ``fm`` the value of ``w`` is ignored
    (``w_n = 1``), off ``pm`` that of ``v`` (``vq = 0``), so NaN there is harmless. The bounds
    are scalars of the arrays' dtype (no float64 conversions in float32); the mean's sum is
    float64.
    """
    n_seq, t_len = w.shape
    for n in range(n_seq):
        total = 0.0
        count = 0
        for t in range(t_len):
            if fm[n, t]:
                x = w[n, t]
                if normalize:
                    x = min(max(x, w_min), w_max)
                total += x
                count += 1
        mean[n] = total / count if (normalize and count > 0) else 1.0
        m = mean[n]  # in the arrays' dtype from here on
        sa = a[n] / m
        sb = b[n] / m
        for t in range(t_len):
            if fm[n, t]:
                x = w[n, t]
                if normalize:
                    x = min(max(x, w_min), w_max)
                wq[n, t] = sa * x
            else:
                wq[n, t] = sa
        for t in range(t_len - 1):
            if pm[n, t]:
                x = v[n, t]
                if normalize:
                    x = min(max(x, v_min), v_max)
                vq[n, t] = sb * x
            else:
                vq[n, t] = 0.0


@_jit
def weights_backward(
    g_wq: np.ndarray[Any, Any],
    g_vq: np.ndarray[Any, Any],
    w: np.ndarray[Any, Any],
    v: np.ndarray[Any, Any],
    a: np.ndarray[Any, Any],
    b: np.ndarray[Any, Any],
    wq: np.ndarray[Any, Any],
    vq: np.ndarray[Any, Any],
    mean: np.ndarray[Any, Any],
    fm: np.ndarray[Any, Any],
    pm: np.ndarray[Any, Any],
    normalize: bool,
    w_min: float,
    w_max: float,
    v_min: float,
    v_max: float,
    g_w: np.ndarray[Any, Any],
    g_v: np.ndarray[Any, Any],
    g_a: np.ndarray[Any, Any],
    g_b: np.ndarray[Any, Any],
) -> None:
    """Adjoint of :func:`weights_forward` (``clamp`` passes gradient inside its closed bounds).

    With ``wq = a x / m``, ``vq = b y / m`` and ``m`` the mean of the bounded real ``x``:
    ``∂x = a/m ∂wq + ∂m / count``, ``∂y = b/m ∂vq``, ``∂m = -Σ(∂wq wq + ∂vq vq) / m``,
    ``∂a = Σ ∂wq wq / a``, ``∂b = Σ ∂vq vq / b`` (sums over real frames and pairs).
    """
    n_seq, t_len = w.shape
    share_t = np.empty(1, dtype=g_w.dtype)
    for n in range(n_seq):
        m = mean[n]
        sa = a[n] / m
        sb = b[n] / m
        acc_w = 0.0
        acc_v = 0.0
        count = 0
        for t in range(t_len):
            if fm[n, t]:
                acc_w += g_wq[n, t] * wq[n, t]
                count += 1
        for t in range(t_len - 1):
            if pm[n, t]:
                acc_v += g_vq[n, t] * vq[n, t]
        g_a[n] = acc_w / a[n] if a[n] != 0.0 else 0.0
        g_b[n] = acc_v / b[n] if b[n] != 0.0 else 0.0
        g_m = -(acc_w + acc_v) / m if (normalize and count > 0) else 0.0
        share_t[0] = g_m / count if count > 0 else 0.0
        share = share_t[0]  # in the arrays' dtype
        for t in range(t_len):
            if fm[n, t]:
                x = w[n, t]
                inside = (not normalize) or (w_min <= x <= w_max)
                g_w[n, t] = sa * g_wq[n, t] + share if inside else 0.0
            else:
                g_w[n, t] = 0.0
        for t in range(t_len - 1):
            if pm[n, t]:
                y = v[n, t]
                inside = (not normalize) or (v_min <= y <= v_max)
                g_v[n, t] = sb * g_vq[n, t] if inside else 0.0
            else:
                g_v[n, t] = 0.0


@_jit
def euclidean_forward(
    obs: np.ndarray[Any, Any],
    incr: np.ndarray[Any, Any],
    wq: np.ndarray[Any, Any],
    vq: np.ndarray[Any, Any],
    inv_s2: np.ndarray[Any, Any],
    fm: np.ndarray[Any, Any],
    pm: np.ndarray[Any, Any],
    diag: np.ndarray[Any, Any],
    off: np.ndarray[Any, Any],
    rhs: np.ndarray[Any, Any],
) -> None:
    """``eq:normal`` for every coordinate ``k`` with ``V = vq / s_k²``.

    ``diag = w + V_{t-1} + V_t``, ``off = -V_t``, ``rhs = w o + V_{t-1} d_{t-1} - V_t d_t``;
    ``obs (N, T, K)``, ``incr (N, T-1, K)`` (zero off ``fm`` / ``pm``; ``vq`` is already zero
    off pairs); outputs component-major ``(K, N, T)`` / ``(K, N, T-1)``.
    """
    n_seq, t_len = wq.shape
    k_dim = inv_s2.shape[0]
    for k in range(k_dim):
        s = inv_s2[k]
        for n in range(n_seq):
            prev_v = 0.0
            prev_vd = 0.0
            for t in range(t_len):
                w_t = wq[n, t]
                r = w_t * obs[n, t, k] if fm[n, t] else 0.0
                d_t = w_t + prev_v
                if t < t_len - 1:
                    v_t = vq[n, t] * s
                    vd = v_t * incr[n, t, k] if pm[n, t] else 0.0
                    d_t += v_t
                    off[k, n, t] = -v_t
                    r -= vd
                else:
                    v_t = 0.0
                    vd = 0.0
                diag[k, n, t] = d_t
                rhs[k, n, t] = r + prev_vd
                prev_v = v_t
                prev_vd = vd


@_jit
def euclidean_backward(
    lam: np.ndarray[Any, Any],
    x: np.ndarray[Any, Any],
    obs: np.ndarray[Any, Any],
    incr: np.ndarray[Any, Any],
    wq: np.ndarray[Any, Any],
    vq: np.ndarray[Any, Any],
    inv_s2: np.ndarray[Any, Any],
    fm: np.ndarray[Any, Any],
    pm: np.ndarray[Any, Any],
    g_wq: np.ndarray[Any, Any],
    g_vq: np.ndarray[Any, Any],
    g_s: np.ndarray[Any, Any],
    g_obs: np.ndarray[Any, Any],
    g_incr: np.ndarray[Any, Any],
) -> None:
    """Adjoint of :func:`euclidean_forward` and the solve, from ``λ = A⁻¹ ∂U`` ``(K, N, T)``.

    ``∂o = w λ``, ``∂d = V Δλ``, ``∂w = Σ_k λ (o - U)``, ``∂V = Δλ (d - ΔU)`` then
    ``∂vq = Σ_k ∂V / s_k²`` and ``∂(1/s_k²) = Σ ∂V vq`` (zeros off frames and pairs).
    """
    n_seq, t_len = wq.shape
    k_dim = inv_s2.shape[0]
    for k in range(k_dim):
        g_s[k] = 0.0
    for n in range(n_seq):
        for t in range(t_len):
            acc = 0.0
            for k in range(k_dim):
                if fm[n, t]:
                    g_obs[n, t, k] = wq[n, t] * lam[k, n, t]
                    acc += lam[k, n, t] * (obs[n, t, k] - x[k, n, t])
                else:
                    g_obs[n, t, k] = 0.0
            g_wq[n, t] = acc
            if t < t_len - 1:
                acc = 0.0
                for k in range(k_dim):
                    s = inv_s2[k]
                    dl = lam[k, n, t + 1] - lam[k, n, t]
                    if pm[n, t]:
                        g_incr[n, t, k] = vq[n, t] * s * dl
                        gv = dl * (incr[n, t, k] - (x[k, n, t + 1] - x[k, n, t]))
                    else:
                        g_incr[n, t, k] = 0.0
                        gv = -dl * (x[k, n, t + 1] - x[k, n, t])
                    acc += gv * s
                    g_s[k] += gv * vq[n, t]
                g_vq[n, t] = acc
