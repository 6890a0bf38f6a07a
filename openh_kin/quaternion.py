"""Unit quaternions in scalar-last ``xyzw`` order, for numpy arrays and torch tensors.

Convention: a quaternion is ``(x, y, z, w)`` with the scalar part last, as in Open-H JHU
columns, ROS, the dVRK and scipy's default. ``multiply(p, q)`` is the Hamilton product
``p ⊗ q``; the rotation of ``p ⊗ q`` applies ``q`` first, then ``p`` (active rotations of
column vectors, ``R(p ⊗ q) = R(p) R(q)``). ``q`` and ``-q`` are the same rotation; compare
them with :func:`geodesic_angle`, never element-wise. Leaves that store ``wxyz`` are converted
once at the IO boundary with :func:`wxyz_to_xyzw`.

Every function takes arrays of shape ``(..., 4)`` (rotation vectors ``(..., 3)``) and returns
the same kind it was given: numpy in, numpy out; torch in, torch out (differentiable, on the
input's device and dtype). torch is imported only when a tensor is passed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, overload

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import torch

__all__ = [
    "ZERO_NORM_TOL",
    "align_hemisphere",
    "conjugate",
    "from_matrix",
    "from_rotvec",
    "geodesic_angle",
    "identity",
    "inverse",
    "multiply",
    "normalize",
    "rotate",
    "to_matrix",
    "to_rotvec",
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
]

ND = NDArray[np.floating[Any]]

ZERO_NORM_TOL = 1e-6
"""A quaternion whose norm is below this is a *zero quaternion*: no rotation was recorded.

The one tolerance used everywhere (reader, metrics, reconstruction, predictions): a zero
quaternion is an invalid state, never normalised into an arbitrary rotation. Unit quaternions
stored as float32 or float16 are far above it.
"""


def _is_torch(x: object) -> bool:
    return type(x).__module__.startswith("torch")


def _split(q: Any) -> tuple[Any, Any, Any, Any]:
    return q[..., 0], q[..., 1], q[..., 2], q[..., 3]


def _stack(parts: list[Any], like: Any) -> Any:
    if _is_torch(like):
        import torch

        return torch.stack(parts, dim=-1)
    return np.stack(parts, axis=-1)


def identity(shape: tuple[int, ...] = (), dtype: Any = np.float64) -> NDArray[np.floating[Any]]:
    """Identity quaternions ``(0, 0, 0, 1)`` of shape ``shape + (4,)`` (numpy)."""
    q = np.zeros((*shape, 4), dtype=dtype)
    q[..., 3] = 1.0
    return q


@overload
def multiply(p: ND, q: ND) -> ND: ...
@overload
def multiply(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor: ...
def multiply(p: Any, q: Any) -> Any:
    """Hamilton product ``p ⊗ q`` of ``(..., 4)`` xyzw quaternions (broadcasting)."""
    x1, y1, z1, w1 = _split(p)
    x2, y2, z2, w2 = _split(q)
    x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    result: Any = _stack([x, y, z, w], p if _is_torch(p) else q)
    return result


@overload
def conjugate(q: ND) -> ND: ...
@overload
def conjugate(q: torch.Tensor) -> torch.Tensor: ...
def conjugate(q: Any) -> Any:
    """Conjugate ``(-x, -y, -z, w)``; the inverse of a unit quaternion."""
    x, y, z, w = _split(q)
    result: Any = _stack([-x, -y, -z, w], q)
    return result


@overload
def inverse(q: ND, eps: float = 1e-12) -> ND: ...
@overload
def inverse(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor: ...
def inverse(q: Any, eps: float = 1e-12) -> Any:
    """Inverse ``conj(q) / |q|^2`` of a (not necessarily unit) quaternion.

    ``eps`` bounds the squared norm from below so that a zero quaternion gives zeros, not NaN.
    """
    c = conjugate(q)
    qa: Any = q
    if _is_torch(qa):
        n2 = (qa * qa).sum(dim=-1, keepdim=True).clamp_min(eps)
    else:
        n2 = np.maximum(np.sum(qa * qa, axis=-1, keepdims=True), eps)
    result: Any = c / n2
    return result


@overload
def normalize(q: ND, eps: float = 1e-12) -> ND: ...
@overload
def normalize(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor: ...
def normalize(q: Any, eps: float = 1e-12) -> Any:
    """``q / |q|``; norms below ``eps`` are clamped to ``eps`` (a zero input stays zero)."""
    qa: Any = q
    n: Any
    if _is_torch(qa):
        import torch

        n = torch.linalg.vector_norm(qa, dim=-1, keepdim=True).clamp_min(eps)
    else:
        n = np.maximum(np.linalg.norm(qa, axis=-1, keepdims=True), eps)
    result: Any = qa / n
    return result


@overload
def from_rotvec(v: ND) -> ND: ...
@overload
def from_rotvec(v: torch.Tensor) -> torch.Tensor: ...
def from_rotvec(v: Any) -> Any:
    """Unit quaternion of a rotation vector ``(..., 3)`` (axis times angle in radians).

    Uses ``sin(θ/2)/θ = sinc(θ/2π)/2`` so it is exact and differentiable at ``θ = 0``.
    """
    vt: Any = v
    if _is_torch(vt):
        import torch

        theta = torch.linalg.vector_norm(vt, dim=-1, keepdim=True)
        # vector_norm has a NaN-free subgradient at 0; sinc is smooth there.
        k = 0.5 * torch.sinc(theta / (2.0 * torch.pi))
        xyz = vt * k
        w = torch.cos(0.5 * theta)
        return torch.cat([xyz, w], dim=-1)
    va = np.asarray(v, dtype=np.float64 if np.asarray(v).dtype != np.float32 else np.float32)
    theta = np.linalg.norm(va, axis=-1, keepdims=True)
    xyz = va * (0.5 * np.sinc(theta / (2.0 * np.pi)))
    return np.concatenate([xyz, np.cos(0.5 * theta)], axis=-1)


@overload
def to_rotvec(q: ND, eps: float = 1e-8) -> ND: ...
@overload
def to_rotvec(q: torch.Tensor, eps: float = 1e-8) -> torch.Tensor: ...
def to_rotvec(q: Any, eps: float = 1e-8) -> Any:
    """Rotation vector ``(..., 3)`` of a quaternion, angle in ``[0, π]`` (sign of ``q`` ignored).

    The input is normalised first. Below ``eps`` of vector-part norm, the series
    ``2/w (1 - n²/(3w²))`` replaces ``2 atan2(n, w) / n`` so the result and its gradient stay
    finite at the identity.
    """
    q_: Any = normalize(q)
    if _is_torch(q_):
        import torch

        w0 = q_[..., 3:4]
        q_ = q_ * torch.where(w0 < 0, -torch.ones_like(w0), torch.ones_like(w0))
        xyz, w = q_[..., :3], q_[..., 3:4]
        n = torch.linalg.vector_norm(xyz, dim=-1, keepdim=True)
        small = n < eps
        n_safe = torch.where(small, torch.ones_like(n), n)
        w_safe = torch.where(small, w.clamp_min(eps), torch.ones_like(w))
        scale = torch.where(
            small,
            2.0 / w_safe * (1.0 - n**2 / (3.0 * w_safe**2)),
            2.0 * torch.atan2(n, w) / n_safe,
        )
        return xyz * scale
    qa = np.where(q_[..., 3:4] < 0, -q_, q_)
    xyz, w = qa[..., :3], qa[..., 3:4]
    n = np.linalg.norm(xyz, axis=-1, keepdims=True)
    small = n < eps
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(
            small,
            2.0 / np.maximum(w, eps) * (1.0 - n**2 / (3.0 * np.maximum(w, eps) ** 2)),
            2.0 * np.arctan2(n, w) / np.where(small, 1.0, n),
        )
    return xyz * scale


@overload
def geodesic_angle(q1: ND, q2: ND) -> ND: ...
@overload
def geodesic_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor: ...
def geodesic_angle(q1: Any, q2: Any) -> Any:
    """Angle in radians ``(...,)`` of the rotation between ``q1`` and ``q2``, in ``[0, π]``.

    Equals ``2 arccos(clip(|<q1, q2>|, 0, 1))`` for unit quaternions (sign-invariant), computed
    as ``2 atan2(|vec(q1* ⊗ q2)|, |scalar(q1* ⊗ q2)|)`` after normalisation, which is accurate
    near 0 and π where ``arccos`` loses precision.
    """
    r: Any = multiply(conjugate(normalize(q1)), normalize(q2))
    if _is_torch(r):
        import torch

        n = torch.linalg.vector_norm(r[..., :3], dim=-1)
        return 2.0 * torch.atan2(n, r[..., 3].abs())
    n = np.linalg.norm(r[..., :3], axis=-1)
    return 2.0 * np.arctan2(n, np.abs(r[..., 3]))


@overload
def align_hemisphere(q: ND, reference: ND | None = None) -> ND: ...
@overload
def align_hemisphere(q: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor: ...
def align_hemisphere(q: Any, reference: Any = None) -> Any:
    """Flip signs so quaternions lie in one hemisphere; the rotations are unchanged.

    With ``reference`` (broadcastable to ``q``), each ``q`` is flipped so ``<q, reference> >= 0``.
    Without it, ``q`` of shape ``(..., T, 4)`` is made continuous along ``T``:
    ``<q_t, q_{t-1}> >= 0`` for every ``t``, with ``q_0`` kept as given. Do this before
    differencing, averaging or smoothing quaternion sequences.
    """
    s: Any
    if reference is not None:
        dot = (q * reference).sum(-1) if _is_torch(q) else np.sum(q * reference, axis=-1)
        if _is_torch(q):
            import torch

            s = torch.where(dot < 0, -torch.ones_like(dot), torch.ones_like(dot))
        else:
            s = np.where(dot < 0, -1.0, 1.0).astype(np.asarray(q).dtype)
        return q * s[..., None]
    if q.shape[-2] < 2:
        return q
    if _is_torch(q):
        import torch

        dots_t = (q[..., 1:, :] * q[..., :-1, :]).sum(-1)
        flips_t = torch.where(dots_t < 0, -torch.ones_like(dots_t), torch.ones_like(dots_t))
        s = torch.cat([torch.ones_like(flips_t[..., :1]), torch.cumprod(flips_t, dim=-1)], dim=-1)
        return q * s[..., None]
    dots = np.sum(q[..., 1:, :] * q[..., :-1, :], axis=-1)
    flips = np.where(dots < 0, -1.0, 1.0)
    s = np.concatenate([np.ones_like(flips[..., :1]), np.cumprod(flips, axis=-1)], axis=-1)
    return q * s[..., None].astype(np.asarray(q).dtype)


@overload
def wxyz_to_xyzw(q_wxyz: ND) -> ND: ...
@overload
def wxyz_to_xyzw(q_wxyz: torch.Tensor) -> torch.Tensor: ...
def wxyz_to_xyzw(q_wxyz: Any) -> Any:
    """Reorder scalar-first ``(w, x, y, z)`` quaternions to this library's ``(x, y, z, w)``."""
    result: Any = q_wxyz[..., [1, 2, 3, 0]]
    return result


@overload
def xyzw_to_wxyz(q_xyzw: ND) -> ND: ...
@overload
def xyzw_to_wxyz(q_xyzw: torch.Tensor) -> torch.Tensor: ...
def xyzw_to_wxyz(q_xyzw: Any) -> Any:
    """Reorder ``(x, y, z, w)`` quaternions to scalar-first ``(w, x, y, z)`` (pytorch3d, evo)."""
    result: Any = q_xyzw[..., [3, 0, 1, 2]]
    return result


@overload
def to_matrix(q: ND) -> ND: ...
@overload
def to_matrix(q: torch.Tensor) -> torch.Tensor: ...
def to_matrix(q: Any) -> Any:
    """Rotation matrices ``(..., 3, 3)`` of (normalised) xyzw quaternions."""
    qn: Any = normalize(q)
    x, y, z, w = _split(qn)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    if _is_torch(q):
        import torch

        return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def from_matrix(matrix: NDArray[np.floating[Any]]) -> NDArray[np.float64]:
    """Unit xyzw quaternions ``(..., 4)`` with ``w >= 0`` of rotation matrices ``(..., 3, 3)``.

    numpy only; uses scipy's robust (Markley) conversion.
    """
    from scipy.spatial.transform import Rotation

    m = np.asarray(matrix, dtype=np.float64)
    flat = m.reshape(-1, 3, 3)
    q = Rotation.from_matrix(flat).as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)
    return np.asarray(q.reshape(*m.shape[:-2], 4), dtype=np.float64)


@overload
def rotate(q: ND, v: ND) -> ND: ...
@overload
def rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor: ...
def rotate(q: Any, v: Any) -> Any:
    """Rotate vectors ``v`` ``(..., 3)`` by quaternions ``q`` ``(..., 4)``: ``q ⊗ (v, 0) ⊗ q*``."""
    qn: Any = normalize(q)
    va: Any = v
    vq: Any
    if _is_torch(va):
        import torch

        vq = torch.cat([va, torch.zeros_like(va[..., :1])], dim=-1)
    else:
        vq = np.concatenate([va, np.zeros_like(va[..., :1])], axis=-1)
    result: Any = multiply(multiply(qn, vq), conjugate(qn))[..., :3]
    return result
