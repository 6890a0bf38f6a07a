"""Differentiable weighted least-squares (WLS) trajectory reconstruction (paper, Sec. Method).

Position and jaw trajectories minimise ``eq:euclidean``; their normal equations ``eq:normal``,
``(W + BᵀVB) U* = W o + BᵀV d``, are one symmetric positive definite (SPD) tridiagonal system
per coordinate. Orientation uses the change of variables of ``eq:quaternion`` (cumulative
rotations ``C``, sign alignment ``ε``) and four tridiagonal systems that share one matrix.
Everything is differentiable: :func:`solve_tridiagonal` is a ``torch.autograd.Function`` whose
backward is one adjoint solve with the forward factorisation.

Conventions:

* Time is the second-to-last axis of states, ``(..., T, K)``; per-frame weights are
  ``(..., T)`` and per-pair quantities ``(..., T-1)`` / ``(..., T-1, K)``. ``...`` is any batch
  shape, e.g. ``(B, A)`` for episodes and arms.
* ``pair_mask`` ``(..., T-1)`` bool is true where frames ``t`` and ``t + 1`` are a motion pair
  (the set ``A`` of the paper, :attr:`openh_kin.episode.Intervals.pair_mask`); a false pair
  drops its motion term, so the system decouples there and nothing crosses a recording gap.
* ``frame_mask`` ``(..., T)`` bool is true for real frames and false for padding added to batch
  episodes of unequal length. Padded frames get a positive diagonal, zero right-hand side and no
  motion terms, so they never influence real frames; their outputs are exactly zero.
* Quaternions are scalar-last ``xyzw`` (:mod:`openh_kin.quaternion`), ``⊗`` the Hamilton
  product.
* Computation happens in the input dtype (float32 or float64) on the input device.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch.autograd.function import once_differentiable

from openh_kin import quaternion as quat
from openh_kin.errors import SolverError

__all__ = [
    "KERNELS",
    "Kernel",
    "WeightBounds",
    "cumulative_rotations",
    "euclidean_wls",
    "normalize_weights",
    "quaternion_wls",
    "select_kernel",
    "solve_tridiagonal",
    "transform_observations",
    "tridiagonal_system",
]

Kernel = Literal["auto", "lapack", "ldl", "pcr"]
"""Solver kernel names; ``"auto"`` picks one from the device (see :func:`select_kernel`)."""

KERNELS: tuple[str, ...] = ("lapack", "ldl", "pcr")
"""Concrete kernels: joined LAPACK ``?pttrf/?pttrs`` (CPU), torch LDLᵀ recursion, torch PCR."""

_DTYPES = (torch.float32, torch.float64)


# ----------------------------------------------------------------------------------------------
# Kernels. Each works on a flat batch: diag (N, T), off (N, T-1), rhs (N, T, K), all contiguous,
# one dtype and device. ``factor`` returns an opaque factorisation (or raises SolverError with
# the index of the first failing system); ``solve`` applies it to a right-hand side.
# ----------------------------------------------------------------------------------------------


def _pivot_error(kernel: str, flat_index: int, batch_shape: tuple[int, ...], detail: str) -> str:
    where = np.unravel_index(flat_index, batch_shape) if batch_shape else ()
    idx = tuple(int(i) for i in where)
    return (
        f"tridiagonal system at batch index {idx} is not positive definite ({kernel} kernel: "
        f"{detail}); check that observation weights are > 0, motion weights are >= 0 and "
        "finite, and that padded frames are masked"
    )


def _lapack_funcs(dtype: torch.dtype) -> tuple[Callable[..., Any], Callable[..., Any]]:
    from scipy.linalg import lapack

    if dtype == torch.float64:
        return lapack.dpttrf, lapack.dpttrs
    return lapack.spttrf, lapack.spttrs


@dataclass
class _LapackFactors:
    d: np.ndarray[Any, Any]
    e: np.ndarray[Any, Any]
    shape: tuple[int, int]
    dtype: torch.dtype


def _lapack_factor(
    diag: torch.Tensor, off: torch.Tensor, batch_shape: tuple[int, ...]
) -> _LapackFactors:
    """Factor all N systems as one block-diagonal system of size N*T (zero coupling between)."""
    n, t = diag.shape
    d = diag.detach().cpu().numpy().reshape(-1)
    e_full = np.empty((n, t), dtype=d.dtype)
    e_full[:, : t - 1] = off.detach().cpu().numpy()
    e_full[:, t - 1] = 0.0  # no coupling between consecutive systems of the joined system
    return _pttrf_joined(d, e_full, batch_shape, diag.dtype, overwrite_d=False)


def _pttrf_joined(
    d: np.ndarray[Any, Any],
    e_full: np.ndarray[Any, Any],
    batch_shape: tuple[int, ...],
    dtype: torch.dtype,
    *,
    overwrite_d: bool,
) -> _LapackFactors:
    """``?pttrf`` of the joined system: ``d (N*T,)``, ``e_full (N, T)`` (last column zero).

    ``e_full`` is always overwritten by the factor; ``d`` only with ``overwrite_d`` (a buffer
    the caller owns).
    """
    n, t = e_full.shape
    pttrf, _ = _lapack_funcs(dtype)
    e = e_full.reshape(-1)[:-1]
    if n * t == 1:  # scipy's f2py wrappers reject n = 1 (empty e); add a decoupled unit row
        d = np.concatenate([d, np.ones(1, dtype=d.dtype)])
        e = np.zeros(1, dtype=d.dtype)
    df, ef, info = pttrf(d, e, overwrite_d=int(overwrite_d), overwrite_e=1)
    if info > 0:
        k = info - 1
        raise SolverError(
            _pivot_error(
                "lapack", k // t, batch_shape, f"pttrf pivot {df[k]:.6g} <= 0 at frame {k % t}"
            )
        )
    if info < 0:  # pragma: no cover - argument error inside LAPACK would be our bug
        raise SolverError(f"LAPACK pttrf rejected argument {-info}")
    # All pivots are > 0 here, so their sum is finite unless one is inf or NaN (NaN passes
    # LAPACK's `d <= 0` test); the sum is a cheap reduction, the search runs only on failure.
    if not np.isfinite(df.sum()):
        k = int(np.argmin(np.isfinite(df)))
        raise SolverError(
            _pivot_error("lapack", k // t, batch_shape, f"non-finite pivot at frame {k % t}")
        )
    return _LapackFactors(df, ef, (n, t), dtype)


def _lapack_solve(f: _LapackFactors, rhs: torch.Tensor) -> torch.Tensor:
    n, t = f.shape
    k = rhs.shape[-1]
    _, pttrs = _lapack_funcs(f.dtype)
    b = rhs.detach().cpu().numpy().reshape(n * t, k)
    if f.d.shape[0] != n * t:  # the padded n = 1 case of _lapack_factor
        b = np.concatenate([b, np.zeros((1, k), dtype=b.dtype)])
    x, info = pttrs(f.d, f.e, b, overwrite_b=0)
    x = x[: n * t]
    if info != 0:  # pragma: no cover - only argument errors are possible here
        raise SolverError(f"LAPACK pttrs failed with info={info}")
    # pttrs returns Fortran order; keep it (a component-major view) rather than copy.
    out = torch.from_numpy(x.reshape(n, t, k))
    return out.to(device=rhs.device, dtype=rhs.dtype)


def _lapack_solve_cm(f: _LapackFactors, b_cm: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """Solve in place: ``b_cm (K, N, T)`` C-contiguous, a buffer the caller owns; returns it.

    ``b_cm.reshape(K, N*T).T`` is the Fortran-ordered ``(N*T, K)`` right-hand side LAPACK reads
    and overwrites, so no copy is made (except in the padded ``N*T = 1`` case).
    """
    k, n, t = b_cm.shape
    if f.d.shape[0] != n * t:  # the padded n = 1 case of _pttrf_joined
        x = _lapack_solve(f, torch.from_numpy(b_cm).permute(1, 2, 0)).numpy()
        b_cm[...] = x.transpose(2, 0, 1)
        return b_cm
    _, pttrs = _lapack_funcs(f.dtype)
    x, info = pttrs(f.d, f.e, b_cm.reshape(k, n * t).T, overwrite_b=1)
    if info != 0:  # pragma: no cover - only argument errors are possible here
        raise SolverError(f"LAPACK pttrs failed with info={info}")
    if not np.shares_memory(x, b_cm):  # pragma: no cover - f2py copied (unexpected layout)
        b_cm[...] = x.T.reshape(k, n, t)
    return b_cm


@dataclass
class _LDLFactors:
    d: list[torch.Tensor]  # T pivots, each (N,)
    mult: list[torch.Tensor]  # T-1 multipliers L_i, each (N,)


def _check_pivots(bad: torch.Tensor, kernel: str, batch_shape: tuple[int, ...], what: str) -> None:
    """``bad`` (N,) bool: raise for the first true entry (one host synchronisation)."""
    if bool(bad.any()):
        k = int(torch.nonzero(bad)[0, 0])
        raise SolverError(_pivot_error(kernel, k, batch_shape, what))


def _ldl_factor(diag: torch.Tensor, off: torch.Tensor, batch_shape: tuple[int, ...]) -> _LDLFactors:
    """LDLᵀ: ``D_0 = d_0; L_i = e_i / D_i; D_{i+1} = d_{i+1} - L_i e_i`` (LAPACK pttrf)."""
    d = list(diag.unbind(-1))
    e = list(off.unbind(-1))
    piv = [d[0]]
    mult: list[torch.Tensor] = []
    for i in range(len(e)):
        li = e[i] / piv[i]
        mult.append(li)
        piv.append(d[i + 1] - li * e[i])
    pv = torch.stack(piv, dim=-1)
    _check_pivots(
        ~(pv > 0).all(dim=-1) | ~torch.isfinite(pv).all(dim=-1),
        "ldl",
        batch_shape,
        "a pivot D_i is <= 0 or not finite",
    )
    return _LDLFactors(piv, mult)


def _ldl_solve(f: _LDLFactors, rhs: torch.Tensor) -> torch.Tensor:
    """Forward ``y_{i+1} = b_{i+1} - L_i y_i``; ``z = y / D``; back ``x_i = z_i - L_i x_{i+1}``."""
    b = rhs.unbind(-2)  # T tensors (N, K)
    t = len(b)
    y = [b[0]]
    for i in range(t - 1):
        y.append(b[i + 1] - f.mult[i][:, None] * y[i])
    x: list[torch.Tensor] = [y[t - 1] / f.d[t - 1][:, None]]
    for i in range(t - 2, -1, -1):
        x.append(y[i] / f.d[i][:, None] - f.mult[i][:, None] * x[-1])
    x.reverse()
    return torch.stack(x, dim=-2)


@dataclass
class _PCRFactors:
    levels: list[tuple[int, torch.Tensor, torch.Tensor]]  # (stride, k1 (N,T), k2 (N,T))
    b: torch.Tensor  # (N, T) final diagonal


def _shift_from_before(x: torch.Tensor, s: int, fill: float) -> torch.Tensor:
    """``y_i = x_{i-s}`` along dim 1 (``fill`` where ``i < s``)."""
    pad = torch.full_like(x[:, :s], fill)
    return torch.cat([pad, x[:, :-s]], dim=1)


def _shift_from_after(x: torch.Tensor, s: int, fill: float) -> torch.Tensor:
    """``y_i = x_{i+s}`` along dim 1 (``fill`` where ``i + s >= T``)."""
    pad = torch.full_like(x[:, :s], fill)
    return torch.cat([x[:, s:], pad], dim=1)


def _pcr_factor(diag: torch.Tensor, off: torch.Tensor, batch_shape: tuple[int, ...]) -> _PCRFactors:
    """Parallel cyclic reduction (Zhang, Cohen and Owens 2010), ``ceil(log2 T)`` steps.

    Row ``i`` of ``a_i x_{i-s} + b_i x_i + c_i x_{i+s} = r_i`` eliminates ``x_{i-s}`` and
    ``x_{i+s}`` with rows ``i - s`` and ``i + s`` (multipliers ``k1 = a_i / b_{i-s}``,
    ``k2 = c_i / b_{i+s}``), doubling ``s``. Every reduced diagonal is the diagonal of a Schur
    complement; because rows of one parity class are uncoupled, all of them are > 0 if and only
    if the matrix is positive definite, which is the pivot check used here.
    """
    t = diag.shape[1]
    zero = torch.zeros_like(diag[:, :1])
    a = torch.cat([zero, off], dim=1)
    c = torch.cat([off, zero], dim=1)
    b = diag
    bad = ~(b > 0).all(dim=1)
    levels: list[tuple[int, torch.Tensor, torch.Tensor]] = []
    s = 1
    while s < t:
        k1 = a / _shift_from_before(b, s, 1.0)
        k2 = c / _shift_from_after(b, s, 1.0)
        b = b - _shift_from_before(c, s, 0.0) * k1 - _shift_from_after(a, s, 0.0) * k2
        a = -_shift_from_before(a, s, 0.0) * k1
        c = -_shift_from_after(c, s, 0.0) * k2
        bad = bad | ~(b > 0).all(dim=1)
        levels.append((s, k1, k2))
        s *= 2
    bad = bad | ~torch.isfinite(b).all(dim=1)
    _check_pivots(bad, "pcr", batch_shape, "a reduced diagonal is <= 0 or not finite")
    return _PCRFactors(levels, b)


def _pcr_solve(f: _PCRFactors, rhs: torch.Tensor) -> torch.Tensor:
    r = rhs
    for s, k1, k2 in f.levels:
        r = (
            r
            - _shift_from_before(r, s, 0.0) * k1[:, :, None]
            - _shift_from_after(r, s, 0.0) * k2[:, :, None]
        )
    return r / f.b[:, :, None]


_FACTOR: dict[str, Callable[[torch.Tensor, torch.Tensor, tuple[int, ...]], Any]] = {
    "lapack": _lapack_factor,
    "ldl": _ldl_factor,
    "pcr": _pcr_factor,
}
_SOLVE: dict[str, Callable[[Any, torch.Tensor], torch.Tensor]] = {
    "lapack": _lapack_solve,
    "ldl": _ldl_solve,
    "pcr": _pcr_solve,
}


@functools.lru_cache(maxsize=1)
def _lapack_available() -> bool:
    try:
        from scipy.linalg import lapack
    except ImportError:  # pragma: no cover - scipy is a dependency
        return False
    return hasattr(lapack, "dpttrf") and hasattr(lapack, "spttrs")


def select_kernel(device: torch.device | str, kernel: Kernel = "auto") -> str:
    """Resolve ``kernel`` for tensors on ``device``.

    ``"auto"`` gives ``"lapack"`` on CPU (one joined ``?pttrf/?pttrs`` call for the whole batch;
    ``"ldl"`` if scipy's LAPACK wrappers cannot be loaded) and ``"pcr"`` on any other device
    (CUDA: ``ceil(log2 T)`` fully vectorised steps instead of ``T`` sequential ones).
    ``"lapack"`` with non-CPU tensors copies to the host and back.

    Raises:
        ValueError: Unknown kernel name.
    """
    if kernel == "auto":
        if torch.device(device).type == "cpu":
            return "lapack" if _lapack_available() else "ldl"
        return "pcr"
    if kernel not in KERNELS:
        raise ValueError(f"kernel={kernel!r} is not one of 'auto', {', '.join(map(repr, KERNELS))}")
    return kernel


class _TridiagonalSolve(torch.autograd.Function):
    """``x = A⁻¹ r`` for SPD tridiagonal ``A`` on flat inputs (N, T), (N, T-1), (N, T, K)."""

    @staticmethod
    def forward(
        ctx: Any,
        diag: torch.Tensor,
        off: torch.Tensor,
        rhs: torch.Tensor,
        kernel: str,
        batch_shape: tuple[int, ...],
    ) -> torch.Tensor:
        factors = _FACTOR[kernel](diag, off, batch_shape)
        x = _SOLVE[kernel](factors, rhs)
        ctx.factors = factors
        ctx.kernel = kernel
        ctx.batch_shape = batch_shape
        ctx.save_for_backward(diag, off, x)
        return x

    @staticmethod
    def backward(
        ctx: Any, grad_x: torch.Tensor
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None, None, None]:
        # Adjoint (ALGORITHMS.md): λ = A⁻¹ g (A symmetric); dL/dr = λ; dL/dd_i = -λ_i·x_i;
        # dL/de_i = -(λ_i·x_{i+1} + λ_{i+1}·x_i), summed over the K right-hand sides.
        diag, off, x = ctx.saved_tensors
        need_d, need_e, need_r = ctx.needs_input_grad[:3]
        g_diag: torch.Tensor | None = None
        g_off: torch.Tensor | None = None
        if torch.is_grad_enabled():
            # create_graph=True: go through the Function again so that λ is differentiable,
            # and use out-of-place operations only.
            lam = _apply_solve(diag, off, grad_x, ctx.kernel, ctx.batch_shape)
            if need_d:
                g_diag = -(lam * x).sum(-1)
            if need_e:
                g_off = -(lam[:, :-1] * x[:, 1:] + lam[:, 1:] * x[:, :-1]).sum(-1)
            return g_diag, g_off, (lam if need_r else None), None, None
        lam = _SOLVE[ctx.kernel](ctx.factors, grad_x.contiguous())
        # First-order backward: fused, in place on fresh buffers (memory-bound at large N*T).
        lk, xk = (lam[..., 0], x[..., 0]) if lam.shape[-1] == 1 else (lam, x)
        if need_d:
            g_diag = lk * xk
            if lam.shape[-1] != 1:
                g_diag = g_diag.sum(-1)
            g_diag.neg_()
        if need_e:
            g_off = lk[:, :-1] * xk[:, 1:]
            g_off.addcmul_(lk[:, 1:], xk[:, :-1])
            if lam.shape[-1] != 1:
                g_off = g_off.sum(-1)
            g_off.neg_()
        return g_diag, g_off, (lam if need_r else None), None, None


def _apply_solve(
    diag: torch.Tensor, off: torch.Tensor, rhs: torch.Tensor, kernel: str, batch: tuple[int, ...]
) -> torch.Tensor:
    out: torch.Tensor = _TridiagonalSolve.apply(  # type: ignore[no-untyped-call]
        diag, off, rhs, kernel, batch
    )
    return out


def solve_tridiagonal(
    diag: torch.Tensor,
    off: torch.Tensor,
    rhs: torch.Tensor,
    *,
    kernel: Kernel = "auto",
) -> torch.Tensor:
    """Solve batched symmetric positive definite tridiagonal systems ``A x = rhs``.

    ``A`` has diagonal ``diag`` and sub/super-diagonal ``off`` (``A[i, i+1] = A[i+1, i] =
    off[i]``). A zero ``off[i]`` splits a system into independent parts (recording gaps).
    Differentiable in all three inputs; the backward pass is one solve with the forward
    factorisation (gradients in ``docs/reconstruction.md``), and double backward works.

    Args:
        diag: ``(..., T)`` diagonal, float32 or float64.
        off: ``(..., T-1)`` off-diagonal.
        rhs: ``(..., T)`` one right-hand side per system, or ``(..., T, K)``: ``K`` right-hand
            sides sharing one factorisation. ``rhs.ndim`` must be ``diag.ndim`` or
            ``diag.ndim + 1``; the batch shapes ``...`` of the three inputs broadcast.
        kernel: ``"auto"`` (default; by device, :func:`select_kernel`), ``"lapack"``, ``"ldl"``
            or ``"pcr"``.

    Returns:
        ``x`` with the broadcast batch shape and ``rhs``'s trailing shape, in the common dtype.

    Raises:
        SolverError: A system is not positive definite (non-positive or non-finite pivot); the
            message gives its batch index.
        ValueError: Shapes do not fit, or a dtype other than float32/float64.
    """
    if diag.ndim < 1:
        raise ValueError("diag must have at least one dimension (..., T)")
    t = diag.shape[-1]
    matrix_rhs = rhs.ndim == diag.ndim + 1
    if not matrix_rhs and rhs.ndim != diag.ndim:
        raise ValueError(
            f"rhs must have shape (..., T) or (..., T, K) with diag (..., T): got rhs "
            f"{tuple(rhs.shape)}, diag {tuple(diag.shape)}"
        )
    t_rhs = rhs.shape[-2] if matrix_rhs else rhs.shape[-1]
    if off.ndim < 1 or off.shape[-1] != max(t - 1, 0) or t_rhs != t:
        raise ValueError(
            f"shapes do not fit: diag {tuple(diag.shape)} (T={t}), off {tuple(off.shape)} "
            f"(needs T-1={max(t - 1, 0)}), rhs {tuple(rhs.shape)} (needs T={t})"
        )
    dtype = torch.promote_types(torch.promote_types(diag.dtype, off.dtype), rhs.dtype)
    if dtype not in _DTYPES:
        raise ValueError(f"dtype {dtype} is not supported; use float32 or float64")
    rhs_m = rhs if matrix_rhs else rhs.unsqueeze(-1)
    k = rhs_m.shape[-1]
    try:
        batch = np.broadcast_shapes(diag.shape[:-1], off.shape[:-1], rhs_m.shape[:-2])
    except ValueError as exc:
        raise ValueError(
            f"batch shapes do not broadcast: diag {tuple(diag.shape)}, off {tuple(off.shape)}, "
            f"rhs {tuple(rhs.shape)}"
        ) from exc
    n = math.prod(batch)
    out_shape = (*batch, t, k) if matrix_rhs else (*batch, t)
    name = select_kernel(diag.device, kernel)
    if n == 0 or t == 0 or k == 0:
        return torch.zeros(out_shape, dtype=dtype, device=diag.device)
    d = diag.to(dtype).broadcast_to((*batch, t)).reshape(n, t).contiguous()
    e = off.to(dtype).broadcast_to((*batch, t - 1)).reshape(n, t - 1).contiguous()
    r = rhs_m.to(dtype).broadcast_to((*batch, t, k)).reshape(n, t, k).contiguous()
    x = _apply_solve(d, e, r, name, tuple(batch))
    return x.reshape(out_shape)


# ----------------------------------------------------------------------------------------------
# Weights and systems
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WeightBounds:
    """Bounds applied to predicted coefficients before normalisation (paper: "We bound them").

    Attributes:
        w_min: Lower bound of observation coefficients ``w_t``; must be > 0 so that every
            system is positive definite (Proposition 1). Default ``1e-3``.
        w_max: Upper bound of ``w_t``. Default ``1e3``; the ratio ``w_max / w_min`` bounds how
            unevenly frames are trusted and so the conditioning of the system.
        v_min: Lower bound of motion coefficients ``v_i`` (>= 0). Default ``0``.
        v_max: Upper bound of ``v_i``. Default ``1e3``.
    """

    w_min: float = 1e-3
    w_max: float = 1e3
    v_min: float = 0.0
    v_max: float = 1e3

    def __post_init__(self) -> None:
        if not (0.0 < self.w_min <= self.w_max) or not (0.0 <= self.v_min <= self.v_max):
            raise ValueError(
                f"WeightBounds needs 0 < w_min <= w_max and 0 <= v_min <= v_max, got {self}"
            )


def _masks(
    batch_t: tuple[int, ...],
    device: torch.device,
    pair_mask: torch.Tensor | None,
    frame_mask: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Broadcast masks to ``(..., T)`` / ``(..., T-1)``; pairs touching padding are dropped."""
    t = batch_t[-1]
    fm = (
        torch.ones(batch_t, dtype=torch.bool, device=device)
        if frame_mask is None
        else torch.as_tensor(frame_mask, device=device).to(torch.bool).broadcast_to(batch_t)
    )
    pshape = (*batch_t[:-1], max(t - 1, 0))
    pm = (
        torch.ones(pshape, dtype=torch.bool, device=device)
        if pair_mask is None
        else torch.as_tensor(pair_mask, device=device).to(torch.bool).broadcast_to(pshape)
    )
    pm = pm & fm[..., :-1] & fm[..., 1:]
    return pm, fm


def normalize_weights(
    w: torch.Tensor,
    v: torch.Tensor,
    *,
    frame_mask: torch.Tensor | None = None,
    bounds: WeightBounds = WeightBounds(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bound coefficients, then divide both by the episode mean observation coefficient.

    Paper (WLS paragraph): "We bound them and divide both by the episode mean observation
    coefficient for each group g". Call once per group ``g`` (position, orientation, jaw). The
    mean is taken over the real frames of each sequence (the ``T`` axis, per batch entry, e.g.
    per episode and arm). Dividing ``w`` and ``v`` by one positive number leaves the minimiser
    of ``eq:euclidean`` / ``eq:quaternion`` unchanged; it fixes the scale of the system.
    Bounding is ``torch.clamp`` (zero gradient outside the bounds).

    Args:
        w: ``(..., T)`` observation coefficients (> 0).
        v: ``(..., T-1)`` motion coefficients (>= 0).
        frame_mask: Optional ``(..., T)`` bool, true for real frames.
        bounds: Clamp bounds (:class:`WeightBounds`).

    Returns:
        ``(w_n, v_n)``, same shapes, differentiable. Padded frames get ``w_n = 1``.
    """
    wb = w.clamp(bounds.w_min, bounds.w_max)
    vb = v.clamp(bounds.v_min, bounds.v_max)
    if frame_mask is None:
        mean = wb.mean(dim=-1, keepdim=True)
        return wb / mean, vb / mean
    fm = torch.as_tensor(frame_mask, device=w.device).to(torch.bool).broadcast_to(wb.shape)
    count = fm.sum(dim=-1, keepdim=True)
    total = torch.where(fm, wb, torch.zeros_like(wb)).sum(dim=-1, keepdim=True)
    mean = torch.where(count > 0, total / count.clamp_min(1), torch.ones_like(total))
    w_n = torch.where(fm, wb / mean, torch.ones_like(wb))
    return w_n, vb / mean


def tridiagonal_system(
    w: torch.Tensor,
    vk: torch.Tensor,
    obs: torch.Tensor,
    incr: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Assemble ``eq:normal``: ``(W + BᵀVB) U = W o + BᵀV d`` for one coordinate per row.

    ``(BU)_i = U_{i+1} - U_i`` over pairs; a pair with ``V_ii = 0`` has no motion term. The
    matrix has diagonal ``w_t + V_{t-1} + V_t`` (missing terms at the ends) and off-diagonal
    ``-V_t``; ``(BᵀV d)_t = V_{t-1} d_{t-1} - V_t d_t``.

    Args:
        w: ``(..., T)`` diagonal of ``W``.
        vk: ``(..., T-1)`` diagonal of ``V`` (already masked at gaps).
        obs: ``(..., T)`` or ``(..., T, K)`` observations ``o``.
        incr: ``(..., T-1)`` / ``(..., T-1, K)`` increments ``d``, or ``None`` for ``d = 0``.

    Returns:
        ``(diag, off, rhs)`` with shapes ``(..., T)``, ``(..., T-1)`` and ``obs``'s shape.
    """
    z = vk.new_zeros((*vk.shape[:-1], 1))
    v_prev = torch.cat([z, vk], dim=-1)
    v_next = torch.cat([vk, z], dim=-1)
    diag = w + v_prev + v_next
    matrix = obs.ndim == w.ndim + 1
    wo = w[..., None] * obs if matrix else w * obs
    if incr is None:
        return diag, -vk, wo
    vd = vk[..., None] * incr if matrix else vk * incr
    zd = vd.new_zeros((*vd.shape[:-2], 1, vd.shape[-1]) if matrix else (*vd.shape[:-1], 1))
    axis = -2 if matrix else -1
    rhs = wo + torch.cat([zd, vd], dim=axis) - torch.cat([vd, zd], dim=axis)
    return diag, -vk, rhs


def _check_shapes(
    name: str, obs: torch.Tensor, incr: torch.Tensor, w: torch.Tensor, v: torch.Tensor, k: int
) -> None:
    if obs.ndim < 2 or (obs.shape[-1] != k and k > 0):
        raise ValueError(f"{name}: obs must be (..., T, {k or 'K'}), got {tuple(obs.shape)}")
    t, kk = obs.shape[-2], obs.shape[-1]
    batch = obs.shape[:-2]
    want = {
        "incr": ((*batch, max(t - 1, 0), kk), incr.shape),
        "w": ((*batch, t), w.shape),
        "v": ((*batch, max(t - 1, 0)), v.shape),
    }
    for arg, (expected, got) in want.items():
        try:
            ok = np.broadcast_shapes(tuple(got), expected) == expected
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(
                f"{name}: {arg} must broadcast to {expected} for obs {tuple(obs.shape)}, "
                f"got {tuple(got)}"
            )


def _fill(x: torch.Tensor, keep: torch.Tensor, value: float) -> torch.Tensor:
    """``x`` where ``keep``, else ``value`` (a replacement: NaN outside ``keep`` is harmless)."""
    return torch.where(keep, x, torch.full_like(x, value))


def _as_tensor(x: float | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    if torch.is_tensor(x):
        return x.to(dtype=like.dtype, device=like.device)
    return torch.tensor(float(x), dtype=like.dtype, device=like.device)


def _as_batch_scalar(x: float | torch.Tensor, like: torch.Tensor, name: str) -> torch.Tensor:
    """A positive scalar or a tensor broadcastable to the batch shape, as ``(..., 1)``."""
    if not torch.is_tensor(x) and not float(x) > 0:  # plain numbers: validate eagerly
        raise ValueError(f"{name}={x} must be > 0")
    return _as_tensor(x, like)[..., None]


def _incr_scale(x: float | ArrayLike | torch.Tensor, like: torch.Tensor, k: int) -> torch.Tensor:
    """``s_Δg`` as a ``(K,)`` tensor; numbers and array-likes are validated (> 0) eagerly."""
    if torch.is_tensor(x):
        s = x.to(dtype=like.dtype, device=like.device)
    else:
        arr = np.asarray(x, dtype=np.float64)
        if arr.size == 0 or not np.all(arr > 0):
            raise ValueError(f"incr_scale={x!r} must be > 0 (a number or {k} positive values)")
        s = torch.as_tensor(arr, dtype=like.dtype, device=like.device)
    if s.ndim > 1 or s.numel() not in (1, k):
        raise ValueError(
            f"incr_scale has shape {tuple(s.shape)}; pass a number or {k} values, one per "
            "coordinate"
        )
    return s.reshape(-1).broadcast_to((k,))


# ----------------------------------------------------------------------------------------------
# Fused reconstructions. The assembly of eq:normal, the change of variables of eq:quaternion and
# their gradients are written out by hand on component-major buffers ``(K, N, T)`` (every
# coordinate a contiguous block, the layout the joined LAPACK call reads without a copy), so
# that forward+backward costs a few passes over the data next to the factorisation and the two
# solves, instead of the dozens of autograd nodes of the composite expression. Both are
# first-order differentiable (``once_differentiable``); the composite building blocks
# (:func:`tridiagonal_system`, :func:`cumulative_rotations`, :func:`transform_observations`,
# :func:`solve_tridiagonal`) stay available for double backward and as test oracles.
# ----------------------------------------------------------------------------------------------


def _qmul_cm(
    p: torch.Tensor,
    q: torch.Tensor,
    *,
    conj_p: bool = False,
    conj_q: bool = False,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Hamilton product ``p ⊗ q`` of component-major quaternions ``(4, ...)`` (xyzw).

    ``conj_p`` / ``conj_q`` use ``conj(p)`` / ``conj(q)`` instead; 4 products and 12 fused
    multiply-adds on contiguous blocks. ``out`` must not alias ``p`` or ``q``.
    """
    x1, y1, z1, w1 = p[0], p[1], p[2], p[3]
    x2, y2, z2, w2 = q[0], q[1], q[2], q[3]
    sp = -1.0 if conj_p else 1.0
    sq = -1.0 if conj_q else 1.0
    spq = sp * sq
    if out is None:
        shape = p.shape if p.shape == q.shape else (p + q).shape  # rare: small operands
        out = torch.empty(shape, dtype=p.dtype, device=p.device)
    ox, oy, oz, ow = out[0], out[1], out[2], out[3]
    torch.mul(w1, x2, out=ox)
    if sq < 0:
        ox.neg_()
    ox.addcmul_(x1, w2, value=sp).addcmul_(y1, z2, value=spq).addcmul_(z1, y2, value=-spq)
    torch.mul(w1, y2, out=oy)
    if sq < 0:
        oy.neg_()
    oy.addcmul_(x1, z2, value=-spq).addcmul_(y1, w2, value=sp).addcmul_(z1, x2, value=spq)
    torch.mul(w1, z2, out=oz)
    if sq < 0:
        oz.neg_()
    oz.addcmul_(x1, y2, value=spq).addcmul_(y1, x2, value=-spq).addcmul_(z1, w2, value=sp)
    torch.mul(w1, w2, out=ow)
    ow.addcmul_(x1, x2, value=-spq).addcmul_(y1, y2, value=-spq).addcmul_(z1, z2, value=-spq)
    return out


def _dot_cm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``Σ_c a_c b_c`` over the leading (component) axis, as contiguous multiply-adds."""
    out = a[0] * b[0]
    for c in range(1, a.shape[0]):
        out.addcmul_(a[c], b[c])
    return out


def _norm_cm(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Euclidean norm over the leading axis, clamped below at ``eps``."""
    return _dot_cm(x, x).sqrt_().clamp_min_(eps)


_SCAN_BLOCK = 16


def _prefix_products_cm(d: torch.Tensor) -> torch.Tensor:
    """Inclusive prefix products ``d_0 ⊗ d_1 ⊗ ... ⊗ d_j`` along the last axis of ``(4, N, P)``.

    Blocked scan: sequential inside blocks of ``_SCAN_BLOCK`` steps (each step vectorised over
    all blocks and systems), the same scan recursively over the block totals, and one product
    that applies each block's exclusive prefix: ``O(P)`` work in ``O(B log_B P)`` vector steps.
    """
    p = d.shape[-1]
    b = _SCAN_BLOCK
    if p <= b:
        out = torch.empty_like(d)
        out[..., 0] = d[..., 0]
        for j in range(1, p):
            _qmul_cm(out[..., j - 1], d[..., j], out=out[..., j])
        return out
    nb = -(-p // b)
    n = d.shape[1]
    padded = d.new_zeros((4, n, nb * b))
    padded[3] = 1.0  # identity increments after the end
    padded[..., :p] = d
    # Step-major layout (4, b, N, nb): the operands of every sequential step are contiguous.
    steps = padded.view(4, n, nb, b).permute(0, 3, 1, 2).contiguous()
    local = torch.empty_like(steps)
    local[:, 0] = steps[:, 0]
    for j in range(1, b):
        _qmul_cm(local[:, j - 1], steps[:, j], out=local[:, j])
    pre = _prefix_products_cm(local[:, b - 1].contiguous())  # (4, N, nb) inclusive, per block
    result = torch.empty_like(local)
    result[..., 0] = local[..., 0]
    # Block m >= 1 is multiplied on the left by the inclusive prefix up to block m - 1.
    _qmul_cm(pre[:, None, :, :-1], local[..., 1:], out=result[..., 1:])
    return result.permute(0, 2, 3, 1).reshape(4, n, nb * b)[..., :p]


def _interval_bounds(pm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Interval bounds of every frame from ``(N, T-1)`` pairs.

    Returns ``(first, after)``, both ``(N, T)`` int64: the index of the frame's interval start,
    and of the first frame after its interval (``T`` for the last interval).
    """
    n, p = pm.shape
    t = p + 1
    starts = torch.cat([pm.new_ones((n, 1)), ~pm], dim=-1)
    idx = torch.arange(t, device=pm.device).expand(n, t)
    first = torch.cummax(torch.where(starts, idx, torch.zeros_like(idx)), dim=-1).values
    ends = torch.cat([~pm, pm.new_ones((n, 1))], dim=-1)  # frame is the last of its interval
    after = torch.where(ends, idx + 1, torch.full_like(idx, t))
    nxt = torch.flip(torch.cummin(torch.flip(after, [-1]), dim=-1).values, [-1])
    return first, nxt


def _gather_t(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[c, n, index[n, t]]`` for component-major ``x`` ``(C, N, T')`` and ``index (N, T)``."""
    return torch.gather(x, -1, index.expand(x.shape[0], *index.shape))


class _EuclideanWLS(torch.autograd.Function):
    """``U* = (W + BᵀVB)⁻¹ (W o + BᵀV d)`` per coordinate, with its adjoint written out.

    Flat inputs: ``w (N, T)`` (> 0; 1 at padding), ``v (N, T-1)`` (``λ v_i``, 0 off pairs),
    ``inv_s2 (K,)`` (``1 / s_k²``), ``obs (N, T, K)``, ``incr (N, T-1, K)`` (any values off
    frames / pairs), masks ``fm (N, T)``, ``pm (N, T-1)`` or ``None`` (nothing to mask).
    Gradients (``λ = A⁻¹ g`` per coordinate, ``Δ`` the forward difference over pairs):
    ``∂o = w λ``, ``∂d = V Δλ``, ``∂w = Σ_k λ (o - U)``, ``∂V = Δλ (d - ΔU)``.
    """

    @staticmethod
    def forward(
        ctx: Any,
        w: torch.Tensor,
        v: torch.Tensor,
        inv_s2: torch.Tensor,
        obs: torch.Tensor,
        incr: torch.Tensor,
        fm: torch.Tensor | None,
        pm: torch.Tensor | None,
        kernel: str,
        batch: tuple[int, ...],
    ) -> torch.Tensor:
        n, t, k = obs.shape
        o, d = obs.permute(2, 0, 1), incr.permute(2, 0, 1)  # (K, N, T), (K, N, T-1) views
        om = torch.empty((k, n, t), dtype=obs.dtype, device=obs.device)
        dm = torch.empty((k, n, t - 1), dtype=obs.dtype, device=obs.device)
        zero = obs.new_zeros(())
        if fm is None:
            om.copy_(o)
        else:
            torch.where(fm, o, zero, out=om)
        if pm is None:
            dm.copy_(d)
        else:
            torch.where(pm, d, zero, out=dm)
        vk = v * inv_s2[:, None, None]  # (K, N, T-1): V_ii = λ v_i / s_k²
        diag = torch.empty((k, n, t), dtype=obs.dtype, device=obs.device)
        diag.copy_(w.expand(k, n, t))
        diag[..., 1:] += vk
        diag[..., :-1] += vk
        rhs = om * w  # W o + BᵀV d
        rhs[..., 1:].addcmul_(vk, dm)
        rhs[..., :-1].addcmul_(vk, dm, value=-1.0)
        factors = _FACTOR[kernel](diag.view(k * n, t), vk.neg().view(k * n, t - 1), (k, *batch))
        x = _SOLVE[kernel](factors, rhs.view(k * n, t, 1)).view(k, n, t)
        ctx.factors, ctx.kernel, ctx.fm, ctx.pm = factors, kernel, fm, pm
        ctx.save_for_backward(w, v, inv_s2, om, dm, vk, x)
        return x.permute(1, 2, 0)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        w, v, inv_s2, om, dm, vk, x = ctx.saved_tensors
        k, n, t = x.shape
        g = torch.empty_like(x)
        g.copy_(grad.permute(2, 0, 1))
        lam = _SOLVE[ctx.kernel](ctx.factors, g.view(k * n, t, 1)).view(k, n, t)
        need = ctx.needs_input_grad
        g_w = g_v = g_s = g_o = g_d = None
        dlam = lam[..., 1:] - lam[..., :-1]
        if need[3]:
            o = lam * w
            if ctx.fm is not None:
                o.masked_fill_(~ctx.fm, 0.0)
            g_o = o.permute(1, 2, 0)
        if need[4]:
            g_d = (vk * dlam).permute(1, 2, 0)
        if need[0]:
            g_w = _dot_cm(lam, om - x)
        if need[1] or need[2]:
            r = dm - (x[..., 1:] - x[..., :-1])
            r.mul_(dlam)  # ∂L/∂V_ii per coordinate
            if need[1]:
                g_v = torch.einsum("knt,k->nt", r, inv_s2)
            if need[2]:
                g_s = (r * v).sum((1, 2))
        return g_w, g_v, g_s, g_o, g_d, None, None, None, None


class _QuaternionWLS(torch.autograd.Function):
    """Everything of ``eq:quaternion`` after the weights, with its adjoint written out.

    Normalisation of ``o`` and ``d``, cumulative rotations, change of variables and sign
    alignment, one shared factorisation with four right-hand sides, ``N(Z* ⊗ C)``.

    Flat inputs: ``wq (N, T)`` (``4 w / s_q²``, > 0 at padding), ``vq (N, T-1)`` (``4 λ v /
    s_Δq²``, 0 off pairs), ``obs (N, T, 4)``, ``incr (N, T-1, 4)``, masks ``fm``, ``pm`` (``None``
    = all true). The backward of the prefix product uses, for unit ``C``, ``H_t = Ḡ_t ⊗ C_t⁻¹``:
    the total adjoint of ``C_t`` is ``(Σ_{s>=t in its interval} H_s) ⊗ C_t``, a reverse cumulative
    sum, so no backward scan is needed.
    """

    @staticmethod
    def forward(
        ctx: Any,
        wq: torch.Tensor,
        vq: torch.Tensor,
        obs: torch.Tensor,
        incr: torch.Tensor,
        fm: torch.Tensor | None,
        pm: torch.Tensor | None,
        kernel: str,
        batch: tuple[int, ...],
    ) -> torch.Tensor:
        n, t, _ = obs.shape
        om = torch.empty((4, n, t), dtype=obs.dtype, device=obs.device)
        om.copy_(obs.permute(2, 0, 1))
        if fm is not None:
            om.masked_fill_(~fm, 0.0)
        no = _dot_cm(om, om).sqrt_()
        zero = no < quat.ZERO_NORM_TOL
        if bool((zero if fm is None else zero & fm).any()):
            raise ValueError(
                "quaternion_wls: an observed quaternion on a real frame has zero norm; mark that "
                "frame out with frame_mask (or give it weight via a valid observation)"
            )
        no.clamp_min_(1e-12)
        on = om / no
        dn = torch.empty((4, n, t - 1), dtype=obs.dtype, device=obs.device)
        dn.copy_(incr.permute(2, 0, 1))
        if pm is not None:
            dn[:3].masked_fill_(~pm, 0.0)
            dn[3].masked_fill_(~pm, 1.0)
        nd = _norm_cm(dn)
        dn.div_(nd)
        c = torch.empty((4, n, t), dtype=obs.dtype, device=obs.device)
        c[:3, :, 0] = 0.0
        c[3, :, 0] = 1.0
        if t > 1:
            c[..., 1:] = _prefix_products_cm(dn)
        first = nxt = None
        if pm is not None:
            first, nxt = _interval_bounds(pm)
            # C_t = P_s⁻¹ ⊗ P_t with s the interval start: the product restarts at every gap.
            c = _qmul_cm(_gather_t(c, first), c, conj_p=True)
        raw = _qmul_cm(on, c, conj_q=True)  # o ⊗ C⁻¹
        ref = raw[..., :1] if first is None else _gather_t(raw, first)
        eps = torch.where(_dot_cm(raw, ref) < 0, -1.0, 1.0).to(obs.dtype)
        ot = raw.mul_(eps)  # õ = ε (o ⊗ C⁻¹)
        diag = wq.clone()
        diag[..., 1:] += vq
        diag[..., :-1] += vq
        factors = _FACTOR[kernel](diag, vq.neg(), batch)
        z = _SOLVE[kernel](factors, (ot * wq).permute(1, 2, 0)).permute(2, 0, 1).contiguous()
        y = _qmul_cm(z, c)
        ny = _norm_cm(y)
        qh = y.div_(ny)
        if fm is not None:
            qh.masked_fill_(~fm, 0.0)
        ctx.factors, ctx.kernel, ctx.fm, ctx.pm, ctx.nxt = factors, kernel, fm, pm, nxt
        ctx.save_for_backward(wq, on, no, dn, nd, c, eps, ot, z, ny, qh)
        return qh.permute(1, 2, 0)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        wq, on, no, dn, nd, c, eps, ot, z, ny, qh = ctx.saved_tensors
        _, n, t = z.shape
        need = ctx.needs_input_grad
        gq = torch.empty_like(z)
        gq.copy_(grad.permute(2, 0, 1))
        if ctx.fm is not None:
            gq.masked_fill_(~ctx.fm, 0.0)
        gy = gq.sub_(qh * _dot_cm(qh, gq)).div_(ny)  # through N(y)
        gz = _qmul_cm(gy, c, conj_q=True)  # y = Z ⊗ C
        lam = _SOLVE[ctx.kernel](ctx.factors, gz.permute(1, 2, 0)).permute(2, 0, 1)
        g_wq = _dot_cm(lam, ot - z) if need[0] else None
        g_vq = None
        if need[1]:
            g_vq = _dot_cm(lam[..., 1:] - lam[..., :-1], z[..., 1:] - z[..., :-1]).neg_()
        g_obs = g_incr = None
        if need[2] or need[3]:
            g_raw = lam.mul(wq).mul_(eps)  # ∂õ = W λ, then through ε
            if need[2]:
                g_on = _qmul_cm(g_raw, c)  # raw = o ⊗ C⁻¹
                g_on.sub_(on * _dot_cm(on, g_on)).div_(no)
                if ctx.fm is not None:
                    g_on.masked_fill_(~ctx.fm, 0.0)
                g_obs = g_on.permute(1, 2, 0)
            if need[3] and t > 1:
                # H_t = Ḡ_t ⊗ C_t⁻¹ with Ḡ = Z* ⊗ ∂y + ∂raw* ⊗ o: Ḡ ⊗ C⁻¹ = Z* ⊗ ∂Z + ∂raw* ⊗ raw.
                h = _qmul_cm(z, gz, conj_p=True)
                h.add_(_qmul_cm(g_raw, ot * eps, conj_p=True))  # ε õ = raw
                rev = h.cumsum(-1).neg_().add_(h).add_(h.sum(-1, keepdim=True))  # Σ_{s>=t}
                if ctx.nxt is not None:  # restart the sums at every gap
                    rev_ext = torch.cat([rev, rev.new_zeros((4, n, 1))], dim=-1)
                    rev = rev - _gather_t(rev_ext, ctx.nxt)
                g_next = _qmul_cm(rev[..., 1:], c[..., 1:])  # total adjoint of C_{t+1}
                g_d = _qmul_cm(c[..., :-1], g_next, conj_p=True)  # C_{t+1} = C_t ⊗ d_t
                g_d.sub_(dn * _dot_cm(dn, g_d)).div_(nd)
                if ctx.pm is not None:
                    g_d.masked_fill_(~ctx.pm, 0.0)
                g_incr = g_d.permute(1, 2, 0)
            elif need[3]:
                g_incr = torch.zeros((n, 0, 4), dtype=z.dtype, device=z.device)
        return g_wq, g_vq, g_obs, g_incr, None, None, None, None


@functools.lru_cache(maxsize=1)
def _compiled_kernels() -> Any:
    """The numba passes of :mod:`openh_kin._wls_kernels`, or ``None`` without numba."""
    try:
        from openh_kin import _wls_kernels
    except ImportError:  # pragma: no cover - numba is a dependency
        return None
    return _wls_kernels


_USE_COMPILED = True
"""Use the compiled CPU passes when numba is importable (tests switch this off for the oracle)."""


def _np(t: torch.Tensor) -> np.ndarray[Any, Any]:
    """A contiguous numpy view of a detached CPU tensor (the compiled passes' input)."""
    return t.detach().contiguous().numpy()


def _u8(mask: torch.Tensor | None, shape: tuple[int, int]) -> np.ndarray[Any, Any]:
    if mask is None:
        return np.ones(shape, dtype=np.uint8)
    return mask.contiguous().view(torch.uint8).numpy()


class _EuclideanWLSCompiled(torch.autograd.Function):
    """:class:`_EuclideanWLS` with the weights, on CPU with LAPACK: compiled passes.

    Inputs: raw ``w (N, T)``, ``v (N, T-1)`` (any value off frames / pairs), ``lam (N,)``,
    ``inv_s2 (K,)`` (``1 / s_k²``), ``obs (N, T, K)``, ``incr (N, T-1, K)``, masks (``None`` =
    all true) and the bounds of :func:`normalize_weights` (``None``: no normalisation). One
    pass bounds and normalises the weights, one assembles ``eq:normal`` for all ``K``
    coordinates, LAPACK factors and solves the ``K N`` systems; backward is one solve and
    one pass for every gradient, then the adjoint of the weights.
    """

    @staticmethod
    def forward(
        ctx: Any,
        w: torch.Tensor,
        v: torch.Tensor,
        lam: torch.Tensor,
        inv_s2: torch.Tensor,
        obs: torch.Tensor,
        incr: torch.Tensor,
        fm: torch.Tensor | None,
        pm: torch.Tensor | None,
        bounds: WeightBounds | None,
        batch: tuple[int, ...],
    ) -> torch.Tensor:
        kern = _compiled_kernels()
        n, t, k = obs.shape
        np_dtype = np.float64 if obs.dtype == torch.float64 else np.float32
        w_n = _np(w)
        v_n = _np(v)
        lam_n = _np(lam)
        s_n = _np(inv_s2)
        obs_n = _np(obs)
        incr_n = _np(incr)
        fm_n = _u8(fm, (n, t))
        pm_n = _u8(pm, (n, t - 1))
        bd = _bounds_tuple(bounds, np_dtype)
        ones = np.ones(n, dtype=np_dtype)
        wq = np.empty((n, t), dtype=np_dtype)
        vq = np.empty((n, t - 1), dtype=np_dtype)
        mean = np.empty(n, dtype=np_dtype)
        kern.weights_forward(w_n, v_n, ones, lam_n, fm_n, pm_n, *bd, wq, vq, mean)
        diag = np.empty((k, n, t), dtype=np_dtype)
        off = np.empty((k, n, t - 1), dtype=np_dtype)
        rhs = np.empty((k, n, t), dtype=np_dtype)
        kern.euclidean_forward(obs_n, incr_n, wq, vq, s_n, fm_n, pm_n, diag, off, rhs)
        factors = _lapack_factor(
            torch.from_numpy(diag.reshape(k * n, t)),
            torch.from_numpy(off.reshape(k * n, t - 1)),
            (k, *batch),
        )
        x = _lapack_solve(factors, torch.from_numpy(rhs.reshape(k * n, t, 1))).numpy()
        x = x.reshape(k, n, t)
        ctx.factors, ctx.bd = factors, bd
        ctx.arrays = (w_n, v_n, ones, lam_n, s_n, obs_n, incr_n, fm_n, pm_n, wq, vq, mean, x)
        return torch.from_numpy(x).permute(1, 2, 0)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        kern = _compiled_kernels()
        w_n, v_n, ones, lam_n, s_n, obs_n, incr_n, fm_n, pm_n, wq, vq, mean, x = ctx.arrays
        k, n, t = x.shape
        g = grad.detach().permute(2, 0, 1).contiguous().reshape(k * n, t, 1)
        lam = _lapack_solve(ctx.factors, g).numpy().reshape(k, n, t)
        g_wq, g_vq = np.empty_like(wq), np.empty_like(vq)
        g_s = np.empty_like(s_n)
        g_obs, g_incr = np.empty_like(obs_n), np.empty_like(incr_n)
        kern.euclidean_backward(
            lam, x, obs_n, incr_n, wq, vq, s_n, fm_n, pm_n, g_wq, g_vq, g_s, g_obs, g_incr
        )
        g_w, g_v = np.empty_like(wq), np.empty_like(vq)
        g_a, g_lam = np.empty_like(mean), np.empty_like(mean)
        kern.weights_backward(
            g_wq, g_vq, w_n, v_n, ones, lam_n, wq, vq, mean, fm_n, pm_n, *ctx.bd,
            g_w, g_v, g_a, g_lam,
        )  # fmt: skip
        need = ctx.needs_input_grad
        out = [torch.from_numpy(a) for a in (g_w, g_v, g_lam, g_s, g_obs, g_incr)]
        return tuple(a if need[i] else None for i, a in enumerate(out)) + (None,) * 4


class _QuaternionWLSCompiled(torch.autograd.Function):
    """:class:`_QuaternionWLS` with the weights, on CPU with LAPACK: compiled passes.

    Inputs: raw coefficients ``w (N, T)``, ``v (N, T-1)`` (any value off frames / pairs),
    per-sequence scales ``a = 4 / s_q²`` and ``b = 4 λ / s_Δq²`` ``(N,)``, ``obs (N, T, 4)``,
    ``incr (N, T-1, 4)``, masks (``None`` = all true) and the bounds of
    :func:`normalize_weights` (``None``: no normalisation). Same formulas as
    :func:`_scaled_weights` followed by :class:`_QuaternionWLS`; the bound and mean of the
    weights, the change of variables before the solve, ``N(Z ⊗ C)`` after it and the adjoint
    on both sides of the backward solve are single passes over the data
    (:mod:`openh_kin._wls_kernels`; the weights' adjoint is fused into the reverse pass), so
    forward+backward costs the factorisation, two four-column ``?pttrs`` solves (in place, in
    the passes' buffers) and five streaming passes, computed in the inputs' dtype.
    """

    @staticmethod
    def forward(
        ctx: Any,
        w: torch.Tensor,
        v: torch.Tensor,
        a: torch.Tensor,
        b: torch.Tensor,
        obs: torch.Tensor,
        incr: torch.Tensor,
        fm: torch.Tensor | None,
        pm: torch.Tensor | None,
        bounds: WeightBounds | None,
        batch: tuple[int, ...],
    ) -> torch.Tensor:
        kern = _compiled_kernels()
        n, t, _ = obs.shape
        np_dtype = np.float64 if obs.dtype == torch.float64 else np.float32
        one = np_dtype(1.0)
        tiny = np_dtype(1e-12)
        w_n = _np(w)
        v_n = _np(v)
        a_n = _np(a)
        b_n = _np(b)
        obs_n = _np(obs)
        incr_n = _np(incr)
        fm_n = _u8(fm, (n, t))
        pm_n = _u8(pm, (n, t - 1))
        bd = _bounds_tuple(bounds, np_dtype)
        wq = np.empty((n, t), dtype=np_dtype)
        vq = np.empty((n, t - 1), dtype=np_dtype)
        mean = np.empty(n, dtype=np_dtype)
        kern.weights_forward(w_n, v_n, a_n, b_n, fm_n, pm_n, *bd, wq, vq, mean)
        ino = np.empty((n, t), dtype=np_dtype)
        ind = np.empty((n, t - 1), dtype=np_dtype)
        c = np.empty((n, t, 4), dtype=np_dtype)
        eps = np.empty((n, t), dtype=np_dtype)
        z = np.empty((4, n, t), dtype=np_dtype)  # right-hand side, then (in place) Z*
        diag = np.empty((n, t), dtype=np_dtype)
        off = np.empty((n, t), dtype=np_dtype)
        bad = kern.forward_pre(
            obs_n, incr_n, wq, vq, fm_n, pm_n, np_dtype(quat.ZERO_NORM_TOL), tiny, one,
            ino, ind, c, eps, z, diag, off,
        )  # fmt: skip
        if bad >= 0:
            raise ValueError(
                "quaternion_wls: an observed quaternion on a real frame has zero norm "
                f"(sequence {bad // t}, frame {bad % t}); mark that frame out with frame_mask "
                "(or give it weight via a valid observation)"
            )
        factors = _pttrf_joined(diag.reshape(-1), off, batch, obs.dtype, overwrite_d=True)
        _lapack_solve_cm(factors, z)
        qh = np.empty((n, t, 4), dtype=np_dtype)
        iny = np.empty((n, t), dtype=np_dtype)
        kern.forward_post(z, c, fm_n, tiny, one, qh, iny)
        ctx.factors, ctx.bd = factors, bd
        ctx.arrays = (w_n, v_n, a_n, b_n, wq, vq, mean, obs_n, incr_n, fm_n, pm_n)
        ctx.arrays2 = (ino, ind, c, eps, z, qh, iny)
        return torch.from_numpy(qh)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        kern = _compiled_kernels()
        w_n, v_n, a_n, b_n, wq, vq, mean, obs_n, incr_n, fm_n, pm_n = ctx.arrays
        ino, ind, c, eps, z, qh, iny = ctx.arrays2
        n, t = iny.shape
        one = qh.dtype.type(1.0)
        gz = np.empty_like(z)
        lam = np.empty_like(z)  # a copy of ∂Z, then (in place) λ = A⁻¹ ∂Z
        kern.backward_pre(_np(grad), qh, iny, c, fm_n, one, gz, lam)
        _lapack_solve_cm(ctx.factors, lam)
        g_w, g_v = np.empty_like(wq), np.empty_like(vq)
        g_a, g_b = np.empty_like(mean), np.empty_like(mean)
        g_obs = np.empty_like(qh)
        g_incr = np.empty((n, t - 1, 4), dtype=qh.dtype)
        kern.backward_post(
            lam, gz, z, obs_n, incr_n, ino, ind, c, eps, w_n, v_n, a_n, b_n, wq, vq, mean,
            fm_n, pm_n, *ctx.bd, one, g_w, g_v, g_a, g_b, g_obs, g_incr,
        )  # fmt: skip
        need = ctx.needs_input_grad
        out = [torch.from_numpy(g) for g in (g_w, g_v, g_a, g_b, g_obs, g_incr)]
        return tuple(g if need[i] else None for i, g in enumerate(out)) + (None,) * 4


def _bounds_tuple(bounds: WeightBounds | None, np_dtype: Any) -> tuple[Any, ...]:
    """``(normalize, w_min, w_max, v_min, v_max)`` for the compiled passes, in ``np_dtype``."""
    if bounds is None:
        return (False, np_dtype(1.0), np_dtype(1.0), np_dtype(0.0), np_dtype(0.0))
    return (True, *(np_dtype(x) for x in _bound_values(bounds)))


def _bound_values(bounds: WeightBounds) -> tuple[float, float, float, float]:
    return (bounds.w_min, bounds.w_max, bounds.v_min, bounds.v_max)


def euclidean_wls(
    obs: torch.Tensor,
    incr: torch.Tensor,
    w: torch.Tensor,
    v: torch.Tensor,
    *,
    lam: float | torch.Tensor,
    incr_scale: float | ArrayLike | torch.Tensor,
    pair_mask: torch.Tensor | None = None,
    frame_mask: torch.Tensor | None = None,
    normalize: bool = True,
    bounds: WeightBounds = WeightBounds(),
    kernel: Kernel = "auto",
) -> torch.Tensor:
    """Position / jaw trajectories minimising ``eq:euclidean`` (solved through ``eq:normal``).

    ``E(U) = Σ_t w_t ||U_t - o_t||² + λ Σ_{(i,j)∈A} Σ_k v_i / s_k² (U_{j,k} - U_{i,k} -
    d_{i,k})²``: per coordinate ``k``, ``W_tt = w_t`` and ``V_ii = λ v_i / s_k²`` give one SPD
    tridiagonal system (Proposition 1), all solved in one batched call.

    Args:
        obs: ``(..., T, K)`` observations ``o_t`` (standardised units, e.g. K=3 for position,
            K=1 for jaw).
        incr: ``(..., T-1, K)`` predicted increments ``d_i`` for pairs ``(i, i+1)``, same units.
        w: ``(..., T)`` observation coefficients (> 0).
        v: ``(..., T-1)`` motion coefficients (>= 0).
        lam: ``λ_g`` > 0: a number or a tensor broadcastable to the batch shape ``...``
            (learnable; gradients flow to it).
        incr_scale: ``s_Δg``: a number, or ``K`` positive increment scales as a tensor
            (gradients flow to it), a numpy array or a sequence.
        pair_mask: ``(..., T-1)`` bool, true for motion pairs (default: all pairs).
        frame_mask: ``(..., T)`` bool, true for real frames (default: all real).
        normalize: Apply :func:`normalize_weights` (bound, then divide by the mean ``w``).
        bounds: Bounds for ``normalize``.
        kernel: Solver kernel (:func:`solve_tridiagonal`).

    Returns:
        ``(..., T, K)`` reconstructed ``U*``; zeros at padded frames.

    Raises:
        SolverError: A system is not positive definite (e.g. ``w <= 0`` with
            ``normalize=False``).
        ValueError: Shapes do not fit, or ``incr_scale`` is not positive or not ``K`` values.
    """
    _check_shapes("euclidean_wls", obs, incr, w, v, 0)
    t, k = obs.shape[-2], obs.shape[-1]
    batch = tuple(obs.shape[:-2])
    batch_t = (*batch, t)
    if obs.dtype not in _DTYPES:
        raise ValueError(f"euclidean_wls: dtype {obs.dtype} is not supported; use float32/64")
    pm, fm = _masks(batch_t, obs.device, pair_mask, frame_mask)
    lam_t = _as_batch_scalar(lam, obs, "lam")  # (..., 1)
    s = _incr_scale(incr_scale, obs, k)
    n = math.prod(batch)
    if n == 0 or t == 0 or k == 0:
        return torch.zeros((*batch, t, k), dtype=obs.dtype, device=obs.device)
    name = select_kernel(obs.device, kernel)
    if name == "lapack" and obs.device.type == "cpu" and _USE_COMPILED and _compiled_kernels():
        all_f, all_p = bool(fm.all()), bool(pm.all())
        u: torch.Tensor = _EuclideanWLSCompiled.apply(  # type: ignore[no-untyped-call]
            w.to(obs.dtype).broadcast_to(batch_t).reshape(n, t),
            v.to(obs.dtype).broadcast_to((*batch, t - 1)).reshape(n, t - 1),
            lam_t.broadcast_to((*batch, 1)).reshape(n),
            1.0 / (s * s),
            obs.reshape(n, t, k),
            incr.to(obs.dtype).broadcast_to((*batch, t - 1, k)).reshape(n, t - 1, k),
            None if all_f else fm.reshape(n, t),
            None if all_p else pm.reshape(n, t - 1),
            bounds if normalize else None,
            batch,
        )
        return u.reshape(*batch, t, k)
    # Padding and gap pairs are replaced (not multiplied), so that any value there, even NaN,
    # reaches neither the solution nor the gradients (obs / incr are masked inside the solve).
    w = _fill(w.to(obs.dtype).broadcast_to(batch_t), fm, 1.0)
    v = _fill(v.to(obs.dtype).broadcast_to((*batch, max(t - 1, 0))), pm, 0.0)
    if normalize:
        w, v = normalize_weights(w, v, frame_mask=fm, bounds=bounds)
    v_eff = torch.where(pm, lam_t * v, torch.zeros_like(v))  # (..., T-1)
    masked = pair_mask is not None or frame_mask is not None
    fm_f = fm.reshape(n, t) if frame_mask is not None else None
    pm_f = pm.reshape(n, t - 1) if masked else None
    u = _EuclideanWLS.apply(  # type: ignore[no-untyped-call]
        w.reshape(n, t),
        v_eff.reshape(n, t - 1),
        1.0 / (s * s),
        obs.reshape(n, t, k),
        incr.to(obs.dtype).broadcast_to((*batch, t - 1, k)).reshape(n, t - 1, k),
        fm_f,
        pm_f,
        name,
        batch,
    )
    return u.reshape(*batch, t, k)


# ----------------------------------------------------------------------------------------------
# Orientation (eq:quaternion, Fig. fig:constraints (c))
# ----------------------------------------------------------------------------------------------


def _interval_starts(pm: torch.Tensor) -> torch.Tensor:
    """``(..., T)`` bool: frame starts an interval (frame 0, or the pair before it is broken)."""
    first = pm.new_ones((*pm.shape[:-1], 1))
    return torch.cat([first, ~pm], dim=-1)


def cumulative_rotations(incr_q_xyzw: torch.Tensor, pair_mask: torch.Tensor) -> torch.Tensor:
    """Cumulative rotations ``C_j = C_i ⊗ d_i`` from ``C = 1`` at each interval start.

    Computed as a segmented inclusive prefix product (Hillis-Steele, ``ceil(log2 T)``
    vectorised steps, reset at every false pair), differentiable. Increments are normalised
    first.

    Args:
        incr_q_xyzw: ``(..., T-1, 4)`` unit-quaternion increments ``d_i`` (xyzw).
        pair_mask: ``(..., T-1)`` bool, true where frames ``i, i+1`` are joined.

    Returns:
        ``(..., T, 4)`` cumulative rotations ``C_t`` (identity at each interval start).
    """
    pm = pair_mask.to(torch.bool)
    d = quat.normalize(incr_q_xyzw)
    ident = d.new_zeros((*d.shape[:-2], 1, 4))
    ident[..., 3] = 1.0
    x = torch.cat([ident, torch.where(pm[..., None], d, ident)], dim=-2)
    f = _interval_starts(pm)
    t = x.shape[-2]
    s = 1
    while s < t:
        prev, cur = x[..., :-s, :], x[..., s:, :]
        f_cur = f[..., s:]
        new = torch.where(f_cur[..., None], cur, quat.multiply(prev, cur))
        x = torch.cat([x[..., :s, :], new], dim=-2)
        f = torch.cat([f[..., :s], f_cur | f[..., :-s]], dim=-1)
        s *= 2
    return x


def transform_observations(
    obs_q_xyzw: torch.Tensor, c_xyzw: torch.Tensor, pair_mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Change of variables ``õ_t = ε_t (o_t ⊗ C_t⁻¹)`` of ``eq:quaternion``.

    ``ε_t ∈ {-1, 1}`` makes ``<õ_t, õ_{t0}> >= 0`` with ``t0`` the first frame of ``t``'s
    interval (the paper's alignment to the first transformed observation; a zero inner product
    keeps ``+1``). ``ε`` is piecewise constant and carries no gradient.

    Args:
        obs_q_xyzw: ``(..., T, 4)`` observed quaternions ``o_t``.
        c_xyzw: ``(..., T, 4)`` cumulative rotations (:func:`cumulative_rotations`).
        pair_mask: ``(..., T-1)`` bool motion pairs.

    Returns:
        ``(obs_tilde (..., T, 4), eps (..., T))``.
    """
    raw = quat.multiply(obs_q_xyzw, quat.conjugate(c_xyzw))
    starts = _interval_starts(pair_mask.to(torch.bool))
    t = starts.shape[-1]
    idx = torch.arange(t, device=starts.device).broadcast_to(starts.shape)
    first = torch.cummax(torch.where(starts, idx, torch.zeros_like(idx)), dim=-1).values
    ref = torch.gather(raw, -2, first[..., None].expand(raw.shape))
    dot = (raw * ref).sum(-1).detach()
    eps = torch.where(dot < 0, -torch.ones_like(dot), torch.ones_like(dot))
    return raw * eps[..., None], eps


def _scaled_weights(
    w: torch.Tensor,
    v: torch.Tensor,
    fm: torch.Tensor | None,
    pm: torch.Tensor | None,
    w_scale: torch.Tensor,
    v_scale: torch.Tensor,
    bounds: WeightBounds | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(w_scale · w_n, v_scale · v_n)`` with :func:`normalize_weights`' ``w_n, v_n``.

    The same bound and mean as :func:`normalize_weights` (``bounds=None``: no normalisation),
    in the fewest full-size operations: values off ``fm`` / ``pm`` (``None``: all true) are
    replaced (so NaN there is harmless), ``v`` is zero off pairs, and ``w`` at padded frames is
    some positive number (those systems decouple; their solution is zero).
    """
    if bounds is not None:
        w = w.clamp(bounds.w_min, bounds.w_max)
        v = v.clamp(bounds.v_min, bounds.v_max)
    if fm is not None:
        w = torch.where(fm, w, torch.ones((), dtype=w.dtype, device=w.device))
    if pm is not None:
        v = torch.where(pm, v, torch.zeros((), dtype=v.dtype, device=v.device))
    if bounds is not None:
        if fm is None:
            mean = w.mean(dim=-1, keepdim=True)
        else:
            fmf = fm.to(w.dtype)
            count = fmf.sum(dim=-1, keepdim=True)
            total = (w * fmf).sum(dim=-1, keepdim=True)
            mean = torch.where(count > 0, total / count.clamp_min(1), torch.ones_like(total))
        w_scale = w_scale / mean
        v_scale = v_scale / mean
    return w * w_scale, v * v_scale


def quaternion_wls(
    obs_q_xyzw: torch.Tensor,
    incr_q_xyzw: torch.Tensor,
    w: torch.Tensor,
    v: torch.Tensor,
    *,
    lam: float | torch.Tensor,
    s_q: float | torch.Tensor,
    s_dq: float | torch.Tensor,
    pair_mask: torch.Tensor | None = None,
    frame_mask: torch.Tensor | None = None,
    normalize: bool = True,
    bounds: WeightBounds = WeightBounds(),
    kernel: Kernel = "auto",
) -> torch.Tensor:
    """Orientation trajectories from ``eq:quaternion`` (Fig. ``fig:constraints`` (c)).

    Steps, exactly as in the paper: cumulative rotations ``C_j = C_i ⊗ d_i`` from the identity
    in each interval (:func:`cumulative_rotations`); ``õ_t = ε_t (o_t ⊗ C_t⁻¹)`` with signs
    aligned to the first transformed observation of the interval
    (:func:`transform_observations`); ``Z*`` minimises ``Σ_t 4 w_t / s_q² ||Z_t - õ_t||² +
    λ Σ_A 4 v_i / s_Δq² ||Z_j - Z_i||²``: four tridiagonal systems with one shared matrix
    (``W_tt = 4 w_t / s_q²``, ``V_ii = 4 λ v_i / s_Δq²``); finally ``q̂_t = N(Z*_t ⊗ C_t)``.
    Equivalently ``Q_t = Z_t ⊗ C_t`` minimises ``Σ W_tt ||Q_t - ε_t o_t||² + Σ V_ii ||Q_j -
    Q_i ⊗ d_i||²`` (proof of Proposition 1). Differentiable end to end.

    Args:
        obs_q_xyzw: ``(..., T, 4)`` observed quaternions ``o_t`` (xyzw, any sign), normalised
            before use (only their direction is meaningful; a zero one on a real frame raises).
        incr_q_xyzw: ``(..., T-1, 4)`` predicted increments ``d_i`` (target ``q_i⁻¹ ⊗ q_j``;
            normalised before use).
        w: ``(..., T)`` observation coefficients (> 0).
        v: ``(..., T-1)`` motion coefficients (>= 0).
        lam: ``λ_q`` > 0, number or tensor broadcastable to the batch shape.
        s_q: Observation scale ``s_q`` (> 0; ``s_q²`` is the training mean of
            ``ℓ_q(q_t, q_anchor)``).
        s_dq: Increment scale ``s_Δq`` (> 0; ``s_Δq²`` the training mean of ``ℓ_q(q_i, q_j)``).
        pair_mask: ``(..., T-1)`` bool motion pairs (default: all).
        frame_mask: ``(..., T)`` bool real frames (default: all).
        normalize: Apply :func:`normalize_weights` to ``w, v`` first.
        bounds: Bounds for ``normalize``.
        kernel: Solver kernel (:func:`solve_tridiagonal`).

    Returns:
        ``(..., T, 4)`` unit quaternions ``q̂_t`` (xyzw); zeros at padded frames.

    Raises:
        SolverError: A system is not positive definite.
        ValueError: Shapes do not fit, a scale is not positive, or an observation on a real
            frame has zero norm.
    """
    _check_shapes("quaternion_wls", obs_q_xyzw, incr_q_xyzw, w, v, 4)
    for name, val in (("s_q", s_q), ("s_dq", s_dq)):
        if not torch.is_tensor(val) and not float(val) > 0:
            raise ValueError(f"{name}={val} must be > 0")
    t = obs_q_xyzw.shape[-2]
    dtype, device = obs_q_xyzw.dtype, obs_q_xyzw.device
    if dtype not in _DTYPES:
        raise ValueError(f"quaternion_wls: dtype {dtype} is not supported; use float32/64")
    batch = tuple(obs_q_xyzw.shape[:-2])
    batch_t = (*batch, t)
    pm, fm = _masks(batch_t, device, pair_mask, frame_mask)
    lam_t = _as_batch_scalar(lam, obs_q_xyzw, "lam")
    sq = _as_tensor(s_q, obs_q_xyzw)
    sdq = _as_tensor(s_dq, obs_q_xyzw)
    n = math.prod(batch)
    if n == 0 or t == 0:
        return torch.zeros((*batch, t, 4), dtype=dtype, device=device)
    all_f, all_p = bool(fm.all()), bool(pm.all())
    fm_f = None if all_f else fm.reshape(n, t)
    pm_f = None if all_p else pm.reshape(n, t - 1)
    w_b = w.to(dtype).broadcast_to(batch_t)
    v_b = v.to(dtype).broadcast_to((*batch, t - 1))
    # W_tt = 4 w_t / s_q², V_ii = 4 λ v_i / s_Δq² (after normalize_weights' bound and mean)
    a_scale = 4.0 / (sq * sq)
    b_scale = 4.0 * lam_t / (sdq * sdq)
    name = select_kernel(device, kernel)
    if name == "lapack" and device.type == "cpu" and _USE_COMPILED and _compiled_kernels():
        q_hat: torch.Tensor = _QuaternionWLSCompiled.apply(  # type: ignore[no-untyped-call]
            w_b.reshape(n, t),
            v_b.reshape(n, t - 1),
            a_scale.broadcast_to((*batch, 1)).reshape(n),
            b_scale.broadcast_to((*batch, 1)).reshape(n),
            obs_q_xyzw.reshape(n, t, 4),
            incr_q_xyzw.to(dtype).broadcast_to((*batch, t - 1, 4)).reshape(n, t - 1, 4),
            fm_f,
            pm_f,
            bounds if normalize else None,
            batch,
        )
        return q_hat.reshape(*batch, t, 4)
    w_q, v_q = _scaled_weights(
        w_b, v_b, fm if not all_f else None, pm if not all_p else None, a_scale, b_scale,
        bounds if normalize else None,
    )  # fmt: skip
    q_hat = _QuaternionWLS.apply(  # type: ignore[no-untyped-call]
        w_q.reshape(n, t),
        v_q.reshape(n, t - 1),
        obs_q_xyzw.reshape(n, t, 4),
        incr_q_xyzw.to(dtype).broadcast_to((*batch, t - 1, 4)).reshape(n, t - 1, 4),
        fm_f,
        pm_f,
        name,
        batch,
    )
    return q_hat.reshape(*batch, t, 4)
