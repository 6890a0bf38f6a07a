"""The proposed reconstruction network (paper, Method, "Learned articulated motion constraints").

Each arm is estimated independently with shared parameters: inputs ``(B, A, T, F)`` are
flattened to ``B·A`` sequences, and all shapes below use ``N = B·A`` internally. Pipeline, one
line per paper equation:

* ``e_t = W_x x_t + b_x`` (``d_model`` = 128);
  ``u_t = e_t + W_τ φ(τ_t - τ_0) + W_s [q̃_t^v; ā_t^v]`` with ``q^v`` sign-aligned to ``q_anchor``
  (``eq:observation_context``);
* ``h = T(u)``: a 4-block, 4-head Transformer encoder (width 128, feed-forward 512) with a key
  padding mask. "Attention spans all retained frames": attention is **not** restricted to a
  recording interval (padding is masked out), so ``h`` of one interval depends on the others.
  Every other module with a temporal receptive field stops at gaps;
* observation head (128 hidden): ``o^{p,0} = f_p(h)``, ``o^{a,0} = ā^v + f_a(h)``,
  ``o^q = N(q̃^v + f_q(h))`` (``eq:observations``); a linear head gives the observation
  weights of position, orientation and jaw;
* motion head (128 hidden) on ``η_i = [h_i; h_{i+1}; h_{i+1} - h_i; θ_i]`` for the consecutive
  pairs ``(i, i+1)`` (``θ_i`` encodes ``τ_{i+1} - τ_i``): position and jaw increments, a
  rotation vector (its unit quaternion is ``d^q_i``) and the three motion weights;
* position and jaw refinement TCNs (64 channels, residual blocks: layer norm, size-3 depthwise
  temporal convolution, channel mixing; dilations 1, 2 and 1, 2, 4, 8) on ``[e; h]`` and
  ``[e; h; ā^v; o^{a,0}]``; linear observation heads and motion heads (64 hidden) give the
  residual corrections of ``eq:position_refinement`` (increments scaled by ``s_Δg``) and of
  the weights' logits;
* displacement branch (96 channels, dilations 1, 2, 4, 8) on ``x``: a standardised position
  correction (``o^p = ō^p + ...``), a direction correction ``r_i`` and a magnitude ``m_i =
  softplus(.) · RMS displacement`` in metres; ``d^p_i = S_p⁻¹ m_i N(S_p G_p d̄^p_i + r_i)``
  (``eq:magnitude``);
* bounded weights (``exp(log_bound · tanh(.))`` in ``[1/bound, bound]``), mean-normalised per
  episode, arm and group inside :func:`~openh_kin.reconstruct.euclidean_wls` and
  :func:`~openh_kin.reconstruct.quaternion_wls` (``eq:euclidean``, ``eq:quaternion``);
  ``λ_p`` is a learned parameter, ``λ_a`` and ``λ_q`` fixed.

Temporal convolutions never mix two recording intervals (nor padding): the two taps at
``t ± dilation`` are dropped when they fall in another interval, exactly as if each interval were
convolved alone with zero padding. Motion terms exist only for pairs in ``pair_mask``.

Units: positions and jaw are standardised (``(p - c) / S_p``, ``(a - mean) / std``, the
dataset's ``position_norm`` / ``jaw_norm``); ``ā^v`` must be in the jaw's standardised units;
quaternions are xyzw; timestamps in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import torch
from torch import nn

from openh_kin import quaternion as quat
from openh_kin.errors import ArgumentError
from openh_kin.reconstruct import WeightBounds, euclidean_wls, quaternion_wls

__all__ = [
    "FlatInputs",
    "GapConv",
    "ReferenceConfig",
    "ReferenceNetwork",
    "ReferenceOutput",
    "ReferenceStats",
    "TemporalBlock",
    "TemporalConvNet",
    "check_positive_ints",
    "flat_inputs",
    "interval_ids",
    "sinusoidal_encoding",
]


# ---------------------------------------------------------------------------------- config


def check_positive_ints(config: Any) -> None:
    """Raise ``ArgumentError`` naming every integer (not bool) field of a config dataclass <= 0."""
    values = {f.name: getattr(config, f.name) for f in fields(config)}
    ints = [n for n, v in values.items() if isinstance(v, int) and not isinstance(v, bool)]
    bad = [n for n in ints if getattr(config, n) <= 0]
    if bad:
        name = type(config).__name__
        raise ArgumentError(f"{name}: {', '.join(bad)} must be > 0, got {config}")


@dataclass(frozen=True)
class ReferenceConfig:
    """Sizes and fixed constants; the defaults are the paper's.

    Attributes:
        in_features: ``F``, per-frame visual features of ``x`` (the dataset's 215).
        d_model: Width of ``e_t``, ``u_t``, ``h_t`` (128).
        n_blocks: Transformer encoder blocks (4).
        n_heads: Attention heads (4).
        d_ff: Feed-forward width (512).
        dropout: Dropout inside the Transformer (not given by the paper; 0.1).
        obs_hidden: Hidden units of the observation head (128).
        motion_hidden: Hidden units of the motion head (128).
        time_frequencies: Sinusoid pairs of ``φ(τ_t - τ_0)`` (not given; 16, periods 0.1 s to
            1000 s, geometric).
        pair_time_frequencies: Sinusoid pairs of ``θ_i`` for ``τ_{i+1} - τ_i`` (not given; 4,
            periods 0.02 s to 2 s).
        refine_channels: Channels of the refinement TCNs (64).
        position_dilations: Dilations of the position refinement TCN ((1, 2)).
        jaw_dilations: Dilations of the jaw refinement TCN ((1, 2, 4, 8)).
        refine_motion_hidden: Hidden units of the refinement motion heads (64).
        displacement_channels: Channels of the displacement branch (96).
        displacement_dilations: Its dilations ((1, 2, 4, 8)).
        displacement_motion_hidden: Hidden units of its motion head (96).
        weight_log_bound: Weights are ``exp(b · tanh(z))`` with ``b`` this value, i.e. in
            ``[e^-b, e^b]`` (not given; ``ln 100``).
        lambda_p_init: Initial learned ``λ_p`` (> 0; 1).
        lambda_a: Fixed ``λ_a`` (1).
        lambda_q: Fixed ``λ_q`` (1).
        uniform_weights: Ablation "Uniform weights" (paper Table 3): every observation and
            motion coefficient of the WLS is 1 (``λ_g`` unchanged); the weight heads are unused.
        position_refinement: False for the removal "No position refinement": the position
            refinement heads and the displacement branch are skipped (``o^p = o^{p,0}``,
            ``d^p = d^{p,0}``, base weight logits) and ``λ_p`` is the coefficient learned
            before refinement (buffer ``lambda_p_before_refinement``, see
            :meth:`ReferenceNetwork.snapshot_lambda_p`).
        jaw_refinement: False for the removal "No jaw refinement" (``o^a = o^{a,0}``,
            ``d^a = d^{a,0}``, base weight logits).
        reconstruction: False for "Without reconstruction": the outputs are the observation
            heads ``o^p``, ``o^q``, ``o^a`` themselves, not the WLS minimisers.
    """

    in_features: int = 215
    d_model: int = 128
    n_blocks: int = 4
    n_heads: int = 4
    d_ff: int = 512
    dropout: float = 0.1
    obs_hidden: int = 128
    motion_hidden: int = 128
    time_frequencies: int = 16
    pair_time_frequencies: int = 4
    refine_channels: int = 64
    position_dilations: tuple[int, ...] = (1, 2)
    jaw_dilations: tuple[int, ...] = (1, 2, 4, 8)
    refine_motion_hidden: int = 64
    displacement_channels: int = 96
    displacement_dilations: tuple[int, ...] = (1, 2, 4, 8)
    displacement_motion_hidden: int = 96
    weight_log_bound: float = math.log(100.0)
    lambda_p_init: float = 1.0
    lambda_a: float = 1.0
    lambda_q: float = 1.0
    uniform_weights: bool = False
    position_refinement: bool = True
    jaw_refinement: bool = True
    reconstruction: bool = True

    def __post_init__(self) -> None:
        check_positive_ints(self)
        if self.d_model % self.n_heads:
            raise ArgumentError(
                f"ReferenceConfig: d_model={self.d_model} must be a multiple of "
                f"n_heads={self.n_heads}"
            )
        for name in ("position_dilations", "jaw_dilations", "displacement_dilations"):
            dil = getattr(self, name)
            if not dil or any(d <= 0 for d in dil):
                raise ArgumentError(f"ReferenceConfig: {name}={dil} must be positive integers")
        for name in ("lambda_p_init", "lambda_a", "lambda_q", "weight_log_bound"):
            if not getattr(self, name) > 0:
                raise ArgumentError(f"ReferenceConfig: {name}={getattr(self, name)} must be > 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ArgumentError(f"ReferenceConfig: dropout={self.dropout} must be in [0, 1)")


@dataclass
class ReferenceStats:
    """Training statistics the network needs (the dataset's ``NormStats``, as tensors).

    Attributes:
        q_anchor: ``(A, 4)`` xyzw per-arm anchor ``q_anchor``.
        s_q2: ``(A,)`` ``s_q²`` (training mean of ``ℓ_q(q_t, q_anchor)``), per arm.
        s_dq2: ``(A,)`` ``s_Δq²`` (training mean of ``ℓ_q(q_i, q_j)`` over pairs), per arm.
        increment_rms_position: ``(3,)`` ``s_Δp``, RMS pair increments in standardised units.
        increment_rms_jaw: ``()`` ``s_Δa``.
        position_std_m: ``(3,)`` ``S_p`` in metres.
        displacement_rms_m: ``()`` RMS of ``||p_j - p_i||`` over pairs, metres.
        position_gain: ``(3,)`` ``G_p`` (validation-calibrated; ones until calibrated).
    """

    q_anchor: torch.Tensor
    s_q2: torch.Tensor
    s_dq2: torch.Tensor
    increment_rms_position: torch.Tensor
    increment_rms_jaw: torch.Tensor
    position_std_m: torch.Tensor
    displacement_rms_m: torch.Tensor
    position_gain: torch.Tensor = field(default_factory=lambda: torch.ones(3))

    @classmethod
    def from_norm_stats(cls, stats: Any, position_gain: Any = None) -> ReferenceStats:
        """From an object with the dataset's ``NormStats`` attribute names (numpy or torch)."""

        def t(x: Any) -> torch.Tensor:
            return torch.as_tensor(x, dtype=torch.float64)

        return cls(
            q_anchor=t(stats.q_anchor_xyzw),
            s_q2=t(stats.s_q2),
            s_dq2=t(stats.s_dq2),
            increment_rms_position=t(stats.increment_rms_position),
            increment_rms_jaw=t(stats.increment_rms_jaw),
            position_std_m=t(stats.position_std_m),
            displacement_rms_m=t(stats.displacement_rms_m),
            position_gain=torch.ones(3) if position_gain is None else t(position_gain),
        )

    def check(self, arms: int) -> None:
        """Raise :class:`ArgumentError` for wrong shapes or non-positive scales."""
        want = {
            "q_anchor": (arms, 4),
            "s_q2": (arms,),
            "s_dq2": (arms,),
            "increment_rms_position": (3,),
            "increment_rms_jaw": (),
            "position_std_m": (3,),
            "displacement_rms_m": (),
            "position_gain": (3,),
        }
        for name, shape in want.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ArgumentError(f"ReferenceStats.{name} has shape {got}, expected {shape}")
            if name != "q_anchor" and not bool((getattr(self, name) > 0).all()):
                raise ArgumentError(f"ReferenceStats.{name} must be > 0, got {getattr(self, name)}")

    def to(self, like: torch.Tensor) -> ReferenceStats:
        """Same statistics in ``like``'s dtype and device."""
        kw = {f.name: getattr(self, f.name).to(like) for f in fields(self)}
        return ReferenceStats(**kw)


@dataclass
class ReferenceOutput:
    """What :meth:`ReferenceNetwork.forward` returns. ``(B, A, ...)`` as the inputs.

    Reconstructions (the WLS minimisers): ``position`` ``(B, A, T, 3)`` standardised,
    ``quat_xyzw`` ``(B, A, T, 4)`` unit, ``jaw`` ``(B, A, T)`` standardised; zeros at padding.

    Heads: ``obs_position0`` ``o^{p,0}``, ``obs_position_refined`` ``ō^p``, ``obs_position``
    ``o^p`` (after the displacement branch), all ``(B, A, T, 3)``; ``obs_jaw0`` ``o^{a,0}`` and
    ``obs_jaw`` ``ō^a`` ``(B, A, T)``; ``obs_quat`` ``o^q`` ``(B, A, T, 4)``;
    ``incr_position0`` ``d^{p,0}``, ``incr_position_refined`` ``d̄^p``, ``incr_position`` ``d^p``
    ``(B, A, T-1, 3)`` standardised; ``incr_jaw0``, ``incr_jaw`` ``(B, A, T-1)``;
    ``incr_quat`` ``d^q`` ``(B, A, T-1, 4)``; ``magnitude_m`` ``m_i`` ``(B, A, T-1)`` metres;
    ``obs_weights`` / ``motion_weights``: dicts ``"p"``, ``"q"``, ``"a"`` of bounded coefficients
    ``(B, A, T)`` / ``(B, A, T-1)`` before mean normalisation; ``lambda_p`` ``()``.
    """

    position: torch.Tensor
    quat_xyzw: torch.Tensor
    jaw: torch.Tensor
    obs_position0: torch.Tensor
    obs_position_refined: torch.Tensor
    obs_position: torch.Tensor
    obs_jaw0: torch.Tensor
    obs_jaw: torch.Tensor
    obs_quat: torch.Tensor
    incr_position0: torch.Tensor
    incr_position_refined: torch.Tensor
    incr_position: torch.Tensor
    incr_jaw0: torch.Tensor
    incr_jaw: torch.Tensor
    incr_quat: torch.Tensor
    magnitude_m: torch.Tensor
    obs_weights: dict[str, torch.Tensor]
    motion_weights: dict[str, torch.Tensor]
    lambda_p: torch.Tensor


# ------------------------------------------------------------------------------ building blocks


def sinusoidal_encoding(
    tau: torch.Tensor, n_freq: int, min_period: float, max_period: float
) -> torch.Tensor:
    """Sinusoidal encoding ``[sin(2π τ / P_k); cos(2π τ / P_k)]``, ``(...)`` -> ``(..., 2 n_freq)``.

    The ``n_freq`` periods ``P_k`` are geometric in ``[min_period, max_period]`` (seconds).
    """
    k = torch.arange(n_freq, dtype=tau.dtype, device=tau.device)
    ratio = 0.0 if n_freq == 1 else math.log(max_period / min_period) / (n_freq - 1)
    periods = min_period * torch.exp(k * ratio)
    ang = 2.0 * math.pi * tau[..., None] / periods
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


def interval_ids(pair_mask: torch.Tensor, frame_mask: torch.Tensor) -> torch.Tensor:
    """``(N, T)`` int64 recording-interval index of each frame; ``-1`` at padding.

    A new interval starts at frame 0 and after every false pair (or padded frame).
    """
    pm = pair_mask & frame_mask[:, :-1] & frame_mask[:, 1:]
    start = torch.cat([torch.ones_like(pm[:, :1]), ~pm], dim=1)
    ids = torch.cumsum(start.to(torch.int64), dim=1)
    return torch.where(frame_mask, ids, torch.full_like(ids, -1))


class GapConv(nn.Module):
    """Depthwise size-3 temporal convolution with dilation ``d`` that stops at gaps.

    ``y_t = b + w_0 x_t + w_- x_{t-d} [same interval] + w_+ x_{t+d} [same interval]``: a tap in
    another recording interval or on padding contributes nothing (zero padding per interval).
    Input and output ``(N, T, C)``; ``ids`` ``(N, T)`` from :func:`interval_ids`.
    """

    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        self.dilation = dilation
        self.weight = nn.Parameter(torch.empty(3, channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        nn.init.uniform_(self.weight, -1.0 / math.sqrt(3.0), 1.0 / math.sqrt(3.0))

    def forward(self, x: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """``(N, T, C)`` -> ``(N, T, C)``; ``ids`` ``(N, T)`` interval indices."""
        d = self.dilation
        t = x.shape[1]
        y = x * self.weight[1] + self.bias
        if d >= t:
            return y
        same = (ids[:, d:] == ids[:, :-d]) & (ids[:, d:] >= 0)  # (N, T-d): frames t, t+d joined
        zero = torch.zeros_like(x[:, :d])
        prev = torch.where(same[..., None], x[:, :-d], torch.zeros_like(x[:, :-d]))  # x_{t-d}
        nxt = torch.where(same[..., None], x[:, d:], torch.zeros_like(x[:, d:]))  # x_{t+d}
        y = y + torch.cat([zero, prev], dim=1) * self.weight[0]
        return y + torch.cat([nxt, zero], dim=1) * self.weight[2]


class TemporalBlock(nn.Module):
    """Residual block ``x + W_2 GELU(W_1 GapConv(LN(x)))``.

    Layer norm, depthwise temporal convolution, channel mixing (two pointwise layers).
    """

    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels)
        self.conv = GapConv(channels, dilation)
        self.mix1 = nn.Linear(channels, channels)
        self.mix2 = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """``(N, T, C)`` -> ``(N, T, C)``."""
        y = self.conv(self.norm(x), ids)
        out: torch.Tensor = x + self.mix2(nn.functional.gelu(self.mix1(y)))
        return out


class TemporalConvNet(nn.Module):
    """Input projection to ``channels`` followed by one :class:`TemporalBlock` per dilation.

    ``(N, T, in_dim)`` -> ``(N, T, channels)``; receptive field ``1 + 2 Σ dilations`` frames,
    never across a gap.
    """

    def __init__(self, in_dim: int, channels: int, dilations: tuple[int, ...]) -> None:
        super().__init__()
        self.proj = nn.Linear(in_dim, channels)
        self.blocks = nn.ModuleList(TemporalBlock(channels, d) for d in dilations)

    def forward(self, x: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """``(N, T, in_dim)`` -> ``(N, T, channels)``."""
        y: torch.Tensor = self.proj(x)
        for block in self.blocks:
            y = block(y, ids)
        return y


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))


def _pairs(z: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Pair features ``[z_i; z_{i+1}; z_{i+1} - z_i; θ_i]``.

    ``(N, T, C)`` and ``θ`` ``(N, T-1, Θ)`` -> ``(N, T-1, 3C + Θ)``.
    """
    a, b = z[:, :-1], z[:, 1:]
    return torch.cat([a, b, b - a, theta], dim=-1)


@dataclass
class FlatInputs:
    """The network inputs flattened to ``N = B·A`` per-arm sequences (:func:`flat_inputs`).

    ``x`` ``(N, T, F)`` (zeros at padding), ``fm`` ``(N, T)`` real frames, ``pm`` ``(N, T-1)``
    motion pairs (both frames real), ``tau`` ``(N, T)`` seconds, ``ids`` ``(N, T)``
    :func:`interval_ids`, ``q_tilde`` ``(N, T, 4)`` unit visual quaternions sign-aligned to
    ``q_anchor`` (the anchor at padding), ``jaw_v`` ``(N, T)`` (zeros at padding).
    """

    b: int
    a: int
    t: int
    n: int
    x: torch.Tensor
    fm: torch.Tensor
    pm: torch.Tensor
    tau: torch.Tensor
    ids: torch.Tensor
    q_tilde: torch.Tensor
    jaw_v: torch.Tensor


def flat_inputs(
    x: torch.Tensor,
    timestamp_s: torch.Tensor,
    pair_mask: torch.Tensor,
    pad_mask: torch.Tensor,
    quat_v: torch.Tensor,
    jaw_v: torch.Tensor,
    *,
    arms: int,
    in_features: int,
    q_anchor: torch.Tensor,
) -> FlatInputs:
    """Check the shapes of :meth:`ReferenceNetwork.forward`'s inputs and flatten them per arm.

    Shared by every model of :mod:`openh_kin.models.registry` (one input contract).
    ``q_anchor`` ``(A, 4)``. Raises :class:`ArgumentError` when shapes do not fit or ``T < 2``.
    """
    if x.ndim == 3:
        b, t, af = x.shape
        if af != arms * in_features:
            raise ArgumentError(
                f"x has {af} features per frame; expected A·F = {arms}·{in_features}"
            )
        x = x.view(b, t, arms, in_features).permute(0, 2, 1, 3)
    if x.ndim != 4 or x.shape[1] != arms or x.shape[-1] != in_features:
        raise ArgumentError(f"x has shape {tuple(x.shape)}; expected (B, {arms}, T, {in_features})")
    b, a, t, f = x.shape
    expect = {
        "timestamp_s": (timestamp_s, (b, t)),
        "pair_mask": (pair_mask, (b, max(t - 1, 0))),
        "pad_mask": (pad_mask, (b, t)),
        "quat_v": (quat_v, (b, a, t, 4)),
        "jaw_v": (jaw_v, (b, a, t)),
    }
    for name, (val, shape) in expect.items():
        if tuple(val.shape) != shape:
            raise ArgumentError(
                f"{name} has shape {tuple(val.shape)}, expected {shape} for x {tuple(x.shape)}"
            )
    if t < 2:
        raise ArgumentError(f"sequences need at least 2 frames, got T={t}")
    dtype = x.dtype
    n = b * a

    def per_arm(v: torch.Tensor) -> torch.Tensor:
        return v[:, None].expand(b, a, *v.shape[1:]).reshape(n, *v.shape[1:])

    fm = per_arm(pad_mask.to(torch.bool))
    pm = per_arm(pair_mask.to(torch.bool)) & fm[:, :-1] & fm[:, 1:]
    tau = per_arm(timestamp_s.to(dtype))
    xf = torch.where(fm[..., None], x.reshape(n, t, f), torch.zeros((), dtype=dtype))
    ids = interval_ids(pm, fm)
    anchor = q_anchor.to(x)[None].expand(b, a, 4).reshape(n, 1, 4)
    qv = torch.where(fm[..., None], quat_v.reshape(n, t, 4).to(dtype), anchor)
    qv = quat.normalize(qv)
    q_tilde = qv * torch.where((qv * anchor).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    av = torch.where(fm, jaw_v.reshape(n, t).to(dtype), torch.zeros((), dtype=dtype))
    return FlatInputs(b, a, t, n, xf, fm, pm, tau, ids, q_tilde, av)


# ---------------------------------------------------------------------------------- network


class ReferenceNetwork(nn.Module):
    """The paper's network: encoder, heads, refinement TCNs, displacement branch and WLS.

    Args:
        stats: Training statistics (:class:`ReferenceStats`); stored as buffers.
        config: Sizes (:class:`ReferenceConfig`; paper defaults).
        bounds: Clamp bounds applied in the WLS normalisation (the network's own weights are
            already within ``[e^-b, e^b]``, inside the default bounds).
    """

    stat_q_anchor: torch.Tensor
    lambda_p_before_refinement: torch.Tensor

    def __init__(
        self,
        stats: ReferenceStats,
        config: ReferenceConfig | None = None,
        *,
        bounds: WeightBounds | None = None,
    ) -> None:
        super().__init__()
        cfg = config or ReferenceConfig()
        self.config = cfg
        self.bounds = bounds or WeightBounds()
        arms = int(stats.q_anchor.shape[0])
        stats.check(arms)
        self.arms = arms
        for f in fields(stats):
            self.register_buffer(f"stat_{f.name}", getattr(stats, f.name).to(torch.float32))
        d = cfg.d_model
        n_tau = 2 * cfg.time_frequencies
        n_theta = 2 * cfg.pair_time_frequencies
        self.input_proj = nn.Linear(cfg.in_features, d)  # W_x, b_x
        self.time_proj = nn.Linear(n_tau, d, bias=False)  # W_τ
        self.state_proj = nn.Linear(5, d, bias=False)  # W_s on [q̃^v; ā^v]
        layer = nn.TransformerEncoderLayer(
            d, cfg.n_heads, cfg.d_ff, cfg.dropout, batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(
            layer, cfg.n_blocks, norm=nn.LayerNorm(d), enable_nested_tensor=False
        )
        self.obs_head = _mlp(d, cfg.obs_hidden, 3 + 1 + 4)  # f_p, f_a, f_q
        self.obs_weight_head = nn.Linear(d, 3)  # w^p, w^q, w^a logits
        # d^p (3), d^a (1), rotation vector (3), v^p, v^q, v^a logits (3)
        self.motion_head = _mlp(3 * d + n_theta, cfg.motion_hidden, 10)
        c = cfg.refine_channels
        self.position_tcn = TemporalConvNet(2 * d, c, cfg.position_dilations)
        self.position_obs = nn.Linear(c, 3 + 1)  # r_p, w^p correction
        self.position_motion = _mlp(3 * c + n_theta, cfg.refine_motion_hidden, 3 + 1)
        self.jaw_tcn = TemporalConvNet(2 * d + 2, c, cfg.jaw_dilations)
        self.jaw_obs = nn.Linear(c, 1 + 1)
        self.jaw_motion = _mlp(3 * c + n_theta, cfg.refine_motion_hidden, 1 + 1)
        cd = cfg.displacement_channels
        self.disp_tcn = TemporalConvNet(cfg.in_features, cd, cfg.displacement_dilations)
        self.disp_obs = nn.Linear(cd, 3)
        self.disp_motion = _mlp(3 * cd + n_theta, cfg.displacement_motion_hidden, 3 + 1)
        # λ_p = exp(log_lambda_p) (learned, kept positive).
        self.log_lambda_p = nn.Parameter(torch.tensor(math.log(cfg.lambda_p_init)))
        # λ_p as learned before the refinement stages; used when position_refinement=False.
        self.register_buffer("lambda_p_before_refinement", torch.tensor(cfg.lambda_p_init))

    def snapshot_lambda_p(self) -> None:
        """Store the current ``λ_p`` as the coefficient "learned before refinement".

        The trainer calls this at the end of stage 2; the removal ``position_refinement=False``
        (paper: "restores the position coefficient learned before refinement") uses it.
        """
        with torch.no_grad():
            self.lambda_p_before_refinement.copy_(torch.exp(self.log_lambda_p))

    # ------------------------------------------------------------------------------ helpers
    def stats(self) -> ReferenceStats:
        """The statistics as stored (buffers)."""
        return ReferenceStats(
            **{f.name: getattr(self, f"stat_{f.name}") for f in fields(ReferenceStats)}
        )

    def _bounded(self, z: torch.Tensor) -> torch.Tensor:
        return torch.exp(self.config.weight_log_bound * torch.tanh(z))

    def encode(
        self,
        x: torch.Tensor,
        tau: torch.Tensor,
        q_tilde: torch.Tensor,
        jaw_v: torch.Tensor,
        frame_mask: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(e, h)``, both ``(N, T, d_model)``, from flat per-arm inputs.

        ``eq:observation_context``; padded frames are masked as keys and zeroed in ``h``.
        """
        e = self.input_proj(x)
        first = tau[:, :1]
        rel = torch.where(frame_mask, tau - first, torch.zeros_like(tau))
        phi = sinusoidal_encoding(rel, self.config.time_frequencies, 0.1, 1000.0)
        u = e + self.time_proj(phi) + self.state_proj(torch.cat([q_tilde, jaw_v[..., None]], -1))
        h = self.encoder(u, src_key_padding_mask=~frame_mask)
        # Padded queries carry no meaning; zero them so nothing downstream can pick them up.
        return e, torch.where(frame_mask[..., None], h, torch.zeros_like(h))

    # ------------------------------------------------------------------------------ forward
    def forward(
        self,
        x: torch.Tensor,
        timestamp_s: torch.Tensor,
        pair_mask: torch.Tensor,
        pad_mask: torch.Tensor,
        quat_v: torch.Tensor,
        jaw_v: torch.Tensor,
    ) -> ReferenceOutput:
        """Reconstruct both arms.

        Args:
            x: ``(B, A, T, F)`` visual features (standardised, imputed), or ``(B, T, A·F)``
                flattened per arm (arm-major, the dataset's ``x`` of ``(A, T, F)`` samples
                collated is ``(B, A, T, F)``).
            timestamp_s: ``(B, T)`` seconds (any origin; ``τ_t - τ_0`` is taken per episode).
            pair_mask: ``(B, T-1)`` bool, the paper's set ``A`` (consecutive frames of one
                interval).
            pad_mask: ``(B, T)`` bool, **true for real frames**.
            quat_v: ``(B, A, T, 4)`` visual quaternion estimates ``q^v`` (xyzw, any sign).
            jaw_v: ``(B, A, T)`` visual jaw estimates ``ā^v`` (standardised jaw units).

        Returns:
            :class:`ReferenceOutput`.

        Raises:
            ArgumentError: Shapes do not fit.
        """
        cfg = self.config
        fi = flat_inputs(
            x, timestamp_s, pair_mask, pad_mask, quat_v, jaw_v,
            arms=self.arms, in_features=cfg.in_features, q_anchor=self.stat_q_anchor,
        )  # fmt: skip
        b, a, n, dtype = fi.b, fi.a, fi.n, fi.x.dtype
        fm, pm, tau, xf, ids, q_tilde, av = fi.fm, fi.pm, fi.tau, fi.x, fi.ids, fi.q_tilde, fi.jaw_v
        st = self.stats().to(xf)

        e, h = self.encode(xf, tau, q_tilde, av, fm)
        dtau = torch.where(pm, tau[:, 1:] - tau[:, :-1], torch.zeros_like(tau[:, 1:]))
        theta = sinusoidal_encoding(dtau, cfg.pair_time_frequencies, 0.02, 2.0)

        # Observation and motion heads (eq:observations).
        ob = self.obs_head(h)
        o_p0 = ob[..., :3]
        o_a0 = av + ob[..., 3]
        o_q = quat.normalize(q_tilde + ob[..., 4:8])
        w_logit = self.obs_weight_head(h)  # p, q, a
        mo = self.motion_head(_pairs(h, theta))
        d_p0, d_a0 = mo[..., :3], mo[..., 3]
        d_q = quat.from_rotvec(mo[..., 4:7])
        v_logit = mo[..., 7:10]

        # Position and jaw refinement (eq:position_refinement).
        s_dp, s_da = st.increment_rms_position, st.increment_rms_jaw
        s_p, g_p = st.position_std_m, st.position_gain
        if cfg.position_refinement:
            zp = self.position_tcn(torch.cat([e, h], -1), ids)
            rp = self.position_obs(zp)
            rpm = self.position_motion(_pairs(zp, theta))
        else:  # removal: no correction, the base weight logits
            rp = torch.zeros((*h.shape[:-1], 4), dtype=dtype, device=h.device)
            rpm = torch.zeros((*theta.shape[:-1], 4), dtype=dtype, device=h.device)
        o_p_bar = o_p0 + rp[..., :3]
        d_p_bar = d_p0 + s_dp * rpm[..., :3]
        if cfg.jaw_refinement:
            za = self.jaw_tcn(torch.cat([e, h, av[..., None], o_a0[..., None]], -1), ids)
            ra = self.jaw_obs(za)
            ram = self.jaw_motion(_pairs(za, theta))
        else:
            ra = torch.zeros((*h.shape[:-1], 2), dtype=dtype, device=h.device)
            ram = torch.zeros((*theta.shape[:-1], 2), dtype=dtype, device=h.device)
        o_a = o_a0 + ra[..., 0]
        d_a = d_a0 + s_da * ram[..., 0]

        # Displacement magnitude and direction (eq:magnitude).
        if cfg.position_refinement:
            zd = self.disp_tcn(xf, ids)
            o_p = o_p_bar + self.disp_obs(zd)
            dm = self.disp_motion(_pairs(zd, theta))
            d_tilde = s_p * g_p * d_p_bar  # metres
            direction = d_tilde + dm[..., :3]
            direction = direction / torch.linalg.vector_norm(
                direction, dim=-1, keepdim=True
            ).clamp_min(1e-9)
            mag = nn.functional.softplus(dm[..., 3]) * st.displacement_rms_m
            d_p = mag[..., None] * direction / s_p
        else:  # removal: the unrefined increments (their length in metres as the magnitude)
            o_p, d_p = o_p_bar, d_p_bar
            mag = torch.linalg.vector_norm(s_p * d_p_bar, dim=-1)

        # Bounded weights: base logits plus the refinement heads' corrections.
        w_p = self._bounded(w_logit[..., 0] + rp[..., 3])
        w_q = self._bounded(w_logit[..., 1])
        w_a = self._bounded(w_logit[..., 2] + ra[..., 1])
        v_p = self._bounded(v_logit[..., 0] + rpm[..., 3])
        v_q = self._bounded(v_logit[..., 1])
        v_a = self._bounded(v_logit[..., 2] + ram[..., 1])
        if cfg.uniform_weights:  # ablation: every coefficient 1
            w_p, w_q, w_a = (torch.ones_like(w) for w in (w_p, w_q, w_a))
            v_p, v_q, v_a = (torch.ones_like(v) for v in (v_p, v_q, v_a))
        if cfg.position_refinement:
            lam_p = torch.exp(self.log_lambda_p).to(dtype)
        else:
            lam_p = self.lambda_p_before_refinement.to(dtype)

        # Weighted least squares (eq:euclidean, eq:quaternion).
        u_p = euclidean_wls(
            o_p, d_p, w_p, v_p, lam=lam_p, incr_scale=s_dp, pair_mask=pm, frame_mask=fm,
            bounds=self.bounds,
        )  # fmt: skip
        u_a = euclidean_wls(
            o_a[..., None], d_a[..., None], w_a, v_a, lam=cfg.lambda_a, incr_scale=s_da,
            pair_mask=pm, frame_mask=fm, bounds=self.bounds,
        )[..., 0]  # fmt: skip
        sq = st.s_q2[None].expand(b, a).reshape(n, 1).sqrt()  # per arm
        sdq = st.s_dq2[None].expand(b, a).reshape(n, 1).sqrt()
        u_q = quaternion_wls(
            o_q, d_q, w_q, v_q, lam=cfg.lambda_q, s_q=sq, s_dq=sdq, pair_mask=pm, frame_mask=fm,
            bounds=self.bounds,
        )  # fmt: skip

        if not cfg.reconstruction:  # ablation: the observations are the output
            u_p = torch.where(fm[..., None], o_p, torch.zeros((), dtype=dtype))
            u_a = torch.where(fm, o_a, torch.zeros((), dtype=dtype))
            u_q = torch.where(fm[..., None], o_q, torch.zeros((), dtype=dtype))

        def out(v: torch.Tensor) -> torch.Tensor:
            return v.reshape(b, a, *v.shape[1:])

        return ReferenceOutput(
            position=out(u_p),
            quat_xyzw=out(u_q),
            jaw=out(u_a),
            obs_position0=out(o_p0),
            obs_position_refined=out(o_p_bar),
            obs_position=out(o_p),
            obs_jaw0=out(o_a0),
            obs_jaw=out(o_a),
            obs_quat=out(o_q),
            incr_position0=out(d_p0),
            incr_position_refined=out(d_p_bar),
            incr_position=out(d_p),
            incr_jaw0=out(d_a0),
            incr_jaw=out(d_a),
            incr_quat=out(d_q),
            magnitude_m=out(mag),
            obs_weights={"p": out(w_p), "q": out(w_q), "a": out(w_a)},
            motion_weights={"p": out(v_p), "q": out(v_q), "a": out(v_a)},
            lambda_p=lam_p,
        )
