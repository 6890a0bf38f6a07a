"""openh_kin.features: backbones, the fixed projection, the feature store, shards and merge."""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from openh_kin.errors import ArgumentError, MissingDependencyError, OutputExistsError
from openh_kin.features import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    PixelsBackbone,
    extract_episode,
    extract_features,
    gaussian_projection,
    make_backbone,
    merge_feature_stores,
)
from openh_kin.io.array_stores import FeatureStore

SIZE = (32, 64)


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from openh_kin.synth import make_cohort

    root = tmp_path_factory.mktemp("features-synth")
    make_cohort(
        root,
        "main",
        episodes=3,
        seed=5,
        resolution=(64, 36),
        codec="libx264",
        episode_frames=(8, 12),
        gap_share=0.0,
    )
    return root


def tiny_dinov3() -> torch.nn.Module:
    pytest.importorskip("transformers", reason="the dinov3 backbone needs openh-kin[vision]")
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    torch.manual_seed(0)
    cfg = DINOv3ViTConfig(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=16,
        num_register_tokens=2,
        image_size=32,
    )
    return DINOv3ViTModel(cfg).eval()


def test_pixels_backbone_matches_numpy_patches() -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 16, 24, 3), dtype=np.uint8)
    bb = PixelsBackbone((16, 24), patch_size=4)
    out = bb(torch.from_numpy(frames)).numpy()
    assert out.shape == (2, 4, 6, 48)
    x = (frames / 255.0 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    # patch (i, j): pixels rows 4i..4i+3, cols 4j..4j+3, flattened row, column, channel
    want = x[:, 4:8, 12:16, :].reshape(2, -1)
    np.testing.assert_allclose(out[:, 1, 3], want, rtol=1e-5, atol=1e-5)


def test_projection_is_fixed_by_seed() -> None:
    a = gaussian_projection(48, 7)
    b = gaussian_projection(48, 7)
    c = gaussian_projection(48, 8)
    assert a.shape == (48, 128) and torch.equal(a, b) and not torch.equal(a, c)
    want = np.random.default_rng(7).standard_normal((48, 128)) / np.sqrt(128)
    np.testing.assert_allclose(a.numpy(), want, rtol=1e-6)
    # norms preserved in expectation (JL scaling)
    v = torch.randn(2000, 48, generator=torch.Generator().manual_seed(1))
    ratio = float(((v @ a).norm(dim=1) ** 2).mean() / (v.norm(dim=1) ** 2).mean())
    assert 0.8 < ratio < 1.2


def test_backbone_is_frozen() -> None:
    bb = make_backbone("dinov3", model=tiny_dinov3(), image_size=SIZE)
    assert all(not p.requires_grad for p in bb.parameters())
    bb.train()
    assert not bb.training and not bb.model.training
    frames = torch.randint(0, 256, (3, 36, 64, 3), dtype=torch.uint8)
    out = bb(frames)
    assert out.shape == (3, 2, 4, 32) and not out.requires_grad
    rec = bb.parameters_record()
    assert str(rec["weights_hash"]).startswith("sha256:")


def test_dinov3_grid_is_the_patch_tokens() -> None:
    model = tiny_dinov3()
    bb = make_backbone("dinov3", model=model, image_size=SIZE)
    frames = torch.randint(0, 256, (2, 32, 64, 3), dtype=torch.uint8)
    with torch.no_grad():
        tokens = model(pixel_values=bb.preprocess(frames)).last_hidden_state
    grid = bb(frames)
    # 1 class + 2 register tokens, then 2 x 4 patches in row-major order
    np.testing.assert_allclose(grid.reshape(2, 8, 32).numpy(), tokens[:, 3:].numpy(), atol=1e-6)


def test_missing_transformers(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "transformers", None)
    with pytest.raises(MissingDependencyError, match=r"openh-kin\[vision\]"):
        make_backbone("dinov3", weights="facebook/dinov3-vitl16-pretrain-lvd1689m")


def test_bad_arguments() -> None:
    with pytest.raises(ArgumentError, match="backbone"):
        make_backbone("resnet")
    with pytest.raises(ArgumentError, match="multiples"):
        make_backbone("pixels", image_size=(30, 64))
    with pytest.raises(ArgumentError, match="no weights"):
        make_backbone("pixels", weights="x")


def test_extract_episode_projects_each_frame() -> None:
    rng = np.random.default_rng(1)
    frames = list(rng.integers(0, 256, (5, 32, 64, 3), dtype=np.uint8))
    bb = PixelsBackbone(SIZE, 8)
    proj = gaussian_projection(bb.dim, 0)
    got = extract_episode(frames, bb, proj, batch_size=2)
    assert got.shape == (5, 4, 8, 128) and got.dtype == np.float16
    want = (bb(torch.from_numpy(np.stack(frames))) @ proj).numpy()
    np.testing.assert_allclose(got.astype(np.float32), want, rtol=2e-3, atol=2e-3)


def test_store_shards_merged_equal_one_run(synth_root: Path, tmp_path: Path) -> None:
    kw = {"backbone": "pixels", "image_size": SIZE, "progress": False, "batch_size": 5}
    one = extract_features(synth_root, "main", tmp_path / "one.h5", **kw)  # type: ignore[arg-type]
    shards = [
        extract_features(synth_root, "main", tmp_path / "f.h5", shard=f"{i}/3", **kw)  # type: ignore[arg-type]
        for i in range(3)
    ]
    assert shards[1].name == "f.shard-001-of-003.h5"
    merged = merge_feature_stores(shards, tmp_path / "merged.h5", progress=False)
    a, b = FeatureStore(one), FeatureStore(merged)
    assert a.keys() == b.keys() and len(a) == 3
    assert a.parameters == b.parameters and a.attrs["inputs"] == b.attrs["inputs"]
    for k in a:
        fa, fb = a.episode(k)["features"], b.episode(k)["features"]
        assert fa.shape[1:] == (4, 8, 128) and fa.dtype == np.float16
        np.testing.assert_array_equal(fa, fb)
    p = a.parameters
    assert p["backbone"] == "pixels" and p["image_size"] == list(SIZE)
    assert p["projection_seed"] == 0 and p["grid"] == [4, 8]
    # an incomplete set of shards is refused
    from openh_kin.errors import FormatError

    with pytest.raises(FormatError, match="missing"):
        merge_feature_stores(shards[:2], tmp_path / "bad.h5", progress=False)


def test_store_resume_force_and_pickle(synth_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "f.h5"
    kw = {"backbone": "pixels", "image_size": SIZE, "progress": False}
    from openh_kin.perception.pipeline import cohort_episodes

    keys = [e.key for e in cohort_episodes(synth_root, "main")[0]]
    extract_features(synth_root, "main", out, keys=keys[:2], **kw)  # type: ignore[arg-type]
    with pytest.raises(OutputExistsError):
        extract_features(synth_root, "main", out, keys=keys[:2], resume=False, **kw)  # type: ignore[arg-type]
    st = FeatureStore(out)
    before = st.episode(keys[0])["features"].copy()
    st.close()
    # other settings on resume are refused
    with pytest.raises(ArgumentError, match="projection_seed"):
        extract_features(synth_root, "main", out, keys=keys[:2], projection_seed=3, **kw)  # type: ignore[arg-type]
    extract_features(synth_root, "main", out, keys=keys[:2], **kw)  # type: ignore[arg-type]
    st2 = pickle.loads(pickle.dumps(FeatureStore(out)))
    np.testing.assert_array_equal(st2.episode(keys[0])["features"], before)
    assert st2.n_frames(keys[0]) == before.shape[0]


def test_cli_features(synth_root: Path, tmp_path: Path) -> None:
    from openh_kin.cli.main import main

    out = tmp_path / "c.h5"
    rc = main(
        [
            "features",
            "--root",
            str(synth_root),
            "--cohort",
            "main",
            "--backbone",
            "pixels",
            "--image-size",
            "32x64",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0 and len(FeatureStore(out)) == 3


def test_one_shard_per_rank_under_torchrun(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    out = extract_features(
        synth_root, "main", tmp_path / "r.h5", backbone="pixels", image_size=SIZE, progress=False
    )
    assert out.name == "r.shard-001-of-002.h5"
    st = FeatureStore(out)
    assert st.parameters["shard"] == [1, 2] and len(st) == 1  # episode 1 of 3 sorted keys
