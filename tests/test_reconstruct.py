"""Tests of openh_kin.reconstruct against scipy, dense solves, finite differences and scipy.optimize."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.optimize as sopt
import torch
from scipy.spatial.transform import Rotation

from openh_kin.errors import SolverError
from openh_kin.reconstruct import (
    KERNELS,
    WeightBounds,
    cumulative_rotations,
    euclidean_wls,
    normalize_weights,
    quaternion_wls,
    select_kernel,
    solve_tridiagonal,
    transform_observations,
    tridiagonal_system,
)

F64 = torch.float64


def random_spd(gen: torch.Generator, batch: tuple[int, ...], t: int, dtype=F64):
    """Random SPD tridiagonal systems; some off-diagonals are zero (gaps)."""
    off = torch.randn((*batch, max(t - 1, 0)), generator=gen, dtype=dtype)
    if t > 3:
        off[..., 1] = 0.0
    z = torch.zeros((*batch, 1), dtype=dtype)
    a = off.abs()
    diag = 0.1 + torch.rand((*batch, t), generator=gen, dtype=dtype)
    diag = diag + torch.cat([z, a], -1) + torch.cat([a, z], -1)
    return diag, off


def scipy_solve(diag: np.ndarray, off: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Oracle: scipy.linalg.solveh_banded per system (n = 1 done by hand: scipy rejects it)."""
    if diag.shape[0] == 1:
        return rhs / (diag[0] if rhs.ndim == 1 else diag[0, None])
    ab = np.stack([np.concatenate([[0.0], off]), diag])
    return sla.solveh_banded(ab, rhs)


def dense(diag: np.ndarray, off: np.ndarray) -> np.ndarray:
    return np.diag(diag) + np.diag(off, 1) + np.diag(off, -1)


# ---------------------------------------------------------------------------------- solver


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("t", [1, 2, 3, 5, 64, 129])
@pytest.mark.parametrize("matrix_rhs", [False, True])
def test_solver_matches_solveh_banded(kernel: str, t: int, matrix_rhs: bool) -> None:
    gen = torch.Generator().manual_seed(t)
    diag, off = random_spd(gen, (3, 2), t)
    shape = (3, 2, t, 3) if matrix_rhs else (3, 2, t)
    rhs = torch.randn(shape, generator=gen, dtype=F64)
    x = solve_tridiagonal(diag, off, rhs, kernel=kernel)  # type: ignore[arg-type]
    assert x.shape == rhs.shape and x.dtype == F64
    for i in range(3):
        for j in range(2):
            ref = scipy_solve(diag[i, j].numpy(), off[i, j].numpy(), rhs[i, j].numpy())
            np.testing.assert_allclose(x[i, j].numpy(), ref, rtol=0, atol=1e-10)


@pytest.mark.parametrize("kernel", KERNELS)
def test_solver_float32(kernel: str) -> None:
    gen = torch.Generator().manual_seed(1)
    diag, off = random_spd(gen, (4,), 200)
    rhs = torch.randn((4, 200, 2), generator=gen, dtype=F64)
    x32 = solve_tridiagonal(diag.float(), off.float(), rhs.float(), kernel=kernel)  # type: ignore[arg-type]
    x64 = solve_tridiagonal(diag, off, rhs, kernel=kernel)  # type: ignore[arg-type]
    assert x32.dtype == torch.float32
    scale = x64.abs().max()
    assert float((x32.double() - x64).abs().max() / scale) < 1e-5


def test_kernels_agree_on_large_batch() -> None:
    gen = torch.Generator().manual_seed(2)
    diag, off = random_spd(gen, (16,), 1000)
    rhs = torch.randn((16, 1000, 4), generator=gen, dtype=F64)
    xs = [solve_tridiagonal(diag, off, rhs, kernel=k) for k in KERNELS]  # type: ignore[arg-type]
    for x in xs[1:]:
        torch.testing.assert_close(x, xs[0], rtol=0, atol=1e-10)


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("matrix_rhs", [False, True])
def test_solver_gradcheck(kernel: str, matrix_rhs: bool) -> None:
    gen = torch.Generator().manual_seed(3)
    diag, off = random_spd(gen, (2,), 7)
    rhs = torch.randn((2, 7, 2) if matrix_rhs else (2, 7), generator=gen, dtype=F64)
    inputs = tuple(x.clone().requires_grad_() for x in (diag, off, rhs))

    def f(d, e, r):
        return solve_tridiagonal(d, e, r, kernel=kernel)  # type: ignore[arg-type]

    assert torch.autograd.gradcheck(f, inputs)
    assert torch.autograd.gradgradcheck(f, inputs)


def test_solver_gradient_formula_matches_dense_inverse() -> None:
    """dL/dA = -λ xᵀ for a dense A; the off-diagonal entry couples (i, i+1) both ways."""
    gen = torch.Generator().manual_seed(4)
    diag, off = random_spd(gen, (), 9)
    rhs = torch.randn(9, generator=gen, dtype=F64)
    g = torch.randn(9, generator=gen, dtype=F64)
    d, e = diag.clone().requires_grad_(), off.clone().requires_grad_()
    (solve_tridiagonal(d, e, rhs) * g).sum().backward()
    a = dense(diag.numpy(), off.numpy())
    x = np.linalg.solve(a, rhs.numpy())
    lam = np.linalg.solve(a, g.numpy())
    ga = -np.outer(lam, x)
    assert d.grad is not None and e.grad is not None
    np.testing.assert_allclose(d.grad.numpy(), np.diag(ga), atol=1e-12)
    np.testing.assert_allclose(e.grad.numpy(), np.diag(ga, 1) + np.diag(ga, -1), atol=1e-12)


@pytest.mark.parametrize("kernel", KERNELS)
def test_gaps_equal_separate_solves(kernel: str) -> None:
    gen = torch.Generator().manual_seed(5)
    diag, off = random_spd(gen, (), 30)
    off = off.clone()
    cuts = [7, 8, 20]  # pairs (7, 8), (8, 9), (20, 21) broken: pieces [0,8) [8,9) [9,21) [21,30)
    off[cuts] = 0.0
    rhs = torch.randn(30, 2, generator=gen, dtype=F64)
    x = solve_tridiagonal(diag, off, rhs, kernel=kernel)  # type: ignore[arg-type]
    bounds = [0, 8, 9, 21, 30]
    for a, b in itertools.pairwise(bounds):
        piece = solve_tridiagonal(diag[a:b], off[a : b - 1], rhs[a:b], kernel=kernel)  # type: ignore[arg-type]
        torch.testing.assert_close(x[a:b], piece, rtol=0, atol=1e-12)


def test_solver_broadcast_and_noncontiguous() -> None:
    gen = torch.Generator().manual_seed(6)
    diag, off = random_spd(gen, (1,), 12)  # one matrix shared by a batch of right-hand sides
    rhs_t = torch.randn(12, 5, generator=gen, dtype=F64)
    rhs = rhs_t.t()  # (5, 12), non-contiguous
    assert not rhs.is_contiguous()
    d, e, r = (x.clone().requires_grad_() for x in (diag, off, rhs))
    x = solve_tridiagonal(d, e, r)
    assert x.shape == (5, 12)
    ref = scipy_solve(diag[0].numpy(), off[0].numpy(), rhs_t.numpy()).T
    np.testing.assert_allclose(x.detach().numpy(), ref, atol=1e-12)
    x.sum().backward()
    assert d.grad is not None and d.grad.shape == (1, 12)
    assert e.grad is not None and e.grad.shape == (1, 11)
    # The shared matrix's gradient is the sum of the per-system gradients.
    d2 = diag.expand(5, 12).clone().requires_grad_()
    solve_tridiagonal(d2, off, rhs).sum().backward()
    assert d2.grad is not None
    torch.testing.assert_close(d.grad, d2.grad.sum(0, keepdim=True))
    # A shared matrix with K right-hand sides in the last axis gives the same solution.
    xk = solve_tridiagonal(diag[0], off[0], rhs_t)
    torch.testing.assert_close(xk, x.detach().t())


@pytest.mark.parametrize("kernel", KERNELS)
def test_non_positive_definite_reports_batch_index(kernel: str) -> None:
    gen = torch.Generator().manual_seed(7)
    diag, off = random_spd(gen, (2, 3), 40)
    # Positive diagonal, yet indefinite: a long chain with |off| close to diag.
    diag[1, 2] = 1.0
    off[1, 2] = 0.9
    a = dense(diag[1, 2].numpy(), off[1, 2].numpy())
    assert np.linalg.eigvalsh(a).min() < 0 and (np.diag(a) > 0).all()
    rhs = torch.ones(2, 3, 40, dtype=F64)
    with pytest.raises(SolverError, match=r"batch index \(1, 2\)"):
        solve_tridiagonal(diag, off, rhs, kernel=kernel)  # type: ignore[arg-type]
    diag2, off2 = random_spd(gen, (4,), 10)
    diag2[3, 0] = float("nan")
    with pytest.raises(SolverError, match=r"batch index \(3,\)"):
        solve_tridiagonal(diag2, off2, torch.ones(4, 10, dtype=F64), kernel=kernel)  # type: ignore[arg-type]
    diag2[3, 0] = -1.0
    with pytest.raises(SolverError, match="not positive definite"):
        solve_tridiagonal(diag2, off2, torch.ones(4, 10, dtype=F64), kernel=kernel)  # type: ignore[arg-type]


def test_solver_argument_errors() -> None:
    d = torch.ones(4, 5, dtype=F64)
    with pytest.raises(ValueError, match="off"):
        solve_tridiagonal(d, torch.zeros(4, 5, dtype=F64), torch.ones(4, 5, dtype=F64))
    with pytest.raises(ValueError, match="rhs"):
        solve_tridiagonal(d, torch.zeros(4, 4, dtype=F64), torch.ones(4, 5, 2, 1, dtype=F64))
    with pytest.raises(ValueError, match="broadcast"):
        solve_tridiagonal(d, torch.zeros(3, 4, dtype=F64), torch.ones(4, 5, dtype=F64))
    with pytest.raises(ValueError, match="float32 or float64"):
        solve_tridiagonal(d.half(), torch.zeros(4, 4).half(), torch.ones(4, 5).half())
    with pytest.raises(ValueError, match="kernel"):
        solve_tridiagonal(d, torch.zeros(4, 4, dtype=F64), d, kernel="cholesky")  # type: ignore[arg-type]
    empty = solve_tridiagonal(torch.ones(0, 5), torch.zeros(0, 4), torch.ones(0, 5))
    assert empty.shape == (0, 5)


def test_select_kernel() -> None:
    assert select_kernel("cpu") == "lapack"
    assert select_kernel(torch.device("cuda", 0)) == "pcr"
    assert select_kernel("cpu", "pcr") == "pcr"
    with pytest.raises(ValueError, match="kernel"):
        select_kernel("cpu", "bogus")  # type: ignore[arg-type]


# --------------------------------------------------------------------------- Euclidean WLS


def dense_wls(obs, incr, w, v, lam, s, pair_mask):
    """Oracle: stacked weighted least squares of eq:euclidean, one coordinate at a time."""
    t, k = obs.shape
    out = np.zeros((t, k))
    for c in range(k):
        rows, rhs = [], []
        for i in range(t):
            r = np.zeros(t)
            r[i] = np.sqrt(w[i])
            rows.append(r)
            rhs.append(np.sqrt(w[i]) * obs[i, c])
        for i in range(t - 1):
            if pair_mask[i]:
                sw = np.sqrt(lam * v[i] / s[c] ** 2)
                r = np.zeros(t)
                r[i], r[i + 1] = -sw, sw
                rows.append(r)
                rhs.append(sw * incr[i, c])
        out[:, c] = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    return out


def euclid_case(gen: torch.Generator, batch=(2, 2), t=25, k=3):
    obs = torch.randn((*batch, t, k), generator=gen, dtype=F64)
    incr = 0.3 * torch.randn((*batch, t - 1, k), generator=gen, dtype=F64)
    w = 0.2 + torch.rand((*batch, t), generator=gen, dtype=F64)
    v = torch.rand((*batch, t - 1), generator=gen, dtype=F64)
    v[..., 3] = 0.0  # a zero motion weight inside an interval (allowed, Proposition 1)
    pm = torch.ones((*batch, t - 1), dtype=torch.bool)
    pm[..., (t - 1) // 2] = False
    pm.reshape(-1, t - 1)[-1, t - 3] = False  # one more gap in the last sequence only
    return obs, incr, w, v, pm


def test_euclidean_recovers_noiseless_trajectory() -> None:
    gen = torch.Generator().manual_seed(10)
    u = torch.randn(2, 2, 40, 3, generator=gen, dtype=F64).cumsum(-2)
    _, _, w, v, _ = euclid_case(gen, t=40)
    pm = torch.rand(2, 2, 39, generator=gen) > 0.1
    incr = u[..., 1:, :] - u[..., :-1, :]
    incr = torch.where(pm[..., None], incr, torch.full_like(incr, 1e3))  # unused at gaps
    out = euclidean_wls(
        u, incr, w, v, lam=2.5, incr_scale=torch.tensor([0.5, 1.0, 2.0]), pair_mask=pm
    )
    torch.testing.assert_close(out, u, rtol=0, atol=1e-10)


@pytest.mark.parametrize("uniform", [True, False])
def test_euclidean_equals_dense_least_squares(uniform: bool) -> None:
    gen = torch.Generator().manual_seed(11)
    obs, incr, w, v, pm = euclid_case(gen)
    if uniform:
        w, v = torch.ones_like(w), torch.ones_like(v)
    s = np.array([0.3, 1.0, 3.0])
    lam = 1.7
    out = euclidean_wls(obs, incr, w, v, lam=lam, incr_scale=torch.tensor(s), pair_mask=pm)
    for i in range(2):
        for j in range(2):
            ref = dense_wls(
                obs[i, j].numpy(),
                incr[i, j].numpy(),
                w[i, j].numpy(),
                v[i, j].numpy(),
                lam,
                s,
                pm[i, j].numpy(),
            )
            np.testing.assert_allclose(out[i, j].numpy(), ref, atol=1e-10)


def test_euclidean_padding_matches_separate_episodes() -> None:
    gen = torch.Generator().manual_seed(12)
    obs, incr, w, v, pm = euclid_case(gen, batch=(3,), t=30, k=1)
    lengths = [30, 17, 1]
    fm = torch.arange(30)[None, :] < torch.tensor(lengths)[:, None]
    # Garbage (NaN) in the padding must reach neither the solution nor the gradients.
    obs = torch.where(fm[..., None], obs, torch.nan)
    w = torch.where(fm, w, torch.nan)
    leaves = [x.clone().requires_grad_() for x in (obs, incr, w, v)]
    lam = torch.tensor(0.8, dtype=F64, requires_grad=True)
    out = euclidean_wls(*leaves, lam=lam, incr_scale=0.5, pair_mask=pm, frame_mask=fm)
    assert torch.equal(out[~fm], torch.zeros_like(out[~fm]))
    for b, n in enumerate(lengths):
        one = euclidean_wls(
            obs[b, :n],
            incr[b, : n - 1],
            w[b, :n],
            v[b, : n - 1],
            lam=0.8,
            incr_scale=0.5,
            pair_mask=pm[b, : n - 1],
        )
        torch.testing.assert_close(out[b, :n], one, rtol=0, atol=1e-12)
    out[fm].sum().backward()
    for x in leaves[:3]:
        assert x.grad is not None and torch.isfinite(x.grad).all()
    assert leaves[0].grad is not None and leaves[2].grad is not None
    assert (leaves[0].grad[~fm] == 0).all() and (leaves[2].grad[~fm] == 0).all()
    assert lam.grad is not None and torch.isfinite(lam.grad)


def test_euclidean_gradcheck() -> None:
    gen = torch.Generator().manual_seed(13)
    obs, incr, w, v, pm = euclid_case(gen, batch=(2,), t=6, k=2)
    v = v + 0.1
    lam = torch.tensor([[0.7], [1.3]], dtype=F64)  # per batch entry
    inputs = tuple(x.clone().requires_grad_() for x in (obs, incr, w, v, lam))

    def f(o, d, ww, vv, la):
        return euclidean_wls(
            o, d, ww, vv, lam=la[:, 0], incr_scale=torch.tensor([0.5, 2.0]), pair_mask=pm
        )

    assert torch.autograd.gradcheck(f, inputs)


def test_normalize_weights_bounds_and_mean() -> None:
    w = torch.tensor([[1e-6, 2.0, 4.0, 1e9], [1.0, 1.0, 1.0, 7.0]], dtype=F64)
    v = torch.tensor([[-1.0, 1.0, 1e9], [1.0, 1.0, 1.0]], dtype=F64)
    fm = torch.tensor([[True, True, True, True], [True, True, True, False]])
    b = WeightBounds(w_min=1e-2, w_max=10.0, v_min=0.0, v_max=5.0)
    wn, vn = normalize_weights(w, v, frame_mask=fm, bounds=b)
    m0 = (1e-2 + 2.0 + 4.0 + 10.0) / 4
    torch.testing.assert_close(wn[0], torch.tensor([1e-2, 2.0, 4.0, 10.0], dtype=F64) / m0)
    torch.testing.assert_close(vn[0], torch.tensor([0.0, 1.0, 5.0], dtype=F64) / m0)
    torch.testing.assert_close(wn[1], torch.tensor([1.0, 1.0, 1.0, 1.0], dtype=F64))
    torch.testing.assert_close(wn[fm].reshape(-1)[:4].mean(), torch.tensor(1.0, dtype=F64))
    with pytest.raises(ValueError, match="w_min"):
        WeightBounds(w_min=0.0)


def test_normalisation_leaves_minimiser_unchanged() -> None:
    gen = torch.Generator().manual_seed(14)
    obs, incr, w, v, pm = euclid_case(gen)
    a = euclidean_wls(obs, incr, w, v, lam=1.0, incr_scale=1.0, pair_mask=pm, normalize=True)
    b = euclidean_wls(obs, incr, w, v, lam=1.0, incr_scale=1.0, pair_mask=pm, normalize=False)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    with pytest.raises(SolverError, match="batch index"):
        euclidean_wls(obs, incr, -w, v, lam=1.0, incr_scale=1.0, pair_mask=pm, normalize=False)
    with pytest.raises(ValueError, match="incr"):
        euclidean_wls(obs, incr[..., :2], w, v, lam=1.0, incr_scale=1.0)
    with pytest.raises(ValueError, match="lam"):
        euclidean_wls(obs, incr, w, v, lam=0.0, incr_scale=1.0)


def test_proposition_1_euclidean() -> None:
    """Positive definite system for w > 0, v >= 0; the solution is the unique minimiser."""
    gen = torch.Generator().manual_seed(15)
    t = 20
    w = 0.01 + torch.rand(t, generator=gen, dtype=F64)
    v = torch.rand(t - 1, generator=gen, dtype=F64)
    v[::3] = 0.0
    o = torch.randn(t, generator=gen, dtype=F64)
    d = torch.randn(t - 1, generator=gen, dtype=F64)
    diag, off, rhs = tridiagonal_system(w, v, o, d)
    a = dense(diag.numpy(), off.numpy())
    bmat = np.zeros((t - 1, t))
    bmat[np.arange(t - 1), np.arange(t - 1)] = -1.0
    bmat[np.arange(t - 1), np.arange(1, t)] = 1.0
    np.testing.assert_allclose(a, np.diag(w) + bmat.T @ np.diag(v) @ bmat, atol=1e-14)
    assert np.linalg.eigvalsh(a).min() > 0
    u = solve_tridiagonal(diag, off, rhs).numpy()

    def energy(x):
        return np.sum(w.numpy() * (x - o.numpy()) ** 2) + np.sum(
            v.numpy() * (np.diff(x) - d.numpy()) ** 2
        )

    rng = np.random.default_rng(0)
    e0 = energy(u)
    for _ in range(20):
        assert energy(u + 1e-3 * rng.normal(size=t)) > e0
    grad = 2 * (a @ u - rhs.numpy())
    assert np.abs(grad).max() < 1e-10


# -------------------------------------------------------------------------- quaternion WLS


def rand_quat(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Oracle Hamilton product (xyzw), checked against scipy's rotation composition."""
    h = quat_mul_plain(p, q)
    r = (Rotation.from_quat(p) * Rotation.from_quat(q)).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(r * h, axis=-1)), 1.0, atol=1e-12)
    return h


def smooth_rotations(rng: np.random.Generator, t: int) -> np.ndarray:
    rv = np.cumsum(0.15 * rng.normal(size=(t, 3)), axis=0)
    return Rotation.from_rotvec(rv).as_quat()


def quat_case(seed: int, t: int = 8, noise: float = 0.1):
    rng = np.random.default_rng(seed)
    q_true = smooth_rotations(rng, t)
    obs = (
        Rotation.from_rotvec(noise * rng.normal(size=(t, 3))) * Rotation.from_quat(q_true)
    ).as_quat()
    obs *= rng.choice([-1.0, 1.0], size=(t, 1))
    rel = Rotation.from_quat(q_true[:-1]).inv() * Rotation.from_quat(q_true[1:])
    incr = (Rotation.from_rotvec(noise * rng.normal(size=(t - 1, 3))) * rel).as_quat()
    incr *= rng.choice([-1.0, 1.0], size=(t - 1, 1))
    w = rng.uniform(0.3, 1.5, size=t)
    v = rng.uniform(0.3, 1.5, size=t - 1)
    pm = np.ones(t - 1, dtype=bool)
    if t > 5:
        pm[4] = False
    return q_true, obs, incr, w, v, pm


def oracle_c(incr: np.ndarray, pm: np.ndarray) -> np.ndarray:
    t = incr.shape[0] + 1
    c = np.zeros((t, 4))
    c[0] = [0, 0, 0, 1]
    for i in range(t - 1):
        c[i + 1] = quat_mul(c[i], incr[i]) if pm[i] else [0, 0, 0, 1]
    return c


def test_cumulative_rotations_match_loop() -> None:
    _, _, incr, _, _, pm = quat_case(20, t=40)
    pm[[11, 12, 30]] = False
    c = cumulative_rotations(torch.tensor(incr), torch.tensor(pm)).numpy()
    np.testing.assert_allclose(c, oracle_c(incr, pm), atol=1e-12)


def test_transform_observations_aligns_to_first_in_interval() -> None:
    _, obs, incr, _, _, pm = quat_case(21, t=12)
    c = cumulative_rotations(torch.tensor(incr), torch.tensor(pm))
    ot, eps = transform_observations(torch.tensor(obs), c, torch.tensor(pm))
    raw = quat_mul(obs, c.numpy() * np.array([-1, -1, -1, 1]))
    np.testing.assert_allclose(ot.numpy(), raw * eps.numpy()[:, None], atol=1e-12)
    first = np.where(np.arange(12) < 5, 0, 5)
    dots = np.sum(ot.numpy() * ot.numpy()[first], axis=1)
    assert (dots >= 0).all()
    np.testing.assert_allclose(ot.numpy()[[0, 5]], obs[[0, 5]], atol=1e-12)  # C = 1 at starts


LAM, SQ, SDQ = 1.3, 0.4, 0.25


def run_qwls(obs, incr, w, v, pm, **kw):
    out = quaternion_wls(
        torch.tensor(obs),
        torch.tensor(incr),
        torch.tensor(w),
        torch.tensor(v),
        lam=LAM,
        s_q=SQ,
        s_dq=SDQ,
        pair_mask=torch.tensor(pm),
        **kw,
    )
    return out.numpy()


def test_quaternion_matches_direct_minimisation() -> None:
    _, obs, incr, w, v, pm = quat_case(22, t=8)
    out = run_qwls(obs, incr, w, v, pm)
    t = 8
    c = oracle_c(incr, pm)
    raw = quat_mul(obs, c * np.array([-1, -1, -1, 1]))
    starts = np.where(np.arange(t) < 5, 0, 5)
    eps = np.where(np.sum(raw * raw[starts], axis=1) < 0, -1.0, 1.0)
    ot = raw * eps[:, None]
    wn = w / w.mean()
    vn = v / w.mean()
    ww = 4 * wn / SQ**2
    vv = 4 * LAM * vn / SDQ**2 * pm

    def e_q(zf):  # eq:quaternion
        z = zf.reshape(t, 4)
        return np.sum(ww * np.sum((z - ot) ** 2, 1)) + np.sum(
            vv * np.sum(np.diff(z, axis=0) ** 2, 1)
        )

    res = sopt.minimize(e_q, ot.ravel(), method="BFGS", options={"gtol": 1e-12})
    z = res.x.reshape(t, 4)
    q_ref = quat_mul(z / np.linalg.norm(z, axis=1, keepdims=True), c)
    np.testing.assert_allclose(out, q_ref, atol=1e-6)

    # The same solution, minimised in quaternion space (proof of Proposition 1):
    # Σ W ||Q_t - ε_t o_t||² + Σ V ||Q_j - Q_i ⊗ d_i||², then normalised.
    def resid(qf):
        q = qf.reshape(t, 4)
        r1 = np.sqrt(ww)[:, None] * (q - eps[:, None] * obs)
        r2 = np.sqrt(vv)[:, None] * (q[1:] - quat_mul_plain(q[:-1], incr))
        return np.concatenate([r1.ravel(), r2.ravel()])

    ls = sopt.least_squares(resid, (eps[:, None] * obs).ravel(), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    qq = ls.x.reshape(t, 4)
    np.testing.assert_allclose(out, qq / np.linalg.norm(qq, axis=1, keepdims=True), atol=1e-6)


def quat_mul_plain(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of arbitrary (non-unit) xyzw quaternions, written out."""
    w = p[..., 3] * q[..., 3] - np.sum(p[..., :3] * q[..., :3], axis=-1)
    x = p[..., 3:] * q[..., :3] + q[..., 3:] * p[..., :3] + np.cross(p[..., :3], q[..., :3])
    return np.concatenate([x, w[..., None]], axis=-1)


def test_quaternion_sign_flip_invariance() -> None:
    _, obs, incr, w, v, pm = quat_case(23, t=10)
    base = run_qwls(obs, incr, w, v, pm)
    for t in (2, 7, 9):  # not the first frame of an interval: output unchanged
        flipped = obs.copy()
        flipped[t] *= -1
        np.testing.assert_allclose(run_qwls(flipped, incr, w, v, pm), base, atol=1e-12)
    for t in (0, 5):  # first frame of an interval: same rotations, interval's sign flips
        flipped = obs.copy()
        flipped[t] *= -1
        out = run_qwls(flipped, incr, w, v, pm)
        np.testing.assert_allclose(np.abs(np.sum(out * base, axis=1)), 1.0, atol=1e-12)
    flipped_incr = incr * np.array([[-1.0]] * 9)  # increment signs do not matter either
    out = run_qwls(obs, flipped_incr, w, v, pm)
    np.testing.assert_allclose(np.abs(np.sum(out * base, axis=1)), 1.0, atol=1e-12)


def test_quaternion_recovers_noiseless_trajectory() -> None:
    q_true, obs, incr, w, v, pm = quat_case(24, t=30, noise=0.0)
    out = run_qwls(obs, incr, w, v, pm)
    np.testing.assert_allclose(np.abs(np.sum(out * q_true, axis=1)), 1.0, atol=1e-12)


def test_quaternion_padding_and_gradcheck() -> None:
    cases = [quat_case(30 + i, t=9) for i in range(2)]
    obs = torch.tensor(np.stack([c[1] for c in cases]))
    incr = torch.tensor(np.stack([c[2] for c in cases]))
    w = torch.tensor(np.stack([c[3] for c in cases]))
    v = torch.tensor(np.stack([c[4] for c in cases]))
    pm = torch.tensor(np.stack([c[5] for c in cases]))
    fm = torch.ones(2, 9, dtype=torch.bool)
    fm[1, 6:] = False
    out = quaternion_wls(obs, incr, w, v, lam=LAM, s_q=SQ, s_dq=SDQ, pair_mask=pm, frame_mask=fm)
    assert torch.equal(out[1, 6:], torch.zeros(3, 4, dtype=F64))
    one = quaternion_wls(
        obs[1, :6], incr[1, :5], w[1, :6], v[1, :5], lam=LAM, s_q=SQ, s_dq=SDQ, pair_mask=pm[1, :5]
    )
    torch.testing.assert_close(out[1, :6], one, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.norm(dim=-1)[fm], torch.ones(15, dtype=F64))

    inputs = tuple(x[:, :6].clone().requires_grad_() for x in (obs, incr, w, v))
    inputs = (inputs[0], inputs[1][:, :5], inputs[2], inputs[3][:, :5])
    inputs = tuple(x.detach().requires_grad_() for x in inputs)
    lam = torch.tensor(LAM, dtype=F64, requires_grad=True)

    def f(o, d, ww, vv, la):
        return quaternion_wls(o, d, ww, vv, lam=la, s_q=SQ, s_dq=SDQ, pair_mask=pm[:, :5])

    assert torch.autograd.gradcheck(f, (*inputs, lam))


def test_proposition_1_quaternion_identity() -> None:
    """||Q_j - Q_i ⊗ d_i|| = ||Z_j - Z_i|| for Q_t = Z_t ⊗ C_t, C_j = C_i ⊗ d_i (any Z)."""
    rng = np.random.default_rng(25)
    incr = rand_quat(rng, 6)
    c = oracle_c(incr, np.ones(6, dtype=bool))
    z = rng.normal(size=(7, 4))
    q = quat_mul_plain(z, c)
    lhs = np.linalg.norm(q[1:] - quat_mul_plain(q[:-1], incr), axis=1)
    np.testing.assert_allclose(lhs, np.linalg.norm(np.diff(z, axis=0), axis=1), atol=1e-12)
    # and the system is positive definite with zero motion weights somewhere
    w = torch.tensor(rng.uniform(0.1, 1.0, 7))
    v = torch.tensor(np.r_[0.0, rng.uniform(0.0, 1.0, 5)])
    diag, off, _ = tridiagonal_system(w, v, torch.zeros(7, 4, dtype=F64), None)
    assert np.linalg.eigvalsh(dense(diag.numpy(), off.numpy())).min() > 0


def test_quaternion_float32_and_errors() -> None:
    _, obs, incr, w, v, pm = quat_case(26, t=10)
    a = run_qwls(obs, incr, w, v, pm)
    b = quaternion_wls(
        torch.tensor(obs).float(),
        torch.tensor(incr).float(),
        torch.tensor(w).float(),
        torch.tensor(v).float(),
        lam=LAM,
        s_q=SQ,
        s_dq=SDQ,
        pair_mask=torch.tensor(pm),
    )
    assert b.dtype == torch.float32
    np.testing.assert_allclose(b.numpy(), a, atol=1e-5)
    with pytest.raises(ValueError, match="s_q"):
        quaternion_wls(
            torch.tensor(obs),
            torch.tensor(incr),
            torch.tensor(w),
            torch.tensor(v),
            lam=LAM,
            s_q=0.0,
            s_dq=SDQ,
        )
    with pytest.raises(ValueError, match=r"\(\.\.\., T, 4\)"):
        quaternion_wls(
            torch.tensor(obs[:, :3]),
            torch.tensor(incr),
            torch.tensor(w),
            torch.tensor(v),
            lam=1,
            s_q=1,
            s_dq=1,
        )


def test_single_frame_sequences() -> None:
    obs = torch.tensor([[[0.0, 0.0, 0.6, -0.8]]], dtype=F64)
    out = quaternion_wls(
        obs,
        torch.zeros(1, 0, 4, dtype=F64),
        torch.ones(1, 1, dtype=F64),
        torch.zeros(1, 0, dtype=F64),
        lam=1.0,
        s_q=1.0,
        s_dq=1.0,
    )
    torch.testing.assert_close(out, obs)
    pos = torch.tensor([[1.0, 2.0, 3.0]], dtype=F64)
    u = euclidean_wls(
        pos,
        torch.zeros(0, 3, dtype=F64),
        torch.full((1,), 3.0, dtype=F64),
        torch.zeros(0, dtype=F64),
        lam=1.0,
        incr_scale=1.0,
    )
    torch.testing.assert_close(u, pos)


# ------------------------------------------------------------------------------ input handling
def test_euclidean_incr_scale_accepts_numpy_and_sequences_and_rejects_bad_values() -> None:
    gen = torch.Generator().manual_seed(40)
    obs, incr, w, v, pm = euclid_case(gen, t=12)
    scale = [0.5, 1.0, 2.0]
    ref = euclidean_wls(obs, incr, w, v, lam=1.5, incr_scale=torch.tensor(scale), pair_mask=pm)
    for given in (np.array(scale), scale, tuple(scale)):
        out = euclidean_wls(obs, incr, w, v, lam=1.5, incr_scale=given, pair_mask=pm)
        torch.testing.assert_close(out, ref, rtol=0, atol=0)
    one = euclidean_wls(obs, incr, w, v, lam=1.5, incr_scale=np.float64(0.7), pair_mask=pm)
    torch.testing.assert_close(
        one, euclidean_wls(obs, incr, w, v, lam=1.5, incr_scale=0.7, pair_mask=pm)
    )
    with pytest.raises(ValueError, match="must be > 0"):
        euclidean_wls(obs, incr, w, v, lam=1.5, incr_scale=np.array([0.5, -1.0, 2.0]))
    with pytest.raises(ValueError, match="one per coordinate"):
        euclidean_wls(obs, incr, w, v, lam=1.5, incr_scale=np.array([0.5, 1.0]))


def test_quaternion_observations_are_normalised_only_their_direction_counts() -> None:
    _, obs, incr, w, v, pm = quat_case(41, t=8)
    ref = run_qwls(obs, incr, w, v, pm)
    scales = np.random.default_rng(41).uniform(0.2, 5.0, size=(8, 1))
    scaled = run_qwls(obs * scales, incr, w, v, pm)
    np.testing.assert_allclose(scaled, ref, atol=1e-12)
    bad = obs.copy()
    bad[3] = 0.0
    with pytest.raises(ValueError, match="zero norm"):
        run_qwls(bad, incr, w, v, pm)
    # a zero quaternion on a padded frame is fine (it is never used)
    out = quaternion_wls(
        torch.tensor(bad),
        torch.tensor(incr),
        torch.tensor(w),
        torch.tensor(v),
        lam=LAM,
        s_q=SQ,
        s_dq=SDQ,
        pair_mask=torch.tensor(pm),
        frame_mask=torch.tensor(np.arange(8) != 3),
    )
    assert torch.all(out[3] == 0)


# ------------------------------------------------------- fused paths vs composite references
def composite_euclidean(obs, incr, w, v, lam, s, pm, fm):
    """eq:normal assembled with tridiagonal_system and solved by solve_tridiagonal (autograd)."""
    w_n, v_n = normalize_weights(
        torch.where(fm, w, torch.ones_like(w)),
        torch.where(pm, v, torch.zeros_like(v)),
        frame_mask=fm,
    )
    pm2 = pm & fm[..., :-1] & fm[..., 1:]
    vk = torch.where(pm2, lam * v_n, torch.zeros_like(v_n))[..., None, :] / (s * s)[:, None]
    o = torch.where(fm[..., None], obs, torch.zeros_like(obs)).movedim(-1, -2)
    d = torch.where(pm2[..., None], incr, torch.zeros_like(incr)).movedim(-1, -2)
    wk = w_n[..., None, :].expand((*vk.shape[:-1], obs.shape[-2]))
    diag, off, rhs = tridiagonal_system(wk, vk, o, d)
    return solve_tridiagonal(diag, off, rhs).movedim(-2, -1)


def composite_quaternion(obs, incr, w, v, lam, s_q, s_dq, pm):
    """eq:quaternion from the public building blocks, differentiated by autograd."""
    w_n, v_n = normalize_weights(w, torch.where(pm, v, torch.zeros_like(v)))
    ident = torch.zeros_like(incr)
    ident[..., 3] = 1.0
    c = cumulative_rotations(torch.where(pm[..., None], incr, ident), pm)
    o_tilde, _ = transform_observations(obs / obs.norm(dim=-1, keepdim=True), c, pm)
    vq = torch.where(pm, 4 * lam * v_n / s_dq**2, torch.zeros_like(v_n))
    diag, off, rhs = tridiagonal_system(4 * w_n / s_q**2, vq, o_tilde, None)
    z = solve_tridiagonal(diag, off, rhs)
    y = quat_mul_torch(z, c)
    return y / y.norm(dim=-1, keepdim=True)


def quat_mul_torch(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    from openh_kin import quaternion as quat

    return quat.multiply(p, q)


@pytest.mark.parametrize("kernel", KERNELS)
def test_fused_euclidean_matches_composite_values_and_gradients(kernel: str) -> None:
    gen = torch.Generator().manual_seed(50)
    obs, incr, w, v, pm = euclid_case(gen, batch=(3, 2), t=40, k=3)
    fm = torch.ones((3, 2, 40), dtype=torch.bool)
    fm[1, :, 29:] = False
    s = torch.tensor([0.5, 1.0, 2.0], dtype=F64, requires_grad=True)
    lam = torch.tensor(0.7, dtype=F64, requires_grad=True)
    leaves = [x.clone().requires_grad_() for x in (obs, incr, w, v)]
    g = torch.randn((3, 2, 40, 3), generator=gen, dtype=F64)
    out = euclidean_wls(
        *leaves,
        lam=lam,
        incr_scale=s,
        pair_mask=pm,
        frame_mask=fm,
        kernel=kernel,  # type: ignore[arg-type]
    )
    ref = composite_euclidean(*leaves, lam, s, pm, fm)
    torch.testing.assert_close(out[fm], ref[fm], rtol=1e-10, atol=1e-10)
    ga = torch.autograd.grad(out, [*leaves, lam, s], grad_outputs=g * fm[..., None])
    gb = torch.autograd.grad(ref, [*leaves, lam, s], grad_outputs=g * fm[..., None])
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


def test_prefix_products_match_sequential_loop() -> None:
    from openh_kin.reconstruct import _prefix_products_cm

    rng = np.random.default_rng(51)
    for p in (1, 2, 15, 16, 17, 70, 300):
        d = Rotation.from_rotvec(0.3 * rng.normal(size=(2, p, 3))).as_quat()  # (2, p, 4)
        want = np.zeros_like(d)
        for n in range(2):
            acc = np.array([0.0, 0.0, 0.0, 1.0])
            for j in range(p):
                acc = quat_mul_plain(acc, d[n, j])
                want[n, j] = acc
        got = _prefix_products_cm(torch.tensor(d).permute(2, 0, 1).contiguous())
        np.testing.assert_allclose(got.permute(1, 2, 0).numpy(), want, atol=1e-12)


@pytest.mark.parametrize("kernel", KERNELS)
def test_fused_quaternion_matches_composite_values_and_gradients(kernel: str) -> None:
    cases = [quat_case(60 + i, t=70) for i in range(3)]
    obs, incr, w, v, pm = (torch.tensor(np.stack([c[j] for c in cases])) for j in range(1, 6))
    pm[1, [20, 21, 50]] = False  # gaps, one of them a single-frame interval
    leaves = [x.clone().requires_grad_() for x in (obs, incr, w, v)]
    lam = torch.tensor(0.9, dtype=F64, requires_grad=True)
    out = quaternion_wls(*leaves, lam=lam, s_q=0.4, s_dq=0.1, pair_mask=pm, kernel=kernel)  # type: ignore[arg-type]
    ref = composite_quaternion(*leaves, lam, 0.4, 0.1, pm)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(61), dtype=F64)
    ga = torch.autograd.grad(out, [*leaves, lam], grad_outputs=g)
    gb = torch.autograd.grad(ref, [*leaves, lam], grad_outputs=g)
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9)


def test_fused_paths_refuse_double_backward() -> None:
    gen = torch.Generator().manual_seed(62)
    obs, incr, w, v, pm = euclid_case(gen, batch=(1,), t=6, k=1)
    o = obs.clone().requires_grad_()
    u = euclidean_wls(o, incr, w, v, lam=1.0, incr_scale=1.0, pair_mask=pm)
    (go,) = torch.autograd.grad(u.pow(2).sum(), o, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable|double backward|differentiable"):
        go.sum().backward()


# ------------------------------------------- compiled CPU orientation path vs the torch path
def _quaternion_both_paths(monkeypatch: pytest.MonkeyPatch, dtype: torch.dtype, **kw):
    """Values and gradients (obs, incr, w, v, lam, s_q) of quaternion_wls on both CPU paths."""
    import openh_kin.reconstruct as rec

    assert rec._compiled_kernels() is not None, "numba is a dependency: the compiled path runs"
    gen = torch.Generator().manual_seed(70)
    b, a, t = 3, 2, 33
    obs = torch.randn((b, a, t, 4), generator=gen, dtype=dtype) * 2.0
    ident = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype)
    incr = 1.5 * (ident + 0.3 * torch.randn((b, a, t - 1, 4), generator=gen, dtype=dtype))
    w = torch.rand((b, a, t), generator=gen, dtype=dtype) * 4.0
    v = torch.rand((b, a, t - 1), generator=gen, dtype=dtype) * 3.0
    pm = torch.rand((b, a, t - 1), generator=gen) > 0.15
    fm = torch.ones((b, a, t), dtype=torch.bool)
    fm[0, :, 25:] = False
    fm[2, 1, -1] = False
    w[0, :, 25:] = float("nan")  # padding: replaced, never read
    v[~pm] = float("nan")  # gap pairs: replaced, never read
    g = torch.randn((b, a, t, 4), generator=gen, dtype=dtype)
    res = []
    for compiled in (True, False):
        monkeypatch.setattr(rec, "_USE_COMPILED", compiled)
        leaves = [x.clone().requires_grad_() for x in (obs, incr, w, v)]
        lam = torch.tensor([[0.7], [1.3], [0.4]], dtype=dtype, requires_grad=True)
        s_q = torch.tensor(0.4, dtype=dtype, requires_grad=True)
        out = quaternion_wls(*leaves, lam=lam, s_q=s_q, s_dq=0.1, pair_mask=pm, frame_mask=fm, **kw)
        grads = torch.autograd.grad(out, [*leaves, lam, s_q], grad_outputs=g)
        res.append((out, grads))
    return res, fm


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"normalize": False},
        {"bounds": WeightBounds(w_min=0.5, w_max=2.0, v_min=0.2, v_max=1.5)},  # clamps active
    ],
)
def test_compiled_quaternion_matches_torch_path(monkeypatch: pytest.MonkeyPatch, kw) -> None:
    (a, ga), (b, gb) = _quaternion_both_paths(monkeypatch, F64, **kw)[0]
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    for x, y in zip(ga, gb, strict=True):
        assert torch.isfinite(x).all()
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-11)


def test_compiled_quaternion_float32_and_padding(monkeypatch: pytest.MonkeyPatch) -> None:
    ((a, ga), (b, gb)), fm = _quaternion_both_paths(monkeypatch, torch.float32)
    assert a.dtype == torch.float32
    assert (a[~fm] == 0).all()
    torch.testing.assert_close(a.norm(dim=-1)[fm], torch.ones(int(fm.sum())), atol=1e-6, rtol=0)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    for x, y in zip(ga, gb, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-3, atol=1e-3)


def test_compiled_quaternion_gradcheck_with_clamps_and_masks() -> None:
    gen = torch.Generator().manual_seed(71)
    t = 7
    obs = torch.randn((2, t, 4), generator=gen, dtype=F64)
    incr = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64) + 0.4 * torch.randn(
        (2, t - 1, 4), generator=gen, dtype=F64
    )
    w = 0.3 + torch.rand((2, t), generator=gen, dtype=F64)
    v = 0.1 + torch.rand((2, t - 1), generator=gen, dtype=F64)
    pm = torch.ones((2, t - 1), dtype=torch.bool)
    pm[0, 3] = False
    fm = torch.ones((2, t), dtype=torch.bool)
    fm[1, -2:] = False
    lam = torch.tensor([0.8, 1.7], dtype=F64)
    bounds = WeightBounds(w_min=0.35, w_max=1.2)  # some w fall outside (zero gradient there)
    w = torch.where((w - 0.35).abs() < 1e-3, w + 0.01, w)  # keep finite differences off kinks
    w = torch.where((w - 1.2).abs() < 1e-3, w + 0.01, w)

    def f(o, d, ww, vv, la):
        out = quaternion_wls(o, d, ww, vv, lam=la, s_q=0.5, s_dq=0.2, pair_mask=pm,
                             frame_mask=fm, bounds=bounds)  # fmt: skip
        return out[fm]

    inputs = [x.clone().requires_grad_() for x in (obs, incr, w, v, lam)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6)


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"normalize": False},
        {"bounds": WeightBounds(w_min=0.5, w_max=2.0, v_min=0.2, v_max=1.5)},
    ],
)
@pytest.mark.parametrize("k", [1, 3])
def test_compiled_euclidean_matches_torch_path(monkeypatch: pytest.MonkeyPatch, kw, k) -> None:
    import openh_kin.reconstruct as rec

    gen = torch.Generator().manual_seed(72)
    b, a, t = 3, 2, 29
    obs = torch.randn((b, a, t, k), generator=gen, dtype=F64)
    incr = torch.randn((b, a, t - 1, k), generator=gen, dtype=F64)
    w = torch.rand((b, a, t), generator=gen, dtype=F64) * 4.0
    v = torch.rand((b, a, t - 1), generator=gen, dtype=F64) * 3.0
    pm = torch.rand((b, a, t - 1), generator=gen) > 0.15
    fm = torch.ones((b, a, t), dtype=torch.bool)
    fm[1, :, 20:] = False
    w[1, :, 20:] = float("nan")
    v[~pm] = float("nan")
    obs[1, :, 22:] = float("nan")
    g = torch.randn((b, a, t, k), generator=gen, dtype=F64)
    res = []
    for compiled in (True, False):
        monkeypatch.setattr(rec, "_USE_COMPILED", compiled)
        leaves = [x.clone().requires_grad_() for x in (obs, incr, w, v)]
        lam = torch.tensor([[0.7], [1.3], [0.4]], dtype=F64, requires_grad=True)
        s = torch.linspace(0.5, 2.0, k, dtype=F64).requires_grad_()
        out = euclidean_wls(*leaves, lam=lam, incr_scale=s, pair_mask=pm, frame_mask=fm, **kw)
        res.append((out, torch.autograd.grad(out, [*leaves, lam, s], grad_outputs=g)))
    (ua, ga), (ub, gb) = res
    assert torch.isfinite(ua).all() and (ua[~fm] == 0).all()
    torch.testing.assert_close(ua, ub, rtol=1e-12, atol=1e-12)
    for x, y in zip(ga, gb, strict=True):
        assert torch.isfinite(x).all()
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-11)
