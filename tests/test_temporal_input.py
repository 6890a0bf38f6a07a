"""The 215-d temporal input: the visual source kind, x from OpenHKinematics, training statistics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from openh_kin.errors import ArgumentError
from openh_kin.io.array_stores import VisualStoreWriter
from openh_kin.temporal_input import (
    X_DIM,
    collate_temporal,
    temporal_input,
    with_temporal_input,
    x_feature_names,
)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg-cache"))


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """``(root, landmarks.h5, visual.h5)``; the visual store holds seeded random values."""
    from openh_kin.io.stores import LandmarkStore
    from openh_kin.perception import run_landmarks
    from openh_kin.splits import make_splits
    from openh_kin.synth import make_cohort

    root = tmp_path_factory.mktemp("x215")
    make_cohort(
        root,
        "main",
        episodes=15,
        seed=4,
        resolution=(64, 36),
        codec="libx264",
        episode_frames=(8, 14),
        gap_share=0.3,
    )
    make_splits(root, "main").save(root / "splits" / "main.json")
    lm = run_landmarks(root, "main", root / "lm.h5", segmenter="gt", progress=False)
    rng = np.random.default_rng(0)
    vis = root / "visual.h5"
    with LandmarkStore(lm) as ls, VisualStoreWriter(vis, parameters={}, inputs={}) as w:
        for k in ls:
            t = ls.episode(k)["landmarks"].shape[0]
            q = rng.standard_normal((t, 2, 4))
            w.add_episode(
                k,
                {
                    "x_app": 3.0 + 2.0 * rng.standard_normal((t, 2, 128)),
                    "quat_xyzw": q / np.linalg.norm(q, axis=-1, keepdims=True),
                    "jaw_rad": rng.uniform(0, 1, (t, 2)),
                    "position_centered_m": rng.standard_normal((t, 2, 3)) * 0.01,
                },
            )
    return root, lm, vis


def test_x_is_imputed_and_standardised_with_training_statistics(
    stores: tuple[Path, Path, Path],
) -> None:
    from openh_kin.dataset import OpenHKinematics
    from openh_kin.io.array_stores import VisualStore
    from openh_kin.io.stores import LandmarkStore

    root, lm, vis = stores
    train = OpenHKinematics(root, "main", 1, "train", stores=[lm, vis], progress=False)
    test = with_temporal_input(
        OpenHKinematics(
            root, "main", 1, "test", stores=[lm, vis], stats=train.stats, progress=False
        )
    )
    # independent oracle: pooled training mean / population std of the raw store values
    ls, vs = LandmarkStore(lm), VisualStore(vis)
    raw = []
    for k in train.keys:
        e, v = ls.episode(k), vs.episode(k)
        raw.append(
            np.concatenate([v["x_app"], e["mask_desc"], e["depth_desc"]], -1).reshape(-1, X_DIM)
        )
    r = np.concatenate(raw).astype(np.float64)
    mean = np.nanmean(r, axis=0)
    std = np.nanstd(r, axis=0)
    std = np.where(std < 1e-8, 1.0, std)
    s = test[0]
    k = s["key"]
    assert k not in train.keys
    e, v = ls.episode(k), vs.episode(k)
    rows = s["video_frame"].numpy()
    want_raw = np.concatenate([v["x_app"], e["mask_desc"], e["depth_desc"]], -1)[rows]
    want_raw = np.moveaxis(want_raw, 1, 0).astype(np.float64)  # (2, T, 215)
    ok = np.isfinite(want_raw)
    want = np.where(ok, (want_raw - mean) / std, 0.0)
    assert s["x"].shape == (2, len(rows), X_DIM) and s["x_available"].dtype == torch.bool
    np.testing.assert_array_equal(s["x_available"].numpy(), ok)
    np.testing.assert_allclose(s["x"].numpy(), want, rtol=1e-4, atol=1e-4)
    assert not ok.all()  # some mask/depth entries were imputed
    # visual estimates travel as fields
    np.testing.assert_allclose(s["q_v"].numpy(), np.moveaxis(v["quat_xyzw"][rows], 1, 0))
    assert s["a_v"].shape == (2, len(rows))


def test_collate_pads_x(stores: tuple[Path, Path, Path]) -> None:
    from openh_kin.dataset import OpenHKinematics

    root, lm, vis = stores
    ds = with_temporal_input(
        OpenHKinematics(root, "main", 1, "train", stores=[lm, vis], progress=False)
    )
    a, b = ds[0], ds[1]
    batch = collate_temporal([a, b])
    t = int(batch["pad_mask"].shape[1])
    assert batch["x"].shape == (2, 2, t, X_DIM)
    la = a["x"].shape[1]
    torch.testing.assert_close(batch["x"][0, :, :la], a["x"])
    assert not batch["x_available"][
        batch["pad_mask"].logical_not()[:, None, :].expand(-1, 2, -1)
    ].any()
    x, ok = temporal_input(a["features"], a["features_available"], ds.feature_names)
    torch.testing.assert_close(x, a["x"])
    assert torch.equal(ok, a["x_available"])


def test_missing_store_is_named(stores: tuple[Path, Path, Path]) -> None:
    from openh_kin.dataset import OpenHKinematics

    root, lm, _ = stores
    ds = OpenHKinematics(root, "main", 1, "train", stores=[lm], progress=False)
    with pytest.raises(ArgumentError, match="visual store"):
        with_temporal_input(ds)
    assert len(x_feature_names()) == X_DIM == 215
