"""Pointwise training losses of the paper (Sec. Method, "Training objectives").

"We supervise observations and reconstructed states with normalized squared position,
sign-invariant quaternion and jaw Huber losses." Every loss takes a boolean ``mask`` of the
frames that count (real frames with a valid recorded state) and returns the masked mean as a
0-d tensor; values outside the mask, even NaN, reach neither the loss nor its gradient. An empty
mask gives 0 (with a zero gradient), so a batch without supervised frames is harmless.

The motion losses (increments, multiscale path lengths), translation calibration and staged
schedules are not here yet (see ``docs/reference_network.md``).
"""

from __future__ import annotations

import torch

from openh_kin.errors import ArgumentError

__all__ = ["jaw_huber_loss", "position_loss", "quaternion_distance", "quaternion_loss"]


def _masked_mean(value: torch.Tensor, mask: torch.Tensor, name: str) -> torch.Tensor:
    if mask.shape != value.shape:
        raise ArgumentError(
            f"{name}: mask has shape {tuple(mask.shape)}, the per-frame loss {tuple(value.shape)};"
            " pass one boolean per frame (e.g. pad_mask & state_valid)"
        )
    m = mask.to(torch.bool)
    v = torch.where(m, value, torch.zeros_like(value))
    return v.sum() / m.sum().clamp_min(1)


def position_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
) -> torch.Tensor:
    """Normalised squared position error ``mean_t ||p̂_t - p_t||² / 3``.

    Args:
        pred: ``(..., T, 3)`` predicted positions in standardised units (``(p - c) / S_p``).
        target: ``(..., T, 3)`` recorded positions, same units.
        mask: ``(..., T)`` bool, frames that count.

    Returns:
        0-d tensor: the mean over masked frames of the per-coordinate mean squared error.
    """
    if pred.shape != target.shape or pred.shape[-1] != 3:
        raise ArgumentError(
            f"position_loss: pred {tuple(pred.shape)} and target {tuple(target.shape)} must both "
            "be (..., T, 3)"
        )
    m = mask.to(torch.bool)
    diff = torch.where(m[..., None], pred - target, torch.zeros_like(pred))
    return _masked_mean(diff.pow(2).mean(-1), m, "position_loss")


def quaternion_distance(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """``ℓ_q(u, v) = 4 (1 - (uᵀv)²)`` per frame (the paper's sign-invariant distance).

    Inputs are normalised first, so ``ℓ_q`` is in ``[0, 4]``, zero iff ``u = ±v`` and equal to
    ``4 sin²(θ/2)`` with ``θ`` the geodesic angle. ``(..., 4)`` xyzw -> ``(...)``.
    """
    u = q1 / torch.linalg.vector_norm(q1, dim=-1, keepdim=True).clamp_min(1e-12)
    v = q2 / torch.linalg.vector_norm(q2, dim=-1, keepdim=True).clamp_min(1e-12)
    dot = (u * v).sum(-1)
    out: torch.Tensor = 4.0 * (1.0 - dot * dot)
    return out


def quaternion_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    *,
    scale: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Sign-invariant quaternion loss ``mean_t ℓ_q(q̂_t, q_t) / s``.

    Invariant to ``q̂ -> -q̂`` and ``q -> -q`` on any frame (tested).

    Args:
        pred: ``(..., T, 4)`` predicted quaternions (xyzw; normalised here).
        target: ``(..., T, 4)`` recorded quaternions.
        mask: ``(..., T)`` bool.
        scale: ``s`` > 0, e.g. ``s_q²`` (the training mean of ``ℓ_q(q_t, q_anchor)``) so that the
            loss is comparable across arms and cohorts; a number or a tensor broadcastable to
            ``(..., T)`` (e.g. ``(A, 1)`` per arm).

    Returns:
        0-d tensor.
    """
    if pred.shape != target.shape or pred.shape[-1] != 4:
        raise ArgumentError(
            f"quaternion_loss: pred {tuple(pred.shape)} and target {tuple(target.shape)} must "
            "both be (..., T, 4)"
        )
    if not torch.is_tensor(scale) and not float(scale) > 0:
        raise ArgumentError(f"quaternion_loss: scale={scale} must be > 0 (e.g. s_q2)")
    m = mask.to(torch.bool)
    ident = torch.zeros_like(pred)
    ident[..., 3] = 1.0
    p = torch.where(m[..., None], pred, ident)
    q = torch.where(m[..., None], target, ident)
    return _masked_mean(quaternion_distance(p, q) / scale, m, "quaternion_loss")


def jaw_huber_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    *,
    delta: float = 1.0,
) -> torch.Tensor:
    """Jaw Huber loss ``mean_t huber_δ(â_t - a_t)`` (standardised jaw units).

    ``huber_δ(r) = r²/2`` for ``|r| <= δ`` and ``δ (|r| - δ/2)`` beyond (``torch``'s
    ``huber_loss``). ``pred``, ``target`` and ``mask`` are ``(..., T)``. The paper does not give
    ``δ``; the default 1 is one training standard deviation of the jaw angle.
    """
    if pred.shape != target.shape:
        raise ArgumentError(
            f"jaw_huber_loss: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ"
        )
    if not delta > 0:
        raise ArgumentError(f"jaw_huber_loss: delta={delta} must be > 0")
    m = mask.to(torch.bool)
    p = torch.where(m, pred, torch.zeros_like(pred))
    q = torch.where(m, target, torch.zeros_like(target))
    per = torch.nn.functional.huber_loss(p, q, reduction="none", delta=delta)
    return _masked_mean(per, m, "jaw_huber_loss")
