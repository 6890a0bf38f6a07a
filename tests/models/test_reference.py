"""Tests of openh_kin.models.reference: gradients, gap isolation, padding, shapes."""

from __future__ import annotations

import math

import pytest
import torch

from openh_kin.errors import ArgumentError
from openh_kin.models.reference import (
    GapConv,
    ReferenceConfig,
    ReferenceNetwork,
    ReferenceStats,
    TemporalConvNet,
    interval_ids,
)

F64 = torch.float64

TINY = ReferenceConfig(
    in_features=5,
    d_model=8,
    n_blocks=1,
    n_heads=2,
    d_ff=16,
    dropout=0.0,
    obs_hidden=8,
    motion_hidden=8,
    time_frequencies=2,
    pair_time_frequencies=2,
    refine_channels=4,
    refine_motion_hidden=4,
    displacement_channels=4,
    displacement_motion_hidden=4,
)


def stats() -> ReferenceStats:
    return ReferenceStats(
        q_anchor=torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.0, 0.6, 0.0, 0.8]], dtype=F64),
        s_q2=torch.tensor([0.3, 0.2], dtype=F64),
        s_dq2=torch.tensor([0.01, 0.02], dtype=F64),
        increment_rms_position=torch.tensor([0.05, 0.06, 0.08], dtype=F64),
        increment_rms_jaw=torch.tensor(0.1, dtype=F64),
        position_std_m=torch.tensor([0.02, 0.02, 0.03], dtype=F64),
        displacement_rms_m=torch.tensor(0.001, dtype=F64),
    )


def tiny_net(seed: int = 0) -> ReferenceNetwork:
    torch.manual_seed(seed)
    return ReferenceNetwork(stats(), TINY).double().eval()


def inputs(seed: int, b: int = 1, t: int = 6, f: int = 5, gap: int | None = None):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn((b, 2, t, f), generator=gen, dtype=F64)
    ts = (torch.arange(t, dtype=F64) / 30.0)[None].expand(b, t).clone()
    pm = torch.ones((b, t - 1), dtype=torch.bool)
    if gap is not None:
        pm[:, gap] = False
        ts[:, gap + 1 :] += 2.5  # a recording gap of 2.5 s
    pad = torch.ones((b, t), dtype=torch.bool)
    qv = torch.randn((b, 2, t, 4), generator=gen, dtype=F64)
    av = torch.randn((b, 2, t), generator=gen, dtype=F64)
    return x, ts, pm, pad, qv, av


HEAD_LAYERS = [
    "obs_head.2.weight",
    "obs_weight_head.weight",
    "motion_head.2.weight",
    "position_obs.weight",
    "position_motion.2.weight",
    "jaw_obs.weight",
    "jaw_motion.2.weight",
    "disp_obs.weight",
    "disp_motion.2.weight",
    "log_lambda_p",
]


def test_gradcheck_wls_outputs_reach_every_head() -> None:
    net = tiny_net(1)
    x, ts, pm, pad, qv, av = inputs(2, gap=2)
    params = dict(net.named_parameters())
    leaves = tuple(params[n].detach().clone().requires_grad_() for n in HEAD_LAYERS)

    def f(*ws: torch.Tensor) -> torch.Tensor:
        out = torch.func.functional_call(
            net, dict(zip(HEAD_LAYERS, ws, strict=True)), (x, ts, pm, pad, qv, av)
        )
        return torch.cat([out.position.flatten(), out.quat_xyzw.flatten(), out.jaw.flatten()])

    assert torch.autograd.gradcheck(f, leaves, fast_mode=True)


def test_every_parameter_gets_a_gradient_from_the_reconstruction() -> None:
    net = tiny_net(3)
    x, ts, pm, pad, qv, av = inputs(4, b=2, t=12, gap=5)
    out = net(x, ts, pm, pad, qv, av)
    (out.position.pow(2).sum() + out.quat_xyzw[..., 0].sum() + out.jaw.pow(2).sum()).backward()
    missing = [
        n for n, p in net.named_parameters() if p.grad is None or not bool(p.grad.abs().max() > 0)
    ]
    assert missing == []


def test_output_shapes_and_flattened_input() -> None:
    net = tiny_net(5)
    x, ts, pm, pad, qv, av = inputs(6, b=3, t=9)
    out = net(x, ts, pm, pad, qv, av)
    assert out.position.shape == (3, 2, 9, 3)
    assert out.quat_xyzw.shape == (3, 2, 9, 4)
    assert out.jaw.shape == (3, 2, 9)
    assert out.incr_position.shape == (3, 2, 8, 3)
    assert out.incr_quat.shape == (3, 2, 8, 4)
    assert out.magnitude_m.shape == (3, 2, 8) and bool((out.magnitude_m > 0).all())
    torch.testing.assert_close(out.quat_xyzw.norm(dim=-1), torch.ones(3, 2, 9, dtype=F64))
    # Weights are bounded by exp(±log_bound).
    bound = math.exp(TINY.weight_log_bound)
    for w in [*out.obs_weights.values(), *out.motion_weights.values()]:
        assert bool((w >= 1 / bound).all()) and bool((w <= bound).all())
    flat = x.permute(0, 2, 1, 3).reshape(3, 9, 10)  # (B, T, A·F), arm-major
    out2 = net(flat, ts, pm, pad, qv, av)
    torch.testing.assert_close(out2.position, out.position, rtol=0, atol=0)
    with pytest.raises(ArgumentError, match="pad_mask"):
        net(x, ts, pm, pad[:, :-1], qv, av)


def test_visual_quaternion_sign_does_not_matter() -> None:
    """q^v is sign-aligned to q_anchor, so flipping the sign of any q^v_t changes nothing."""
    net = tiny_net(7)
    x, ts, pm, pad, qv, av = inputs(8, b=1, t=10, gap=4)
    flip = torch.where(
        torch.rand(1, 2, 10, 1, generator=torch.Generator().manual_seed(9)) < 0.5, -1.0, 1.0
    )
    a = net(x, ts, pm, pad, qv, av)
    b = net(x, ts, pm, pad, qv * flip.to(F64), av)
    torch.testing.assert_close(a.position, b.position, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.quat_xyzw, b.quat_xyzw, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------- recording gaps
def test_interval_ids() -> None:
    pm = torch.tensor([[True, False, True, True], [True, True, True, True]])
    fm = torch.tensor([[True] * 5, [True, True, True, False, False]])
    assert interval_ids(pm, fm).tolist() == [[1, 1, 2, 2, 2], [1, 1, 1, -1, -1]]


@pytest.mark.parametrize("dilations", [(1,), (1, 2), (1, 2, 4, 8)])
def test_temporal_convolutions_stop_at_gaps(dilations: tuple[int, ...]) -> None:
    torch.manual_seed(10)
    tcn = TemporalConvNet(3, 4, dilations).double()
    t, gap = 40, 17  # frames 0..17 | 18..39
    pm = torch.ones(2, t - 1, dtype=torch.bool)
    pm[:, gap] = False
    fm = torch.ones(2, t, dtype=torch.bool)
    ids = interval_ids(pm, fm)
    x = torch.randn(2, t, 3, dtype=F64)
    y = tcn(x, ids)
    for lo, hi, olo, ohi in ((0, gap + 1, gap + 1, t), (gap + 1, t, 0, gap + 1)):
        x2 = x.clone()
        x2[:, lo:hi] += torch.randn(2, hi - lo, 3, dtype=F64)
        y2 = tcn(x2, ids)
        assert torch.equal(y2[:, olo:ohi], y[:, olo:ohi])  # other interval: bit-identical
        assert not torch.allclose(y2[:, lo:hi], y[:, lo:hi])  # own interval does change
    # Within an interval the receptive field is 1 + 2·Σ dilations frames.
    rf = sum(dilations)
    x3 = x.clone()
    x3[:, 30] += 1.0
    changed = (tcn(x3, ids) - y).abs().sum((0, 2)) > 0
    assert changed.nonzero().flatten().tolist() == list(
        range(max(30 - rf, gap + 1), min(30 + rf, t - 1) + 1)
    )


def test_gapconv_equals_zero_padded_conv_per_interval() -> None:
    torch.manual_seed(11)
    conv = GapConv(3, 2).double()
    x = torch.randn(1, 12, 3, dtype=F64)
    pm = torch.ones(1, 11, dtype=torch.bool)
    pm[0, 4] = False  # intervals 0..4 and 5..11
    y = conv(x, interval_ids(pm, torch.ones(1, 12, dtype=torch.bool)))
    weight = conv.weight.T[:, None, :]  # (C, 1, 3) depthwise
    for lo, hi in ((0, 5), (5, 12)):
        seg = x[:, lo:hi].transpose(1, 2)
        ref = torch.nn.functional.conv1d(seg, weight, conv.bias, padding=2, dilation=2, groups=3)
        torch.testing.assert_close(y[:, lo:hi], ref.transpose(1, 2), rtol=0, atol=1e-14)


class _PointwiseEncoder(ReferenceNetwork):
    """The network with the Transformer replaced by a per-frame map, to test the rest."""

    def encode(self, x, tau, q_tilde, jaw_v, frame_mask):  # type: ignore[no-untyped-def]
        e = self.input_proj(x)
        u = e + self.state_proj(torch.cat([q_tilde, jaw_v[..., None]], -1))
        return e, torch.tanh(u)


def test_nothing_after_the_encoder_crosses_a_gap() -> None:
    """Heads, refinement TCNs, displacement branch and WLS: perturbing every input of one
    interval leaves every output of the other interval unchanged."""
    torch.manual_seed(12)
    net = _PointwiseEncoder(stats(), TINY).double().eval()
    t, gap = 30, 11
    x, ts, pm, pad, qv, av = inputs(13, b=2, t=t, gap=gap)
    base = net(x, ts, pm, pad, qv, av)
    gen = torch.Generator().manual_seed(14)
    for lo, hi in ((0, gap + 1), (gap + 1, t)):
        other = [i for i in range(t) if not lo <= i < hi]
        x2, qv2, av2 = x.clone(), qv.clone(), av.clone()
        x2[:, :, lo:hi] += torch.randn(x2[:, :, lo:hi].shape, generator=gen, dtype=F64)
        qv2[:, :, lo:hi] += torch.randn(qv2[:, :, lo:hi].shape, generator=gen, dtype=F64)
        av2[:, :, lo:hi] += torch.randn(av2[:, :, lo:hi].shape, generator=gen, dtype=F64)
        pert = net(x2, ts, pm, pad, qv2, av2)
        pairs = [i for i in other if i + 1 in other]
        for name in ("position", "quat_xyzw", "jaw", "obs_position", "obs_jaw", "obs_quat"):
            a, b = getattr(base, name)[:, :, other], getattr(pert, name)[:, :, other]
            # WLS divides by the episode mean weight, which leaves the minimiser unchanged but
            # is not bit-exact; heads before the WLS are.
            tol = 1e-10 if name in ("position", "quat_xyzw", "jaw") else 0.0
            torch.testing.assert_close(a, b, rtol=0, atol=tol, msg=name)
            assert not torch.allclose(
                getattr(base, name)[:, :, lo:hi], getattr(pert, name)[:, :, lo:hi]
            )
        for name in ("incr_position", "incr_jaw", "incr_quat", "magnitude_m"):
            torch.testing.assert_close(
                getattr(base, name)[:, :, pairs], getattr(pert, name)[:, :, pairs], rtol=0, atol=0
            )


def test_transformer_attends_across_gaps_as_the_paper_says() -> None:
    """Decision (paper: "Attention spans all retained frames"): no interval mask in attention."""
    net = tiny_net(15)
    t, gap = 20, 9
    x, ts, pm, pad, qv, av = inputs(16, b=1, t=t, gap=gap)
    base = net(x, ts, pm, pad, qv, av)
    x2 = x.clone()
    x2[:, :, gap + 1 :] += 1.0
    pert = net(x2, ts, pm, pad, qv, av)
    assert not torch.allclose(
        base.obs_position[:, :, : gap + 1], pert.obs_position[:, :, : gap + 1]
    )


# ---------------------------------------------------------------------------------- padding
def test_padding_never_changes_a_real_frame() -> None:
    net = tiny_net(17)
    t_real, t_pad = 14, 20
    x, ts, pm, pad, qv, av = inputs(18, b=1, t=t_real, gap=6)
    ref = net(x, ts, pm, pad, qv, av)
    # The same episode padded to 20 frames with NaN garbage, batched with a full-length one.
    x2, ts2, pm2, pad2, qv2, av2 = inputs(19, b=2, t=t_pad, gap=3)
    x2[1] = torch.nan
    qv2[1] = torch.nan
    av2[1] = torch.nan
    ts2[1] = torch.nan
    x2[1, :, :t_real], qv2[1, :, :t_real], av2[1, :, :t_real] = x[0], qv[0], av[0]
    ts2[1, :t_real] = ts[0]
    pm2[1] = True
    pm2[1, : t_real - 1] = pm[0]
    pad2[1, t_real:] = False
    out = net(x2, ts2, pm2, pad2, qv2, av2)
    for name in ("position", "quat_xyzw", "jaw", "obs_position", "obs_quat", "obs_jaw"):
        torch.testing.assert_close(
            getattr(out, name)[1, :, :t_real], getattr(ref, name)[0], rtol=0, atol=1e-12, msg=name
        )
    for name in ("incr_position", "incr_quat", "incr_jaw"):
        torch.testing.assert_close(
            getattr(out, name)[1, :, : t_real - 1], getattr(ref, name)[0], rtol=0, atol=1e-12
        )
    assert torch.equal(out.position[1, :, t_real:], torch.zeros(2, t_pad - t_real, 3, dtype=F64))
    # Gradients stay finite despite the NaN garbage.
    leaf = x2.clone().requires_grad_()
    o = net(leaf, ts2, pm2, pad2, qv2, av2)
    (o.position.sum() + o.quat_xyzw.sum() + o.jaw.sum()).backward()
    assert leaf.grad is not None and bool(torch.isfinite(leaf.grad).all())
    assert bool((leaf.grad[1, :, t_real:] == 0).all())


def test_paper_size_defaults() -> None:
    cfg = ReferenceConfig()
    assert (cfg.d_model, cfg.n_blocks, cfg.n_heads, cfg.d_ff) == (128, 4, 4, 512)
    assert (cfg.obs_hidden, cfg.motion_hidden, cfg.refine_channels) == (128, 128, 64)
    assert cfg.position_dilations == (1, 2) and cfg.jaw_dilations == (1, 2, 4, 8)
    assert (cfg.displacement_channels, cfg.displacement_dilations) == (96, (1, 2, 4, 8))
    net = ReferenceNetwork(stats(), cfg)
    assert len(net.encoder.layers) == 4
    with pytest.raises(ArgumentError, match="multiple"):
        ReferenceConfig(d_model=10, n_heads=4)
    with pytest.raises(ArgumentError, match="s_q2"):
        ReferenceNetwork(ReferenceStats(**{**stats().__dict__, "s_q2": torch.zeros(2)}), TINY)
