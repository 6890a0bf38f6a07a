from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openh_kin.synth import GroundTruth, Manifest, make_cohort
from openh_kin.synth.camera import PinholeCamera
from openh_kin.synth.ground_truth import landmark_visibility, landmarks_3d
from openh_kin.synth.kinematics import InstrumentModel, instrument_geometry
from openh_kin.synth.render import ArmPose, Renderer, SceneStyle, part_label

INS = InstrumentModel()


@pytest.fixture(scope="module")
def main_cohort(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Manifest]:
    """Main cohort: 4 episodes (2/1/1 over the leaves), gaps in about half of them."""
    out = tmp_path_factory.mktemp("synth_main")
    m = make_cohort(
        out, "main", episodes=4, seed=11, gap_share=0.5, resolution=(96, 54),
        episode_frames=(30, 44), codec="mpeg4",
    )  # fmt: skip
    return out, m


def _gt_files(main_cohort: tuple[Path, Manifest]) -> list[Path]:
    out, m = main_cohort
    return [out / lf["ground_truth"] for lf in m.leaves]


def _project(cam: PinholeCamera, p: np.ndarray) -> np.ndarray:
    hom = p @ cam.matrix.T  # independent of PinholeCamera.project
    return hom[..., :2] / hom[..., 2:]


def _visible_mask(cam: PinholeCamera, p: np.ndarray) -> np.ndarray:
    uv = _project(cam, p)
    return (
        (p[..., 2] >= cam.near_m)
        & (uv[..., 0] >= -0.5)
        & (uv[..., 0] < cam.width - 0.5)
        & (uv[..., 1] >= -0.5)
        & (uv[..., 1] < cam.height - 0.5)
    )


def test_saved_landmarks_equal_projection_of_saved_geometry(
    main_cohort: tuple[Path, Manifest],
) -> None:
    n_checked = 0
    for path in _gt_files(main_cohort):
        with GroundTruth(path) as gt:
            cam = gt.camera
            for ep in gt:
                # the pixel landmarks are the projection of the 3-D landmarks
                ok = ep.in_view
                np.testing.assert_allclose(
                    ep.landmarks_px[ok], _project(cam, ep.landmarks_cam_m[ok]), atol=2e-3
                )
                assert np.isnan(ep.landmarks_px[~ok]).all()
                # part landmarks: midpoints of the saved geometry
                np.testing.assert_allclose(
                    ep.landmarks_cam_m[..., 3, :][ok[..., 3]],
                    ((ep.wrist_cam_m + ep.hinge_cam_m) / 2)[ok[..., 3]],
                    atol=1e-12,
                )
                for k, side in ((4, 0), (5, 1)):
                    mid = (ep.jaw_bases_cam_m[:, :, side] + ep.jaw_tips_cam_m[:, :, side]) / 2
                    np.testing.assert_allclose(
                        ep.landmarks_cam_m[..., k, :][ok[..., k]], mid[ok[..., k]], atol=1e-12
                    )
                # axis landmarks against dense sampling of the RCM-wrist-hinge-tip polyline
                s = np.linspace(0.0, 1.0, 4001)[:, None]
                for t in range(0, ep.n_frames, 7):
                    for a in range(2):
                        nodes = [
                            ep.rcm_cam_m[a],
                            ep.wrist_cam_m[t, a],
                            ep.hinge_cam_m[t, a],
                            ep.jaw_tips_cam_m[t, a].mean(axis=0),
                        ]
                        segs = [nodes[i] + s * (nodes[i + 1] - nodes[i]) for i in range(3)]
                        vis = [_visible_mask(cam, g) for g in segs]
                        pts = np.concatenate([g[v] for g, v in zip(segs, vis, strict=True)])
                        if pts.shape[0] == 0:
                            assert not ep.in_view[t, a, :3].any()
                            continue
                        entry_px = _project(cam, ep.landmarks_cam_m[t, a, 2])
                        distal_px = _project(cam, ep.landmarks_cam_m[t, a, 1])
                        np.testing.assert_allclose(entry_px, _project(cam, pts[0]), atol=0.3)
                        np.testing.assert_allclose(distal_px, _project(cam, pts[-1]), atol=0.3)
                        # centroid: arc-length midpoint of the visible shaft + wrist
                        body = [g[v] for g, v in zip(segs[:2], vis[:2], strict=True)]
                        lens = [
                            np.linalg.norm(nodes[i + 1] - nodes[i]) * v.mean()
                            for i, v in enumerate(vis[:2])
                        ]
                        if sum(lens) > 0:
                            half = sum(lens) / 2
                            i = 0 if half <= lens[0] else 1
                            frac = (half if i == 0 else half - lens[0]) / lens[i]
                            want = body[i][min(int(frac * len(body[i])), len(body[i]) - 1)]
                            np.testing.assert_allclose(
                                _project(cam, ep.landmarks_cam_m[t, a, 0]),
                                _project(cam, want),
                                atol=0.5,
                            )
                        n_checked += 1
    assert n_checked > 20


def test_visible_landmarks_lie_in_their_rendered_masks(
    main_cohort: tuple[Path, Manifest],
) -> None:
    counts = np.zeros(6, dtype=int)
    for path in _gt_files(main_cohort):
        with GroundTruth(path) as gt:
            cam = gt.camera
            for ep in gt:
                labels = gt.labels(ep.episode_index)
                px = np.floor(np.nan_to_num(ep.landmarks_px, nan=-9) + 0.5).astype(int)
                for t, a, k in zip(*np.nonzero(ep.visible), strict=True):
                    col, row = px[t, a, k]
                    assert 0 <= col < cam.width and 0 <= row < cam.height
                    lab = int(labels[t, row, col])
                    own_arm = {part_label(a, p) for p in range(4)}
                    if k in (0, 2):  # centroid and entry lie on the shaft or wrist
                        assert lab in own_arm, (path, ep.episode_index, t, a, k, lab)
                    elif k >= 3:  # wrist, left and right gripper: their own part
                        assert lab == part_label(a, k - 2), (path, ep.episode_index, t, a, k, lab)
                    counts[k] += 1
    assert np.all(counts[[0, 2, 3]] > 50)
    assert np.all(counts[[4, 5]] > 10)


def test_depth_maps_compose_instruments_over_tissue(main_cohort: tuple[Path, Manifest]) -> None:
    path = _gt_files(main_cohort)[0]
    with GroundTruth(path) as gt:
        ep = gt.episode(0)
        labels = gt.labels(0, [0, 5])
        depth = gt.depth_m(0, [0, 5])
        assert depth.shape == labels.shape and depth.dtype == np.float32
        np.testing.assert_allclose(
            depth[labels == 0], np.broadcast_to(ep.scene_depth_m, depth.shape)[labels == 0]
        )
        inst = depth[labels > 0]
        assert inst.size and np.all(inst < 0.16) and np.all(inst > 0.0)
        # a visible wrist landmark sits inside its cylinder (at 96x54 a pixel spans up to a
        # couple of millimetres of depth along a steep axis)
        for t_sel, t in enumerate((0, 5)):
            for a in range(2):
                if ep.visible[t, a, 3]:
                    col, row = np.floor(ep.landmarks_px[t, a, 3] + 0.5).astype(int)
                    z = ep.landmarks_cam_m[t, a, 3, 2]
                    d = depth[t_sel, row, col]
                    assert z - INS.wrist_radius_m - 2e-3 <= d <= z + 1e-3


def _pose(wrist: np.ndarray, rcm: np.ndarray, jaw: float, roll: float = 0.0) -> ArmPose:
    tr = instrument_geometry(
        rcm, wrist[None], np.array([[roll, 0.0, 0.0]]), np.array([jaw]), np.zeros(1), INS
    )
    return ArmPose(tr.rcm_m, tr.wrist_m[0], tr.hinge_m[0], tr.jaw_bases_m[0], tr.jaw_tips_m[0])


def _renderer(cam: PinholeCamera) -> Renderer:
    return Renderer(cam, SceneStyle(), np.random.default_rng(0), INS)


def test_gripper_separation_grows_with_jaw_angle() -> None:
    cam = PinholeCamera.from_fov(320, 180, 60.0)
    r = _renderer(cam)
    rcm = np.array([0.09, -0.01, -0.03])
    wrist = np.array([0.0, 0.0, 0.09])
    landmark_sep, mask_sep = [], []
    for jaw in (0.0, 0.3, 0.6, 0.9, 1.2):
        # roll so the jaws open across the view
        pose = _pose(wrist, rcm, jaw, roll=1.2)
        _, labels, _ = r.render([pose, None], 0.0)
        pts, _ = landmarks_3d(
            cam,
            pose.rcm_m,
            pose.wrist_m[None],
            pose.hinge_m[None],
            pose.jaw_bases_m[None],
            pose.jaw_tips_m[None],
        )
        px = cam.project(pts[0])
        landmark_sep.append(float(np.linalg.norm(px[4] - px[5])))
        cl = np.argwhere(labels == part_label(0, 2)).mean(axis=0)
        cr = np.argwhere(labels == part_label(0, 3)).mean(axis=0)
        mask_sep.append(float(np.linalg.norm(cl - cr)))
    assert np.all(np.diff(landmark_sep) > 0.5)
    assert np.all(np.diff(mask_sep) > 0.5)


def test_occlusion_order_between_instruments() -> None:
    cam = PinholeCamera.from_fov(160, 90, 60.0)
    r = _renderer(cam)
    near_arm = _pose(np.array([-0.01, 0.0, 0.07]), np.array([0.09, -0.01, -0.03]), 0.5)
    far_arm = _pose(np.array([0.01, 0.005, 0.12]), np.array([-0.09, 0.02, -0.03]), 0.5)
    for order in ((near_arm, far_arm), (far_arm, near_arm)):
        _, labels, depth = r.render(list(order), 0.0)
        both = np.zeros(labels.shape, dtype=bool)
        # pixels where both shafts project: the nearer arm wins whatever the drawing order
        lab_a = r.render([order[0], None], 0.0)[1] > 0
        lab_b = r.render([None, order[1]], 0.0)[1] > 0
        both = lab_a & lab_b
        assert both.sum() > 10
        near_index = 0 if order[0] is near_arm else 1
        near_labels = {part_label(near_index, p) for p in range(4)}
        assert set(np.unique(labels[both]).tolist()) <= near_labels
        # landmarks of the far arm that fall on the crossing are not visible
        far_index = 1 - near_index
        pose = order[far_index]
        pts, inview = landmarks_3d(
            cam,
            pose.rcm_m,
            pose.wrist_m[None],
            pose.hinge_m[None],
            pose.jaw_bases_m[None],
            pose.jaw_tips_m[None],
        )
        vis = landmark_visibility(cam, far_index, pts[0], inview[0], labels, depth, r.scene_depth_m)
        px = cam.pixel_of(cam.project(pts[0]))
        for k in range(6):
            if inview[0, k] and both[px[k, 1], px[k, 0]]:
                assert not vis[k]


def test_rendered_depth_of_a_cylinder_facing_the_camera() -> None:
    cam = PinholeCamera.from_fov(320, 180, 60.0)
    # shaft parallel to the image plane at depth 0.1 m: front surface at z - r on the axis
    rcm = np.array([0.2, 0.0, 0.1])
    pose = _pose(np.array([0.0, 0.0, 0.1]), rcm, 0.4)
    _, labels, depth = _renderer(cam).render([pose, None], 0.0)
    mid = (pose.rcm_m + pose.wrist_m) / 2
    mid[0] = 0.04
    col, row = cam.pixel_of(cam.project(mid))
    assert labels[row, col] == part_label(0, 0)
    assert depth[row, col] == pytest.approx(0.1 - INS.shaft_radius_m, abs=5e-5)
    # the silhouette half-width is f r / z
    column = labels[:, col] == part_label(0, 0)
    assert column.sum() == pytest.approx(2 * cam.fx * INS.shaft_radius_m / 0.1, abs=1.5)


def test_instrument_out_of_view_has_no_landmarks() -> None:
    cam = PinholeCamera.from_fov(64, 36, 60.0)
    pose = _pose(np.array([0.2, 0.0, 0.08]), np.array([0.25, 0.0, -0.03]), 0.5)
    pts, inview = landmarks_3d(
        cam,
        pose.rcm_m,
        pose.wrist_m[None],
        pose.hinge_m[None],
        pose.jaw_bases_m[None],
        pose.jaw_tips_m[None],
    )
    assert not inview.any() and np.isnan(pts).all()
    _, labels, depth = _renderer(cam).render([pose, None], 0.0)
    assert not labels.any() and not depth.any()


@pytest.mark.parametrize("res", [(64, 36), (320, 180)])
def test_thin_parts_are_drawn_at_low_resolution(res: tuple[int, int]) -> None:
    cam = PinholeCamera.from_fov(*res, 60.0)
    pose = _pose(np.array([0.0, 0.0, 0.13]), np.array([0.09, -0.01, -0.03]), 1.0, roll=1.2)
    _, labels, _ = _renderer(cam).render([pose, None], 0.0)
    for part in range(4):
        assert (labels == part_label(0, part)).sum() >= 1


def test_left_jaw_carries_the_blue_cue() -> None:
    """The left jaw (tool +x) is blue-anodised; the right jaw and wrist are bare metal."""
    cam = PinholeCamera.from_fov(320, 180, 60.0)
    r = _renderer(cam)
    pose = _pose(np.array([0.0, 0.0, 0.08]), np.array([0.09, -0.01, -0.03]), 0.9, roll=1.2)
    rgb, labels, _ = r.render([pose, None], 0.0)
    img = rgb.astype(np.float64)
    blue = 0.5 * img[..., 2] - 0.5 * img[..., 0]  # Cb - Cr up to a scale, no luma term
    left, right, wrist = (labels == part_label(0, p) for p in (2, 3, 1))
    assert left.sum() > 30 and right.sum() > 30
    assert np.median(blue[left]) > np.median(blue[right]) + 15.0
    assert abs(np.median(blue[right]) - np.median(blue[wrist])) < 5.0
