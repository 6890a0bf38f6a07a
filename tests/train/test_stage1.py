"""openh_kin.train.stage1: the protocol, determinism, checkpoint and visual store."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from openh_kin.io.array_stores import FeatureStore, VisualStore
from openh_kin.models.visual import VisualConfig
from openh_kin.train.stage1 import (
    FrameSet,
    Stage1Config,
    fit_visual,
    frame_set,
    load_checkpoint,
    train_stage1,
)

SMALL = Stage1Config(max_epochs=4, batch_size=64, network=VisualConfig(sigma=0.1))


def _random_frames(n: int = 96, seed: int = 0) -> FrameSet:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 2, 4, generator=g)
    av = torch.rand(n, 2, 6, generator=g) > 0.2
    lm = torch.where(av[..., None], torch.rand(n, 2, 6, 2, generator=g), torch.tensor(float("nan")))
    return FrameSet(
        features=torch.randn(n, 3, 4, 128, generator=g).half(),
        landmarks=lm,
        available=av,
        position=torch.randn(n, 2, 3, generator=g),
        quat=q / q.norm(dim=-1, keepdim=True),
        jaw=torch.randn(n, 2, generator=g),
        valid=torch.rand(n, 2, generator=g) > 0.1,
    )


def test_fit_is_deterministic() -> None:
    fs = _random_frames()
    a, ca, _ = fit_visual(fs, SMALL, epochs=2)
    b, cb, _ = fit_visual(fs, SMALL, epochs=2)
    assert ca == cb
    for (ka, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(va, vb), ka
    c, _, _ = fit_visual(fs, Stage1Config(**{**SMALL.__dict__, "seed": 1}), epochs=2)
    assert not torch.equal(a.conv1.weight, c.conv1.weight)
    assert ca[1] < ca[0]  # it learns


def test_frame_set_reads_the_dataset(stage1_inputs: tuple[Path, Path, Path]) -> None:
    from openh_kin.dataset import OpenHKinematics

    root, lm, ft = stage1_inputs
    ds = OpenHKinematics(root, "main", 1, "train", stores=[lm], progress=False)
    fs = frame_set(ds, FeatureStore(ft))
    assert fs.features.shape[1:] == (4, 8, 128) and len(fs) == int(ds.lengths.sum())
    s = ds[0]
    t = s["video_frame"].shape[0]
    np.testing.assert_array_equal(
        fs.features[:t].numpy(), FeatureStore(ft).episode(s["key"])["features"][s["video_frame"]]
    )
    torch.testing.assert_close(fs.position[:t], s["position_norm"].transpose(0, 1))


@pytest.mark.slow
def test_train_stage1_protocol(stage1_inputs: tuple[Path, Path, Path], tmp_path: Path) -> None:
    root, lm, ft = stage1_inputs
    res = train_stage1(
        root, "main", 1, features=ft, landmarks=lm, out_dir=tmp_path, config=SMALL, progress=False
    )
    assert len(res.train_curve) == len(res.val_curve) == 4
    assert res.selected_epochs == int(np.argmin(res.val_curve)) + 1
    assert len(res.refit_curve) == res.selected_epochs
    net, ck = load_checkpoint(res.checkpoint)
    assert ck["fold"] == 1 and ck["cohort"] == "main"
    assert ck["splits_checksum"].startswith("sha256:")
    assert ck["stats"]["fit_split"] == "trainval"
    for k, v in net.state_dict().items():
        assert torch.equal(v, res.network.state_dict()[k])
    vs = VisualStore(res.store)
    fst = FeatureStore(ft)
    assert vs.keys() == fst.keys() and len(vs) == 15  # every episode, test folds included
    k = vs.keys()[0]
    ep = vs.episode(k)
    t = fst.n_frames(k)
    assert ep["x_app"].shape == (t, 2, 128) and ep["quat_xyzw"].shape == (t, 2, 4)
    np.testing.assert_allclose(np.linalg.norm(ep["quat_xyzw"], axis=-1), 1.0, atol=1e-5)
    assert vs.parameters["selected_epochs"] == res.selected_epochs
