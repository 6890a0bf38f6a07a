"""openh_kin.io.array_stores: schema checks, incomplete episodes, shapes, visual store."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from openh_kin.errors import ArgumentError, FormatError
from openh_kin.io.array_stores import (
    FeatureStore,
    FeatureStoreWriter,
    VisualStore,
    VisualStoreWriter,
)

KEY = "Surgical/x/leaf/episode_000001"
PARAMS = {"grid": [2, 3], "projection_dim": 128}


def test_feature_store_round_trip_and_incomplete(tmp_path: Path) -> None:
    p = tmp_path / "f.h5"
    a = np.random.default_rng(0).standard_normal((4, 2, 3, 128)).astype(np.float16)
    with FeatureStoreWriter(p, parameters=PARAMS, inputs={}) as w:
        w.add_episode(KEY, {"features": a})
        with pytest.raises(ArgumentError, match="shape"):
            w.add_episode("Surgical/x/leaf/episode_000002", {"features": a[:, :1]})
    with h5py.File(p, "r+") as f:  # an interrupted episode: group written, not complete
        f.create_group("Surgical/x/leaf/episode_000003").attrs["complete"] = False
    st = FeatureStore(p)
    assert st.keys() == [KEY] and st.incomplete == ("Surgical/x/leaf/episode_000003",)
    np.testing.assert_array_equal(st.episode(KEY)["features"], a)
    with pytest.raises(FormatError, match="incomplete"):
        st.episode("Surgical/x/leaf/episode_000003")
    st.close()
    with FeatureStoreWriter(p, parameters=PARAMS, inputs={}, resume=True) as w:
        assert w.done == frozenset({KEY})
    assert FeatureStore(p).incomplete == ()


def test_schema_mismatch(tmp_path: Path) -> None:
    p = tmp_path / "v.h5"
    with VisualStoreWriter(p, parameters={}, inputs={}) as w:
        t = 3
        w.add_episode(
            KEY,
            {
                "x_app": np.zeros((t, 2, 128)),
                "quat_xyzw": np.tile([0, 0, 0, 1.0], (t, 2, 1)),
                "jaw_rad": np.zeros((t, 2)),
                "position_centered_m": np.zeros((t, 2, 3)),
            },
        )
    assert VisualStore(p).episode(KEY)["x_app"].dtype == np.float32
    with pytest.raises(FormatError, match="openh_kin.stores.features"):
        FeatureStore(p)
    with (
        pytest.raises(ArgumentError, match="non-finite"),
        VisualStoreWriter(tmp_path / "w.h5", parameters={}, inputs={}) as w,
    ):
        w.add_episode(
            KEY,
            {
                "x_app": np.full((1, 2, 128), np.nan),
                "quat_xyzw": np.zeros((1, 2, 4)),
                "jaw_rad": np.zeros((1, 2)),
                "position_centered_m": np.zeros((1, 2, 3)),
            },
        )
