"""Pinhole camera of the synthetic endoscope (or external camera), and view-frustum clipping.

Convention: camera frame ``x`` right, ``y`` down, ``z`` forward along the optical axis (OpenCV,
and the dVRK endoscope frame after hand-eye registration, which is the PSM base frame of the JHU
leaves). A point ``(X, Y, Z)`` with ``Z > 0`` projects to pixel ``(u, v) = (fx X / Z + cx,
fy Y / Z + cy)``. Pixel centres sit at integer coordinates: pixel ``(i, j)`` (column, row) covers
``[i - 0.5, i + 0.5) x [j - 0.5, j + 0.5)``, so the image spans ``[-0.5, W - 0.5) x
[-0.5, H - 0.5)`` and the pixel of a point is ``floor(u + 0.5), floor(v + 0.5)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["PinholeCamera", "clip_segments_to_frustum"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PinholeCamera:
    """An ideal pinhole camera (no distortion), intrinsics in pixels.

    Attributes:
        width: Image width ``W`` in pixels.
        height: Image height ``H`` in pixels.
        fx: Focal length along ``x``, pixels.
        fy: Focal length along ``y``, pixels.
        cx: Principal point ``x``, pixels (pixel-centre convention, see the module docstring).
        cy: Principal point ``y``, pixels.
        near_m: Near clipping distance in metres; geometry with ``Z < near_m`` is not drawn.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near_m: float = 0.005

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise ValueError(f"camera size {self.width}x{self.height} must be at least 2x2 pixels")
        if not (self.fx > 0 and self.fy > 0 and self.near_m > 0):
            raise ValueError(
                f"fx={self.fx}, fy={self.fy} and near_m={self.near_m} must all be positive"
            )

    @classmethod
    def from_fov(
        cls, width: int, height: int, hfov_deg: float, *, near_m: float = 0.005
    ) -> PinholeCamera:
        """Square-pixel camera with horizontal field of view ``hfov_deg``.

        The principal point is the image centre ``((W - 1) / 2, (H - 1) / 2)``.
        """
        if not 1.0 < hfov_deg < 179.0:
            raise ValueError(f"hfov_deg={hfov_deg} must lie in (1, 179) degrees")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0, near_m)

    @property
    def matrix(self) -> FloatArray:
        """``(3, 3)`` intrinsic matrix ``K``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view in degrees."""
        return math.degrees(2.0 * math.atan((self.width / 2.0) / self.fx))

    def project(self, points_m: NDArray[Any]) -> FloatArray:
        """Pixel coordinates ``(..., 2)`` of camera-frame points ``(..., 3)`` in metres.

        Points with ``Z <= 0`` give non-finite or meaningless values; check ``Z`` first (or use
        :meth:`in_view`). NaN inputs give NaN outputs.
        """
        p = np.asarray(points_m, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p[..., 0] / p[..., 2] + self.cx
            v = self.fy * p[..., 1] / p[..., 2] + self.cy
        return np.stack([u, v], axis=-1)

    def in_view(self, points_m: NDArray[Any]) -> NDArray[np.bool_]:
        """``(...,)`` true where a point is beyond the near plane and projects inside the image."""
        p = np.asarray(points_m, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            uv = self.project(p)
            ok = (
                (p[..., 2] >= self.near_m)
                & (uv[..., 0] >= -0.5)
                & (uv[..., 0] < self.width - 0.5)
                & (uv[..., 1] >= -0.5)
                & (uv[..., 1] < self.height - 0.5)
            )
        return np.asarray(ok & np.all(np.isfinite(p), axis=-1))

    def pixel_of(self, uv: NDArray[Any]) -> NDArray[np.int64]:
        """Integer pixel ``(col, row)`` ``(..., 2)`` containing sub-pixel points ``(..., 2)``.

        Results are clipped into the image; check :meth:`in_view` first.
        """
        q = np.floor(np.nan_to_num(np.asarray(uv, dtype=np.float64), nan=-1.0) + 0.5)
        col = np.clip(q[..., 0], 0, self.width - 1)
        row = np.clip(q[..., 1], 0, self.height - 1)
        return np.stack([col, row], axis=-1).astype(np.int64)

    def frustum_planes(self, inset_px: float = 1e-3) -> FloatArray:
        """``(5, 4)`` half-spaces ``n . X + c >= 0`` bounding the visible volume.

        Rows: near plane, then the left, right, top and bottom image borders pulled in by
        ``inset_px`` pixels (so that a point on a clipped boundary still rounds into the image,
        also after storing its coordinates as float32).
        """
        lo_u, hi_u = -0.5 + inset_px, self.width - 0.5 - inset_px
        lo_v, hi_v = -0.5 + inset_px, self.height - 0.5 - inset_px
        return np.array(
            [
                [0.0, 0.0, 1.0, -self.near_m],
                [self.fx, 0.0, self.cx - lo_u, 0.0],  # u >= lo_u
                [-self.fx, 0.0, hi_u - self.cx, 0.0],  # u <= hi_u
                [0.0, self.fy, self.cy - lo_v, 0.0],  # v >= lo_v
                [0.0, -self.fy, hi_v - self.cy, 0.0],  # v <= hi_v
            ]
        )

    def scaled(self, width: int, height: int) -> PinholeCamera:
        """The same optics resampled to ``width x height`` pixels."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            self.near_m,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready intrinsics."""
        return {
            "model": "pinhole",
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "near_m": self.near_m,
        }


def clip_segments_to_frustum(
    p0: NDArray[Any], p1: NDArray[Any], planes: NDArray[Any]
) -> tuple[FloatArray, FloatArray]:
    """Liang-Barsky clipping of 3-D segments ``p0 -> p1`` against convex half-spaces.

    Args:
        p0: ``(..., 3)`` segment starts.
        p1: ``(..., 3)`` segment ends.
        planes: ``(P, 4)`` half-spaces ``n . X + c >= 0``
            (e.g. :meth:`PinholeCamera.frustum_planes`).

    Returns:
        ``(s_in, s_out)``, each ``(...,)``: the segment parameters (``X = p0 + s (p1 - p0)``,
        ``s`` in ``[0, 1]``) where the segment enters and leaves the volume. Segments that miss the
        volume get ``s_in > s_out`` (both NaN-free).
    """
    a = np.asarray(p0, dtype=np.float64)
    b = np.asarray(p1, dtype=np.float64)
    d = b - a
    s_in = np.zeros(a.shape[:-1])
    s_out = np.ones(a.shape[:-1])
    for n0, n1, n2, c in np.asarray(planes, dtype=np.float64):
        fa = a[..., 0] * n0 + a[..., 1] * n1 + a[..., 2] * n2 + c  # value at s = 0
        fd = d[..., 0] * n0 + d[..., 1] * n1 + d[..., 2] * n2  # slope in s
        with np.errstate(divide="ignore", invalid="ignore"):
            s_cross = -fa / fd
        entering = fd > 0  # inside for s >= s_cross
        leaving = fd < 0  # inside for s <= s_cross
        parallel_out = (fd == 0) & (fa < 0)
        s_in = np.where(entering, np.maximum(s_in, s_cross), s_in)
        s_out = np.where(leaving, np.minimum(s_out, s_cross), s_out)
        s_in = np.where(parallel_out, 2.0, s_in)
        s_out = np.where(parallel_out, -1.0, s_out)
    return s_in, s_out
