"""openh_kin.train.stage1: the protocol, determinism, checkpoint and visual store."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from openh_kin.io.array_stores import FeatureStore, VisualStore
from openh_kin.models.visual import VisualConfig
from openh_kin.train.stage1 import (
    FrameSet,
    Stage1Config,
    center_by_group,
    episode_means,
    fit_visual,
    frame_set,
    group_batches,
    load_checkpoint,
    stage1_loss,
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


def test_cosine_schedule_is_over_max_epochs() -> None:
    """A refit for fewer epochs repeats the selection run's first epochs (same rates)."""
    fs = _random_frames()
    cos = Stage1Config(**{**SMALL.__dict__, "lr_schedule": "cosine", "max_epochs": 4})
    _, short, _ = fit_visual(fs, cos, epochs=2)
    _, full, _ = fit_visual(fs, cos)
    assert len(full) == 4 and short == full[:2]
    _, const, _ = fit_visual(fs, SMALL, epochs=2)
    assert const[0] == short[0] and const[1] != short[1]  # epoch 1 already at a lower rate
    from openh_kin.errors import ArgumentError

    with pytest.raises(ArgumentError):
        fit_visual(fs, Stage1Config(**{**SMALL.__dict__, "lr_schedule": "step"}), epochs=1)


def test_center_by_group_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    v = rng.standard_normal((30, 2, 3))
    grp = rng.integers(0, 4, 30)
    valid = rng.random((30, 2)) > 0.3
    got = center_by_group(torch.from_numpy(v), torch.from_numpy(grp), torch.from_numpy(valid))
    want = v.copy()
    for gi in np.unique(grp):
        for a in range(2):
            m = (grp == gi) & valid[:, a]
            if m.any():
                want[grp == gi, a] -= v[m, a].mean(0)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)


def test_grouped_loss_ignores_an_offset_per_group() -> None:
    from types import SimpleNamespace

    g = torch.Generator().manual_seed(1)
    n = 40
    grp = torch.arange(n) // 10
    q = torch.nn.functional.normalize(torch.randn(n, 2, 4, generator=g), dim=-1)
    pos, jaw = torch.randn(n, 2, 3, generator=g), torch.randn(n, 2, generator=g)
    valid = torch.rand(n, 2, generator=g) > 0.2
    pred = SimpleNamespace(
        position=pos + 0.1 * torch.randn(n, 2, 3, generator=g), quat_xyzw=q, jaw=jaw
    )
    shifted = SimpleNamespace(
        position=pred.position + torch.randn(4, 2, 3, generator=g)[grp], quat_xyzw=q, jaw=jaw
    )
    base = stage1_loss(pred, pos, q, jaw, valid, group=grp)
    torch.testing.assert_close(stage1_loss(shifted, pos, q, jaw, valid, group=grp), base)
    assert stage1_loss(shifted, pos, q, jaw, valid) > 10 * base  # uncentred: the offset counts


def test_loss_weights_scale_each_term() -> None:
    """Each weight multiplies its own term only (terms computed directly here)."""
    from types import SimpleNamespace

    g = torch.Generator().manual_seed(2)
    n = 30
    q = torch.nn.functional.normalize(torch.randn(n, 2, 4, generator=g), dim=-1)
    qh = torch.nn.functional.normalize(torch.randn(n, 2, 4, generator=g), dim=-1)
    pos, ph = torch.randn(n, 2, 3, generator=g), torch.randn(n, 2, 3, generator=g)
    jaw, jh = torch.randn(n, 2, generator=g), 3 * torch.randn(n, 2, generator=g)
    valid = torch.rand(n, 2, generator=g) > 0.2
    pred = SimpleNamespace(position=ph, quat_xyzw=qh, jaw=jh)
    w = valid.double()
    lp = ((ph - pos).double() ** 2).sum(-1)
    dot = (q * qh).sum(-1).double().abs()
    lq = 2 - 2 * dot  # min(|q - q^|^2, |q + q^|^2) for unit quaternions
    d = (jh - jaw).double().abs()
    lj = torch.where(d <= 1, 0.5 * d**2, d - 0.5)
    for wts in ((1.0, 1.0, 1.0), (2.0, 8.0, 0.5), (0.0, 1.0, 0.0)):
        want = ((wts[0] * lp + wts[1] * lq + wts[2] * lj) * w).sum() / w.sum()
        got = stage1_loss(pred, pos, q, jaw, valid, weights=wts)
        torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-6)


def test_episode_means_and_scene_swap_shift() -> None:
    from openh_kin.train.stage1 import _scene_shift

    g = torch.Generator().manual_seed(3)
    episode = torch.repeat_interleave(torch.arange(4), torch.tensor([5, 7, 3, 9]))
    f = torch.randn(24, 2, 3, 5, generator=g).half()
    means = episode_means(f, episode)
    for e in range(4):
        want = f[episode == e].double().mean(0)
        torch.testing.assert_close(means[e].double(), want, rtol=1e-5, atol=1e-5)
    idx = torch.tensor([0, 1, 2, 5, 6, 12, 13, 14])
    grp = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2])
    assert not _scene_shift(means, episode[idx], grp, 0.0, g).any()
    shift = _scene_shift(means, episode[idx], grp, 1.0, g)
    assert shift.shape == (8, 2, 3, 5)
    for gi in range(3):
        rows = shift[grp == gi]
        assert torch.equal(rows, rows[:1].expand_as(rows))  # one draw per group
        own = int(episode[idx][grp == gi][0])
        hits = [e for e in range(4) if torch.allclose(rows[0], means[e] - means[own])]
        assert hits and own not in hits  # another episode's scene, never its own
    again = _scene_shift(means, episode[idx], grp, 1.0, torch.Generator().manual_seed(3))
    first = _scene_shift(means, episode[idx], grp, 0.0, torch.Generator().manual_seed(3))
    assert not first.any() and again.shape == shift.shape


def test_group_batches_cover_every_frame_once() -> None:
    episode = torch.repeat_interleave(torch.arange(7), torch.tensor([5, 40, 17, 1, 33, 16, 9]))
    gen = torch.Generator().manual_seed(0)
    batches = group_batches(episode, 32, 8, gen)
    idx = torch.cat([b[0] for b in batches])
    assert sorted(idx.tolist()) == list(range(episode.numel()))
    for frames, grp in batches:
        assert frames.numel() >= 32 or frames is batches[-1][0]
        for gi in torch.unique(grp):
            members = frames[grp == gi]
            assert torch.unique(episode[members]).numel() == 1 and members.numel() <= 8
    again = group_batches(episode, 32, 8, torch.Generator().manual_seed(0))
    assert all(torch.equal(a[0], b[0]) for a, b in zip(batches, again, strict=True))


def _offset_frames(n_ep: int, seed: int) -> FrameSet:
    """Episodes whose state is shown by one landmark but whose offset no frame shows.

    Landmark 0 of each arm sits at ``0.5 + 0.1 * p`` (``p`` the absolute position x), the
    episodes' positions move by a few tenths around an offset drawn with standard deviation 1,
    and the targets are centred within each episode (as the dataset gives them).
    """
    g = torch.Generator().manual_seed(seed)
    per = 24
    n = n_ep * per
    episode = torch.arange(n) // per
    offset = torch.randn(n_ep, 2, generator=g)[episode]
    motion = 0.3 * torch.randn(n, 2, generator=g)
    p_abs = offset + motion
    lm = torch.rand(n, 2, 6, 2, generator=g)
    lm[:, :, 0, 0] = 0.5 + 0.1 * p_abs
    centred = torch.zeros(n, 2, 3)
    for e in range(n_ep):
        m = episode == e
        centred[m, :, 0] = p_abs[m] - p_abs[m].mean(0)
    q = torch.zeros(n, 2, 4)
    q[..., 3] = 1.0
    return FrameSet(
        features=torch.zeros(n, 2, 3, 128).half(),
        landmarks=lm,
        available=torch.ones(n, 2, 6, dtype=torch.bool),
        position=centred,
        quat=q,
        jaw=torch.zeros(n, 2),
        valid=torch.ones(n, 2, dtype=torch.bool),
        episode=episode,
    )


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Run on one torch thread (bit-reproducible training curves whatever the machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.slow
@pytest.mark.usefixtures("one_thread")
def test_centred_loss_learns_the_motion_a_per_frame_loss_misses() -> None:
    """The diagnosis of the constant stage-1 positions: centred targets need a centred loss."""
    train, test = _offset_frames(24, 0), _offset_frames(8, 1)
    cfg = Stage1Config(
        max_epochs=25, batch_size=96, lr=3e-3, group_frames=12, network=VisualConfig(sigma=0.2)
    )

    def r2(net: torch.nn.Module) -> float:
        with torch.no_grad():
            out = net(test.features.float(), test.landmarks, test.available)
        pred = center_by_group(out.position, test.episode, test.valid)[..., 0]
        true = test.position[..., 0]
        return float(1 - (pred - true).square().sum() / true.square().sum())

    centred, _, _ = fit_visual(train, cfg)
    per_frame, _, _ = fit_visual(train, Stage1Config(**{**cfg.__dict__, "center_loss": False}))
    assert r2(centred) > 0.8
    assert r2(per_frame) < 0.5 * r2(centred)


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
    assert fs.episode is not None and fs.episode.shape == (len(fs),)
    assert torch.equal(fs.episode[:t], torch.zeros(t, dtype=torch.int64))
    assert int(fs.episode[-1]) == len(ds) - 1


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
