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


# ----------------------------------------------------------------------------- motion losses
from openh_kin.models.losses import (  # noqa: E402
    calibrate_translation,
    calibrated_position_loss,
    chunk_ids,
    endpoint_loss,
    episode_path_loss,
    increment_loss,
    jaw_l1_loss,
    magnitude_loss,
    multiscale_terms,
    pair_increments,
    path_length_loss,
    quaternion_increment_loss,
    reconstructed_increment_loss,
    valid_pairs,
)


def _runs(mask_row: np.ndarray) -> list[list[int]]:
    """Indices of the true pairs of one row, grouped by interval (numpy oracle)."""
    runs: list[list[int]] = []
    cur: list[int] = []
    for i, m in enumerate(mask_row):
        if m:
            cur.append(i)
        elif cur:
            runs.append(cur)
            cur = []
    if cur:
        runs.append(cur)
    return runs


def _chunks(mask_row: np.ndarray, length: int | None) -> list[list[int]]:
    out = []
    for run in _runs(mask_row):
        if length is None:
            out.append(run)
        else:
            out.extend(run[s : s + length] for s in range(0, len(run), length))
    return out


def _case(seed: int = 0, b: int = 2, a: int = 2, t: int = 40) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    pair = torch.rand(b, 1, t - 1, generator=gen) > 0.1  # gaps
    valid = torch.rand(b, a, t, generator=gen) > 0.05
    return {
        "pred": torch.randn(b, a, t - 1, 3, generator=gen, dtype=F64),
        "target": torch.randn(b, a, t - 1, 3, generator=gen, dtype=F64),
        "mask": valid_pairs(pair, valid),
    }


def test_chunk_ids_never_cross_a_gap() -> None:
    mask = torch.tensor(
        [[1, 1, 1, 0, 1, 1, 1, 1, 1, 0, 0, 1], [0, 1, 1, 1, 1, 1, 0, 1, 0, 0, 1, 1]]
    )
    mask = mask.bool()
    for length in (1, 2, 3, None):
        ids, n = chunk_ids(mask, length)
        want = [c for r in range(2) for c in _chunks(mask[r].numpy(), length)]
        assert n == len(want)
        got = [
            [int(i) for i in torch.nonzero(ids.flatten() == k).flatten() % mask.shape[1]]
            for k in range(n)
        ]
        assert got == want, length
        assert bool((ids[~mask] == -1).all())


def test_path_and_endpoint_losses_match_a_numpy_loop() -> None:
    c = _case()
    unit = torch.tensor([0.02, 0.03, 0.01], dtype=F64)
    s = torch.tensor([0.5, 0.7, 0.9], dtype=F64)
    rms, scales = 0.004, (1, 3, 7)
    pred, target, mask = (c[k].numpy() for k in ("pred", "target", "mask"))
    u = unit.numpy()
    rows_p, rows_t, rows_m = (x.reshape(-1, *x.shape[2:]) for x in (pred, target, mask))
    path_terms, end_terms = [], []
    for length in (*scales, None):
        pp, ee = [], []
        for r in range(rows_m.shape[0]):
            for ch in _chunks(rows_m[r], length):
                lp = sum(np.linalg.norm(rows_p[r, i] * u) for i in ch)
                lt = sum(np.linalg.norm(rows_t[r, i] * u) for i in ch)
                pp.append(abs(lp - lt) / (len(ch) * rms))
                e = (rows_p[r, ch].sum(0) - rows_t[r, ch].sum(0)) / s.numpy()
                ee.append((e**2).mean() / len(ch))
        path_terms.append(np.mean(pp))
        end_terms.append(np.mean(ee))
    got_p = path_length_loss(c["pred"], c["target"], c["mask"], unit=unit, rms=rms, scales=scales)
    got_e = endpoint_loss(c["pred"], c["target"], c["mask"], scale=s, scales=scales)
    np.testing.assert_allclose(float(got_p), np.mean(path_terms), rtol=1e-7)
    np.testing.assert_allclose(float(got_e), np.mean(end_terms), rtol=1e-12)


def test_episode_path_and_magnitude_losses_match_numpy() -> None:
    c = _case(1)
    unit = torch.tensor([0.02, 0.03, 0.01], dtype=F64)
    pred, target, mask = (c[k].numpy() for k in ("pred", "target", "mask"))
    u = unit.numpy()
    rel = []
    for b in range(pred.shape[0]):
        lp = np.mean([np.linalg.norm(pred[b, a][mask[b, a]] * u, axis=-1).sum() for a in range(2)])
        lt = np.mean([np.linalg.norm(target[b, a][mask[b, a]] * u, axis=-1).sum() for a in (0, 1)])
        rel.append(abs(lp - lt) / lt)
    got = episode_path_loss(c["pred"], c["target"], c["mask"], unit=unit)
    np.testing.assert_allclose(float(got), np.mean(rel), rtol=1e-7)  # eps under sqrt
    mag = c["pred"][..., 0].abs()
    want = np.abs(mag.numpy() - np.linalg.norm(target * u, axis=-1))[mask].mean() / 0.01
    got_m = magnitude_loss(mag, c["target"], c["mask"], unit=unit, rms=0.01)
    np.testing.assert_allclose(float(got_m), want, rtol=1e-12)


def test_increment_losses_match_formulas() -> None:
    c = _case(2)
    s = torch.tensor([0.5, 0.7, 0.9], dtype=F64)
    m = c["mask"]
    want = (((c["pred"] - c["target"]) / s) ** 2).mean(-1)[m].mean()
    torch.testing.assert_close(increment_loss(c["pred"], c["target"], m, scale=s), want)
    gen = torch.Generator().manual_seed(5)
    u = torch.randn(2, 2, 40, 3, generator=gen, dtype=F64)
    p = torch.randn(2, 2, 40, 3, generator=gen, dtype=F64)
    p[..., 5, :] = torch.nan  # a frame outside every valid pair
    m2 = m.clone()
    m2[..., 4:6] = False
    got = reconstructed_increment_loss(u, p, m2, scale=s)
    want2 = (((u[..., 1:, :] - u[..., :-1, :]) - (p[..., 1:, :] - p[..., :-1, :])) / s) ** 2
    torch.testing.assert_close(got, want2.mean(-1)[m2].mean())
    assert bool(torch.isfinite(pair_increments(p, m2)).all())


def test_quaternion_increment_loss_against_scipy() -> None:
    r = Rotation.random(2 * 30, random_state=7)
    q = torch.tensor(r.as_quat()).reshape(2, 30, 4)
    d = torch.tensor(Rotation.random(2 * 29, random_state=8).as_quat()).reshape(2, 29, 4)
    mask = torch.ones(2, 29, dtype=torch.bool)
    mask[0, 10] = False
    rq = r.as_quat().reshape(2, 30, 4)
    rel = [
        (Rotation.from_quat(rq[b, i]).inv() * Rotation.from_quat(rq[b, i + 1])).as_quat()
        for b in range(2)
        for i in range(29)
    ]
    rel_t = torch.tensor(np.array(rel)).reshape(2, 29, 4)
    want = quaternion_distance(d, rel_t)[mask].mean() / 0.3
    got = quaternion_increment_loss(d, q, mask, scale=0.3)
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(quaternion_increment_loss(-d, -q, mask, scale=0.3), got)
    torch.testing.assert_close(quaternion_increment_loss(d, q, mask, scale=0.3), got)
    assert float(quaternion_increment_loss(rel_t, q, mask)) < 1e-12


def test_translation_calibration() -> None:
    gen = torch.Generator().manual_seed(9)
    target = torch.randn(2, 2, 30, 3, generator=gen, dtype=F64)
    shift = torch.randn(2, 2, 1, 3, generator=gen, dtype=F64)
    cal = torch.zeros(2, 2, 30, dtype=torch.bool)
    cal[..., :8] = True
    score = ~cal
    # a pure translation is removed exactly
    torch.testing.assert_close(calibrate_translation(target + shift, target, cal), target)
    assert float(calibrated_position_loss(target + shift, target, cal, score)) < 1e-24
    pred = target + shift + 0.1 * torch.randn(2, 2, 30, 3, generator=gen, dtype=F64)
    res = (pred - target)[..., :8, :].mean(-2, keepdim=True)
    want = ((pred - res - target)[..., 8:, :] ** 2).mean()
    torch.testing.assert_close(calibrated_position_loss(pred, target, cal, score), want)
    # a sequence without calibration frames is left out
    cal[0, 0] = False
    keep = torch.ones(2, 2, dtype=torch.bool)
    keep[0, 0] = False
    per = ((pred - (pred - target).where(cal[..., None], 0).sum(-2, keepdim=True)
            / cal.sum(-1)[..., None, None].clamp_min(1) - target) ** 2).mean(-1)  # fmt: skip
    want2 = per[..., 8:][keep].mean()
    torch.testing.assert_close(calibrated_position_loss(pred, target, cal, score), want2)


def test_motion_losses_have_finite_difference_gradients() -> None:
    c = _case(3, b=1, a=2, t=12)
    unit = torch.tensor([0.02, 0.03, 0.01], dtype=F64)
    pred = c["pred"].clone().requires_grad_()

    def f(x: torch.Tensor) -> torch.Tensor:
        return (
            path_length_loss(x, c["target"], c["mask"], unit=unit, rms=0.02, scales=(1, 3))
            + endpoint_loss(x, c["target"], c["mask"], scale=0.5, scales=(2,))
            + episode_path_loss(x, c["target"], c["mask"], unit=unit)
            + increment_loss(x, c["target"], c["mask"], scale=0.5)
        )

    assert torch.autograd.gradcheck(f, (pred,), eps=1e-6, atol=1e-5)
    u = torch.randn(1, 2, 12, 3, dtype=F64, requires_grad=True)
    tgt = torch.randn(1, 2, 12, 3, dtype=F64)
    cal = torch.zeros(1, 2, 12, dtype=torch.bool)
    cal[..., :4] = True
    assert torch.autograd.gradcheck(
        lambda x: calibrated_position_loss(x, tgt, cal, ~cal), (u,), eps=1e-6, atol=1e-6
    )


def test_perturbing_one_interval_never_changes_another_intervals_terms() -> None:
    c = _case(4, b=1, a=1, t=60)
    mask = c["mask"].clone()
    mask[..., 25] = False  # a gap between frames 25 and 26: intervals end at pair 24, start at 26
    pred2 = c["pred"].clone()
    pred2[..., 30:40, :] += 5.0  # perturb inside the second part only
    for length in (1, 4, 16, None):
        a = multiscale_terms(c["pred"], c["target"], mask, length)
        b = multiscale_terms(pred2, c["target"], mask, length)
        torch.testing.assert_close(a.ids, b.ids)
        first = torch.unique(a.ids[..., :25][a.ids[..., :25] >= 0])  # chunks of pairs < 25
        changed = (a.pred_path != b.pred_path) | (a.pred_end != b.pred_end).any(-1)
        assert not bool(changed[first].any()), length
        assert bool(changed.any())
        # no chunk holds pairs on both sides of the gap
        before = set(a.ids[..., :25][a.ids[..., :25] >= 0].tolist())
        after = set(a.ids[..., 26:][a.ids[..., 26:] >= 0].tolist())
        assert not before & after
    # an interval-local loss on the first interval alone is unchanged
    only_first = mask.clone()
    only_first[..., 25:] = False
    for fn in (path_length_loss, endpoint_loss):
        torch.testing.assert_close(
            fn(c["pred"], c["target"], only_first), fn(pred2, c["target"], only_first)
        )


def test_jaw_l1_loss() -> None:
    p = torch.tensor([1.0, -2.0, 0.5, float("nan")], dtype=F64)
    t = torch.zeros(4, dtype=F64)
    m = torch.tensor([True, True, True, False])
    torch.testing.assert_close(jaw_l1_loss(p, t, m), torch.tensor(3.5 / 3, dtype=F64))
