"""openh_kin.models.visual: Gaussian pooling, missing landmarks, attention, gradients, padding."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from openh_kin.models.visual import VisualConfig, VisualFeatureNet, gaussian_pool, grid_centres


def _inputs(n: int = 5, h: int = 4, w: int = 6, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(n, h, w, 128, generator=g)
    lm = torch.rand(n, 2, 6, 2, generator=g) * 1.2 - 0.1  # some outside [0, 1]: clipped
    av = torch.rand(n, 2, 6, generator=g) > 0.3
    lm = torch.where(av[..., None], lm, torch.tensor(float("nan")))
    return feats, lm, av


def test_gaussian_pool_equals_the_formula() -> None:
    rng = np.random.default_rng(0)
    hh, ww, d, sigma = 3, 5, 7, 0.13
    spatial = rng.standard_normal((2, hh * ww, d))
    pts = rng.uniform(-0.2, 1.2, (2, 4, 2))
    got, alpha = gaussian_pool(
        torch.from_numpy(spatial),
        grid_centres(hh, ww, dtype=torch.float64),
        torch.from_numpy(pts),
        sigma,
    )
    for n in range(2):
        for k in range(4):
            lx, ly = np.clip(pts[n, k], 0, 1)
            logits = np.empty(hh * ww)
            for r in range(hh):
                for c in range(ww):
                    ux, uy = (c + 0.5) / ww, (r + 0.5) / hh
                    logits[r * ww + c] = -((ux - lx) ** 2 + (uy - ly) ** 2) / (2 * sigma**2)
            wts = np.exp(logits - logits.max())
            wts /= wts.sum()
            np.testing.assert_allclose(alpha[n, k].numpy(), wts, rtol=1e-10)
            np.testing.assert_allclose(got[n, k].numpy(), wts @ spatial[n], rtol=1e-10)


def test_missing_landmarks_give_g_and_attention_sums_to_one() -> None:
    torch.manual_seed(0)
    net = VisualFeatureNet()
    feats, lm, av = _inputs()
    out = net(feats, lm, av)
    assert out.x_app.shape == (5, 2, 128) and out.local.shape == (5, 2, 6, 128)
    assert out.attention.shape == (5, 2, 24)
    torch.testing.assert_close(out.attention.sum(-1), torch.ones(5, 2))
    miss = ~av
    assert miss.any()
    g = out.g[:, :, None, :].expand_as(out.local)
    assert torch.equal(out.local[miss], g[miss])
    assert not torch.equal(out.local[av], g[av])
    # the two arms have their own attention maps
    assert not torch.allclose(out.attention[:, 0], out.attention[:, 1])
    torch.testing.assert_close(out.quat_xyzw.norm(dim=-1), torch.ones(5, 2))


def test_missing_landmark_coordinates_do_not_matter() -> None:
    torch.manual_seed(1)
    net = VisualFeatureNet(VisualConfig(sigma=0.1)).eval()  # no appearance dropout
    feats, lm, av = _inputs(seed=2)
    other = torch.where(av[..., None], lm, torch.tensor(0.7))
    a = net(feats, lm, av)
    b = net(feats, other, av)
    assert torch.equal(a.x_app, b.x_app) and torch.isfinite(a.x_app).all()


def test_gradients_reach_the_convolutions_not_the_frozen_backbone() -> None:
    pytest.importorskip("transformers", reason="the dinov3 backbone needs openh-kin[vision]")
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    from openh_kin.features import gaussian_projection, make_backbone

    torch.manual_seed(0)
    cfg = DINOv3ViTConfig(
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=16,
        image_size=32,
    )
    bb = make_backbone("dinov3", model=DINOv3ViTModel(cfg), image_size=(32, 64))
    proj = gaussian_projection(bb.dim, 0)
    net = VisualFeatureNet()
    frames = torch.randint(0, 256, (3, 32, 64, 3), dtype=torch.uint8)
    feats = bb(frames) @ proj
    _, lm, av = _inputs(n=3, h=2, w=4)
    out = net(feats, lm, av)
    loss = out.position.square().sum() + out.jaw.square().sum() + out.quat_xyzw[..., 0].sum()
    loss.backward()
    for conv in (net.conv1, net.conv2, net.attention):
        assert conv.weight.grad is not None and conv.weight.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in bb.parameters())


def test_padded_batch_matches_unpadded_frames() -> None:
    torch.manual_seed(3)
    net = VisualFeatureNet().eval()  # no appearance dropout
    feats, lm, av = _inputs(n=6, seed=4)
    # batch of 2 sequences, lengths 4 and 2, padded to 4
    fb = torch.zeros(2, 4, 4, 6, 128)
    lb = torch.full((2, 4, 2, 6, 2), float("nan"))
    ab = torch.zeros(2, 4, 2, 6, dtype=torch.bool)
    mask = torch.tensor([[True] * 4, [True, True, False, False]])
    fb[0], lb[0], ab[0] = feats[:4], lm[:4], av[:4]
    fb[1, :2], lb[1, :2], ab[1, :2] = feats[4:], lm[4:], av[4:]
    fb[1, 2:] = float("nan")  # whatever lies in padding must not leak
    out = net(fb, lb, ab, frame_mask=mask)
    ref = net(feats, lm, av)
    torch.testing.assert_close(out.x_app[0], ref.x_app[:4])
    torch.testing.assert_close(out.x_app[1, :2], ref.x_app[4:])
    assert torch.equal(out.x_app[1, 2:], torch.zeros(2, 2, 128))
    loss = (out.position.square().sum(-1) * mask[..., None]).sum()
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_matrix_to_quaternion_matches_scipy() -> None:
    from scipy.spatial.transform import Rotation

    from openh_kin.models.visual import matrix_to_quat_xyzw

    rot = Rotation.random(500, random_state=0)
    # include the branch edges: half turns about each axis and the identity
    extra = Rotation.from_rotvec(np.pi * np.eye(3))
    mats = np.concatenate([rot.as_matrix(), extra.as_matrix(), np.eye(3)[None]])
    want = Rotation.from_matrix(mats).as_quat()
    got = matrix_to_quat_xyzw(torch.from_numpy(mats)).numpy()
    np.testing.assert_allclose(np.abs((got * want).sum(-1)), 1.0, atol=1e-9)


def test_rotation_6d_gives_rotations_and_gram_schmidt() -> None:
    from openh_kin.models.visual import rotation_6d_to_matrix

    d6 = torch.randn(50, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    m = rotation_6d_to_matrix(d6)
    torch.testing.assert_close(
        m.transpose(-1, -2) @ m, torch.eye(3, dtype=torch.float64).expand(50, 3, 3)
    )
    torch.testing.assert_close(torch.det(m), torch.ones(50, dtype=torch.float64))
    a = d6[:, :3].numpy()
    np.testing.assert_allclose(m[..., 0].numpy(), a / np.linalg.norm(a, axis=-1, keepdims=True))
    # the second column lies in the plane of the two halves
    b = d6[:, 3:].numpy()
    normal = np.cross(a, b)
    np.testing.assert_allclose((m[..., 1].numpy() * normal).sum(-1), 0.0, atol=1e-12)


@pytest.mark.parametrize("head", ["6d", "quaternion"])
def test_orientation_heads_give_unit_quaternions_with_gradients(head: str) -> None:
    torch.manual_seed(0)
    net = VisualFeatureNet(VisualConfig(orientation_head=head))
    assert net.regressors[0][-1].out_features == (10 if head == "6d" else 8)
    feats, lm, av = _inputs()
    out = net(feats, lm, av)
    torch.testing.assert_close(out.quat_xyzw.norm(dim=-1), torch.ones(5, 2))
    out.quat_xyzw[..., 0].sum().backward()
    assert net.regressors[1][-1].weight.grad is not None
    assert net.regressors[1][-1].weight.grad.abs().sum() > 0


def test_coordinate_scale_scales_only_the_fusion_coordinates() -> None:
    from openh_kin.errors import ArgumentError

    feats, lm, av = _inputs()
    torch.manual_seed(0)
    a = VisualFeatureNet(VisualConfig(coord_scale=1.0)).eval()
    torch.manual_seed(0)
    b = VisualFeatureNet(VisualConfig(coord_scale=4.0)).eval()
    with torch.no_grad():  # fold the factor into b's first fusion weights: same outputs
        k = 6
        cols = slice(128 * (1 + k), 128 * (1 + k) + 2 * k)
        b.fuse[0].weight[:, cols] /= 4.0
    torch.testing.assert_close(a(feats, lm, av).x_app, b(feats, lm, av).x_app)
    with pytest.raises(ArgumentError):
        VisualFeatureNet(VisualConfig(orientation_head="euler"))
    with pytest.raises(ArgumentError):
        VisualFeatureNet(VisualConfig(input_dropout=1.0))


def test_appearance_dropout_only_acts_in_training() -> None:
    feats, lm, av = _inputs()
    torch.manual_seed(0)
    plain = VisualFeatureNet(VisualConfig(appearance_dropout=0.0))
    torch.manual_seed(0)
    drop = VisualFeatureNet(VisualConfig(appearance_dropout=0.5, input_dropout=0.2))
    drop.eval()
    torch.testing.assert_close(drop(feats, lm, av).x_app, plain(feats, lm, av).x_app)
    drop.train()
    torch.manual_seed(1)
    out = drop(feats, lm, av)
    # a dropped arm-frame's x^app is f_fuse of zeros, coordinates and availability only
    with torch.no_grad():
        k = 6
        c = torch.where(av[..., None], (lm - 0.5) * drop.config.coord_scale, torch.zeros(()))
        z = torch.cat([torch.zeros(5, 2, 128 * (1 + k)), c.flatten(2), av.float()], dim=-1)
        only_landmarks = drop.fuse(z)
    dropped = torch.isclose(out.x_app, only_landmarks, atol=1e-6).all(-1)
    assert dropped.any() and not dropped.all()
