"""Atomic writes, --force semantics and provenance headers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from openh_kin import __version__
from openh_kin.errors import DatasetNotFoundError, FormatError, OutputExistsError
from openh_kin.files import (
    atomic_path,
    atomic_write_text,
    hash_bytes,
    hash_file,
    hash_files,
    read_json,
    write_json,
)


def test_write_json_header_is_deterministic(tmp_path: Path) -> None:
    p = tmp_path / "out.json"
    write_json(p, {"x": [1, 2]}, schema="openh-kin/test", schema_version=1, parameters={"seed": 0})
    first = p.read_bytes()
    obj = json.loads(first)
    assert obj["schema"] == "openh-kin/test"
    assert obj["schema_version"] == 1
    assert obj["openh_kin_version"] == __version__
    assert obj["parameters"] == {"seed": 0}
    write_json(
        p,
        {"x": [1, 2]},
        schema="openh-kin/test",
        schema_version=1,
        parameters={"seed": 0},
        force=True,
    )
    assert p.read_bytes() == first


def test_never_overwrite_without_force(tmp_path: Path) -> None:
    p = tmp_path / "a.txt"
    atomic_write_text(p, "one")
    with pytest.raises(OutputExistsError, match="--force"):
        atomic_write_text(p, "two")
    assert p.read_text() == "one"
    atomic_write_text(p, "two", force=True)
    assert p.read_text() == "two"


def test_atomic_path_leaves_nothing_on_failure(tmp_path: Path) -> None:
    p = tmp_path / "sub" / "b.bin"
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        tmp.write_bytes(b"partial")
        raise RuntimeError("boom")
    assert not p.exists()
    assert list((tmp_path / "sub").iterdir()) == []


def test_reserved_keys_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="reserved"):
        write_json(tmp_path / "c.json", {"schema": 1}, schema="s", schema_version=1)


def test_read_json_checks_schema_and_version(tmp_path: Path) -> None:
    p = tmp_path / "d.json"
    write_json(p, {}, schema="openh-kin/x", schema_version=3)
    assert read_json(p, schema="openh-kin/x", max_version=3)["schema_version"] == 3
    with pytest.raises(FormatError, match="schema_version 3 is not supported"):
        read_json(p, schema="openh-kin/x", max_version=2)
    with pytest.raises(FormatError, match="expected 'openh-kin/y'"):
        read_json(p, schema="openh-kin/y")
    with pytest.raises(DatasetNotFoundError):
        read_json(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(FormatError, match="not valid JSON"):
        read_json(tmp_path / "bad.json")


def test_hashes(tmp_path: Path) -> None:
    (tmp_path / "a").write_bytes(b"x")
    (tmp_path / "b").write_bytes(b"y")
    assert hash_file(tmp_path / "a") == hash_bytes(b"x")
    h1 = hash_files([tmp_path / "b", tmp_path / "a"], root=tmp_path)
    h2 = hash_files([tmp_path / "a", tmp_path / "b"], root=tmp_path)
    assert h1 == h2 and h1.startswith("sha256:")
    (tmp_path / "b").write_bytes(b"z")
    assert hash_files([tmp_path / "a", tmp_path / "b"], root=tmp_path) != h1


# -- Schema ------------------------------------------------------------------------------------
def test_schema_round_trip_and_version_policy(tmp_path):
    import h5py
    from pydantic import BaseModel

    from openh_kin.errors import ArgumentError, FormatError
    from openh_kin.files import Schema, validate_model

    s = Schema("openh_kin.test_thing", 2, oldest=1)
    p = s.write_json(tmp_path / "a.json", {"x": 1}, parameters={"k": 3})
    obj = s.read_json(p)
    assert obj["x"] == 1 and obj["schema_version"] == 2 and obj["parameters"] == {"k": 3}
    assert s.check("openh_kin.test_thing", 1, where="f") == 1
    with pytest.raises(FormatError, match="newer openh-kin.*upgrade"):
        s.check("openh_kin.test_thing", 3, where="f")
    with pytest.raises(FormatError, match="too old"):
        Schema("openh_kin.test_thing", 3, oldest=2).check("openh_kin.test_thing", 1, where="f")
    with pytest.raises(FormatError, match="expected 'openh_kin.test_thing'"):
        s.check("openh_kin.other", 1, where="f")
    with pytest.raises(FormatError, match="not an integer"):
        s.check("openh_kin.test_thing", "2", where="f")
    with pytest.raises(ArgumentError):
        Schema("Bad Id", 1)
    with h5py.File(tmp_path / "a.h5", "w") as f:
        f.attrs.update(s.h5_attrs(parameters={"a": 1}))
    with h5py.File(tmp_path / "a.h5", "r") as f:
        assert s.check_h5(f.attrs, where="a.h5") == 2

    class M(BaseModel):
        name: str
        n: int

    assert validate_model(M, {"name": "a", "n": 2}, where="f.json").n == 2
    with pytest.raises(FormatError, match=r"f.json: n: value 'x'"):
        validate_model(M, {"name": "a", "n": "x"}, where="f.json")


def test_atomic_files_honour_the_umask(tmp_path):
    import os
    import stat

    from openh_kin.files import atomic_write_text

    old = os.umask(0o022)
    try:
        p = atomic_write_text(tmp_path / "x.txt", "hi")
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o644


def test_atomic_path_errors_are_one_line(tmp_path):
    import os

    from openh_kin.errors import OutputError
    from openh_kin.files import atomic_write_text

    (tmp_path / "d").mkdir()
    with pytest.raises(OutputError, match="is a directory"):
        atomic_write_text(tmp_path / "d", "x", force=True)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="cannot write"):
        atomic_write_text(blocker / "sub" / "out.txt", "x")
    if os.geteuid() != 0:  # root ignores permissions
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        with pytest.raises(OutputError, match="cannot write"):
            atomic_write_text(ro / "out.txt", "x")


def test_stale_temporaries_of_a_killed_write_are_removed(tmp_path):
    from openh_kin.files import atomic_write_text

    stale = tmp_path / ".out[1].json.abc123.tmp"
    stale.write_text("half")
    other = tmp_path / ".other.json.abc.tmp"
    other.write_text("keep")
    atomic_write_text(tmp_path / "out[1].json", "{}")
    assert not stale.exists() and other.exists()
    assert (tmp_path / "out[1].json").read_text() == "{}"
