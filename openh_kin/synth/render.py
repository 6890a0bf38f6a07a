"""A small numpy z-buffer renderer for synthetic endoscope frames.

The scene is a static textured tissue surface (seeded multi-octave value noise mapped through a
per-leaf palette, with vessels and wet highlights) at a known depth, lit by a light whose gain
and centre drift slowly, and two instruments. Each instrument is four parts, each a tapered
cylinder between two 3-D points: shaft (RCM to wrist, flat ends), wrist (round at the shaft
end, flat at the hinge) and the left and right jaws (flat at the base, round at the tip). The
shaft is black, the wrist and right jaw bare metal, the left jaw blue-anodised (the cue that
tells the mirror-symmetric jaws apart). A
part covers the pixels within its projected radius ``max(fx r / z, min_half_width_px)`` of its
projected axis segment; its depth there is the
perspective-correct axis depth minus the cylinder's bulge. Parts are z-tested against the
tissue depth and each other, so occlusion between instruments is exact per pixel.

Outputs per frame: RGB ``(H, W, 3)`` uint8, labels ``(H, W)`` uint8 (0 background,
``1 + 4 a + part`` for arm ``a`` in ``ARMS`` order and part in :data:`PART_NAMES`) and instrument
depth ``(H, W)`` float32 metres (0 where no instrument is drawn). Colours use OpenCV only for
the background texture; labels and depth are pure numpy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.synth.camera import PinholeCamera
from openh_kin.synth.kinematics import InstrumentModel

__all__ = [
    "LABEL_NAMES",
    "PART_NAMES",
    "ArmPose",
    "Renderer",
    "SceneStyle",
    "part_label",
]

PART_NAMES: tuple[str, ...] = ("shaft", "wrist", "left_gripper", "right_gripper")
"""Instrument parts, in label order within an arm."""

LABEL_NAMES: tuple[str, ...] = (
    "background",
    *(f"{arm}_{part}" for arm in ("psm1", "psm2") for part in PART_NAMES),
)
"""Name of each label id ``0..8``."""

RGB = tuple[float, float, float]


def part_label(arm: int, part: int) -> int:
    """Label id of ``part`` (index into :data:`PART_NAMES`) of arm ``arm`` (0 PSM1, 1 PSM2)."""
    return 1 + 4 * arm + part


@dataclass(frozen=True)
class SceneStyle:
    """Appearance of a leaf's scenes.

    Attributes:
        tissue_dark: RGB (0-255) of the darkest tissue.
        tissue_light: RGB of the lightest tissue.
        vessel: RGB of vessels / dark structures.
        n_vessels: Number of vessel curves per scene.
        pattern: ``"organic"`` (noise), ``"rings"`` (airway-like cartilage rings) or ``"pad"``
            (a flat training pad with a grid).
        char_spots: Number of dark cautery char spots.
        specular: Strength of wet highlights on tissue (0-1).
        scene_depth_m: Range of the tissue surface depth (its mean and tilt are drawn in it).
        light_drift: Relative amplitude of the slow illumination drift.
        light_period_s: Range of the drift period in seconds.
        vignette: Relative width of the light spot (larger is flatter).
        noise_sigma: Sensor noise standard deviation (0-255 units).
        shaft_rgb: Shaft colour.
        metal_rgb: Wrist and right-jaw colour.
        left_jaw_rgb: Left-jaw colour: the synthetic instrument's left jaw (tool ``+x`` side)
            is blue-anodised, an asymmetric cue that tells the jaws apart in the image (the
            geometry of the two jaws is mirror-symmetric).
    """

    tissue_dark: RGB = (110.0, 30.0, 35.0)
    tissue_light: RGB = (215.0, 110.0, 105.0)
    vessel: RGB = (90.0, 10.0, 25.0)
    n_vessels: int = 6
    pattern: str = "organic"
    char_spots: int = 0
    specular: float = 0.5
    scene_depth_m: tuple[float, float] = (0.16, 0.22)
    light_drift: float = 0.08
    light_period_s: tuple[float, float] = (6.0, 16.0)
    vignette: float = 0.9
    noise_sigma: float = 2.0
    shaft_rgb: RGB = (38.0, 38.0, 42.0)
    metal_rgb: RGB = (175.0, 175.0, 182.0)
    left_jaw_rgb: RGB = (135.0, 165.0, 220.0)

    def __post_init__(self) -> None:
        if self.pattern not in ("organic", "rings", "pad"):
            raise ValueError(f"pattern={self.pattern!r} must be 'organic', 'rings' or 'pad'")


@dataclass(frozen=True)
class ArmPose:
    """Geometry of one instrument in one frame, camera frame, metres.

    Attributes:
        rcm_m: ``(3,)`` remote centre of motion.
        wrist_m: ``(3,)`` wrist pitch axis point.
        hinge_m: ``(3,)`` jaw hinge.
        jaw_bases_m: ``(2, 3)`` left and right jaw axis starts.
        jaw_tips_m: ``(2, 3)`` left and right jaw tips.
    """

    rcm_m: NDArray[np.float64]
    wrist_m: NDArray[np.float64]
    hinge_m: NDArray[np.float64]
    jaw_bases_m: NDArray[np.float64]
    jaw_tips_m: NDArray[np.float64]


def _value_noise(rng: np.random.Generator, h: int, w: int, octaves: Sequence[int]) -> Any:
    """Sum of bicubically upsampled random grids, roughly in [0, 1], shape ``(h, w)``."""
    import cv2

    out = np.zeros((h, w), dtype=np.float32)
    total = 0.0
    for i, cells in enumerate(octaves):
        gw = max(2, cells)
        gh = max(2, round(cells * h / w))
        grid = rng.random((gh + 1, gw + 1)).astype(np.float32)
        amp = 0.5**i
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
    out /= total
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def _smooth_polyline(pts: Any, sigma: float) -> Any:
    """Gaussian-smooth a ``(N, 2)`` polyline along its length (ends kept in place)."""
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(pts, sigma, axis=0, mode="nearest")


@dataclass
class _Frame:
    rgb: Any
    zbuf: Any
    labels: Any
    depth: Any


@dataclass
class Renderer:
    """Renders frames of one episode: the background is built once, instruments per frame.

    Args:
        camera: The camera.
        style: Scene appearance.
        rng: Generator for the scene (texture, depth, light, noise); consumed at construction.
        instrument: Instrument dimensions (radii).
        fps: Frame rate, for the illumination drift period.
        min_half_width_px: Smallest drawn half-width of a part, pixels (keeps thin jaws visible
            at low resolution and guarantees that points on a visible axis fall on their part).
    """

    camera: PinholeCamera
    style: SceneStyle
    rng: np.random.Generator
    instrument: InstrumentModel = field(default_factory=InstrumentModel)
    fps: float = 30.0
    min_half_width_px: float = 0.75

    def __post_init__(self) -> None:
        cam, st, rng = self.camera, self.style, self.rng
        h, w = cam.height, cam.width
        self._xs = np.arange(w, dtype=np.float32)
        self._ys = np.arange(h, dtype=np.float32)
        self._scratch = np.zeros((h, w), dtype=np.uint8)
        self.scene_depth_m = self._make_depth(rng)
        self.albedo = self._make_texture(rng)
        # endoscope light at the camera: irradiance falls off with depth
        ref = float(np.median(self.scene_depth_m))
        falloff = np.clip((ref / self.scene_depth_m) ** 2, 0.6, 1.5)
        self.albedo *= falloff[:, :, None]
        self._phase = rng.uniform(0.0, 2.0 * math.pi, 4)
        self._period = rng.uniform(st.light_period_s[0], st.light_period_s[1], 2)
        tint = (1.0 + rng.uniform(-0.03, 0.03, 3)).astype(np.float32)
        self.albedo *= tint[None, None, :]
        self._noise = [
            rng.standard_normal((h, w, 1), dtype=np.float32) * np.float32(st.noise_sigma)
            for _ in range(4)
        ]
        tone = np.float32(rng.uniform(0.9, 1.1))
        self._shaft = np.asarray(st.shaft_rgb, dtype=np.float32) * tone * tint
        self._metal = np.asarray(st.metal_rgb, dtype=np.float32) * tone * tint
        self._left_jaw = np.asarray(st.left_jaw_rgb, dtype=np.float32) * tone * tint

    # -- scene -------------------------------------------------------------------------------
    def _make_depth(self, rng: np.random.Generator) -> Any:
        cam, st = self.camera, self.style
        lo, hi = st.scene_depth_m
        mean = rng.uniform(lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo))
        gx, gy = rng.uniform(-0.2, 0.2, 2) * (hi - lo)
        u = (self._xs - cam.cx) / cam.width
        v = (self._ys - cam.cy) / cam.height
        bumps = _value_noise(rng, cam.height, cam.width, (3, 6)) - 0.5
        depth = mean + gx * u[None, :] + gy * v[:, None] + 0.3 * (hi - lo) * bumps
        return np.clip(depth, lo, hi).astype(np.float32)

    def _make_texture(self, rng: np.random.Generator) -> Any:
        import cv2

        cam, st = self.camera, self.style
        h, w = cam.height, cam.width
        n = _value_noise(rng, h, w, (4, 8, 16, 32, 64))
        if st.pattern == "rings":
            ang = rng.uniform(-0.4, 0.4)
            coord = self._xs[None, :] * math.cos(ang) + self._ys[:, None] * math.sin(ang)
            rings = 0.5 + 0.5 * np.sin(2 * math.pi * coord / (w / rng.uniform(4.0, 7.0)))
            n = 0.55 * n + 0.45 * rings.astype(np.float32)
        elif st.pattern == "pad":
            step = w / rng.uniform(8.0, 12.0)
            grid = (np.mod(self._xs[None, :], step) < 1.0) | (np.mod(self._ys[:, None], step) < 1.0)
            n = 0.7 + 0.3 * n - 0.25 * grid.astype(np.float32)
        dark = np.asarray(st.tissue_dark, dtype=np.float32)
        light = np.asarray(st.tissue_light, dtype=np.float32)
        img = dark[None, None, :] + n[:, :, None] * (light - dark)[None, None, :]
        if st.n_vessels:
            mask = np.zeros((h, w), dtype=np.float32)
            for _ in range(st.n_vessels):
                k = int(rng.integers(4, 9))
                ctrl = np.cumsum(rng.normal(0.0, w / 6.0, (k, 2)), axis=0)
                ctrl += rng.uniform(0, 1, 2) * np.array([w, h]) - ctrl.mean(axis=0)
                fine = np.linspace(0.0, k - 1.0, 12 * k)
                pts = np.stack(
                    [np.interp(fine, np.arange(k), ctrl[:, i]) for i in range(2)], axis=1
                )
                pts = _smooth_polyline(pts, 6.0)
                thick = max(1, round(rng.uniform(0.004, 0.012) * w))
                cv2.polylines(
                    mask, [pts.astype(np.int32).reshape(-1, 1, 2)], False, 1.0, thick, cv2.LINE_AA
                )
            mask = np.asarray(cv2.GaussianBlur(mask, (0, 0), max(0.6, w / 320.0)), np.float32)
            vessel = np.asarray(st.vessel, dtype=np.float32)
            a = np.clip(mask, 0.0, 1.0)[:, :, None] * 0.7
            img = img * (1 - a) + vessel[None, None, :] * a
        for _ in range(st.char_spots):
            c = (rng.uniform(0, w), rng.uniform(0, h))
            r = rng.uniform(0.01, 0.04) * w
            yy, xx = self._ys[:, None] - c[1], self._xs[None, :] - c[0]
            a = np.exp(-(xx * xx + yy * yy) / (2 * r * r))[:, :, None] * 0.8
            img = img * (1 - a) + np.float32(25.0) * a
        if st.specular > 0:
            spec = _value_noise(rng, h, w, (24, 48))
            spec = np.clip((spec - 0.82) / 0.18, 0.0, 1.0) ** 2 * (255.0 * st.specular)
            img = img + spec[:, :, None]
        return np.clip(img, 0, 255).astype(np.float32)

    def illumination(self, t_s: float) -> Any:
        """``(H, W)`` light gain at time ``t_s``.

        A separable light spot whose centre and brightness drift slowly; the colour tint is
        folded into the albedo.
        """
        cam, st = self.camera, self.style
        ph, per = self._phase, self._period
        g = 1.0 + st.light_drift * math.sin(2 * math.pi * t_s / per[0] + ph[0])
        cx = cam.width * (0.5 + 0.15 * math.sin(2 * math.pi * t_s / per[1] + ph[1]))
        cy = cam.height * (0.5 + 0.15 * math.sin(2 * math.pi * t_s / per[1] + ph[2]))
        sx = st.vignette * cam.width
        sy = st.vignette * cam.width
        gx = np.exp(-((self._xs - cx) ** 2) / (2 * sx * sx)).astype(np.float32)
        gy = np.exp(-((self._ys - cy) ** 2) / (2 * sy * sy)).astype(np.float32)
        return (np.float32(g * 1.15) * gy)[:, None] * gx[None, :]

    # -- instruments ---------------------------------------------------------------------------
    def render(
        self, poses: Sequence[ArmPose | None], t_s: float, frame_number: int = 0
    ) -> tuple[Any, Any, Any]:
        """Render one frame.

        Args:
            poses: One :class:`ArmPose` per arm in ``ARMS`` order (``None`` hides an arm).
            t_s: Time for the illumination drift, seconds.
            frame_number: Selects the sensor-noise pattern.

        Returns:
            ``(rgb (H, W, 3) uint8, labels (H, W) uint8, instrument_depth_m (H, W) float32)``.
        """
        h, w = self.camera.height, self.camera.width
        fr = _Frame(
            rgb=self.albedo.copy(),
            zbuf=self.scene_depth_m.copy(),
            labels=np.zeros((h, w), dtype=np.uint8),
            depth=np.zeros((h, w), dtype=np.float32),
        )
        ins = self.instrument
        for arm, pose in enumerate(poses):
            if pose is None:
                continue
            rj0, rj1 = ins.jaw_radius_base_m, ins.jaw_radius_tip_m
            parts = (
                (pose.rcm_m, pose.wrist_m, ins.shaft_radius_m, ins.shaft_radius_m, (False, False)),
                (pose.wrist_m, pose.hinge_m, ins.wrist_radius_m, ins.wrist_radius_m, (True, False)),
                (pose.jaw_bases_m[0], pose.jaw_tips_m[0], rj0, rj1, (False, True)),
                (pose.jaw_bases_m[1], pose.jaw_tips_m[1], rj0, rj1, (False, True)),
            )
            for part, (a, b, ra, rb, caps) in enumerate(parts):
                color = (self._shaft, self._metal, self._left_jaw, self._metal)[part]
                self._draw(fr, a, b, ra, rb, caps, part_label(arm, part), color)
        out = fr.rgb
        out *= self.illumination(t_s)[:, :, None]
        out += self._noise[frame_number % len(self._noise)]
        np.clip(out, 0.0, 255.0, out=out)
        return out.astype(np.uint8), fr.labels, fr.depth

    def _candidates(
        self,
        ax: float,
        ay: float,
        bx: float,
        by: float,
        ha: float,
        hb: float,
        caps: tuple[bool, bool],
    ) -> tuple[Any, Any]:
        """Pixels ``(rows, cols)`` that may lie on a part: its projected outline grown by 1 px.

        The projected half-width is linear in the screen parameter along the axis (perspective
        makes ``1 / z`` linear there), so the trapezoid with end half-widths ``ha``, ``hb`` (plus
        discs at rounded ends) contains the part; the exact test follows in :meth:`_draw`.
        """
        import cv2

        cam = self.camera
        dx, dy = bx - ax, by - ay
        length = math.hypot(dx, dy)
        if length > 1e-9:
            ux, uy = dx / length, dy / length
        else:
            ux, uy = 1.0, 0.0
        nx, ny = -uy, ux
        ga, gb = ha + 1.0, hb + 1.0
        lim = 1e6
        corners = np.array(
            [
                [ax - ux + nx * ga, ay - uy + ny * ga],
                [bx + ux + nx * gb, by + uy + ny * gb],
                [bx + ux - nx * gb, by + uy - ny * gb],
                [ax - ux - nx * ga, ay - uy - ny * ga],
            ]
        )
        ca, cb = ga + 2.0, gb + 2.0  # disc radius g + 1 px, plus rounding
        x0 = max(0, math.floor(min(corners[:, 0].min(), ax - ca, bx - cb)) - 1)
        x1 = min(cam.width, math.ceil(max(corners[:, 0].max(), ax + ca, bx + cb)) + 2)
        y0 = max(0, math.floor(min(corners[:, 1].min(), ay - ca, by - cb)) - 1)
        y1 = min(cam.height, math.ceil(max(corners[:, 1].max(), ay + ca, by + cb)) + 2)
        if x0 >= x1 or y0 >= y1:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        scratch = self._scratch
        sub = scratch[y0:y1, x0:x1]
        pts = np.clip(np.round(corners * 16.0), -lim, lim).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillConvexPoly(scratch, pts, 1, lineType=cv2.LINE_8, shift=4)
        for use, cx, cy, g in ((caps[0], ax, ay, ga), (caps[1], bx, by, gb)):
            if use and abs(cx) < lim and abs(cy) < lim:
                cv2.circle(
                    scratch,
                    (round(cx * 16), round(cy * 16)),
                    round(g * 16) + 16,
                    1,
                    -1,
                    lineType=cv2.LINE_8,
                    shift=4,
                )
        rr, cc = np.nonzero(sub)
        sub[...] = 0  # everything drawn lies inside the box
        return rr + y0, cc + x0

    def _draw(
        self,
        fr: _Frame,
        a3: NDArray[np.float64],
        b3: NDArray[np.float64],
        ra: float,
        rb: float,
        caps: tuple[bool, bool],
        label: int,
        color: Any,
    ) -> None:
        cam = self.camera
        near = cam.near_m
        za, zb = float(a3[2]), float(b3[2])
        if za < near and zb < near:
            return
        if za < near or zb < near:  # clip the axis at the near plane (radius interpolated)
            s = (near - za) / (zb - za)
            cut = a3 + s * (b3 - a3)
            rc = ra + s * (rb - ra)
            if za < near:
                a3, ra, za = cut, rc, near
                caps = (False, caps[1])
            else:
                b3, rb, zb = cut, rc, near
                caps = (caps[0], False)
        fx = cam.fx
        ax, ay = fx * a3[0] / za + cam.cx, cam.fy * a3[1] / za + cam.cy
        bx, by = fx * b3[0] / zb + cam.cx, cam.fy * b3[1] / zb + cam.cy
        ha = max(fx * ra / za, self.min_half_width_px)
        hb = max(fx * rb / zb, self.min_half_width_px)
        dx, dy = bx - ax, by - ay
        l2 = dx * dx + dy * dy
        kx, ky = (dx / l2, dy / l2) if l2 > 1e-12 else (0.0, 0.0)
        rr, cc = self._candidates(ax, ay, bx, by, ha, hb, caps)
        if rr.size == 0:
            return
        rxs = cc.astype(np.float32) - np.float32(ax)
        rys = rr.astype(np.float32) - np.float32(ay)
        s = rxs * np.float32(kx) + rys * np.float32(ky)
        sc0 = np.clip(s, 0.0, 1.0)
        ex = rxs - sc0 * np.float32(dx)
        ey = rys - sc0 * np.float32(dy)
        dist = np.sqrt(ex * ex + ey * ey)
        keep = np.ones(s.shape, dtype=bool)
        if not caps[0]:
            keep &= s >= 0.0
        if not caps[1]:
            keep &= s <= 1.0
        if not keep.all():
            s, dist, rr, cc = s[keep], dist[keep], rr[keep], cc[keep]
        idx = rr.astype(np.int64) * cam.width + cc
        sc = np.clip(s, 0.0, 1.0)
        inv_z = (1.0 - sc) * np.float32(1.0 / za) + sc * np.float32(1.0 / zb)
        z_axis = 1.0 / inv_z
        t3 = sc * np.float32(1.0 / zb) * z_axis  # 3-D parameter along the axis
        r3 = np.float32(ra) + t3 * np.float32(rb - ra)
        half = np.maximum(np.float32(fx) * r3 * inv_z, np.float32(self.min_half_width_px))
        q = dist / half
        inside = q <= 1.0
        bulge = np.sqrt(np.clip(1.0 - q * q, 0.0, 1.0))
        z = z_axis - r3 * bulge
        zflat = fr.zbuf.reshape(-1)
        win = inside & (z < zflat[idx])
        if not win.any():
            return
        wi = idx[win]
        zw = z[win]
        bw = bulge[win]
        zflat[wi] = zw
        fr.labels.reshape(-1)[wi] = label
        fr.depth.reshape(-1)[wi] = zw
        shade = 0.3 + 0.7 * bw
        spec = (bw**24) * np.float32(120.0)
        fr.rgb.reshape(-1, 3)[wi] = color[None, :] * shade[:, None] + spec[:, None]
