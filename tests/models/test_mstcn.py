"""Tests of openh_kin.models.mstcn: the MS-TCN model, its loss, training and persistence."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch
from motion_cases import phase_trajectory

from openh_kin import metrics as M
from openh_kin.errors import DatasetNotFoundError, FormatError, OutputExistsError
from openh_kin.models import mstcn as S


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """Tiny models run fastest on one thread (and do not stall on a loaded machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ------------------------------------------------------------------------------ MS-TCN
TINY = S.MSTCNConfig(n_layers=2, n_channels=8, epochs=3, batch_size=4, seed=3)


def test_ms_tcn_padding_does_not_change_outputs_and_stages_refine_residually() -> None:
    torch.manual_seed(0)
    model = S.MSTCN(S.MSTCNConfig(n_layers=4, n_channels=8), 6, 5).eval()
    x = torch.randn(1, 6, 20)
    alone = model(x, torch.ones(1, 1, 20))
    xp = torch.zeros(2, 6, 50)
    xp[0, :, :20] = x[0]
    xp[1] = torch.randn(6, 50)
    m = torch.zeros(2, 1, 50)
    m[0, :, :20] = 1
    m[1] = 1
    padded = model(xp, m)
    torch.testing.assert_close(padded[:, :1, :, :20], alone, atol=1e-6, rtol=1e-5)
    assert alone.shape == (2, 1, 5, 20)
    delta = model.stages[0](torch.softmax(alone[0], dim=1), torch.ones(1, 1, 20))
    torch.testing.assert_close(alone[1], alone[0] + delta)
    plain = S.MSTCN(S.MSTCNConfig(n_layers=4, n_channels=8, residual_refinement=False), 6, 5)
    plain.load_state_dict(model.state_dict())
    plain.eval()
    torch.testing.assert_close(plain(x, torch.ones(1, 1, 20))[1], delta)


def test_ms_tcn_loss_matches_a_direct_computation() -> None:
    torch.manual_seed(1)
    z = torch.randn(2, 2, 5, 7)
    y = torch.randint(0, 5, (2, 7))
    y[1, 5:] = -1
    m = torch.ones(2, 1, 7)
    m[1, :, 5:] = 0
    got = S.ms_tcn_loss(z, y, m)
    expected = torch.zeros(())
    for s in range(2):
        ce = []
        sm = []
        for b in range(2):
            n = 7 if b == 0 else 5
            ce.append(
                torch.nn.functional.cross_entropy(z[s, b, :, :n].T, y[b, :n], reduction="sum")
            )
            ls = torch.log_softmax(z[s, b, :, :n], dim=0)
            sm.append(((ls[:, 1:] - ls[:, :-1]) ** 2).clamp(max=16).sum())
        expected = expected + sum(ce) / 12 + 0.15 * sum(sm) / (5 * (6 + 4))
    torch.testing.assert_close(got, expected)


def test_training_reduces_loss_is_deterministic_and_keeps_global_rng() -> None:
    g = np.random.default_rng(8)
    trajs = [phase_trajectory(g, f"e{i}", n=60, gap_at=40 if i == 0 else None) for i in range(6)]
    th = M.MotionThresholds.from_training(trajs)
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a = S.train_segmenter(trajs, th, TINY)
    after = torch.rand(1)
    assert torch.equal(before, after)  # the global generator was not consumed
    b = S.train_segmenter(trajs, th, TINY)
    assert a.history == b.history
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k])
    assert a.history[-1] < a.history[0]
    c = S.train_segmenter(trajs, th, S.MSTCNConfig(**{**TINY.__dict__, "seed": 4}))
    assert c.history != a.history
    out = a.predict(trajs[:2])
    assert len(out) == 2 and len(out[0]) == 2
    lab, prob = out[0][0]
    assert lab.shape == (60,) and prob.shape == (60, 5)
    np.testing.assert_allclose(prob.sum(axis=1), 1.0, rtol=1e-5)
    assert (lab == prob.argmax(axis=1)).all()


def test_segmenter_save_load_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    g = np.random.default_rng(9)
    trajs = [phase_trajectory(g, f"e{i}", n=60) for i in range(4)]
    th = M.MotionThresholds.from_training(trajs)
    seg = S.train_segmenter(trajs, th, S.MSTCNConfig(**{**TINY.__dict__, "epochs": 1}))
    path = seg.save(tmp_path / "seg.pt")
    with pytest.raises(OutputExistsError):
        seg.save(path)
    seg.save(path, force=True)
    back = S.MotionSegmenter.load(path)
    assert back.config == seg.config and back.thresholds == seg.thresholds
    np.testing.assert_array_equal(back.feature_mean, seg.feature_mean)
    p1, p2 = seg.predict(trajs), back.predict(trajs)
    for x, y in zip(p1, p2, strict=True):
        for (la, pa), (lb, pb) in zip(x, y, strict=True):
            np.testing.assert_array_equal(la, lb)
            np.testing.assert_allclose(pa, pb)
    bad = tmp_path / "bad.pt"
    torch.save({"schema": "other"}, bad)
    with pytest.raises(FormatError, match="not a"):
        S.MotionSegmenter.load(bad)
    newer = tmp_path / "newer.pt"
    torch.save({"schema": S.SEGMENTER_SCHEMA, "schema_version": 99}, newer)
    with pytest.raises(FormatError, match="newer"):
        S.MotionSegmenter.load(newer)
    with pytest.raises(DatasetNotFoundError):
        S.MotionSegmenter.load(tmp_path / "missing.pt")


@pytest.mark.slow
def test_segmenter_learns_the_classes_on_held_out_episodes() -> None:
    g = np.random.default_rng(10)
    train = [phase_trajectory(g, f"t{i}") for i in range(120)]
    test = [phase_trajectory(g, f"v{i}") for i in range(40)]
    th = M.MotionThresholds.from_training(train)
    seg = S.train_segmenter(train, th, S.MSTCNConfig(epochs=30))
    out = seg.predict(test)
    refs = [M.trajectory_classes(tr, th) for tr in test]
    preds = [out[i][a] for i in range(len(test)) for a in range(2)]
    ref = [refs[i][a] for i in range(len(test)) for a in range(2)]
    scores = M.segmentation_scores(preds, ref)
    assert scores.accuracy > 85.0
    assert scores.map > 50.0
    assert math.isfinite(scores.edit)


def test_ms_tcn_loss_detaches_the_previous_frame_in_the_smoothing_term() -> None:
    torch.manual_seed(4)
    z = torch.randn(2, 1, 5, 6, dtype=torch.float64)
    y = torch.randint(0, 5, (1, 6))
    m = torch.ones(1, 1, 6, dtype=torch.float64)

    def grad(weight: float) -> torch.Tensor:
        zz = z.clone().requires_grad_(True)
        S.ms_tcn_loss(zz, y, m, smooth_weight=weight).backward()  # type: ignore[no-untyped-call]
        assert zz.grad is not None
        return zz.grad

    g_smooth = grad(0.15) - grad(0.0)  # the smoothing term's share of the gradient
    # frame 0 only ever appears as the (detached) previous frame: no smoothing gradient at all
    torch.testing.assert_close(g_smooth[..., 0], torch.zeros_like(g_smooth[..., 0]))
    # every later frame gets exactly the gradient of its own pair with the previous one fixed
    for t in range(1, 6):
        cur = z[:, :, :, t].clone().requires_grad_(True)
        prev = torch.log_softmax(z[:, :, :, t - 1], dim=2)
        d = torch.log_softmax(cur, dim=2) - prev
        (0.15 * (d * d).clamp(max=16.0).sum() / (5 * 5)).backward()  # type: ignore[no-untyped-call]
        assert cur.grad is not None
        torch.testing.assert_close(g_smooth[..., t], cur.grad)


def test_segmenter_records_and_checks_its_fold(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from openh_kin.errors import SplitError

    g = np.random.default_rng(12)
    trajs = [phase_trajectory(g, f"e{i}", n=60) for i in range(3)]
    th = M.MotionThresholds.from_training(trajs)
    keys = [t.key for t in trajs]
    prov = {
        "cohort": "main",
        "fold": 2,
        "splits_checksum": "sha256:abc",
        "training_keys_sha256": S.training_keys_hash(keys),
    }
    cfg = S.MSTCNConfig(**{**TINY.__dict__, "epochs": 1})
    seg = S.train_segmenter(trajs, th, cfg, provenance=prov)
    back = S.MotionSegmenter.load(seg.save(tmp_path / "seg.pt"))
    assert back.provenance == prov
    ok = {"cohort": "main", "fold": 2, "splits_checksum": "sha256:abc"}
    back.check_provenance(**ok, training_keys=list(reversed(keys)))  # order does not matter
    for change, word in (
        ({"fold": 1}, "fold 2"),
        ({"cohort": "cao"}, "cohort 'main'"),
        ({"splits_checksum": "sha256:def"}, "splits_checksum"),
    ):
        with pytest.raises(SplitError, match=word):
            back.check_provenance(**{**ok, **change}, training_keys=keys)  # type: ignore[arg-type]
    with pytest.raises(SplitError, match="training_keys_sha256"):
        back.check_provenance(**ok, training_keys=keys[:2])
    anonymous = S.train_segmenter(trajs, th, cfg)
    with pytest.raises(SplitError, match="records no cohort"):
        anonymous.check_provenance(**ok, training_keys=keys)
