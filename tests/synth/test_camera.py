from __future__ import annotations

import numpy as np
import pytest

from openh_kin.synth.camera import PinholeCamera, clip_segments_to_frustum


def test_projection_matches_intrinsic_matrix() -> None:
    cam = PinholeCamera(320, 180, 300.0, 310.0, 159.5, 90.2)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.05, -0.05, 0.05], [0.05, 0.05, 0.2], (50, 3))
    hom = pts @ cam.matrix.T
    np.testing.assert_allclose(cam.project(pts), hom[:, :2] / hom[:, 2:], rtol=1e-12)


def test_from_fov_gives_the_field_of_view_and_centre() -> None:
    cam = PinholeCamera.from_fov(320, 180, 60.0)
    assert cam.hfov_deg == pytest.approx(60.0)
    # the left and right image borders (-0.5, W - 0.5) lie at +-hfov/2
    z = 1.0
    x = np.tan(np.radians(30.0)) * z
    uv = cam.project(np.array([[-x, 0, z], [x, 0, z]]))
    np.testing.assert_allclose(uv[:, 0], [-0.5, 319.5], atol=1e-9)
    assert (cam.cx, cam.cy) == (159.5, 89.5)


def test_in_view_boundaries_and_pixel_of() -> None:
    cam = PinholeCamera(10, 6, 10.0, 10.0, 4.5, 2.5)
    z = 1.0
    inside = np.array([[(-0.5 + 1e-9 - 4.5) / 10 * z, 0.0, z], [(9.5 - 1e-9 - 4.5) / 10, 0.0, z]])
    outside = np.array([[(9.5 - 4.5) / 10, 0.0, z], [0.0, 0.0, cam.near_m / 2], [0, 0, -1.0]])
    assert cam.in_view(inside).all()
    assert not cam.in_view(outside).any()
    np.testing.assert_array_equal(
        cam.pixel_of(np.array([[0.49, 0.51], [8.6, 5.49]])), [[0, 1], [9, 5]]
    )


def test_scaled_camera_keeps_rays() -> None:
    cam = PinholeCamera.from_fov(320, 180, 60.0)
    big = cam.scaled(960, 540)
    p = np.array([[0.01, -0.02, 0.1]])
    # the same ray lands on the same relative position (pixel-centre convention)
    np.testing.assert_allclose((cam.project(p) + 0.5) * 3.0 - 0.5, big.project(p), atol=1e-9)


def test_clip_segments_matches_dense_sampling() -> None:
    cam = PinholeCamera.from_fov(64, 36, 60.0)
    planes = cam.frustum_planes()
    rng = np.random.default_rng(3)
    a = rng.uniform([-0.2, -0.2, -0.05], [0.2, 0.2, 0.2], (200, 3))
    b = rng.uniform([-0.2, -0.2, -0.05], [0.2, 0.2, 0.2], (200, 3))
    s_in, s_out = clip_segments_to_frustum(a, b, planes)
    s = np.linspace(0, 1, 2001)
    for i in range(200):
        pts = a[i] + s[:, None] * (b[i] - a[i])
        ok = cam.in_view(pts)
        if not ok.any():
            assert s_in[i] > s_out[i] or s_out[i] - s_in[i] < 1e-3
            continue
        assert s_in[i] == pytest.approx(s[ok][0], abs=1e-3)
        assert s_out[i] == pytest.approx(s[ok][-1], abs=1e-3)


def test_invalid_camera_is_refused() -> None:
    with pytest.raises(ValueError, match="fx"):
        PinholeCamera(10, 10, -1.0, 1.0, 0, 0)
    with pytest.raises(ValueError, match="hfov"):
        PinholeCamera.from_fov(10, 10, 200.0)
