"""The visual feature network: appearance descriptors and per-frame state estimates (stage 1).

The paper's Method, "Global and local appearance features". Input per frame: the projected
backbone grid ``F`` (``h x w`` cells, 128 channels, from the feature store written by
``openh-kin features``) and, per arm, six landmarks ``l_k`` in normalised image coordinates
with their availability ``b_k`` (from the landmark store). Per frame and arm ``a``:

1. ``H = conv3x3(GELU(conv3x3(F)))``: two 128-channel 3x3 convolutions (padding 1), ``H_j`` at
   the cell centres ``u_j = ((col + 0.5) / w, (row + 0.5) / h)`` (x right, y down, in [0, 1]).
2. Global descriptor ``g_a = sum_j softmax_j(A_{a,j}) H_j`` with ``A = conv1x1(H)`` giving one
   attention map per arm (arm-specific attention pooling).
3. Local descriptors ``h_{a,k} = sum_j alpha_{a,k,j} H_j``,
   ``alpha_{a,k,j} = softmax_j(-||u_j - clip(l_{a,k}, 0, 1)||^2 / (2 sigma^2))``; a missing
   landmark uses ``h_{a,k} = g_a`` and coordinates ``c_{a,k} = 0``; available ones use the
   image-centred ``c_{a,k} = l_{a,k} - 0.5``.
4. ``x^app_a = g_a + f_fuse([g_a, h_{a,1..6}, c_a, b_a])``, ``f_fuse`` one 256-unit hidden layer
   (GELU), shared by the arms.
5. Arm-specific regressors (two 128-unit hidden layers, GELU) map ``x^app_a`` to a centred,
   standardised position (3), an orientation (6 numbers of the continuous 6-D rotation
   parameterisation, or 4 normalised; returned as a unit quaternion, xyzw) and a
   standardised jaw angle (1).

Shapes: any leading batch dims ``*B`` (frames, or batch x time of a padded batch):
``features (*B, h, w, C)``, ``landmarks (*B, 2, 6, 2)``, ``available (*B, 2, 6)`` and optional
``frame_mask (*B)`` (true = real frame, ``OpenHKinematics.collate``'s ``pad_mask``). Outputs
at padded frames are zero (quaternion ``(0, 0, 0, 1)``) and NaN landmarks never reach the
arithmetic, so padded batches give finite losses and gradients.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

__all__ = [
    "ORIENTATION_HEADS",
    "VisualConfig",
    "VisualFeatureNet",
    "VisualOutput",
    "gaussian_pool",
    "grid_centres",
    "matrix_to_quat_xyzw",
    "rotation_6d_to_matrix",
]

ORIENTATION_HEADS = ("6d", "quaternion")
"""Parameterisations of the regressors' orientation output (:class:`VisualConfig`)."""


@dataclass(frozen=True)
class VisualConfig:
    """Sizes of :class:`VisualFeatureNet` (defaults: the paper's).

    Attributes:
        in_dim: Channels of the stored grid (the projection's 128).
        dim: Channels of ``H``, ``g``, ``h`` and ``x^app``.
        fuse_hidden: Hidden units of ``f_fuse``.
        reg_hidden: Hidden units of each regressor layer.
        reg_layers: Hidden layers of each regressor.
        n_landmarks: Landmarks per arm.
        n_arms: Arms.
        sigma: Gaussian pooling scale in normalised image units.
        coord_scale: Factor on the image-centred landmark coordinates ``c = l - 0.5`` before
            ``f_fuse`` (an input scaling, not part of the paper, which gives none). The
            coordinates span about ``[-0.5, 0.5]`` and move by a hundredth within an episode,
            while ``g`` and ``h`` have unit scale; the factor (default 10) lets the fusion
            network use them as readily as the appearance vectors.
        input_dropout: Dropout probability on the stored grid ``F`` during training (a
            regulariser against memorising scenes; 0 = off; inactive in ``eval()``).
        appearance_dropout: During training, the probability that an arm-frame's appearance
            vectors (``g`` and every ``h_k``) are replaced by zeros in ``f_fuse``'s input and
            in the residual, so that the fusion network must also estimate the state from
            the landmark coordinates and availability alone (a regulariser against
            memorising scenes by their texture; default 0.5; 0 = off; inactive in
            ``eval()``).
        orientation_head: How the regressors' output parameterises the orientation (the
            paper does not say): ``"6d"`` (default) outputs two 3-vectors made orthonormal
            by Gram-Schmidt (:func:`rotation_6d_to_matrix`, a continuous parameterisation
            of all rotations) and converted to a unit quaternion; ``"quaternion"`` outputs
            four numbers, normalised. Either way ``quat_xyzw`` is a unit quaternion and the
            loss is the paper's sign-invariant quaternion loss.
    """

    in_dim: int = 128
    dim: int = 128
    fuse_hidden: int = 256
    reg_hidden: int = 128
    reg_layers: int = 2
    n_landmarks: int = 6
    n_arms: int = 2
    sigma: float = 0.05
    coord_scale: float = 10.0
    input_dropout: float = 0.0
    appearance_dropout: float = 0.5
    orientation_head: str = "6d"

    def to_dict(self) -> dict[str, Any]:
        """Plain values (checkpoints)."""
        return asdict(self)


@dataclass
class VisualOutput:
    """What :meth:`VisualFeatureNet.forward` returns (``J = h * w`` cells, ``A`` arms).

    Attributes:
        x_app: ``(*B, A, dim)`` appearance descriptor.
        g: ``(*B, A, dim)`` global descriptor.
        local: ``(*B, A, 6, dim)`` landmark descriptors (``g`` where missing).
        attention: ``(*B, A, J)`` arm attention weights (sum to one over ``J``).
        position: ``(*B, A, 3)`` centred position in training standard deviations.
        quat_xyzw: ``(*B, A, 4)`` unit quaternion.
        jaw: ``(*B, A)`` jaw angle, standardised with the training statistics.
    """

    x_app: torch.Tensor
    g: torch.Tensor
    local: torch.Tensor
    attention: torch.Tensor
    position: torch.Tensor
    quat_xyzw: torch.Tensor
    jaw: torch.Tensor


def grid_centres(
    h: int, w: int, device: Any = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """``(h * w, 2)`` cell centres ``(x, y)`` in [0, 1], row-major (row = y)."""
    ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) / h
    xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) / w
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([xx.reshape(-1), yy.reshape(-1)], dim=-1)


def gaussian_pool(
    spatial: torch.Tensor, centres: torch.Tensor, points: torch.Tensor, sigma: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussian-weighted pooling of ``spatial`` vectors at ``points``.

    Args:
        spatial: ``(N, J, D)`` vectors ``H_j``.
        centres: ``(J, 2)`` locations ``u_j``.
        points: ``(N, K, 2)`` finite points (clipped to [0, 1] here).
        sigma: Pooling scale.

    Returns:
        ``(pooled (N, K, D), alpha (N, K, J))`` with
        ``alpha = softmax_j(-||u_j - clip(l_k, 0, 1)||^2 / (2 sigma^2))``.
    """
    p = points.clamp(0.0, 1.0)
    d2 = ((p[:, :, None, :] - centres[None, None, :, :]) ** 2).sum(-1)
    alpha = torch.softmax(-d2 / (2.0 * float(sigma) ** 2), dim=-1)
    return alpha @ spatial, alpha


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` -> ``(..., 3, 3)`` rotation matrices (columns: Gram-Schmidt of the halves).

    The first three numbers give the first column (normalised), the last three the second
    after removing their component along the first; the third column is their cross
    product (Zhou et al., "On the continuity of rotation representations", CVPR 2019).
    """
    a, b = d6[..., :3], d6[..., 3:]
    x = nn.functional.normalize(a, dim=-1, eps=1e-8)
    y = nn.functional.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1, eps=1e-8)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def matrix_to_quat_xyzw(m: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotation matrices -> ``(..., 4)`` unit quaternions, xyzw (sign arbitrary).

    Differentiable (of the four algebraically equal forms, the one with the largest
    denominator is taken, as in PyTorch3D's ``matrix_to_quaternion``).
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    sq = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        dim=-1,
    )
    q_abs = torch.sqrt(sq.clamp_min(0.0) + 1e-12)  # 2|w|, 2|x|, 2|y|, 2|z|
    cand = torch.stack(  # rows: (w, x, y, z) * 4 * (w, x, y, z)[row]
        [
            torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    ) / (2.0 * q_abs[..., None].clamp_min(0.1))
    pick = q_abs.argmax(dim=-1)
    wxyz = torch.gather(cand, -2, pick[..., None, None].expand(*pick.shape, 1, 4))[..., 0, :]
    wxyz = nn.functional.normalize(wxyz, dim=-1, eps=1e-8)
    return torch.cat([wxyz[..., 1:], wxyz[..., :1]], dim=-1)


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


class VisualFeatureNet(nn.Module):
    """The visual feature network (module docstring); ``VisualFeatureNet(VisualConfig())``."""

    def __init__(self, config: VisualConfig | None = None) -> None:
        super().__init__()
        c = config or VisualConfig()
        if c.sigma <= 0:
            from openh_kin.errors import ArgumentError

            raise ArgumentError(f"sigma={c.sigma} must be positive (normalised image units)")
        if not 0.0 <= c.input_dropout < 1.0:
            from openh_kin.errors import ArgumentError

            raise ArgumentError(f"input_dropout={c.input_dropout} must be in [0, 1)")
        if not 0.0 <= c.appearance_dropout < 1.0:
            from openh_kin.errors import ArgumentError

            raise ArgumentError(f"appearance_dropout={c.appearance_dropout} must be in [0, 1)")
        if c.orientation_head not in ORIENTATION_HEADS:
            from openh_kin.errors import ArgumentError

            raise ArgumentError(
                f"orientation_head={c.orientation_head!r}: use one of {ORIENTATION_HEADS}"
            )
        self.config = c
        self.n_out = 3 + (6 if c.orientation_head == "6d" else 4) + 1
        self.dropout = nn.Dropout(c.input_dropout)
        self.conv1 = nn.Conv2d(c.in_dim, c.dim, 3, padding=1)
        self.conv2 = nn.Conv2d(c.dim, c.dim, 3, padding=1)
        self.attention = nn.Conv2d(c.dim, c.n_arms, 1)
        k = c.n_landmarks
        self.fuse = _mlp([c.dim * (1 + k) + 2 * k + k, c.fuse_hidden, c.dim])
        self.regressors = nn.ModuleList(
            _mlp([c.dim] + [c.reg_hidden] * c.reg_layers + [self.n_out]) for _ in range(c.n_arms)
        )

    def spatial(self, features: torch.Tensor) -> torch.Tensor:
        """``(N, h, w, C)`` grid -> ``(N, dim, h, w)`` vectors ``H`` (the two convolutions)."""
        x = self.dropout(features.permute(0, 3, 1, 2).to(self.conv1.weight.dtype))
        out: torch.Tensor = self.conv2(nn.functional.gelu(self.conv1(x)))
        return out

    def forward(
        self,
        features: torch.Tensor,
        landmarks: torch.Tensor,
        available: torch.Tensor,
        frame_mask: torch.Tensor | None = None,
    ) -> VisualOutput:
        """Descriptors and state estimates (shapes in the module docstring)."""
        c = self.config
        lead = features.shape[:-3]
        hh, ww, ch = features.shape[-3:]
        n = int(torch.tensor(lead).prod()) if len(lead) else 1
        a, k = c.n_arms, c.n_landmarks
        f = features.reshape(n, hh, ww, ch)
        avail = available.reshape(n, a, k).bool()
        lm = landmarks.reshape(n, a, k, 2).to(self.conv1.weight.dtype)
        if frame_mask is not None:
            real = frame_mask.reshape(n).bool()
            avail = avail & real[:, None, None]
            f = torch.where(real[:, None, None, None], f, torch.zeros((), dtype=f.dtype))
        ok = avail & torch.isfinite(lm).all(-1)
        lm = torch.where(ok[..., None], lm, torch.zeros((), dtype=lm.dtype))
        spatial = self.spatial(f)  # (N, D, h, w)
        hvec = spatial.flatten(2).transpose(1, 2)  # (N, J, D)
        att = torch.softmax(self.attention(spatial).flatten(2), dim=-1)  # (N, A, J)
        g = att @ hvec  # (N, A, D)
        centres = grid_centres(hh, ww, device=f.device, dtype=hvec.dtype)
        pooled, _ = gaussian_pool(
            hvec.repeat_interleave(a, dim=0), centres, lm.reshape(n * a, k, 2), c.sigma
        )
        local = pooled.reshape(n, a, k, -1)
        local = torch.where(ok[..., None], local, g[:, :, None, :])
        coords = torch.where(
            ok[..., None], (lm - 0.5) * c.coord_scale, torch.zeros((), dtype=lm.dtype)
        )
        g_in, local_in = g, local
        if self.training and c.appearance_dropout > 0:
            keep = (torch.rand(n, a, 1, device=g.device) >= c.appearance_dropout).to(g.dtype)
            g_in, local_in = g * keep, local * keep[..., None]
        z = torch.cat(
            [g_in, local_in.flatten(2), coords.flatten(2), ok.to(g.dtype)], dim=-1
        )  # (N, A, D(1+K) + 3K)
        x_app = g_in + self.fuse(z)
        out = torch.stack([self.regressors[i](x_app[:, i]) for i in range(a)], dim=1)
        pos = out[..., :3]
        if c.orientation_head == "6d":
            q = matrix_to_quat_xyzw(rotation_6d_to_matrix(out[..., 3:9]))
        else:
            q = out[..., 3:7]
            q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        jaw = out[..., -1]
        if frame_mask is not None:
            r = real[:, None]
            x_app = x_app * r[..., None]
            g = g * r[..., None]
            local = local * r[..., None, None]
            pos = pos * r[..., None]
            ident = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=q.dtype, device=q.device)
            q = torch.where(r[..., None], q, ident)
            jaw = jaw * r

        def shape(t: torch.Tensor) -> torch.Tensor:
            return t.reshape(*lead, *t.shape[1:])

        return VisualOutput(
            x_app=shape(x_app),
            g=shape(g),
            local=shape(local),
            attention=shape(att),
            position=shape(pos),
            quat_xyzw=shape(q),
            jaw=shape(jaw),
        )
