"""Training losses of the paper (Sec. Method, "Training objectives").

Pointwise: "We supervise observations and reconstructed states with normalized squared
position, sign-invariant quaternion and jaw Huber losses" (:func:`position_loss`,
:func:`quaternion_loss`, :func:`jaw_huber_loss`; :func:`jaw_l1_loss` for stage 3's "absolute
observation and reconstructed-angle errors for jaw").

Motion: "We gradually introduce motion losses on predicted increments, reconstructed position
increments and multiscale path lengths, including complete episodes, without crossing gaps"
(:func:`increment_loss`, :func:`reconstructed_increment_loss`,
:func:`quaternion_increment_loss`, :func:`path_length_loss`, :func:`endpoint_loss`,
:func:`episode_path_loss`, :func:`magnitude_loss`). "Translation calibration subtracts the mean
first-second position residual" (:func:`calibrate_translation`,
:func:`calibrated_position_loss`).

Masks. Every loss takes a boolean mask of what counts: frames ``(..., T)`` (real frames with a
valid recorded state) or pairs ``(..., T-1)`` (the paper's set ``A``: consecutive frames of one
recording interval whose two states are valid; :func:`valid_pairs` builds it from the dataset's
``pair_mask`` and ``state_valid``). Values outside the mask, even NaN, reach neither the loss
nor its gradient; an empty mask gives 0 with a zero gradient. A false pair is a gap: multiscale
chunks and whole-interval terms end there, so perturbing one interval never changes a term of
another (tested); the whole-episode path sums the lengths of its intervals, never a pair across
a gap.

Units: positions and jaw in the dataset's standardised units (``(p - c) / S_p``, ``(a - mean) /
std``); path lengths and magnitudes in metres (``unit`` = ``S_p`` converts); quaternions xyzw.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from openh_kin import quaternion as quat
from openh_kin.errors import ArgumentError

__all__ = [
    "MultiscaleTerms",
    "calibrate_translation",
    "calibrated_position_loss",
    "chunk_ids",
    "endpoint_loss",
    "episode_path_loss",
    "increment_loss",
    "jaw_huber_loss",
    "jaw_l1_loss",
    "magnitude_loss",
    "multiscale_terms",
    "pair_increments",
    "path_length_loss",
    "position_loss",
    "quaternion_distance",
    "quaternion_increment_loss",
    "quaternion_loss",
    "reconstructed_increment_loss",
    "valid_pairs",
]

DEFAULT_SCALES: tuple[int, ...] = (1, 4, 16, 64)
"""Chunk lengths (pairs) of the multiscale terms; whole intervals are added on top."""

_EPS_NORM = 1e-12
"""Added under the square root of path lengths so the gradient at a zero increment is finite."""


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


def jaw_l1_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Absolute jaw error ``mean_t |â_t - a_t|`` (stage 3's jaw objective), ``(..., T)``."""
    if pred.shape != target.shape:
        raise ArgumentError(
            f"jaw_l1_loss: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ"
        )
    m = mask.to(torch.bool)
    diff = torch.where(m, pred - target, torch.zeros_like(pred))
    return _masked_mean(diff.abs(), m, "jaw_l1_loss")


# --------------------------------------------------------------------------------- motion


def valid_pairs(pair_mask: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The pairs of ``A`` whose two recorded states are valid: ``(..., T-1)`` bool.

    ``pair_mask`` ``(..., T-1)`` (the dataset's, broadcastable, e.g. ``(B, 1, T-1)`` against
    ``valid`` ``(B, A, T)``), ``valid`` ``(..., T)`` bool (``state_valid & pad_mask``).
    """
    v = valid.to(torch.bool)
    return pair_mask.to(torch.bool) & v[..., :-1] & v[..., 1:]


def pair_increments(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``x_{t+1} - x_t`` along time: ``(..., T, K)`` -> ``(..., T-1, K)``.

    With ``mask`` ``(..., T-1)``, increments outside it are 0 (so NaN there stays out).
    """
    d = x[..., 1:, :] - x[..., :-1, :]
    if mask is None:
        return d
    return torch.where(mask.to(torch.bool)[..., None], d, torch.zeros_like(d))


def _scale(scale: float | torch.Tensor, like: torch.Tensor, name: str) -> torch.Tensor:
    s = torch.as_tensor(scale, dtype=like.dtype, device=like.device)
    if not bool((s > 0).all()):
        raise ArgumentError(f"{name}: scale {s.tolist()} must be > 0 (e.g. the training s_Δ)")
    return s


def increment_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    *,
    scale: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Predicted-increment loss ``mean_{(i,j)∈A} (1/K) Σ_k (d̂_{i,k} - Δ_{i,k})² / s_{Δ,k}²``.

    The paper's "motion losses on predicted increments" (``d^{p,0}``, ``d̄^p``, ``d^a``): the
    squared residual of the motion term of ``eq:euclidean`` against the recorded increment
    ``Δ_i = p_j - p_i``, scaled by the training RMS increment ``s_Δ`` so that it is O(1).

    Args:
        pred: ``(..., T-1, K)`` predicted increments (standardised units).
        target: ``(..., T-1, K)`` recorded increments (e.g. :func:`pair_increments`).
        mask: ``(..., T-1)`` bool pairs that count (:func:`valid_pairs`).
        scale: ``s_Δ``: a number or ``K`` values (``increment_rms_position``).

    Returns:
        0-d tensor.
    """
    if pred.shape != target.shape or pred.ndim < 2:
        raise ArgumentError(
            f"increment_loss: pred {tuple(pred.shape)} and target {tuple(target.shape)} must "
            "both be (..., T-1, K)"
        )
    s = _scale(scale, pred, "increment_loss")
    m = mask.to(torch.bool)
    diff = torch.where(m[..., None], (pred - target) / s, torch.zeros_like(pred))
    return _masked_mean(diff.pow(2).mean(-1), m, "increment_loss")


def reconstructed_increment_loss(
    recon: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    *,
    scale: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Reconstructed-increment loss: :func:`increment_loss` of ``U_j - U_i`` against ``p_j - p_i``.

    The paper's "reconstructed position increments". ``recon``, ``target`` ``(..., T, K)``
    (reconstructed and recorded trajectories), ``mask`` ``(..., T-1)`` pairs.
    """
    if recon.shape != target.shape:
        raise ArgumentError(
            f"reconstructed_increment_loss: recon {tuple(recon.shape)} and target "
            f"{tuple(target.shape)} differ"
        )
    return increment_loss(
        pair_increments(recon, mask), pair_increments(target, mask), mask, scale=scale
    )


def quaternion_increment_loss(
    pred: torch.Tensor,
    target_quat: torch.Tensor,
    mask: torch.Tensor,
    *,
    scale: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Rotation-increment loss ``mean_{(i,j)∈A} ℓ_q(d^q_i, q_i⁻¹ ⊗ q_j) / s_Δq²``.

    The motion head's "unit-quaternion increments d^q_i with target q_i⁻¹ ⊗ q_j" (sign
    invariant, like :func:`quaternion_loss`).

    Args:
        pred: ``(..., T-1, 4)`` predicted increments ``d^q`` (xyzw).
        target_quat: ``(..., T, 4)`` recorded orientations ``q``.
        mask: ``(..., T-1)`` bool pairs.
        scale: ``s_Δq²`` (a number or broadcastable to ``(..., T-1)``, e.g. ``(A, 1)``).
    """
    if target_quat.shape[-1] != 4 or pred.shape[:-2] != target_quat.shape[:-2]:
        raise ArgumentError(
            f"quaternion_increment_loss: pred {tuple(pred.shape)} must be (..., T-1, 4) for "
            f"target {tuple(target_quat.shape)} (..., T, 4)"
        )
    m = mask.to(torch.bool)
    ident = torch.zeros_like(target_quat)
    ident[..., 3] = 1.0
    q = torch.where(torch.isfinite(target_quat).all(-1, keepdim=True), target_quat, ident)
    rel = quat.multiply(quat.inverse(q[..., :-1, :]), q[..., 1:, :])
    ident_p = torch.zeros_like(pred)
    ident_p[..., 3] = 1.0
    p = torch.where(m[..., None], pred, ident_p)
    r = torch.where(m[..., None], rel, ident_p)
    return _masked_mean(quaternion_distance(p, r) / scale, m, "quaternion_increment_loss")


def chunk_ids(mask: torch.Tensor, length: int | None) -> tuple[torch.Tensor, int]:
    """Group pairs into chunks of ``length`` consecutive pairs that never cross a gap.

    Args:
        mask: ``(N, P)`` bool pairs (false = a gap or padding; it ends an interval).
        length: Pairs per chunk; ``None``: one chunk per whole interval. The last chunk of an
            interval may be shorter.

    Returns:
        ``(ids, n)``: ``(N, P)`` int64 chunk index in ``[0, n)`` of every true pair (``-1``
        elsewhere) and the number of chunks ``n``. Chunks are ordered by row, then time.
    """
    if mask.ndim != 2:
        raise ArgumentError(f"chunk_ids: mask must be (N, P), got {tuple(mask.shape)}")
    if length is not None and length < 1:
        raise ArgumentError(f"chunk_ids: length={length} must be >= 1 (pairs) or None")
    m = mask.to(torch.bool)
    n_rows, p = m.shape
    if p == 0 or not bool(m.any()):
        return torch.full(m.shape, -1, dtype=torch.int64, device=m.device), 0
    c = torch.cumsum(m.to(torch.int64), dim=1)  # true pairs up to and including each pair
    run = torch.cumsum((~m).to(torch.int64), dim=1)  # interval index (a false pair separates)
    before = torch.cummax(torch.where(m, torch.zeros_like(c), c), dim=1).values
    rank = c - 1 - before  # 0-based position of a true pair inside its interval
    if length is None:
        chunk = torch.zeros_like(rank)
    else:
        chunk = torch.div(rank, length, rounding_mode="floor")
    rows = torch.arange(n_rows, device=m.device)[:, None].expand(n_rows, p)
    key = (rows * (p + 1) + run) * (p + 1) + chunk
    uniq, inverse = torch.unique(key[m], return_inverse=True)
    ids = torch.full(m.shape, -1, dtype=torch.int64, device=m.device)
    ids[m] = inverse
    return ids, int(uniq.numel())


@dataclass
class MultiscaleTerms:
    """Per-chunk sums of one scale (:func:`multiscale_terms`); ``n`` chunks.

    Attributes:
        pred_path: ``(n,)`` predicted path length ``Σ ||unit ⊙ d̂_i||`` of the chunk.
        true_path: ``(n,)`` recorded path length.
        pred_end: ``(n, K)`` predicted endpoint displacement ``Σ d̂_i`` (input units).
        true_end: ``(n, K)`` recorded endpoint displacement.
        pairs: ``(n,)`` pairs in the chunk (float).
        row: ``(n,)`` int64 row of the flattened ``(N, P)`` input the chunk belongs to.
        ids: ``(N, P)`` chunk index of every pair (``-1`` outside the mask).
    """

    pred_path: torch.Tensor
    true_path: torch.Tensor
    pred_end: torch.Tensor
    true_end: torch.Tensor
    pairs: torch.Tensor
    row: torch.Tensor
    ids: torch.Tensor


def _path_len(d: torch.Tensor, unit: torch.Tensor) -> torch.Tensor:
    return torch.sqrt((d * unit).pow(2).sum(-1) + _EPS_NORM)


def multiscale_terms(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    length: int | None,
    *,
    unit: float | torch.Tensor = 1.0,
) -> MultiscaleTerms:
    """Chunk sums of predicted and recorded increments at one scale.

    Args:
        pred: ``(..., T-1, K)`` predicted increments.
        target: ``(..., T-1, K)`` recorded increments.
        mask: ``(..., T-1)`` bool pairs (gaps false).
        length: Pairs per chunk, or ``None`` for whole intervals (:func:`chunk_ids`).
        unit: Per-coordinate factor applied before the Euclidean norm of path lengths (``S_p``
            to measure standardised position increments in metres).

    Returns:
        :class:`MultiscaleTerms` (leading dimensions flattened to rows).
    """
    if pred.shape != target.shape or pred.ndim < 2:
        raise ArgumentError(
            f"multiscale_terms: pred {tuple(pred.shape)} and target {tuple(target.shape)} must "
            "both be (..., T-1, K)"
        )
    if mask.shape != pred.shape[:-1]:
        raise ArgumentError(
            f"multiscale_terms: mask {tuple(mask.shape)} must be {tuple(pred.shape[:-1])}"
        )
    k = pred.shape[-1]
    p2 = pred.reshape(-1, pred.shape[-2], k)
    t2 = target.reshape(-1, pred.shape[-2], k)
    m2 = mask.reshape(-1, pred.shape[-2]).to(torch.bool)
    u = torch.as_tensor(unit, dtype=pred.dtype, device=pred.device)
    ids, n = chunk_ids(m2, length)
    sel = ids >= 0
    idx = ids[sel]
    dp = p2[sel]
    dt = t2[sel]
    zeros_k = torch.zeros(n, k, dtype=pred.dtype, device=pred.device)
    zeros = torch.zeros(n, dtype=pred.dtype, device=pred.device)
    rows = torch.arange(m2.shape[0], device=pred.device)[:, None].expand_as(m2)[sel]
    row = torch.zeros(n, dtype=torch.int64, device=pred.device).scatter(0, idx, rows)
    return MultiscaleTerms(
        pred_path=zeros.index_add(0, idx, _path_len(dp, u)),
        true_path=zeros.index_add(0, idx, _path_len(dt, u)),
        pred_end=zeros_k.index_add(0, idx, dp),
        true_end=zeros_k.index_add(0, idx, dt),
        pairs=zeros.index_add(0, idx, torch.ones_like(idx, dtype=pred.dtype)),
        row=row,
        ids=ids,
    )


def _scales(scales: Sequence[int], whole_intervals: bool) -> list[int | None]:
    out: list[int | None] = [int(s) for s in scales]
    if any(s is not None and s < 1 for s in out):
        raise ArgumentError(f"scales={tuple(scales)} must be chunk lengths >= 1 (pairs)")
    if whole_intervals:
        out.append(None)
    if not out:
        raise ArgumentError("no scale: pass scales or whole_intervals=True")
    return out


def path_length_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    *,
    unit: float | torch.Tensor = 1.0,
    rms: float | torch.Tensor = 1.0,
    scales: Sequence[int] = DEFAULT_SCALES,
    whole_intervals: bool = True,
) -> torch.Tensor:
    """Multiscale path-length loss ("multiscale path lengths ... without crossing gaps").

    For every scale (chunks of ``L`` consecutive pairs of one interval, and whole intervals),
    the chunk's path length ``ℓ = Σ_{i∈chunk} ||unit ⊙ d_i||`` (the paper's ``L(P)``
    restricted to the chunk), and the loss is, averaged over the scales, the mean over chunks of
    ``|ℓ̂ - ℓ| / (n_chunk · rms)``: a relative error, since a chunk of ``n`` pairs travels
    about ``n · rms``.

    Args:
        pred: ``(..., T-1, K)`` predicted (or reconstructed) increments.
        target: ``(..., T-1, K)`` recorded increments.
        mask: ``(..., T-1)`` bool pairs.
        unit: Per-coordinate factor (``S_p`` for standardised positions -> metres).
        rms: RMS pair displacement in the units of ``unit · d`` (``displacement_rms_m``).
        scales: Chunk lengths in pairs.
        whole_intervals: Add one term per whole recording interval.

    Returns:
        0-d tensor.
    """
    r = _scale(rms, pred, "path_length_loss")
    total = pred.new_zeros(())
    for length in _scales(scales, whole_intervals):
        t = multiscale_terms(pred, target, mask, length, unit=unit)
        if t.pairs.numel() == 0:
            continue
        total = total + ((t.pred_path - t.true_path).abs() / (t.pairs * r)).mean()
    return total / len(_scales(scales, whole_intervals))


def endpoint_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    *,
    scale: float | torch.Tensor = 1.0,
    scales: Sequence[int] = DEFAULT_SCALES,
    whole_intervals: bool = True,
) -> torch.Tensor:
    """Multiscale endpoint loss (stages 3 and 4: "multiscale endpoint displacements").

    Per chunk, the endpoint displacement ``E = Σ_{i∈chunk} d_i`` (``U_last - U_first`` for
    reconstructed increments); the loss is, averaged over the scales, the mean over chunks of
    ``(1/K) Σ_k (Ê_k - E_k)² / (n_chunk · s_k²)`` (a random walk of ``n`` steps of RMS ``s``
    ends about ``√n · s`` away).

    Args:
        pred: ``(..., T-1, K)`` predicted (or reconstructed) increments.
        target: ``(..., T-1, K)`` recorded increments.
        mask: ``(..., T-1)`` bool pairs.
        scale: ``s_Δ``: a number or ``K`` values.
        scales: Chunk lengths in pairs.
        whole_intervals: Add one term per whole recording interval.
    """
    s = _scale(scale, pred, "endpoint_loss")
    total = pred.new_zeros(())
    for length in _scales(scales, whole_intervals):
        t = multiscale_terms(pred, target, mask, length)
        if t.pairs.numel() == 0:
            continue
        per = ((t.pred_end - t.true_end) / s).pow(2).mean(-1) / t.pairs
        total = total + per.mean()
    return total / len(_scales(scales, whole_intervals))


def episode_path_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    *,
    unit: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Whole-episode relative path error of the arm mean.

    Stage 4's "absolute error in the mean episode path length of both arms".
    Per episode, ``L̄ = mean_arms Σ_{(i,j)∈A} ||unit ⊙ d_i||`` (the paper's path length: a sum
    over the pairs of all recording intervals, never one across a gap); the loss is the mean
    over episodes of ``|L̄_pred - L̄_true| / L̄_true`` (relative; an episode with no recorded
    motion is left out).

    Args:
        pred: ``(B, A, T-1, K)`` predicted increments.
        target: ``(B, A, T-1, K)`` recorded increments.
        mask: ``(B, A, T-1)`` bool pairs.
        unit: Per-coordinate factor (``S_p``).
    """
    if pred.ndim != 4 or pred.shape != target.shape or mask.shape != pred.shape[:-1]:
        raise ArgumentError(
            f"episode_path_loss: pred {tuple(pred.shape)}, target {tuple(target.shape)} must be "
            f"(B, A, T-1, K) and mask {tuple(mask.shape)} (B, A, T-1)"
        )
    u = torch.as_tensor(unit, dtype=pred.dtype, device=pred.device)
    m = mask.to(torch.bool)
    zero = torch.zeros((), dtype=pred.dtype, device=pred.device)
    lp = torch.where(m, _path_len(torch.where(m[..., None], pred, zero), u), zero)
    lt = torch.where(m, _path_len(torch.where(m[..., None], target, zero), u), zero)
    ep_pred = lp.sum(-1).mean(-1)
    ep_true = lt.sum(-1).mean(-1)
    keep = ep_true > 0
    rel = torch.where(keep, (ep_pred - ep_true).abs() / ep_true.clamp_min(1e-12), zero)
    return rel.sum() / keep.sum().clamp_min(1)


def magnitude_loss(
    magnitude: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    *,
    unit: float | torch.Tensor = 1.0,
    rms: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Displacement-magnitude loss ``mean_{(i,j)∈A} |m_i - ||unit ⊙ Δ_i||| / rms``.

    Stage 4's "Losses supervise displacement magnitude": ``m_i`` (metres, ``eq:magnitude``)
    against the recorded displacement length.

    Args:
        magnitude: ``(..., T-1)`` predicted ``m_i``.
        target: ``(..., T-1, K)`` recorded increments (standardised; ``unit`` = ``S_p``).
        mask: ``(..., T-1)`` bool pairs.
        unit: Per-coordinate factor (``S_p``).
        rms: ``displacement_rms_m``.
    """
    if magnitude.shape != target.shape[:-1]:
        raise ArgumentError(
            f"magnitude_loss: magnitude {tuple(magnitude.shape)} must be target's "
            f"{tuple(target.shape[:-1])}"
        )
    r = _scale(rms, magnitude, "magnitude_loss")
    u = torch.as_tensor(unit, dtype=target.dtype, device=target.device)
    m = mask.to(torch.bool)
    t = torch.where(m[..., None], target, torch.zeros_like(target))
    length = torch.linalg.vector_norm(t * u, dim=-1)
    diff = torch.where(m, (magnitude - length).abs() / r, torch.zeros_like(magnitude))
    return _masked_mean(diff, m, "magnitude_loss")


def calibrate_translation(
    pred: torch.Tensor,
    target: torch.Tensor,
    calibration_mask: torch.Tensor,
) -> torch.Tensor:
    """Translation calibration: ``p̃_t = p̂_t - mean_{t∈C}(p̂_t - p_t)`` per sequence.

    The paper's "Translation calibration subtracts the mean first-second position residual"
    (``C``: ``τ_t < τ_0 + 1 s``, the dataset's ``calibration_mask`` and valid states). A
    sequence with an empty ``C`` is returned unshifted.

    Args:
        pred: ``(..., T, 3)`` predicted positions.
        target: ``(..., T, 3)`` recorded positions (same units).
        calibration_mask: ``(..., T)`` bool frames of ``C`` with a valid state.

    Returns:
        ``(..., T, 3)`` calibrated predictions (differentiable in ``pred``).
    """
    if pred.shape != target.shape or calibration_mask.shape != pred.shape[:-1]:
        raise ArgumentError(
            f"calibrate_translation: pred {tuple(pred.shape)}, target {tuple(target.shape)} "
            f"must be (..., T, 3) and calibration_mask {tuple(calibration_mask.shape)} (..., T)"
        )
    m = calibration_mask.to(torch.bool)[..., None]
    res = torch.where(m, pred - target, torch.zeros_like(pred))
    shift = res.sum(-2, keepdim=True) / m.sum(-2, keepdim=True).clamp_min(1)
    return pred - shift


def calibrated_position_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    calibration_mask: torch.Tensor,
    scoring_mask: torch.Tensor,
) -> torch.Tensor:
    """:func:`position_loss` on ``S`` after :func:`calibrate_translation` on ``C``.

    "Aligned position supervision and state evaluation use later frames": sequences without a
    calibration frame are left out. Shapes: ``(..., T, 3)``, masks ``(..., T)`` (valid states
    already included).
    """
    cal = calibration_mask.to(torch.bool)
    has = cal.any(-1, keepdim=True)
    return position_loss(
        calibrate_translation(pred, target, cal), target, scoring_mask.to(torch.bool) & has
    )
