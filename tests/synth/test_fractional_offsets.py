"""Fractional offsets in the generator: recorded in the manifest, shown by the video states."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from openh_kin.io.lerobot import LeafReader
from openh_kin.synth import GroundTruth, make_cohort


def test_fractional_offsets(tmp_path: Path) -> None:
    kw = dict(
        episodes=3,
        seed=2,
        resolution=(32, 18),
        codec="libx264",
        episode_frames=(40, 50),
        gap_share=0.0,
    )
    plain = make_cohort(tmp_path / "a", "main", **kw)  # type: ignore[arg-type]
    frac = make_cohort(tmp_path / "b", "main", fractional_offsets=True, **kw)  # type: ignore[arg-type]
    assert frac.data["parameters"]["fractional_offsets"] is True
    assert "fractional_offsets" not in plain.data["parameters"]
    assert frac.offsets() == plain.offsets()  # the integer part is drawn as before
    sub = frac.subframe_offsets()
    assert plain.subframe_offsets() == {k: float(v) for k, v in plain.offsets().items()}
    for key, k in frac.offsets().items():
        assert abs(sub[key] - k) <= 0.5 and sub[key] != k
    lf = frac.leaves[0]
    reader = LeafReader(tmp_path / "b" / lf["path"])
    with GroundTruth(tmp_path / "b" / lf["ground_truth"]) as gt:
        for ep_rec in lf["episodes"]:
            ep = reader.read_episode(ep_rec["episode_index"])
            g = gt.episode(ep_rec["episode_index"])
            o = sub[ep_rec["key"]]
            base = int(np.floor(o))
            w = o - base
            t = np.arange(max(0, -base), min(ep.n_frames, ep.n_frames - base - 1))
            pos = ep.position_m  # (A, T, 3), base frame = camera frame for JHU leaves
            expect = (1 - w) * pos[:, t + base] + w * pos[:, t + base + 1]
            # recorded states are float32 in the leaf; the shown state is interpolated exactly
            np.testing.assert_allclose(
                g.video_state[t, :, :3], expect.transpose(1, 0, 2), atol=2e-6
            )
