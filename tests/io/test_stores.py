"""The HDF5 landmark store: round trip, lazy and process-safe reading, refusals, crash safety."""

from __future__ import annotations

import json
import multiprocessing
import os
import pickle
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError, OutputExistsError
from openh_kin.io import stores
from openh_kin.io.stores import (
    EPISODE_ARRAYS,
    LANDMARK_NAMES,
    LANDMARKS_SCHEMA,
    LandmarkStore,
    LandmarkStoreWriter,
    episode_array_shapes,
)
from openh_kin.perception import DEPTH_DESC_NAMES, MASK_DESC_NAMES

LEAF = "Surgical/jhu/lcsr/arcade/cholecystectomy"
KEYS = [f"{LEAF}/episode_{i:06d}" for i in (3, 0, 1)]


def fake_episode(t: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    available = rng.random((t, 2, 6)) < 0.7
    landmarks = rng.random((t, 2, 6, 2)).astype(np.float32)
    landmarks[~available] = np.nan
    mask_desc = rng.standard_normal((t, 2, 46)).astype(np.float32)
    mask_desc[rng.random((t, 2)) < 0.2] = np.nan
    depth_desc = rng.standard_normal((t, 2, 41)).astype(np.float32)
    return {
        "landmarks": landmarks,
        "available": available,
        "mask_desc": mask_desc,
        "depth_desc": depth_desc,
        "score": rng.random((t, 2)).astype(np.float32),
        "n_instances": rng.integers(0, 4, t).astype(np.uint8),
    }


def write_store(path: Path, n: int = 3, t: int = 7) -> dict[str, dict[str, np.ndarray]]:
    data = {k: fake_episode(t + i, seed=i) for i, k in enumerate(KEYS[:n])}
    with LandmarkStoreWriter(
        path, parameters={"segmenter": "gt", "gate": 0.2}, inputs={"a": "sha256:0"}, segmenter="gt"
    ) as w:
        for i, (k, arrays) in enumerate(data.items()):
            w.add_episode(k, arrays, {"tracking_events": [{"frame": i, "event": "swap"}]})
    return data


def assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert set(a) == set(b) == set(EPISODE_ARRAYS)
    for name in EPISODE_ARRAYS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_layout_names() -> None:
    assert LANDMARK_NAMES == (
        "centroid",
        "distal",
        "entry",
        "wrist",
        "left_gripper",
        "right_gripper",
    )
    assert len(MASK_DESC_NAMES) == 46 and len(set(MASK_DESC_NAMES)) == 46
    assert len(DEPTH_DESC_NAMES) == 41 and len(set(DEPTH_DESC_NAMES)) == 41
    assert episode_array_shapes(5)["mask_desc"] == (5, 2, 46)
    assert episode_array_shapes(5)["depth_desc"] == (5, 2, 41)


def test_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    data = write_store(p)
    s = LandmarkStore(p)
    assert s.keys() == sorted(KEYS)
    assert KEYS[0] in s and "x/episode_000009" not in s and 3 not in s
    for k, arrays in data.items():
        got = s.episode(k)
        assert_same(got, arrays)
        assert got["landmarks"].dtype == np.float32 and got["available"].dtype == np.bool_
        assert got["n_instances"].dtype == np.uint8
    assert s.episode_attrs(KEYS[1])["tracking_events"] == [{"frame": 1, "event": "swap"}]
    assert s.episode_attrs(KEYS[1])["frames"] == 8
    a = s.attrs
    assert a["schema"] == "openh_kin.stores.landmarks" and a["schema_version"] == 1
    assert a["parameters"] == {"segmenter": "gt", "gate": 0.2}
    assert a["inputs"] == {"a": "sha256:0"}
    assert a["segmenter"] == "gt" == s.segmenter
    with h5py.File(p) as f:  # nested groups from the slash path, as the contract says
        assert isinstance(f["Surgical/jhu/lcsr"], h5py.Group)
        assert bool(f[KEYS[0]].attrs["complete"]) is True
    s.close()


def test_episode_reads_only_the_named_arrays(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    data = write_store(p)
    with LandmarkStore(p) as s:
        got = s.episode(KEYS[1], ("available", "landmarks"))
        assert sorted(got) == ["available", "landmarks"]
        for name in got:
            np.testing.assert_array_equal(got[name], data[KEYS[1]][name], err_msg=name)
        with pytest.raises(ArgumentError, match=r"no arrays \['wrong'\]"):
            s.episode(KEYS[1], ("landmarks", "wrong"))


def test_zero_frame_episode(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    with LandmarkStoreWriter(p, parameters={}, inputs={}, segmenter="gt") as w:
        w.add_episode(KEYS[0], fake_episode(0))
    assert LandmarkStore(p).episode(KEYS[0])["landmarks"].shape == (0, 2, 6, 2)


def test_open_is_lazy(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    write_store(p)
    s = LandmarkStore(p)
    # No handle is held after construction: a writer may open the file (HDF5 locks it otherwise).
    with h5py.File(p, "r+") as f:
        f.attrs["touched"] = 1
    s.episode(KEYS[0])
    assert s._file is not None
    s.close()
    assert s._file is None
    s.episode(KEYS[0])  # reopens
    with s:
        pass
    assert s._file is None


def test_pickle_keeps_only_the_path(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    data = write_store(p)
    s = LandmarkStore(p)
    s.episode(KEYS[0])
    blob = pickle.dumps(s)
    assert len(blob) < 300
    s2 = pickle.loads(blob)
    assert s2.keys() == s.keys()
    assert_same(s2.episode(KEYS[2]), data[KEYS[2]])


def _run_in_fork(work: Callable[[], object], timeout_s: int = 20) -> object:
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        code = 1
        try:
            os.close(rfd)
            signal.signal(signal.SIGALRM, signal.SIG_DFL)
            signal.alarm(timeout_s)
            os.write(wfd, pickle.dumps(work()))
            code = 0
        finally:
            os._exit(code)
    os.close(wfd)
    with os.fdopen(rfd, "rb") as fh:
        blob = fh.read()
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0, f"forked child failed: status {status}"
    return pickle.loads(blob)


def test_forked_worker_reads_with_parent_handle_open(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    data = write_store(p)
    s = LandmarkStore(p)
    s.episode(KEYS[0])  # the parent holds an open handle when the worker forks
    parent_handle = s._file

    def child() -> object:
        got = s.episode(KEYS[1])
        return (s._file is not parent_handle, float(np.nansum(got["mask_desc"])))

    reopened, total = _run_in_fork(child)  # type: ignore[misc]
    assert reopened
    assert total == pytest.approx(float(np.nansum(data[KEYS[1]]["mask_desc"])))
    # the parent's handle still works after the child has gone
    assert_same(s.episode(KEYS[2]), data[KEYS[2]])


def test_spawned_worker_reads(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    data = write_store(p)
    s = LandmarkStore(p)
    s.episode(KEYS[0])
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        got = pool.apply(s.episode, (KEYS[1],))
    assert_same(got, data[KEYS[1]])


def test_missing_file_and_key(tmp_path: Path) -> None:
    with pytest.raises(DatasetNotFoundError, match="does not exist"):
        LandmarkStore(tmp_path / "nope.h5")
    p = tmp_path / "lm.h5"
    write_store(p)
    with pytest.raises(DatasetNotFoundError, match="no episode"):
        LandmarkStore(p).episode(f"{LEAF}/episode_000099")


@pytest.mark.parametrize(
    ("schema", "version", "match"),
    [
        ("openh_kin.stores.features", 1, "schema is 'openh_kin.stores.features'"),
        ("openh_kin.stores.landmarks", 2, "newer openh-kin"),
        (None, None, "no 'schema' attribute"),
    ],
)
def test_refuses_other_schema_or_version(
    tmp_path: Path, schema: str | None, version: int | None, match: str
) -> None:
    p = tmp_path / "other.h5"
    with h5py.File(p, "w") as f:
        if schema is not None:
            f.attrs["schema"] = schema
            f.attrs["schema_version"] = version
    with pytest.raises(FormatError, match=match) as info:
        LandmarkStore(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(FormatError):
        LandmarkStoreWriter(p, parameters={}, inputs={}, segmenter="gt", resume=True)


def test_truncated_file_is_one_line_format_error(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    write_store(p)
    blob = p.read_bytes()
    p.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(FormatError) as info:
        LandmarkStore(p)
    msg = str(info.value)
    assert str(p) in msg and "truncated or damaged" in msg and "\n" not in msg
    p.write_bytes(b"not hdf5 at all")
    with pytest.raises(FormatError, match="not a readable HDF5"):
        LandmarkStore(p)


def test_damaged_episode_bytes_name_file_and_episode(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    data = write_store(p)
    with h5py.File(p) as f:
        offset = f[KEYS[1]]["mask_desc"].id.get_chunk_info(0).byte_offset
    with open(p, "r+b") as fh:
        fh.seek(offset + 10)
        b = fh.read(8)
        fh.seek(offset + 10)
        fh.write(bytes(x ^ 0xFF for x in b))
    s = LandmarkStore(p)
    with pytest.raises(FormatError) as info:
        s.episode(KEYS[1])
    msg = str(info.value)
    assert str(p) in msg and KEYS[1] in msg and "mask_desc" in msg and "\n" not in msg
    assert_same(s.episode(KEYS[0]), data[KEYS[0]])
    assert_same(s.episode(KEYS[2]), data[KEYS[2]])


def test_wrong_shape_in_file_is_format_error(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    write_store(p)
    with h5py.File(p, "r+") as f:
        g = f[KEYS[0]]
        del g["score"]
        g.create_dataset("score", data=np.zeros((7, 3), np.float32))
        del f[KEYS[1]]["depth_desc"]
    s = LandmarkStore(p)
    with pytest.raises(FormatError, match=r"episode .*episode_000003: score has shape \(7, 3\)"):
        s.episode(KEYS[0])
    with pytest.raises(FormatError, match="'depth_desc' is missing"):
        s.episode(KEYS[1])


def _crash_while_writing(path: Path) -> None:
    """In a forked child: write two episodes, die (no close) inside the third."""

    def work() -> object:
        w = LandmarkStoreWriter(path, parameters={"p": 1}, inputs={}, segmenter="gt")
        w.add_episode(KEYS[0], fake_episode(5, 0))
        w.add_episode(KEYS[1], fake_episode(6, 1))
        real = h5py.Group.create_dataset
        calls = [0]

        def dying(self: Any, name: str, *a: Any, **kw: Any) -> Any:
            calls[0] += 1
            if calls[0] == 3:
                os._exit(0)  # killed mid-episode: no flush, no close
            return real(self, name, *a, **kw)

        h5py.Group.create_dataset = dying  # type: ignore[method-assign]
        w.add_episode(KEYS[2], fake_episode(7, 2))
        return None

    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            os.close(rfd)
            signal.signal(signal.SIGALRM, signal.SIG_DFL)
            signal.alarm(20)
            work()
        finally:
            os._exit(1)
    os.close(wfd)
    os.close(rfd)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def test_crash_mid_episode_leaves_finished_episodes_readable(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    _crash_while_writing(p)
    s = LandmarkStore(p)
    assert s.keys() == sorted(KEYS[:2])
    assert_same(s.episode(KEYS[0]), fake_episode(5, 0))
    assert_same(s.episode(KEYS[1]), fake_episode(6, 1))
    # the half-written episode: one line naming file and episode
    assert s.incomplete == (KEYS[2],)
    assert KEYS[2] not in s
    with pytest.raises(FormatError) as info:
        s.episode(KEYS[2])
    msg = str(info.value)
    assert str(p) in msg and KEYS[2] in msg and "incomplete" in msg and "\n" not in msg
    # a writer cannot open the file while this process reads it
    with pytest.raises(ArgumentError, match="close the readers"):
        LandmarkStoreWriter(p, parameters={"p": 1}, inputs={}, segmenter="gt", resume=True)
    s.close()
    # resuming keeps the finished ones and redoes the unfinished one
    with LandmarkStoreWriter(p, parameters={"p": 1}, inputs={}, segmenter="gt", resume=True) as w:
        assert w.done == frozenset(KEYS[:2]) and w.resumed
        assert KEYS[0] in w and KEYS[2] not in w
        w.add_episode(KEYS[2], fake_episode(7, 2))
    s = LandmarkStore(p)
    assert s.keys() == sorted(KEYS) and s.incomplete == ()
    assert_same(s.episode(KEYS[2]), fake_episode(7, 2))


def test_writer_refusals(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    write_store(p, n=1)
    with pytest.raises(OutputExistsError, match="already exists"):
        LandmarkStoreWriter(p, parameters={}, inputs={}, segmenter="gt")
    with pytest.raises(ArgumentError, match="exclude each other"):
        LandmarkStoreWriter(p, parameters={}, inputs={}, segmenter="gt", force=True, resume=True)
    with pytest.raises(ArgumentError, match="gate"):
        LandmarkStoreWriter(
            p, parameters={"segmenter": "gt", "gate": 0.3}, inputs={}, segmenter="gt", resume=True
        )
    with pytest.raises(ArgumentError, match="segmenter"):
        LandmarkStoreWriter(
            p,
            parameters={"segmenter": "gt", "gate": 0.2},
            inputs={},
            segmenter="classical",
            resume=True,
        )
    # force starts over
    with LandmarkStoreWriter(p, parameters={}, inputs={}, segmenter="masks", force=True) as w:
        assert w.done == frozenset()
        with pytest.raises(ArgumentError, match="not '<leaf>/episode_<index:06d>'"):
            w.add_episode("episode_1", fake_episode(3))
        with pytest.raises(ArgumentError, match="missing \\['n_instances'\\]"):
            w.add_episode(KEYS[0], {k: v for k, v in fake_episode(3).items() if k != "n_instances"})
        bad = fake_episode(3)
        bad["mask_desc"] = bad["mask_desc"][:, :, :45]
        with pytest.raises(ArgumentError, match=r"mask_desc has shape \(3, 2, 45\)"):
            w.add_episode(KEYS[0], bad)
        bad = fake_episode(3)
        bad["available"][0, 0, 0] = not bad["available"][0, 0, 0]
        with pytest.raises(ArgumentError, match="finite exactly where available"):
            w.add_episode(KEYS[0], bad)
        bad = fake_episode(3)
        bad["landmarks"][bad["available"]] += 2.0
        with pytest.raises(ArgumentError, match=r"in \[0, 1\]"):
            w.add_episode(KEYS[0], bad)
        w.add_episode(KEYS[0], fake_episode(3))
        with pytest.raises(ArgumentError, match="already in the store"):
            w.add_episode(KEYS[0], fake_episode(3))
    assert LandmarkStore(p).segmenter == "masks"
    with pytest.raises(ArgumentError, match="closed"):
        w.add_episode(KEYS[1], fake_episode(3))


def test_header_is_the_schema_header(tmp_path: Path) -> None:
    p = tmp_path / "lm.h5"
    write_store(p, n=1)
    with h5py.File(p) as f:
        expected = LANDMARKS_SCHEMA.h5_attrs({"segmenter": "gt", "gate": 0.2}, {"a": "sha256:0"})
        for k, v in expected.items():
            got = f.attrs[k]
            assert (got.decode() if isinstance(got, bytes) else got) == v
        assert json.loads(f.attrs["parameters"]) == {"gate": 0.2, "segmenter": "gt"}
    assert stores.LANDMARK_NAMES is LANDMARK_NAMES
