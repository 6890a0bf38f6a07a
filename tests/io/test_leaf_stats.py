"""LeRobot statistics emulation: lerobot's image sampling and exact stats."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from leaf_helpers import VERSIONS

from openh_kin.errors import (
    FormatError,
)
from openh_kin.io.leaf_stats import (
    QUANTILE_KEYS,
    ImageStats,
    image_downsample_step,
    image_sample_indices,
)


@pytest.mark.parametrize(
    ("n", "k"),
    [(1, 1), (7, 7), (99, 99), (100, 100), (134, 100), (464, 100), (466, 100), (1000, 177),
     (5000, 594), (10000, 1000), (20000, 1681), (10**7, 10000)],
)  # fmt: skip
def test_image_sample_indices_follow_lerobot(n, k):
    # k: lerobot's documented estimate_num_samples table (k = n below 100, int(n**0.75) above)
    idx = image_sample_indices(n)
    assert idx.size == k and idx[0] == 0 and idx[-1] == n - 1
    assert np.all(np.diff(idx) >= 1)
    np.testing.assert_array_equal(idx, np.round(np.linspace(0, n - 1, k)).astype(int))
    with pytest.raises(FormatError, match="at least one frame"):
        image_sample_indices(0)


@pytest.mark.parametrize(
    ("hw", "step"),
    [((32, 48), 1), ((299, 200), 1), ((180, 320), 2), ((540, 960), 6), ((300, 100), 2),
     ((1080, 1920), 12), ((480, 640), 4)],
)  # fmt: skip
def test_image_downsample_step_follows_lerobot(hw, step):
    assert image_downsample_step(*hw) == step


@pytest.mark.parametrize(("n", "hw"), [(134, (180, 320)), (40, (32, 48)), (1, (64, 96))])
def test_image_stats_are_exact_on_the_sampled_pixels(n, hw):
    rng = np.random.default_rng(n)
    frames = rng.integers(0, 256, size=(n, *hw, 3), dtype=np.uint8)
    frames[..., 2] //= 3  # channels with different ranges
    img = ImageStats(n)
    for f in frames:
        img.add(f)
    st = img.stats(quantiles=True)
    s = image_downsample_step(*hw)
    px = frames[image_sample_indices(n)][:, ::s, ::s].reshape(-1, 3).astype(np.float64) / 255.0
    oracle = {
        "min": px.min(axis=0),
        "max": px.max(axis=0),
        "mean": px.mean(axis=0),
        "std": px.std(axis=0),
        **dict(
            zip(QUANTILE_KEYS, np.quantile(px, [0.01, 0.1, 0.5, 0.9, 0.99], axis=0), strict=True)
        ),
    }
    for key, want in oracle.items():
        got = np.asarray(st[key])
        assert got.shape == (3, 1, 1), key
        np.testing.assert_allclose(got[:, 0, 0], want, rtol=1e-12, atol=1e-15, err_msg=key)
    assert st["count"] == [min(n, 100)]
    assert set(img.stats(quantiles=False)) == {"min", "max", "mean", "std", "count"}


def test_image_stats_need_every_frame():
    img = ImageStats(50)
    for _ in range(49):
        img.add(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(FormatError, match="49 frames were given for an episode of 50"):
        img.stats(quantiles=False)


@pytest.mark.parametrize("version", VERSIONS)
def test_written_image_stats_are_the_sampled_ones(make_leaf, version):
    built = make_leaf(n_episodes=2, n_frames=[24, 130], version=version, with_video=True)
    cam = built.camera
    meta = built.path / "meta"
    if version == "v2.1":
        rows = [json.loads(x) for x in (meta / "episodes_stats.jsonl").read_text().splitlines()]
        st = rows[1]["stats"][cam]
    else:
        ep_tbl = pq.read_table(meta / "episodes/chunk-000/file-000.parquet").to_pylist()
        st = {k.split("/")[-1]: v for k, v in ep_tbl[1].items() if k.startswith(f"stats/{cam}/")}
    px = built.frames[1][image_sample_indices(130)].reshape(-1, 3) / 255.0  # 32x48: no stride
    assert st["count"] == [100]
    np.testing.assert_allclose(np.asarray(st["mean"])[:, 0, 0], px.mean(axis=0), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(st["std"])[:, 0, 0], px.std(axis=0), rtol=1e-10)
    assert ("q50" in st) == (version == "v3.0")
