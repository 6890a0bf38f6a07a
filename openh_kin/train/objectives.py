"""The staged objectives of the reference network (paper, Method, "Training objectives").

One function per stage turns a model output and a batch into a scalar loss and its named parts
(logged). Every term is a loss of :mod:`openh_kin.models.losses`; ``ramp`` in ``[0, 1]``
multiplies the motion terms of stage 2 ("We gradually introduce motion losses").

* Stage 2 (encoder + initial heads): pointwise losses on the observations ``o^{p,0}``,
  ``o^q``, ``o^{a,0}`` and on the reconstructed states (normalised squared position,
  sign-invariant quaternion, jaw Huber), translation-calibrated position on ``S``; motion terms
  (ramped): predicted increments ``d^{p,0}``, ``d^{a,0}``, ``d^q``, reconstructed position and
  jaw increments, multiscale path lengths of the reconstruction and its whole-episode path.
* Stage 3 (refinement heads): "multiscale endpoint and path-length losses for position, and
  absolute observation and reconstructed-angle errors for jaw": endpoint and path terms of
  ``d̄^p``, of ``ō^p``'s increments and of the reconstruction; ``|ō^a - a|``, ``|U^a - a|``.
* Stage 4 (displacement branch, ``λ_p``): "displacement magnitude, multiscale endpoint
  displacements in observations and reconstructed positions, aligned position error, and
  absolute error in the mean episode path length of both arms".

Before stage 4 the displacement branch is not trained, so the position reconstruction of
stages 2 and 3 is solved here from ``ō^p`` and ``d̄^p`` (:func:`stage_position`) with the
network's weights and ``λ_p``; stage 4 and inference after it use the network's own
reconstruction (``d^p`` of ``eq:magnitude``).

Models of the registry without the reference heads (only ``.position``, ``.quat_xyzw``,
``.jaw``) are trained by stage 2's pointwise, calibration and reconstructed-motion terms.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from openh_kin.errors import ArgumentError
from openh_kin.models import losses as L
from openh_kin.models.reference import ReferenceOutput
from openh_kin.reconstruct import WeightBounds, euclidean_wls

__all__ = [
    "STAGE_MODULES",
    "BatchTensors",
    "LossWeights",
    "has_heads",
    "model_inputs",
    "prepare_batch",
    "stage_loss",
    "stage_position",
    "validation_sums",
]

STAGE_MODULES: dict[int, tuple[str, ...]] = {
    2: (
        "input_proj",
        "time_proj",
        "state_proj",
        "encoder",
        "obs_head",
        "obs_weight_head",
        "motion_head",
    ),
    3: ("position_tcn", "position_obs", "position_motion", "jaw_tcn", "jaw_obs", "jaw_motion"),
    4: ("disp_tcn", "disp_obs", "disp_motion", "log_lambda_p"),
}
"""Parameters (name prefixes of :class:`~openh_kin.models.reference.ReferenceNetwork`) each
stage trains; all others are frozen. Stage 2 of a model without heads trains all of them."""

ZERO_INIT: tuple[str, ...] = (
    "position_obs",
    "position_motion",
    "jaw_obs",
    "jaw_motion",
    "disp_obs",
    "disp_motion",
)
"""Heads whose last linear layer starts at zero, so the refinement and displacement
corrections start as the identity (``ō = o^0``, ``d̄ = d^0``) and stage 2 trains the initial
heads alone."""


@dataclass(frozen=True)
class LossWeights:
    """Multipliers of the loss terms (the paper gives none; all 1 by default).

    Attributes:
        pointwise: Pointwise position, quaternion and jaw terms.
        calibration: Translation-calibrated position on ``S``.
        motion: Every motion term (increments, endpoints, paths, magnitude).
        jaw_delta: Huber threshold of the jaw loss (standardised units).
        scales: Chunk lengths (pairs) of the multiscale terms (whole intervals are added).
    """

    pointwise: float = 1.0
    calibration: float = 1.0
    motion: float = 1.0
    jaw_delta: float = 1.0
    scales: tuple[int, ...] = L.DEFAULT_SCALES

    def to_dict(self) -> dict[str, Any]:
        """Plain values (checkpoints)."""
        return {
            "pointwise": self.pointwise,
            "calibration": self.calibration,
            "motion": self.motion,
            "jaw_delta": self.jaw_delta,
            "scales": list(self.scales),
        }


@dataclass
class BatchTensors:
    """A collated batch as the objectives read it (``B`` samples, ``A = 2`` arms, ``T`` frames).

    Attributes:
        x: ``(B, A, T, F)`` float32 visual features.
        timestamp_s: ``(B, T)`` seconds.
        pair_mask: ``(B, T-1)`` bool (the set ``A``).
        pad_mask: ``(B, T)`` bool, true for real frames.
        quat_v: ``(B, A, T, 4)`` visual quaternions (non-finite replaced by ``q_anchor``).
        jaw_v: ``(B, A, T)`` visual jaw, standardised (non-finite replaced by 0).
        position: ``(B, A, T, 3)`` recorded standardised positions (0 where invalid).
        quat: ``(B, A, T, 4)`` recorded quaternions (identity where invalid).
        jaw: ``(B, A, T)`` recorded standardised jaw (0 where invalid).
        valid: ``(B, A, T)`` bool: real frame with a valid recorded state.
        pairs: ``(B, A, T-1)`` bool: pairs of ``A`` with two valid states.
        calibration: ``(B, A, T)`` bool: ``C`` and valid.
        scoring: ``(B, A, T)`` bool: ``S`` and valid.
    """

    x: torch.Tensor
    timestamp_s: torch.Tensor
    pair_mask: torch.Tensor
    pad_mask: torch.Tensor
    quat_v: torch.Tensor
    jaw_v: torch.Tensor
    position: torch.Tensor
    quat: torch.Tensor
    jaw: torch.Tensor
    valid: torch.Tensor
    pairs: torch.Tensor
    calibration: torch.Tensor
    scoring: torch.Tensor


def prepare_batch(batch: Mapping[str, Any], stats: Any, device: str = "cpu") -> BatchTensors:
    """:class:`BatchTensors` from a ``collate_temporal`` batch (needs ``x``, ``q_v``, ``a_v``).

    Args:
        batch: A batch of :class:`~openh_kin.dataset.OpenHKinematics` samples with the
            temporal input (``openh_kin.temporal_input``).
        stats: The dataset's :class:`~openh_kin.dataset.NormStats` (``a_v`` is standardised
            with its jaw mean and standard deviation).
        device: Torch device of the tensors.

    Raises:
        ArgumentError: a field is missing.
    """
    need = ("x", "q_v", "a_v", "timestamp_s", "pair_mask", "pad_mask", "position_norm")
    missing = [k for k in need if k not in batch]
    if missing:
        raise ArgumentError(
            f"the batch lacks {missing}: build the dataset with stores=[landmarks.h5, visual.h5],"
            " normalize=True and with_temporal_input, and collate with collate_temporal"
        )

    def f(name: str) -> torch.Tensor:
        return torch.as_tensor(batch[name]).to(device)

    pad = f("pad_mask").to(torch.bool)
    valid = f("state_valid").to(torch.bool) & pad[:, None, :]
    anchor = torch.tensor(np.array(stats.q_anchor_xyzw), dtype=torch.float32, device=device)
    qv = f("q_v").to(torch.float32)
    qv_ok = torch.isfinite(qv).all(-1, keepdim=True) & (qv.abs().sum(-1, keepdim=True) > 0)
    qv = torch.where(qv_ok, qv, anchor[None, :, None, :].expand_as(qv))
    av = (f("a_v").to(torch.float32) - float(stats.jaw_mean_rad)) / float(stats.jaw_std_rad)
    av = torch.where(torch.isfinite(av), av, torch.zeros_like(av))
    pos = f("position_norm").to(torch.float32)
    pos = torch.where(valid[..., None] & torch.isfinite(pos), pos, torch.zeros_like(pos))
    q = f("quat_xyzw").to(torch.float32)
    ident = torch.zeros_like(q)
    ident[..., 3] = 1.0
    q = torch.where(valid[..., None], q, ident)
    jaw = f("jaw_norm").to(torch.float32)
    jaw = torch.where(valid & torch.isfinite(jaw), jaw, torch.zeros_like(jaw))
    pm = f("pair_mask").to(torch.bool)
    cal = f("calibration_mask").to(torch.bool)[:, None, :] & valid
    score = f("scoring_mask").to(torch.bool)[:, None, :] & valid
    return BatchTensors(
        x=f("x").to(torch.float32),
        timestamp_s=f("timestamp_s").to(torch.float64),
        pair_mask=pm,
        pad_mask=pad,
        quat_v=qv,
        jaw_v=av,
        position=pos,
        quat=q,
        jaw=jaw,
        valid=valid,
        pairs=L.valid_pairs(pm[:, None, :], valid),
        calibration=cal,
        scoring=score,
    )


def model_inputs(b: BatchTensors) -> tuple[torch.Tensor, ...]:
    """The positional arguments of every registry model's ``forward``."""
    return (b.x, b.timestamp_s, b.pair_mask, b.pad_mask, b.quat_v, b.jaw_v)


def has_heads(out: Any) -> bool:
    """Whether a model output carries the reference network's heads."""
    return isinstance(out, ReferenceOutput)


def _net(model: nn.Module) -> nn.Module:
    inner = getattr(model, "module", None)
    return inner if isinstance(inner, nn.Module) else model


def _stat(model: nn.Module, name: str, like: torch.Tensor) -> torch.Tensor:
    v = getattr(_net(model), f"stat_{name}")
    assert isinstance(v, torch.Tensor)
    return v.to(like)


def stage_position(model: nn.Module, out: ReferenceOutput, b: BatchTensors) -> torch.Tensor:
    """Position reconstruction of stages 2 and 3: ``eq:euclidean`` on ``ō^p``, ``d̄^p``.

    The network's observation and motion weights and ``λ_p``; ``(B, A, T, 3)`` standardised.
    """
    arms = out.position.shape[1]
    fm = b.pad_mask[:, None, :].expand(-1, arms, -1)
    pm = b.pair_mask[:, None, :].expand(-1, arms, -1) & fm[..., :-1] & fm[..., 1:]
    bounds = getattr(_net(model), "bounds", WeightBounds())
    return euclidean_wls(
        out.obs_position_refined,
        out.incr_position_refined,
        out.obs_weights["p"],
        out.motion_weights["p"],
        lam=out.lambda_p,
        incr_scale=_stat(model, "increment_rms_position", out.position),
        pair_mask=pm,
        frame_mask=fm,
        bounds=bounds,
    )


def _scales_of(model: nn.Module, like: torch.Tensor) -> dict[str, torch.Tensor]:
    net = _net(model)
    out: dict[str, torch.Tensor] = {}
    for name in (
        "increment_rms_position",
        "increment_rms_jaw",
        "position_std_m",
        "displacement_rms_m",
        "s_q2",
        "s_dq2",
    ):
        v = getattr(net, f"stat_{name}", None)
        if isinstance(v, torch.Tensor):
            out[name] = v.to(like)
    return out


def _common_stats(model: nn.Module, stats: Any, like: torch.Tensor) -> dict[str, torch.Tensor]:
    """The scales the losses need: the model's buffers, else the dataset's statistics."""
    got = _scales_of(model, like)

    def t(x: Any) -> torch.Tensor:
        return torch.tensor(np.array(x, dtype=np.float64), dtype=like.dtype, device=like.device)

    fallback = {
        "increment_rms_position": stats.increment_rms_position,
        "increment_rms_jaw": stats.increment_rms_jaw,
        "position_std_m": stats.position_std_m,
        "displacement_rms_m": stats.displacement_rms_m,
        "s_q2": stats.s_q2,
        "s_dq2": stats.s_dq2,
    }
    return {k: got.get(k, t(v)) for k, v in fallback.items()}


def _incr(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return L.pair_increments(x, mask)


def stage_loss(
    stage: int,
    model: nn.Module,
    out: Any,
    b: BatchTensors,
    stats: Any,
    *,
    ramp: float = 1.0,
    weights: LossWeights | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """``(loss, parts)`` of ``stage`` (2, 3 or 4) for one batch.

    Args:
        stage: The training stage.
        model: The model (or its DDP wrapper); its ``stat_*`` buffers give the scales.
        out: The model's output for ``b``.
        b: :func:`prepare_batch`'s tensors.
        stats: The dataset's statistics (scales of models without buffers).
        ramp: Weight of stage 2's motion terms, in ``[0, 1]``.
        weights: :class:`LossWeights`.

    Returns:
        The scalar loss and its terms as floats (for the log).

    Raises:
        ArgumentError: an unknown stage, or stage 3 or 4 for a model without heads.
    """
    w = weights or LossWeights()
    sc = _common_stats(model, stats, out.position)
    s_dp, s_da, s_p = sc["increment_rms_position"], sc["increment_rms_jaw"], sc["position_std_m"]
    rms = sc["displacement_rms_m"]
    sq2 = sc["s_q2"][None, :, None]
    sdq2 = sc["s_dq2"][None, :, None]
    pairs, valid = b.pairs, b.valid
    dp_true = _incr(b.position, pairs)
    da_true = _incr(b.jaw[..., None], pairs)
    heads = has_heads(out)
    if stage in (3, 4) and not heads:
        raise ArgumentError(
            f"stage {stage} trains the reference network's refinement or displacement heads; "
            "this model has none (train it with --stages 2)"
        )
    terms: dict[str, torch.Tensor] = {}
    motion: dict[str, torch.Tensor] = {}
    scales = w.scales
    if stage == 2:
        u_p = stage_position(model, out, b) if heads else out.position
        if heads:
            terms["obs_position"] = L.position_loss(out.obs_position0, b.position, valid)
            terms["obs_quat"] = L.quaternion_loss(out.obs_quat, b.quat, valid, scale=sq2)
            terms["obs_jaw"] = L.jaw_huber_loss(out.obs_jaw0, b.jaw, valid, delta=w.jaw_delta)
            motion["incr_position"] = L.increment_loss(
                out.incr_position0, dp_true, pairs, scale=s_dp
            )
            motion["incr_jaw"] = L.increment_loss(
                out.incr_jaw0[..., None], da_true, pairs, scale=s_da
            )
            motion["incr_quat"] = L.quaternion_increment_loss(
                out.incr_quat, b.quat, pairs, scale=sdq2
            )
        terms["position"] = L.position_loss(u_p, b.position, valid)
        terms["quat"] = L.quaternion_loss(out.quat_xyzw, b.quat, valid, scale=sq2)
        terms["jaw"] = L.jaw_huber_loss(out.jaw, b.jaw, valid, delta=w.jaw_delta)
        cal = L.calibrated_position_loss(u_p, b.position, b.calibration, b.scoring)
        du = _incr(u_p, pairs)
        motion["recon_incr_position"] = L.increment_loss(du, dp_true, pairs, scale=s_dp)
        motion["recon_incr_jaw"] = L.increment_loss(
            _incr(out.jaw[..., None], pairs), da_true, pairs, scale=s_da
        )
        motion["path"] = L.path_length_loss(du, dp_true, pairs, unit=s_p, rms=rms, scales=scales)
        motion["episode_path"] = L.episode_path_loss(du, dp_true, pairs, unit=s_p)
        loss = w.pointwise * sum(terms.values(), out.position.new_zeros(()))
        loss = loss + w.calibration * cal + w.motion * ramp * sum(motion.values(), cal * 0)
        terms["calibrated_position"] = cal
    elif stage == 3:
        u_p = stage_position(model, out, b)
        d_bar = out.incr_position_refined
        do_bar = _incr(out.obs_position_refined, pairs)
        du = _incr(u_p, pairs)
        for name, d in (("incr", d_bar), ("obs", do_bar), ("recon", du)):
            motion[f"endpoint_{name}"] = L.endpoint_loss(
                d, dp_true, pairs, scale=s_dp, scales=scales
            )
            motion[f"path_{name}"] = L.path_length_loss(
                d, dp_true, pairs, unit=s_p, rms=rms, scales=scales
            )
        terms["obs_jaw_l1"] = L.jaw_l1_loss(out.obs_jaw, b.jaw, valid)
        terms["jaw_l1"] = L.jaw_l1_loss(out.jaw, b.jaw, valid)
        loss = w.pointwise * sum(terms.values(), out.position.new_zeros(()))
        loss = loss + w.motion * sum(motion.values(), out.position.new_zeros(()))
    elif stage == 4:
        u_p = out.position
        du = _incr(u_p, pairs)
        do = _incr(out.obs_position, pairs)
        motion["magnitude"] = L.magnitude_loss(out.magnitude_m, dp_true, pairs, unit=s_p, rms=rms)
        motion["endpoint_obs"] = L.endpoint_loss(do, dp_true, pairs, scale=s_dp, scales=scales)
        motion["endpoint_recon"] = L.endpoint_loss(du, dp_true, pairs, scale=s_dp, scales=scales)
        motion["episode_path"] = L.episode_path_loss(du, dp_true, pairs, unit=s_p)
        terms["calibrated_position"] = L.calibrated_position_loss(
            u_p, b.position, b.calibration, b.scoring
        )
        loss = w.calibration * terms["calibrated_position"]
        loss = loss + w.motion * sum(motion.values(), out.position.new_zeros(()))
    else:
        raise ArgumentError(f"stage {stage}: stages 2, 3 and 4 have objectives here")
    parts = {k: float(v.detach()) for k, v in {**terms, **motion}.items()}
    parts["ramp"] = float(ramp)
    parts["loss"] = float(loss.detach())
    return loss, parts


def validation_sums(
    stage: int, model: nn.Module, out: Any, b: BatchTensors, stats: Any
) -> dict[str, tuple[float, float]]:
    """Physical-unit validation metrics of one batch as ``name -> (sum, count)``.

    Per arm and sample (then averaged over them by the caller): translation-calibrated position
    MAE on ``S`` (cm, ``E_p`` of the paper without the Kabsch variant), orientation error
    (deg), jaw MAE (deg); per sample, the absolute error of the arm-mean path length (cm).
    The position is the one the stage reconstructs (:func:`stage_position` before stage 4).
    """
    sc = _common_stats(model, stats, out.position)
    s_p = sc["position_std_m"]
    heads = has_heads(out)
    u_p = stage_position(model, out, b) if heads and stage < 4 else out.position
    p = u_p.detach().double() * s_p.double()
    t = b.position.double() * s_p.double()
    cal = L.calibrate_translation(p, t, b.calibration)
    res: dict[str, tuple[float, float]] = {}
    score = b.scoring & b.calibration.any(-1, keepdim=True)
    n = score.sum(-1)
    has = n > 0
    mae = ((cal - t).abs().mean(-1) * score).sum(-1) / n.clamp_min(1)
    res["calibrated_cm"] = (float(100.0 * mae[has].sum()), float(has.sum()))
    v = b.valid & b.scoring
    nv = v.sum(-1)
    dot = (quat_unit(out.quat_xyzw.detach().double()) * b.quat.double()).sum(-1).abs()
    ang = (360.0 / math.pi) * torch.arccos(dot.clamp(max=1.0))
    okv = nv > 0
    res["orientation_deg"] = (
        float(((ang * v).sum(-1) / nv.clamp_min(1))[okv].sum()),
        float(okv.sum()),
    )
    jaw_err = (out.jaw.detach().double() - b.jaw.double()).abs() * float(stats.jaw_std_rad)
    res["jaw_deg"] = (
        float((math.degrees(1.0) * (jaw_err * v).sum(-1) / nv.clamp_min(1))[okv].sum()),
        float(okv.sum()),
    )
    pm = b.pairs
    zero = torch.zeros((), dtype=torch.float64)
    lp = torch.where(pm, torch.linalg.vector_norm(p[..., 1:, :] - p[..., :-1, :], dim=-1), zero)
    lt = torch.where(pm, torch.linalg.vector_norm(t[..., 1:, :] - t[..., :-1, :], dim=-1), zero)
    path_err = (lp.sum(-1).mean(-1) - lt.sum(-1).mean(-1)).abs() * 100.0
    real = b.pad_mask.any(-1)
    res["path_cm"] = (float(path_err[real].sum()), float(real.sum()))
    return res


def quat_unit(q: torch.Tensor) -> torch.Tensor:
    """``q / ||q||`` (a zero quaternion stays zero)."""
    out: torch.Tensor = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    return out
