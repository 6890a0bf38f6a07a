"""Tests of openh_kin.models.losses against scipy / explicit formulas."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from openh_kin.errors import ArgumentError
from openh_kin.models.losses import (
    jaw_huber_loss,
    position_loss,
    quaternion_distance,
    quaternion_loss,
)

F64 = torch.float64


def test_quaternion_distance_is_four_sin_squared_half_geodesic() -> None:
    r1 = Rotation.random(50, random_state=1)
    r2 = Rotation.random(50, random_state=2)
    theta = (r1.inv() * r2).magnitude()
    got = quaternion_distance(torch.tensor(r1.as_quat()), torch.tensor(r2.as_quat()))
    np.testing.assert_allclose(got.numpy(), 4 * np.sin(theta / 2) ** 2, atol=1e-12)


def test_quaternion_loss_is_sign_invariant() -> None:
    gen = torch.Generator().manual_seed(3)
    pred = torch.randn(2, 2, 30, 4, generator=gen, dtype=F64, requires_grad=True)
    target = torch.randn(2, 2, 30, 4, generator=gen, dtype=F64)
    mask = torch.rand(2, 2, 30, generator=gen) < 0.8
    s1 = torch.where(torch.rand(2, 2, 30, 1, generator=gen) < 0.5, -1.0, 1.0).to(F64)
    s2 = torch.where(torch.rand(2, 2, 30, 1, generator=gen) < 0.5, -1.0, 1.0).to(F64)
    scale = torch.tensor([[0.3], [0.2]], dtype=F64)
    a = quaternion_loss(pred, target, mask, scale=scale)
    b = quaternion_loss(pred * s1, target * s2, mask, scale=scale)
    c = quaternion_loss(-pred, -target, mask, scale=scale)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-14)
    torch.testing.assert_close(a, c, rtol=0, atol=1e-14)
    assert not torch.allclose(a, quaternion_loss(pred, target, mask))  # the scale matters
    # Oracle: the masked mean of 4(1 - <u, v>²) / s.
    u = pred.detach() / pred.detach().norm(dim=-1, keepdim=True)
    v = target / target.norm(dim=-1, keepdim=True)
    per = 4 * (1 - (u * v).sum(-1) ** 2) / scale
    torch.testing.assert_close(a, per[mask].mean())


def test_position_loss_matches_formula_and_ignores_masked_nan() -> None:
    gen = torch.Generator().manual_seed(4)
    pred = torch.randn(3, 20, 3, generator=gen, dtype=F64)
    target = torch.randn(3, 20, 3, generator=gen, dtype=F64)
    mask = torch.rand(3, 20, generator=gen) < 0.6
    target[~mask] = torch.nan
    leaf = pred.clone().requires_grad_()
    got = position_loss(leaf, target, mask)
    want = ((pred - target)[mask] ** 2).mean()
    torch.testing.assert_close(got, want)
    got.backward()
    assert leaf.grad is not None and bool(torch.isfinite(leaf.grad).all())
    assert bool((leaf.grad[~mask] == 0).all())
    assert position_loss(pred, target, torch.zeros_like(mask)) == 0
    with pytest.raises(ArgumentError):
        position_loss(pred[..., :2], target[..., :2], mask)


def test_jaw_huber_loss_matches_piecewise_formula() -> None:
    r = torch.tensor([-3.0, -1.0, -0.5, 0.0, 0.2, 1.0, 2.5], dtype=F64)
    target = torch.zeros_like(r)
    mask = torch.ones_like(r, dtype=torch.bool)
    delta = 1.0
    want = torch.where(r.abs() <= delta, 0.5 * r**2, delta * (r.abs() - 0.5 * delta)).mean()
    torch.testing.assert_close(jaw_huber_loss(r, target, mask, delta=delta), want)
    with pytest.raises(ArgumentError, match="delta"):
        jaw_huber_loss(r, target, mask, delta=0.0)
