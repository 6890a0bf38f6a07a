"""Tests of openh_kin.models.registry and the baselines: one contract for every entry."""

from __future__ import annotations

import pytest
import torch

from openh_kin.errors import ArgumentError
from openh_kin.models.baselines import BaselineConfig, _segments
from openh_kin.models.reference import ReferenceConfig, ReferenceNetwork, ReferenceStats
from openh_kin.models.registry import MODEL_NAMES, MODEL_SPECS, build_model

F64 = torch.float64
FEAT = 5

TINY_REFERENCE = {
    "in_features": FEAT, "d_model": 8, "n_blocks": 1, "n_heads": 2, "d_ff": 16, "dropout": 0.0,
    "obs_hidden": 8, "motion_hidden": 8, "time_frequencies": 2, "pair_time_frequencies": 2,
    "refine_channels": 4, "refine_motion_hidden": 4, "displacement_channels": 4,
    "displacement_motion_hidden": 4,
}  # fmt: skip
TINY_BASELINE = {
    "in_features": FEAT, "d_model": 8, "head_hidden": 8, "time_frequencies": 2, "dropout": 0.0,
    "n_blocks": 1, "n_heads": 2, "d_ff": 16, "rnn_hidden": 6, "tcn_channels": 6,
    "tcn_dilations": [1, 2], "mstcn_channels": 6, "mstcn_layers": 3, "patch_len": 4,
    "patch_stride": 2, "patch_blocks": 1, "patch_heads": 2, "patch_d_ff": 16,
}  # fmt: skip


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


def tiny(name: str, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    over = TINY_BASELINE if MODEL_SPECS[name].kind == "baseline" else TINY_REFERENCE
    return build_model(name, stats(), dict(over)).double().eval()


def inputs(seed: int, b: int = 2, t: int = 13, gap: int | None = None):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn((b, 2, t, FEAT), generator=gen, dtype=F64)
    ts = (torch.arange(t, dtype=F64) / 30.0)[None].expand(b, t).clone()
    pm = torch.ones((b, t - 1), dtype=torch.bool)
    if gap is not None:
        pm[:, gap] = False
        ts[:, gap + 1 :] += 2.5
    pad = torch.ones((b, t), dtype=torch.bool)
    qv = torch.randn((b, 2, t, 4), generator=gen, dtype=F64)
    av = torch.randn((b, 2, t), generator=gen, dtype=F64)
    return x, ts, pm, pad, qv, av


def test_registry_lists_the_paper_entries() -> None:
    assert MODEL_NAMES[0] == "proposed"
    want = {
        "proposed", "direct", "direct_rts", "transformer", "gru", "lstm", "tcn", "mstcn",
        "patchtst", "uniform_weights", "no_refinement", "no_position_refinement",
        "no_jaw_refinement", "no_reconstruction",
    }  # fmt: skip
    assert set(MODEL_NAMES) == want
    assert MODEL_SPECS["direct"].postprocess == "none"
    assert MODEL_SPECS["direct_rts"].postprocess == "rts"
    assert MODEL_SPECS["proposed"].postprocess == "none"
    assert all(MODEL_SPECS[n].postprocess == "rts" for n in ("transformer", "gru", "patchtst"))


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_contract_shapes_unit_quaternions_and_finite_gradients(name: str) -> None:
    model = tiny(name)
    assert model.postprocess == MODEL_SPECS[name].postprocess
    assert model.registry_name == name
    x, ts, pm, pad, qv, av = inputs(1, gap=5)
    pad[1, 10:] = False
    out = model(x, ts, pm, pad, qv, av)
    assert out.position.shape == (2, 2, 13, 3)
    assert out.quat_xyzw.shape == (2, 2, 13, 4)
    assert out.jaw.shape == (2, 2, 13)
    real = pad[:, None].expand(2, 2, 13)
    norms = out.quat_xyzw.norm(dim=-1)
    torch.testing.assert_close(norms[real], torch.ones_like(norms[real]), atol=1e-9, rtol=0)
    for v in (out.position, out.quat_xyzw, out.jaw):
        assert torch.isfinite(v).all()
        assert (v[~real] == 0).all()  # zeros at padding
    loss = out.position.pow(2).sum() + out.jaw.pow(2).sum() + out.quat_xyzw[..., 0].sum()
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads, "no parameter received a gradient"
    assert all(torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_padding_never_changes_a_real_frame(name: str) -> None:
    model = tiny(name)
    x, ts, pm, pad, qv, av = inputs(2, b=1, t=9, gap=3)
    ref = model(x, ts, pm, pad, qv, av)
    extra = 7  # pad to 16 frames with garbage
    gen = torch.Generator().manual_seed(3)

    def grow(v: torch.Tensor, dim: int) -> torch.Tensor:
        shape = list(v.shape)
        shape[dim] = extra
        junk = (
            torch.randn(shape, generator=gen, dtype=F64) * 100
            if v.dtype == F64
            else torch.ones(shape, dtype=v.dtype)
        )
        return torch.cat([v, junk], dim=dim)

    pad2 = torch.cat([pad, torch.zeros((1, extra), dtype=torch.bool)], dim=1)
    out = model(grow(x, 2), grow(ts, 1), grow(pm, 1), pad2, grow(qv, 2), grow(av, 2))
    for a, b in ((ref.position, out.position), (ref.quat_xyzw, out.quat_xyzw)):
        torch.testing.assert_close(b[:, :, :9], a, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(out.jaw[:, :, :9], ref.jaw, atol=1e-10, rtol=1e-10)
    assert (out.position[:, :, 9:] == 0).all()


@pytest.mark.parametrize("name", [n for n in MODEL_NAMES if MODEL_SPECS[n].gap_safe])
def test_gap_safe_models_never_mix_two_intervals(name: str) -> None:
    model = tiny(name)
    x, ts, pm, pad, qv, av = inputs(4, b=1, t=14, gap=6)  # intervals 0..6 and 7..13
    ref = model(x, ts, pm, pad, qv, av)
    x2, qv2, av2 = x.clone(), qv.clone(), av.clone()
    x2[:, :, :7] += 3.0
    qv2[:, :, :7] = torch.randn_like(qv2[:, :, :7])
    av2[:, :, :7] -= 2.0
    out = model(x2, ts, pm, pad, qv2, av2)
    torch.testing.assert_close(out.position[:, :, 7:], ref.position[:, :, 7:], atol=1e-12, rtol=0)
    torch.testing.assert_close(out.jaw[:, :, 7:], ref.jaw[:, :, 7:], atol=1e-12, rtol=0)
    torch.testing.assert_close(out.quat_xyzw[:, :, 7:], ref.quat_xyzw[:, :, 7:], atol=1e-12, rtol=0)
    assert not torch.allclose(out.position[:, :, :7], ref.position[:, :, :7])  # it is sensitive


@pytest.mark.parametrize("name", ["gru", "lstm", "tcn", "mstcn"])
def test_temporal_baselines_use_context_inside_an_interval(name: str) -> None:
    model = tiny(name)
    x, ts, pm, pad, qv, av = inputs(5, b=1, t=10)
    ref = model(x, ts, pm, pad, qv, av)
    x2 = x.clone()
    x2[:, :, 2] += 5.0  # one frame changes; its neighbours' outputs change too
    out = model(x2, ts, pm, pad, qv, av)
    assert not torch.allclose(out.position[:, :, 3], ref.position[:, :, 3])


@pytest.mark.parametrize("cell", ["gru", "lstm"])
def test_recurrent_state_resets_at_gaps(cell: str) -> None:
    """With a gap the second interval ignores the first (previous test); without it the state
    carries over: the same frames joined give different outputs after frame 5."""
    model = tiny(cell)
    x, ts, pm, pad, qv, av = inputs(6, b=1, t=12, gap=4)
    split = model(x, ts, pm, pad, qv, av)
    joined = model(x, ts, torch.ones_like(pm), pad, qv, av)
    assert not torch.allclose(joined.position[:, :, 5:], split.position[:, :, 5:])
    x2 = x.clone()
    x2[:, :, :5] += 1.0
    moved = model(x2, ts, torch.ones_like(pm), pad, qv, av)
    assert not torch.allclose(moved.position[:, :, 5:], joined.position[:, :, 5:])


def test_segments_of_interval_ids() -> None:
    ids = torch.tensor([[1, 1, 2, 2, 2, -1], [1, 2, 2, 3, -1, -1]])
    seg, pos, lengths = _segments(ids)
    assert lengths.tolist() == [2, 3, 1, 2, 1]
    assert seg.tolist() == [0, 0, 1, 1, 1, 2, 3, 3, 4]
    assert pos.tolist() == [0, 1, 0, 1, 2, 0, 0, 1, 0]


def test_ablation_flags_and_errors() -> None:
    m = build_model("no_refinement", stats(), dict(TINY_REFERENCE))
    assert isinstance(m, ReferenceNetwork)
    assert not m.config.position_refinement and not m.config.jaw_refinement
    assert build_model("uniform_weights", stats(), dict(TINY_REFERENCE)).config.uniform_weights
    with pytest.raises(ArgumentError, match="unknown model"):
        build_model("nope", stats())
    with pytest.raises(ArgumentError, match="unknown configuration fields"):
        build_model("gru", stats(), {"refine_channels": 3})
    with pytest.raises(ArgumentError, match="fixes"):
        build_model("no_reconstruction", stats(), {"reconstruction": True})
    assert ReferenceConfig().reconstruction and ReferenceConfig().position_refinement
    with pytest.raises(ArgumentError):
        BaselineConfig(patch_len=4, patch_stride=8)


def test_paper_sizes_of_the_baselines() -> None:
    cfg = BaselineConfig()
    assert (cfg.n_blocks, cfg.n_heads, cfg.d_model, cfg.d_ff) == (4, 4, 128, 512)
    assert cfg.rnn_layers == 2 and cfg.mstcn_stages == 2
    gru = build_model("gru", stats())
    assert gru.rnn.num_layers == 2


def test_uniform_weights_and_no_reconstruction_semantics() -> None:
    x, ts, pm, pad, qv, av = inputs(7, b=1, t=8)
    torch.manual_seed(0)
    base = tiny("proposed")
    state = base.state_dict()
    for name in ("no_reconstruction", "uniform_weights", "no_jaw_refinement"):
        m = tiny(name)
        m.load_state_dict(state)  # component removals reuse the proposed checkpoint
        out, ref = m(x, ts, pm, pad, qv, av), base(x, ts, pm, pad, qv, av)
        if name == "no_reconstruction":
            torch.testing.assert_close(out.position, ref.obs_position)
            torch.testing.assert_close(out.jaw, ref.obs_jaw)
            torch.testing.assert_close(out.quat_xyzw, ref.obs_quat)
        elif name == "uniform_weights":
            assert all((w == 1).all() for w in out.obs_weights.values())
            assert not torch.allclose(out.position, ref.position)
        else:
            torch.testing.assert_close(out.obs_jaw, ref.obs_jaw0)
            torch.testing.assert_close(out.position, ref.position)  # position untouched


def test_no_position_refinement_restores_lambda_before_refinement() -> None:
    x, ts, pm, pad, qv, av = inputs(8, b=1, t=8)
    m = tiny("no_position_refinement")
    with torch.no_grad():
        m.log_lambda_p.fill_(2.0)
    assert float(m(x, ts, pm, pad, qv, av).lambda_p) == pytest.approx(1.0)
    m.snapshot_lambda_p()
    out = m(x, ts, pm, pad, qv, av)
    assert float(out.lambda_p) == pytest.approx(float(torch.exp(torch.tensor(2.0))))
    torch.testing.assert_close(out.obs_position, out.obs_position0)
    torch.testing.assert_close(out.incr_position, out.incr_position0)
