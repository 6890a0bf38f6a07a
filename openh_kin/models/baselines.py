"""The paper's baseline regressors (Tables 2 and 3) on the reference network's inputs.

Every model here regresses the eight state coordinates directly ("direct state loss", no WLS)
with the proposed network's inputs and output parameterisation (paper, "Temporal estimation
with shared visual features": "our visual representation, initial orientation and jaw
estimates, output parameterization and direct state loss"):

* per frame ``u_t = W [x_t; q̃^v_t; ā^v_t; φ(τ_t - τ_0)]`` (``q̃^v`` sign-aligned to
  ``q_anchor``, ``φ`` the reference network's sinusoidal time encoding), then a temporal
  backbone to ``h_t``;
* a head (``head_hidden`` units) gives ``o^p = f_p(h)``, ``o^a = ā^v + f_a(h)`` and
  ``o^q = N(q̃^v + f_q(h))``: position and jaw standardised, quaternions unit xyzw.

Backbones (``BaselineConfig`` holds every size; docs/reference_network.md, "Baselines and
ablations", lists what the paper fixes and what is our choice):

* :class:`DirectRegressor`: per-frame MLP (no temporal context);
* :class:`TransformerRegressor`: 4-block, 4-head encoder (width 128, feed-forward 512) with a
  key padding mask; attention spans all real frames of the episode, as the proposed encoder's;
* :class:`RecurrentRegressor`: 2-layer bidirectional GRU or LSTM run on every recording
  interval separately (its state resets at each gap);
* :class:`TCNRegressor`: dilated TCN (Bai et al. 2018), non-causal, convolutions stop at gaps;
* :class:`MSTCNRegressor`: two-stage MS-TCN (Farha and Gall 2019) for regression, each stage
  dilated residual layers that stop at gaps, the second refining the first's states;
* :class:`PatchTSTRegressor`: PatchTST (Nie et al. 2023) with multivariate patches of the
  per-frame embedding, a Transformer over patches and an overlap-add decoder back to frames.

Padding never changes a real frame's output for any of them (inputs are zeroed at padding,
attention masks padded keys, recurrences and convolutions never reach padding). Only the
Transformer and PatchTST mix frames of two recording intervals (attention spans the episode).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from openh_kin import quaternion as quat
from openh_kin.errors import ArgumentError
from openh_kin.models.reference import (
    FlatInputs,
    ReferenceStats,
    check_positive_ints,
    flat_inputs,
    sinusoidal_encoding,
)

__all__ = [
    "BaselineConfig",
    "DirectRegressor",
    "MSTCNRegressor",
    "PatchTSTRegressor",
    "RecurrentRegressor",
    "StateOutput",
    "StateRegressor",
    "TCNRegressor",
    "TransformerRegressor",
]


@dataclass(frozen=True)
class BaselineConfig:
    """Sizes of the baselines. Paper values where the paper gives them, else our choice.

    Attributes:
        in_features: ``F`` per-frame visual features (215).
        d_model: Width of the per-frame embedding and of the backbones (128, the proposed
            encoder's width).
        head_hidden: Hidden units of the state head (128, as the observation head).
        time_frequencies: Sinusoid pairs of ``φ(τ_t - τ_0)`` (16, as the proposed network).
        dropout: Dropout in the backbones (0.1).
        direct_layers: Hidden layers (width ``d_model``) of the per-frame MLP (2).
        n_blocks: Transformer blocks (4, paper).
        n_heads: Transformer heads (4).
        d_ff: Transformer feed-forward width (512).
        rnn_layers: GRU / LSTM layers (2, paper).
        rnn_hidden: Hidden units per direction (128).
        bidirectional: Bidirectional recurrences (True: offline reconstruction).
        tcn_channels: Channels of the dilated TCN (128).
        tcn_dilations: Its dilations, one residual block (two convolutions) each
            ((1, 2, 4, 8, 16)).
        mstcn_stages: MS-TCN stages (2, paper: "two stages").
        mstcn_channels: MS-TCN channels (64, Farha and Gall).
        mstcn_layers: Dilated residual layers per stage, dilations ``2^0 .. 2^(L-1)`` (10).
        patch_len: PatchTST patch length in frames (16, Nie et al.).
        patch_stride: Patch stride (8).
        patch_blocks: PatchTST encoder blocks (3).
        patch_heads: PatchTST heads (16).
        patch_d_ff: PatchTST feed-forward width (256).
    """

    in_features: int = 215
    d_model: int = 128
    head_hidden: int = 128
    time_frequencies: int = 16
    dropout: float = 0.1
    direct_layers: int = 2
    n_blocks: int = 4
    n_heads: int = 4
    d_ff: int = 512
    rnn_layers: int = 2
    rnn_hidden: int = 128
    bidirectional: bool = True
    tcn_channels: int = 128
    tcn_dilations: tuple[int, ...] = (1, 2, 4, 8, 16)
    mstcn_stages: int = 2
    mstcn_channels: int = 64
    mstcn_layers: int = 10
    patch_len: int = 16
    patch_stride: int = 8
    patch_blocks: int = 3
    patch_heads: int = 16
    patch_d_ff: int = 256

    def __post_init__(self) -> None:
        check_positive_ints(self)
        if self.d_model % self.n_heads or self.d_model % self.patch_heads:
            raise ArgumentError(
                f"BaselineConfig: d_model={self.d_model} must be a multiple of n_heads="
                f"{self.n_heads} and patch_heads={self.patch_heads}"
            )
        if not self.tcn_dilations or any(d <= 0 for d in self.tcn_dilations):
            raise ArgumentError(f"BaselineConfig: tcn_dilations={self.tcn_dilations} invalid")
        if self.patch_stride > self.patch_len:
            raise ArgumentError(
                f"BaselineConfig: patch_stride={self.patch_stride} > patch_len="
                f"{self.patch_len} would leave frames uncovered"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ArgumentError(f"BaselineConfig: dropout={self.dropout} must be in [0, 1)")


@dataclass
class StateOutput:
    """A baseline's prediction, ``(B, A, ...)``; zeros at padding.

    ``position`` ``(B, A, T, 3)`` standardised, ``quat_xyzw`` ``(B, A, T, 4)`` unit,
    ``jaw`` ``(B, A, T)`` standardised.
    """

    position: torch.Tensor
    quat_xyzw: torch.Tensor
    jaw: torch.Tensor


# ------------------------------------------------------------------------------ building blocks


def _gap_taps(x: torch.Tensor, ids: torch.Tensor, d: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x_{t-d}, x_{t+d})`` for ``x`` ``(N, T, C)``.

    Zero where that frame lies in another recording interval, on padding or outside the
    sequence (zero padding per interval).
    """
    t = x.shape[1]
    zero = torch.zeros_like(x[:, : min(d, t)])
    if d >= t:
        return torch.zeros_like(x), torch.zeros_like(x)
    same = ((ids[:, d:] == ids[:, :-d]) & (ids[:, d:] >= 0))[..., None]
    prev = torch.where(same, x[:, :-d], torch.zeros((), dtype=x.dtype, device=x.device))
    nxt = torch.where(same, x[:, d:], torch.zeros((), dtype=x.dtype, device=x.device))
    return torch.cat([zero, prev], dim=1), torch.cat([nxt, zero], dim=1)


class GapDilatedConv(nn.Module):
    """Full (channel-mixing) size-3 temporal convolution with dilation ``d`` that stops at gaps.

    ``y_t = W_- x_{t-d} + W_0 x_t + W_+ x_{t+d} + b`` with a tap dropped when its frame is in
    another interval or padding. ``(N, T, C_in)`` -> ``(N, T, C_out)``.
    """

    def __init__(self, c_in: int, c_out: int, dilation: int) -> None:
        super().__init__()
        self.dilation = dilation
        self.lin = nn.Linear(3 * c_in, c_out)

    def forward(self, x: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """``(N, T, C_in)``, ids ``(N, T)`` -> ``(N, T, C_out)``."""
        prev, nxt = _gap_taps(x, ids, self.dilation)
        out: torch.Tensor = self.lin(torch.cat([prev, x, nxt], dim=-1))
        return out


def _mask(y: torch.Tensor, fm: torch.Tensor) -> torch.Tensor:
    return torch.where(fm[..., None], y, torch.zeros((), dtype=y.dtype, device=y.device))


class StateRegressor(nn.Module):
    """Shared input embedding, state head and output parameterisation of the baselines.

    Subclasses implement :meth:`backbone` (``(N, T, d_model)`` embedding -> ``(N, T, C)``) or
    override :meth:`states` (-> ``(N, T, 8)`` raw ``[f_p; f_a; f_q]``). ``postprocess`` is
    what the trainer applies to predictions (``"rts"``: constant-velocity RTS with
    validation-selected parameters; set by :func:`openh_kin.models.registry.build_model`).
    """

    postprocess: Literal["none", "rts"] = "none"
    q_anchor: torch.Tensor

    def __init__(self, stats: ReferenceStats, config: BaselineConfig, out_dim: int) -> None:
        super().__init__()
        self.config = config
        arms = int(stats.q_anchor.shape[0])
        stats.check(arms)
        self.arms = arms
        self.register_buffer("q_anchor", stats.q_anchor.to(torch.float32))
        n_in = config.in_features + 5 + 2 * config.time_frequencies
        self.embed = nn.Linear(n_in, config.d_model)
        self.head = nn.Sequential(
            nn.Linear(out_dim, config.head_hidden), nn.GELU(), nn.Linear(config.head_hidden, 8)
        )

    def backbone(self, u: torch.Tensor, fi: FlatInputs) -> torch.Tensor:
        """``(N, T, d_model)`` (zeros at padding) -> ``(N, T, C)``."""
        raise NotImplementedError  # pragma: no cover - every subclass implements it

    def embed_inputs(self, fi: FlatInputs) -> torch.Tensor:
        """``(N, T, d_model)`` per-frame embedding ``u_t``, zeros at padding."""
        rel = torch.where(fi.fm, fi.tau - fi.tau[:, :1], torch.zeros_like(fi.tau))
        phi = sinusoidal_encoding(rel, self.config.time_frequencies, 0.1, 1000.0)
        feats = torch.cat([fi.x, fi.q_tilde, fi.jaw_v[..., None], phi], dim=-1)
        return _mask(self.embed(feats), fi.fm)

    def states(self, fi: FlatInputs) -> torch.Tensor:
        """``(N, T, 8)`` raw head outputs ``[f_p (3); f_a (1); f_q (4)]``."""
        h = _mask(self.backbone(self.embed_inputs(fi), fi), fi.fm)
        out: torch.Tensor = self.head(h)
        return out

    def forward(
        self,
        x: torch.Tensor,
        timestamp_s: torch.Tensor,
        pair_mask: torch.Tensor,
        pad_mask: torch.Tensor,
        quat_v: torch.Tensor,
        jaw_v: torch.Tensor,
    ) -> StateOutput:
        """Predict both arms; inputs as :meth:`ReferenceNetwork.forward`.

        Raises:
            ArgumentError: Shapes do not fit.
        """
        fi = flat_inputs(
            x, timestamp_s, pair_mask, pad_mask, quat_v, jaw_v,
            arms=self.arms, in_features=self.config.in_features, q_anchor=self.q_anchor,
        )  # fmt: skip
        y = self.states(fi)
        pos = _mask(y[..., :3], fi.fm)
        jaw = torch.where(fi.fm, fi.jaw_v + y[..., 3], torch.zeros((), dtype=y.dtype))
        q = _mask(quat.normalize(fi.q_tilde + y[..., 4:8]), fi.fm)

        def out(v: torch.Tensor) -> torch.Tensor:
            return v.reshape(fi.b, fi.a, *v.shape[1:])

        return StateOutput(position=out(pos), quat_xyzw=out(q), jaw=out(jaw))


# ----------------------------------------------------------------------------------- backbones


class DirectRegressor(StateRegressor):
    """Per-frame direct state regression: an MLP on each frame's inputs (no temporal context)."""

    def __init__(self, stats: ReferenceStats, config: BaselineConfig) -> None:
        super().__init__(stats, config, config.d_model)
        d = config.d_model
        layers: list[nn.Module] = []
        for _ in range(config.direct_layers):
            layers += [nn.GELU(), nn.Dropout(config.dropout), nn.Linear(d, d)]
        self.mlp = nn.Sequential(*layers)

    def backbone(self, u: torch.Tensor, fi: FlatInputs) -> torch.Tensor:
        """Frame by frame."""
        out: torch.Tensor = self.mlp(u)
        return out


def _encoder(d: int, heads: int, d_ff: int, blocks: int, dropout: float) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(d, heads, d_ff, dropout, batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, blocks, norm=nn.LayerNorm(d), enable_nested_tensor=False)


class TransformerRegressor(StateRegressor):
    """Transformer encoder regression (4 blocks) with a key padding mask."""

    def __init__(self, stats: ReferenceStats, config: BaselineConfig) -> None:
        super().__init__(stats, config, config.d_model)
        self.encoder = _encoder(
            config.d_model, config.n_heads, config.d_ff, config.n_blocks, config.dropout
        )

    def backbone(self, u: torch.Tensor, fi: FlatInputs) -> torch.Tensor:
        """Self-attention over the episode's real frames."""
        out: torch.Tensor = self.encoder(u, src_key_padding_mask=~fi.fm)
        return out


def _segments(ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Recording intervals of ``(N, T)`` ids as segments.

    Returns ``(seg, pos, lengths)``: per real frame (row-major order of ``ids >= 0``) its
    segment index and position inside it, and the ``(M,)`` segment lengths.
    """
    n, t = ids.shape
    real = ids >= 0
    key = (torch.arange(n, device=ids.device)[:, None] * (t + 1) + ids)[real]
    _, seg = torch.unique(key, return_inverse=True)
    idx = torch.arange(t, device=ids.device).expand(n, t)
    start = torch.cat([torch.ones_like(ids[:, :1], dtype=torch.bool), ids[:, 1:] != ids[:, :-1]], 1)
    first = torch.cummax(torch.where(start, idx, torch.zeros_like(idx)), dim=1).values
    pos = (idx - first)[real]
    lengths = torch.bincount(seg)
    return seg, pos, lengths


class RecurrentRegressor(StateRegressor):
    """2-layer (bidirectional) GRU or LSTM, run on each recording interval on its own."""

    def __init__(self, stats: ReferenceStats, config: BaselineConfig, cell: str) -> None:
        n_dir = 2 if config.bidirectional else 1
        super().__init__(stats, config, n_dir * config.rnn_hidden)
        rnn = {"gru": nn.GRU, "lstm": nn.LSTM}[cell]
        self.cell = cell
        self.rnn = rnn(
            config.d_model,
            config.rnn_hidden,
            num_layers=config.rnn_layers,
            batch_first=True,
            dropout=config.dropout if config.rnn_layers > 1 else 0.0,
            bidirectional=config.bidirectional,
        )

    def backbone(self, u: torch.Tensor, fi: FlatInputs) -> torch.Tensor:
        """Segments (one per interval) packed into one batch; zero state at every start."""
        n, t, c = u.shape
        seg, pos, lengths = _segments(fi.ids)
        m, lmax = int(lengths.numel()), int(lengths.max())
        packed_in = u.new_zeros((m, lmax, c))
        packed_in[seg, pos] = u[fi.fm]
        packed = nn.utils.rnn.pack_padded_sequence(
            packed_in, lengths.cpu(), batch_first=True, enforce_sorted=False
        )
        y, _ = self.rnn(packed)
        y, _ = nn.utils.rnn.pad_packed_sequence(y, batch_first=True, total_length=lmax)
        out = u.new_zeros((n, t, y.shape[-1]))
        out[fi.fm] = y[seg, pos]
        return out


class _TCNBlock(nn.Module):
    """Bai et al.'s residual block: two dilated convolutions (ReLU, dropout) plus the input."""

    def __init__(self, channels: int, dilation: int, dropout: float) -> None:
        super().__init__()
        self.conv1 = GapDilatedConv(channels, channels, dilation)
        self.conv2 = GapDilatedConv(channels, channels, dilation)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, fi: FlatInputs) -> torch.Tensor:
        y = _mask(self.drop(torch.relu(self.conv1(x, fi.ids))), fi.fm)
        y = _mask(self.drop(torch.relu(self.conv2(y, fi.ids))), fi.fm)
        return torch.relu(x + y)


class TCNRegressor(StateRegressor):
    """Dilated TCN (non-causal), one residual block per dilation; stops at gaps."""

    def __init__(self, stats: ReferenceStats, config: BaselineConfig) -> None:
        super().__init__(stats, config, config.tcn_channels)
        c = config.tcn_channels
        self.proj = nn.Linear(config.d_model, c)
        self.blocks = nn.ModuleList(_TCNBlock(c, d, config.dropout) for d in config.tcn_dilations)

    def backbone(self, u: torch.Tensor, fi: FlatInputs) -> torch.Tensor:
        """Residual blocks with growing dilation."""
        y = _mask(self.proj(u), fi.fm)
        for block in self.blocks:
            y = block(y, fi)
        return y


class _MSTCNStage(nn.Module):
    """Farha and Gall's single stage: 1x1 in, dilated residual layers, 1x1 out (8 states)."""

    def __init__(self, c_in: int, channels: int, layers: int, dropout: float) -> None:
        super().__init__()
        self.inp = nn.Linear(c_in, channels)
        self.convs = nn.ModuleList(GapDilatedConv(channels, channels, 2**i) for i in range(layers))
        self.mix = nn.ModuleList(nn.Linear(channels, channels) for _ in range(layers))
        self.drop = nn.Dropout(dropout)
        self.out = nn.Linear(channels, 8)

    def forward(self, x: torch.Tensor, fi: FlatInputs) -> torch.Tensor:
        y = _mask(self.inp(x), fi.fm)
        for conv, mix in zip(self.convs, self.mix, strict=True):
            y = _mask(y + self.drop(mix(torch.relu(conv(y, fi.ids)))), fi.fm)
        out: torch.Tensor = self.out(y)
        return out


class MSTCNRegressor(StateRegressor):
    """Multi-stage TCN for regression: stage 1 on the embedding, later stages refine states.

    Stage ``s > 1`` sees the previous stage's eight raw states and adds a residual correction
    (the regression analogue of the segmenter's residual logit refinement); the last stage's
    states feed the output parameterisation directly (no extra head).
    """

    def __init__(self, stats: ReferenceStats, config: BaselineConfig) -> None:
        super().__init__(stats, config, config.d_model)
        c, n_layers = config.mstcn_channels, config.mstcn_layers
        self.stages = nn.ModuleList(
            _MSTCNStage(config.d_model if s == 0 else 8, c, n_layers, config.dropout)
            for s in range(config.mstcn_stages)
        )
        del self.head  # the stages end in their own 1x1 output layer

    def states(self, fi: FlatInputs) -> torch.Tensor:
        """Stage 1, then residual refinements."""
        y = _mask(self.stages[0](self.embed_inputs(fi), fi), fi.fm)
        for stage in self.stages[1:]:
            y = _mask(y + stage(y, fi), fi.fm)
        return y


class PatchTSTRegressor(StateRegressor):
    """PatchTST with multivariate patches and an overlap-add decoder to frames.

    The per-frame embedding (zeros at padding) is cut into patches of ``patch_len`` frames
    every ``patch_stride`` frames, starting at frame 0 and covering every frame; each patch is
    projected to ``d_model``, given a sinusoidal encoding of its index and encoded by a
    Transformer whose key padding mask drops patches without a real frame. A linear decoder
    maps each patch token back to ``patch_len`` frame vectors, averaged over the patches
    covering each frame.
    """

    def __init__(self, stats: ReferenceStats, config: BaselineConfig) -> None:
        super().__init__(stats, config, config.d_model)
        d, p = config.d_model, config.patch_len
        self.patch_in = nn.Linear(p * d, d)
        self.encoder = _encoder(
            d, config.patch_heads, config.patch_d_ff, config.patch_blocks, config.dropout
        )
        self.patch_out = nn.Linear(d, p * d)

    def backbone(self, u: torch.Tensor, fi: FlatInputs) -> torch.Tensor:
        """Patch, encode, overlap-add back to ``(N, T, d_model)``."""
        n, t, d = u.shape
        p, s = self.config.patch_len, self.config.patch_stride
        n_patch = -(-t // s)  # patches start at 0, s, ..., <= T-1
        total = (n_patch - 1) * s + p
        pad = total - t
        up = torch.cat([u, u.new_zeros((n, pad, d))], dim=1)
        fmp = torch.cat([fi.fm, fi.fm.new_zeros((n, pad))], dim=1)
        patches = up.unfold(1, p, s)  # (N, n_patch, d, p)
        tokens = self.patch_in(patches.transpose(-1, -2).reshape(n, n_patch, p * d))
        idx = torch.arange(n_patch, dtype=u.dtype, device=u.device)
        tokens = tokens + _index_encoding(idx, d)[None]
        valid = fmp.unfold(1, p, s).any(-1)  # (N, n_patch): the patch holds a real frame
        z = self.encoder(tokens, src_key_padding_mask=~valid)
        z = torch.where(valid[..., None], z, torch.zeros((), dtype=z.dtype, device=z.device))
        dec = self.patch_out(z).reshape(n, n_patch, p, d)
        # Overlap-add: frame (k s + j) receives dec[:, k, j]; divide by the patches covering it.
        summed = nn.functional.fold(
            dec.permute(0, 3, 2, 1).reshape(n, d * p, n_patch),
            output_size=(1, total),
            kernel_size=(1, p),
            stride=(1, s),
        ).reshape(n, d, total)
        ones = torch.ones((1, p, n_patch), dtype=u.dtype, device=u.device)
        count = nn.functional.fold(ones, (1, total), (1, p), stride=(1, s)).reshape(total)
        return (summed / count).transpose(1, 2)[:, :t]


def _index_encoding(idx: torch.Tensor, d: int) -> torch.Tensor:
    """Transformer sinusoidal encoding of positions ``idx`` ``(P,)`` -> ``(P, d)``."""
    half = d // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=idx.dtype) / max(half, 1))
    ang = idx[:, None] * freq.to(idx.device)[None]
    enc = torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)
    if enc.shape[1] < d:
        enc = torch.cat([enc, torch.zeros_like(enc[:, :1])], dim=-1)
    return enc
