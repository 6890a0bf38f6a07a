"""The pooled second pass: leave-one-clip-out statistics against a direct refit, the estimate
of a held-out clip with the other clips' map, the misfit gate for a clip of another setup, and
the offsets-file entry it writes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sync_factories import make_clip

from openh_kin.errors import ArgumentError
from openh_kin.sync import SyncParams, estimate_cohort, load_offsets
from openh_kin.sync.pooled import (
    POOL_FEATURES,
    PooledEstimate,
    PoolStats,
    _clip,
    _partners,
    combine_pooled,
    group_test,
    pool_features,
    pool_groups,
    pool_stats,
    pooled_estimate,
)
from openh_kin.sync.synthetic import write_ground_truth_store
from openh_kin.synth import make_cohort

_TRAIN = [
    (s, float(k)) for s, k in zip(range(10, 20), (-6, -3, 0, 2, 5, 7, -8, 4, -1, 3), strict=True)
]


def _totals(params: SyncParams, noise_px: float = 2.0) -> tuple[PoolStats, list[PoolStats]]:
    parts = [
        pool_stats(*make_clip(140, k, seed=s, noise_px=noise_px), int(k), params) for s, k in _TRAIN
    ]
    total = parts[0]
    for st in parts[1:]:
        total = total + st
    return total, parts


def test_pool_features_layout() -> None:
    ep, _ = make_clip(60, 0.0, seed=1)
    f = pool_features(ep.position_m, ep.quat_xyzw, ep.jaw_rad)
    assert len(f) == 2 and f[0].shape == (60, len(POOL_FEATURES)) == (60, 41)
    p = ep.position_m[0]
    np.testing.assert_allclose(f[0][:, :3], p)
    i = POOL_FEATURES.index("px_pz")
    np.testing.assert_allclose(f[0][:, i], p[:, 0] * p[:, 2])
    key = "Surgical/a/b/episode_000003"
    assert pool_groups(key, "auto") == ("leaf:Surgical/a/b", "cohort")
    assert pool_groups(key, "leaf") == ("leaf:Surgical/a/b",)
    assert pool_groups(key, "cohort") == ("cohort",)
    assert pool_groups(key, "none") == ()


def test_leave_one_out_statistics_equal_a_refit_without_the_clip() -> None:
    p = SyncParams()
    total, parts = _totals(p)
    assert total.clips == 10
    loo = total - parts[3]
    direct = parts[0]
    for j, st in enumerate(parts[1:], start=1):
        if j != 3:
            direct = direct + st
    np.testing.assert_allclose(loo.gram, direct.gram, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(loo.cross, direct.cross, rtol=1e-9, atol=1e-12)
    # the coefficients are the least-squares fit of the others' within-clip-centred frames
    beta, fitted = loo.coefficients(1e-12, 10)
    xs, ys = [], []
    for j, (s, k) in enumerate(_TRAIN):
        if j == 3:
            continue
        c = _clip(*make_clip(140, k, seed=s, noise_px=2.0), p)
        rows, valid = _partners(c, np.array([int(k)]))
        m = c.m[:, 7] & valid[0] & c.has_lm  # arm 0, wrist v
        x = c.feats[0][rows[0]][m]
        y = c.y[m, 7]
        xs.append(x - x.mean(axis=0))
        ys.append(y - y.mean())
    x, y = np.concatenate(xs), np.concatenate(ys)
    sc = np.sqrt((x**2).sum(axis=0))
    ref = np.linalg.lstsq(x / sc, y, rcond=None)[0] / sc
    assert fitted[0, 7]
    pred, pred_ref = x @ beta[0, 7], x @ ref
    # the same fit (the columns are nearly collinear: compare the predictions)
    assert np.sqrt(np.mean((pred - pred_ref) ** 2)) < 1e-3 * y.std()


@pytest.mark.parametrize("offset", [5.3, -7.6, 0.0])
def test_held_out_clip_is_found_with_the_others_map(offset: float) -> None:
    p = SyncParams()
    total, _ = _totals(p)
    ep, lm = make_clip(140, offset, seed=3, noise_px=2.0)
    est = pooled_estimate(ep, lm, total, None, p)
    assert est.accepted and est.reason == "pooled", est
    assert est.offset_frames == round(offset)
    assert abs(est.offset_subframe - offset) < 0.3
    assert est.misfit < p.pool_max_misfit and est.evidence >= p.pool_min_evidence
    assert est.clips == 10 and len(est.offsets) == len(est.error) > 20


def test_own_contribution_is_left_out() -> None:
    p = SyncParams()
    total, _ = _totals(p)
    s, k = _TRAIN[4]
    ep, lm = make_clip(140, k, seed=s, noise_px=2.0)
    est = pooled_estimate(ep, lm, total, int(k), p)
    assert est.clips == 9
    assert est.accepted and est.offset_frames == int(k)


def test_clip_of_another_setup_keeps_its_own_estimate() -> None:
    p = SyncParams()
    total, _ = _totals(p)
    ep, lm = make_clip(140, 4.0, seed=3, noise_px=2.0, base=True)  # rotated, shifted base
    est = pooled_estimate(ep, lm, total, None, p)
    assert not est.accepted
    assert est.reason == "pooled_misfit" and est.misfit > p.pool_max_misfit


def test_too_few_frames_and_bad_parameters() -> None:
    p = SyncParams()
    total, _ = _totals(p)
    ep, lm = make_clip(30, 2.0, seed=3)
    assert pooled_estimate(ep, lm, total, None, p).reason == "pooled_too_few_frames"
    for bad in ({"pool": "scene"}, {"pool_min_clips": 1}, {"pool_max_misfit": 0.0}):
        with pytest.raises(ArgumentError, match="pool"):
            SyncParams(**bad)


def test_combine_keeps_the_first_pass() -> None:
    p = SyncParams()
    total, _ = _totals(p)
    ep, lm = make_clip(140, 5.3, seed=3, noise_px=2.0)
    est = pooled_estimate(ep, lm, total, None, p)
    first = {"offset_frames": 0, "offset_subframe": 0.0, "status": "released", "reason": "x"}
    out = combine_pooled(first, est, 30.0)
    assert out["status"] == "estimated" and out["reason"] == "pooled"
    assert out["offset_frames"] == 5 and out["offset_s"] == pytest.approx(
        out["offset_subframe"] / 30
    )
    assert out["first_pass"] == first and out["pooled"]["accepted"]
    assert out["curve"]["offsets"] == [float(o) for o in est.offsets]
    rejected = combine_pooled(
        first, pooled_estimate(*make_clip(140, 4.0, seed=3, base=True), total, None, p), 30.0
    )
    assert rejected["status"] == "released" and rejected["pooled"]["reason"] == "pooled_misfit"
    assert "first_pass" not in rejected


def test_cohort_second_pass(tmp_path: Path) -> None:
    root = tmp_path / "synth"
    make_cohort(
        root,
        "main",
        episodes=6,
        seed=5,
        resolution=(32, 18),
        codec="libx264",
        episode_frames=(110, 130),
    )
    store = root / "lm.h5"
    write_ground_truth_store(root, "main", store, noise_px=1.0, missing=0.05, seed=1)
    plain = load_offsets(
        estimate_cohort(root, "main", store, tmp_path / "a.json", pool="none", progress=False)
    )
    kw: dict[str, Any] = {"pool": "cohort", "pool_min_clips": 2}
    out = estimate_cohort(root, "main", store, tmp_path / "b.json", progress=False, **kw)
    import json

    entries = json.loads(out.read_text())["episodes"]
    assert set(entries) == set(plain)
    n_est = sum(r.status == "estimated" for r in plain.values())
    assert n_est >= 2
    for key, e in entries.items():
        if plain[key].status == "rejected":
            continue
        assert "pooled" in e, key  # every clip of the group was scored again
        if e["reason"] == "pooled":
            assert e["first_pass"]["status"] == plain[key].status
        else:  # the first pass's record stands
            assert (e["status"], e["offset_frames"]) == (
                plain[key].status,
                plain[key].offset_frames,
            )
    again = estimate_cohort(root, "main", store, tmp_path / "c.json", progress=False, jobs=2, **kw)
    assert json.loads(again.read_text())["episodes"] == entries  # jobs do not change the result


def test_group_test_by_median_misfit() -> None:
    def est(misfit: float) -> PooledEstimate:
        return PooledEstimate(True, "pooled", 1, 1.0, misfit=misfit, evidence=50.0)

    ests = {f"a{i}": ("leaf:a", est(m)) for i, m in enumerate((1.2, 1.3, 9.0))}
    ests |= {f"b{i}": ("leaf:b", est(m)) for i, m in enumerate((3.5, 1.1, float("nan")))}
    passing, medians = group_test(ests, 2.0)
    assert passing == {"leaf:a"}
    assert medians == {"leaf:a": pytest.approx(1.3), "leaf:b": pytest.approx(3.5)}
    out = combine_pooled(
        {"status": "released", "reason": "x", "offset_frames": 0}, None, 30.0, None, medians
    )
    assert out["status"] == "released" and out["pooled"]["reason"] == "pooled_group_misfit"
    assert out["pooled"]["groups"] == medians
