"""openh_kin.train.objectives: stage losses, stage reconstruction, padding, models without heads."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn
from train_fixtures import TINY

from openh_kin.errors import ArgumentError
from openh_kin.models.reference import ReferenceConfig, ReferenceNetwork, ReferenceStats
from openh_kin.reconstruct import euclidean_wls
from openh_kin.train.objectives import (
    STAGE_MODULES,
    model_inputs,
    prepare_batch,
    stage_loss,
    stage_position,
    validation_sums,
)
from openh_kin.train.staged import set_trainable, zero_init

STATS = SimpleNamespace(
    q_anchor_xyzw=np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]),
    s_q2=np.array([0.2, 0.3]),
    s_dq2=np.array([0.01, 0.02]),
    increment_rms_position=np.array([0.1, 0.1, 0.1]),
    increment_rms_jaw=0.1,
    position_std_m=np.array([0.01, 0.02, 0.01]),
    displacement_rms_m=0.002,
    jaw_mean_rad=0.3,
    jaw_std_rad=0.2,
)


def _batch(b: int = 2, t: int = 24, seed: int = 0, f: int = 215) -> dict[str, Any]:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, 2, t, 4, generator=g)
    pos = torch.cumsum(0.1 * torch.randn(b, 2, t, 3, generator=g), dim=2)
    pair = torch.ones(b, t - 1, dtype=torch.bool)
    pair[:, t // 2] = False  # a gap
    ts = torch.arange(t, dtype=torch.float64)[None].expand(b, t) / 10.0
    qv = q + 0.1 * torch.randn(b, 2, t, 4, generator=g)
    qv[0, 0, 3] = float("nan")  # a missing visual estimate
    return {
        "x": torch.randn(b, 2, t, f, generator=g),
        "q_v": qv,
        "a_v": 0.3 + 0.2 * torch.randn(b, 2, t, generator=g),
        "timestamp_s": ts,
        "pair_mask": pair,
        "pad_mask": torch.ones(b, t, dtype=torch.bool),
        "position_norm": pos,
        "quat_xyzw": q / q.norm(dim=-1, keepdim=True),
        "jaw_norm": torch.randn(b, 2, t, generator=g),
        "state_valid": torch.ones(b, 2, t, dtype=torch.bool),
        "calibration_mask": ts < 1.0,
        "scoring_mask": ts >= 1.0,
    }


def _pad(batch: dict[str, Any], extra: int) -> dict[str, Any]:
    """The same batch with ``extra`` padded frames at the end (as collate pads)."""
    out = {}
    for k, v in batch.items():
        tdim = 2 if v.ndim >= 3 and k not in ("timestamp_s", "pad_mask", "pair_mask") else 1
        shape = list(v.shape)
        shape[tdim] = extra
        out[k] = torch.cat([v, torch.zeros(shape, dtype=v.dtype)], dim=tdim)
    return out


def _net(seed: int = 0) -> ReferenceNetwork:
    torch.manual_seed(seed)
    net = ReferenceNetwork(ReferenceStats.from_norm_stats(STATS), ReferenceConfig(**TINY))
    zero_init(net)
    return net.eval()


def test_prepare_batch_imputes_and_standardises() -> None:
    b = prepare_batch(_batch(), STATS)
    assert bool(torch.isfinite(b.quat_v).all()) and bool(torch.isfinite(b.jaw_v).all())
    torch.testing.assert_close(b.quat_v[0, 0, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]))
    raw = _batch()["a_v"]
    torch.testing.assert_close(b.jaw_v, (raw - 0.3) / 0.2)
    assert not bool(b.pairs[:, :, 12].any())  # the gap
    with pytest.raises(ArgumentError, match="lacks"):
        prepare_batch({"x": 1}, STATS)


def test_zero_init_makes_stage_two_use_the_initial_heads() -> None:
    net = _net()
    b = prepare_batch(_batch(), STATS)
    out = net(*model_inputs(b))
    torch.testing.assert_close(out.obs_position_refined, out.obs_position0)
    torch.testing.assert_close(out.incr_position_refined, out.incr_position0)
    torch.testing.assert_close(out.obs_jaw, out.obs_jaw0)
    u = stage_position(net, out, b)
    fm = b.pad_mask[:, None].expand(-1, 2, -1)
    want = euclidean_wls(
        out.obs_position0,
        out.incr_position0,
        out.obs_weights["p"],
        out.motion_weights["p"],
        lam=out.lambda_p,
        incr_scale=torch.tensor([0.1, 0.1, 0.1]),
        pair_mask=b.pair_mask[:, None].expand(-1, 2, -1),
        frame_mask=fm,
    )
    torch.testing.assert_close(u, want)


@pytest.mark.parametrize("stage", [2, 3, 4])
def test_each_stage_trains_only_its_parameters(stage: int) -> None:
    net = _net()
    trainable = set_trainable(net, stage)
    names = {n for n, p in net.named_parameters() if p.requires_grad}
    assert names and all(any(n.startswith(m) for m in STAGE_MODULES[stage]) for n in names)
    assert len(trainable) == len(names)
    b = prepare_batch(_batch(), STATS)
    loss, parts = stage_loss(stage, net, net(*model_inputs(b)), b, STATS, ramp=0.5)
    assert math.isfinite(float(loss.detach()))
    assert parts["loss"] == pytest.approx(float(loss.detach()))
    loss.backward()  # type: ignore[no-untyped-call]
    got = [n for n, p in net.named_parameters() if p.grad is not None and bool(p.grad.ne(0).any())]
    assert got and set(got) <= names
    if stage == 4:
        assert "log_lambda_p" in got  # λ_p is learned in stage 4


@pytest.mark.parametrize("stage", [2, 3, 4])
def test_padding_changes_no_loss_or_metric(stage: int) -> None:
    net = _net()
    raw = _batch(t=20)
    b1 = prepare_batch(raw, STATS)
    b2 = prepare_batch(_pad(raw, 7), STATS)
    with torch.no_grad():
        l1, _ = stage_loss(stage, net, net(*model_inputs(b1)), b1, STATS)
        l2, _ = stage_loss(stage, net, net(*model_inputs(b2)), b2, STATS)
        v1 = validation_sums(stage, net, net(*model_inputs(b1)), b1, STATS)
        v2 = validation_sums(stage, net, net(*model_inputs(b2)), b2, STATS)
    torch.testing.assert_close(l1, l2, rtol=1e-4, atol=1e-5)
    for k in v1:
        np.testing.assert_allclose(v1[k], v2[k], rtol=1e-4, atol=1e-6, err_msg=k)


class _Plain(nn.Module):
    """A registry-style model without heads: per-frame linear estimates."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(215, 8)

    def forward(self, x: torch.Tensor, *_: torch.Tensor) -> SimpleNamespace:
        y = self.lin(x)
        q = y[..., 3:7] + torch.tensor([0.0, 0.0, 0.0, 1.0])
        return SimpleNamespace(
            position=y[..., :3], quat_xyzw=q / q.norm(dim=-1, keepdim=True), jaw=y[..., 7]
        )


def test_a_model_without_heads_trains_stage_two_only() -> None:
    model = _Plain()
    b = prepare_batch(_batch(), STATS)
    params = set_trainable(model, 2)
    assert len(params) == 2
    loss, parts = stage_loss(2, model, model(*model_inputs(b)), b, STATS)
    loss.backward()  # type: ignore[no-untyped-call]
    assert model.lin.weight.grad is not None and "obs_position" not in parts
    assert {"path", "episode_path", "recon_incr_position"} <= set(parts)
    with pytest.raises(ArgumentError, match="no"):
        stage_loss(3, model, model(*model_inputs(b)), b, STATS)
    with pytest.raises(ArgumentError):
        set_trainable(model, 3)


def test_ramp_scales_only_the_motion_terms() -> None:
    net = _net()
    b = prepare_batch(_batch(), STATS)
    with torch.no_grad():
        out = net(*model_inputs(b))
        l0, p0 = stage_loss(2, net, out, b, STATS, ramp=0.0)
        l1, p1 = stage_loss(2, net, out, b, STATS, ramp=1.0)
    motion = ("incr_position", "incr_jaw", "incr_quat", "recon_incr_position", "recon_incr_jaw")
    motion_sum = sum(p1[k] for k in (*motion, "path", "episode_path"))
    np.testing.assert_allclose(float(l1) - float(l0), motion_sum, rtol=1e-4)
    assert p0["incr_position"] == p1["incr_position"]
