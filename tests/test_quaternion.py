"""xyzw quaternion ops: numpy and torch give the same answers; scipy is the oracle."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from openh_kin import quaternion as Q

Backend = Callable[[np.ndarray], Any]
BACKENDS: dict[str, Backend] = {
    "numpy": lambda a: np.asarray(a, dtype=np.float64),
    "torch": lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64),
}


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


@pytest.fixture(params=sorted(BACKENDS))
def to(request: pytest.FixtureRequest) -> Backend:
    return BACKENDS[request.param]


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_quat()


def test_multiply_matches_scipy_composition(to: Backend) -> None:
    p, q = _random_quats(50, 1), _random_quats(50, 2)
    got = _np(Q.multiply(to(p), to(q)))
    ref = (Rotation.from_quat(p) * Rotation.from_quat(q)).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(got * ref, axis=-1)), 1.0, atol=1e-12)


def test_to_matrix_and_rotate_match_scipy(to: Backend) -> None:
    q = _random_quats(20, 3)
    v = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(
        _np(Q.to_matrix(to(q))), Rotation.from_quat(q).as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(
        _np(Q.rotate(to(q), to(v))), Rotation.from_quat(q).apply(v), atol=1e-12
    )


def test_inverse_and_conjugate(to: Backend) -> None:
    q = _random_quats(10, 4)
    ident = _np(Q.multiply(to(q), Q.conjugate(to(q))))
    np.testing.assert_allclose(ident, np.tile([0, 0, 0, 1.0], (10, 1)), atol=1e-12)
    scaled = to(q * 3.0)
    ident2 = _np(Q.multiply(scaled, Q.inverse(scaled)))
    np.testing.assert_allclose(ident2, np.tile([0, 0, 0, 1.0], (10, 1)), atol=1e-12)


def test_rotvec_round_trip_and_scipy(to: Backend) -> None:
    q = _random_quats(100, 5)
    rv = _np(Q.to_rotvec(to(q)))
    np.testing.assert_allclose(rv, Rotation.from_quat(q).as_rotvec(), atol=1e-10)
    back = _np(Q.from_rotvec(to(rv)))
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=-1)), 1.0, atol=1e-12)


def test_rotvec_at_identity_and_small_angles(to: Backend) -> None:
    zero = to(np.zeros((1, 3)))
    np.testing.assert_allclose(_np(Q.from_rotvec(zero)), [[0, 0, 0, 1.0]])
    np.testing.assert_allclose(_np(Q.to_rotvec(to(np.array([[0, 0, 0, 1.0]])))), [[0, 0, 0.0]])
    tiny = np.array([[1e-10, -2e-10, 3e-10]])
    np.testing.assert_allclose(_np(Q.to_rotvec(Q.from_rotvec(to(tiny)))), tiny, rtol=1e-6)


def test_all_rotations_by_pi(to: Backend) -> None:
    axes = np.eye(3)
    q = _np(Q.from_rotvec(to(np.pi * axes)))
    np.testing.assert_allclose(q[:, 3], 0.0, atol=1e-15)
    ang = _np(Q.geodesic_angle(to(np.tile([0, 0, 0, 1.0], (3, 1))), to(q)))
    np.testing.assert_allclose(ang, np.pi, atol=1e-12)


def test_geodesic_angle_sign_invariant_and_matches_scipy(to: Backend) -> None:
    p, q = _random_quats(40, 6), _random_quats(40, 7)
    a = _np(Q.geodesic_angle(to(p), to(q)))
    b = _np(Q.geodesic_angle(to(p), to(-q)))
    ref = (Rotation.from_quat(p).inv() * Rotation.from_quat(q)).magnitude()
    np.testing.assert_allclose(a, ref, atol=1e-10)
    np.testing.assert_allclose(a, b, atol=1e-12)
    # the arccos form of ALGORITHMS.md
    np.testing.assert_allclose(
        a, 2 * np.arccos(np.clip(np.abs(np.sum(p * q, -1)), 0, 1)), atol=1e-6
    )


def test_align_hemisphere_consecutive_and_reference(to: Backend) -> None:
    q = _random_quats(30, 8)
    q = np.cumsum(q * 0.05, axis=0) + np.array([0, 0, 0, 1.0])
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    flips = np.where(np.random.default_rng(1).random(30) < 0.5, -1.0, 1.0)
    noisy = q * flips[:, None]
    aligned = _np(Q.align_hemisphere(to(noisy)))
    assert np.all(np.sum(aligned[1:] * aligned[:-1], -1) >= 0)
    np.testing.assert_allclose(aligned[0], noisy[0])
    np.testing.assert_allclose(np.abs(np.sum(aligned * q, -1)), 1.0, atol=1e-12)
    ref = np.array([0, 0, 0, 1.0])
    to_ref = _np(Q.align_hemisphere(to(noisy), to(ref)))
    assert np.all(to_ref @ ref >= 0)


def test_wxyz_conversion_round_trip(to: Backend) -> None:
    q = _random_quats(5, 9)
    wxyz = _np(Q.xyzw_to_wxyz(to(q)))
    np.testing.assert_allclose(wxyz, Rotation.from_quat(q).as_quat(scalar_first=True))
    np.testing.assert_allclose(_np(Q.wxyz_to_xyzw(to(wxyz))), q)


def test_normalize_zero_stays_zero(to: Backend) -> None:
    out = _np(Q.normalize(to(np.zeros((2, 4)))))
    np.testing.assert_array_equal(out, 0.0)


def test_from_matrix_matches_scipy() -> None:
    q = _random_quats(10, 10)
    got = Q.from_matrix(Rotation.from_quat(q).as_matrix())
    assert np.all(got[:, 3] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(got * q, -1)), 1.0, atol=1e-12)


def test_torch_gradients_finite_at_identity_and_gradcheck() -> None:
    v = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    Q.from_rotvec(v).sum().backward()
    assert v.grad is not None and torch.all(torch.isfinite(v.grad))
    q = torch.tensor([[0, 0, 0, 1.0]], dtype=torch.float64, requires_grad=True)
    Q.to_rotvec(q).sum().backward()
    assert q.grad is not None and torch.all(torch.isfinite(q.grad))
    rv = torch.tensor(np.random.default_rng(2).normal(size=(4, 3)), dtype=torch.float64)
    assert torch.autograd.gradcheck(Q.from_rotvec, (rv.requires_grad_(),))
    qq = torch.tensor(_random_quats(4, 11), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(Q.to_rotvec, (qq,))
    p = torch.tensor(_random_quats(4, 12), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(Q.multiply, (p, qq))


def test_torch_keeps_dtype_and_float32() -> None:
    q = torch.tensor(_random_quats(3, 13), dtype=torch.float32)
    assert Q.multiply(q, q).dtype == torch.float32
    assert Q.to_rotvec(q).dtype == torch.float32
    assert Q.geodesic_angle(q, q).dtype == torch.float32
