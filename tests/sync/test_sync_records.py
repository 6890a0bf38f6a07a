"""Offsets and retained-interval files: round trips, schema checks, manifest compatibility."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from openh_kin.cohorts import load_manifest
from openh_kin.errors import FormatError, OutputExistsError
from openh_kin.sync import (
    OFFSETS_SCHEMA,
    RETAINED_SCHEMA,
    DroppedRange,
    OffsetRecord,
    load_offsets,
    load_retained,
    read_retained,
    write_offsets,
    write_retained,
)

KEY_A = "Surgical/jhu/lcsr/arcade/cautery/episode_000000"
KEY_B = "Surgical/jhu/lcsr/arcade/cautery/episode_000001"


def records() -> dict[str, OffsetRecord]:
    return {
        KEY_A: OffsetRecord(
            offset_frames=4,
            offset_subframe=4.25,
            offset_s=4.25 / 30,
            status="estimated",
            reason="confident",
            cv_error_at_offset=1e-4,
            cv_error_at_zero=3e-3,
            frames_used=90,
            curve_offsets=(3.0, 4.0, 5.0),
            curve_cv_error=(2e-4, 1e-4, math.nan),
        ),
        KEY_B: OffsetRecord(
            offset_frames=0,
            offset_subframe=0.0,
            offset_s=0.0,
            status="released",
            reason="no_landmarks",
            cv_error_at_offset=None,
            cv_error_at_zero=None,
            frames_used=0,
        ),
    }


def test_offsets_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "offsets.json"
    write_offsets(path, records(), parameters={"max_offset_s": 1.0}, summary={"n": 2})
    obj = json.loads(path.read_text())
    assert obj["schema"] == OFFSETS_SCHEMA.id
    assert obj["schema_version"] == 1
    assert obj["parameters"] == {"max_offset_s": 1.0}
    assert obj["episodes"][KEY_A]["curve"]["cv_error"] == [2e-4, 1e-4, None]
    back = load_offsets(path)
    a, b = back[KEY_A], back[KEY_B]
    assert a.offset_frames == 4
    assert a.curve_cv_error[:2] == (2e-4, 1e-4)
    assert math.isnan(a.curve_cv_error[2])
    assert a.applied_offset == 4.25
    assert b.applied_offset == 0.0
    assert b.curve_offsets == ()
    with pytest.raises(OutputExistsError):
        write_offsets(path, records())
    write_offsets(path, records(), force=True)


def test_offsets_are_deterministic(tmp_path: Path) -> None:
    write_offsets(tmp_path / "a.json", records())
    write_offsets(tmp_path / "b.json", dict(reversed(list(records().items()))))
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()


def test_offsets_schema_checks(tmp_path: Path) -> None:
    path = tmp_path / "offsets.json"
    write_offsets(path, records())
    obj = json.loads(path.read_text())
    obj["schema_version"] = 2
    (tmp_path / "new.json").write_text(json.dumps(obj))
    with pytest.raises(FormatError, match="upgrade openh-kin"):
        load_offsets(tmp_path / "new.json")
    obj["schema_version"] = 1
    obj["schema"] = "openh_kin.splits"
    (tmp_path / "other.json").write_text(json.dumps(obj))
    with pytest.raises(FormatError, match="expected 'openh_kin.sync.offsets'"):
        load_offsets(tmp_path / "other.json")
    obj["schema"] = OFFSETS_SCHEMA.id
    obj["episodes"][KEY_A]["status"] = "maybe"
    (tmp_path / "bad.json").write_text(json.dumps(obj))
    with pytest.raises(FormatError, match=r"episodes\..*status"):
        load_offsets(tmp_path / "bad.json")
    obj["episodes"][KEY_A]["status"] = "estimated"
    obj["episodes"][KEY_A]["curve"]["cv_error"] = [1.0]
    (tmp_path / "bad2.json").write_text(json.dumps(obj))
    with pytest.raises(FormatError, match="curve has 3 offsets and 1 errors"):
        load_offsets(tmp_path / "bad2.json")


def test_record_checks() -> None:
    with pytest.raises(FormatError, match="status"):
        OffsetRecord(0, 0.0, 0.0, "guess", "", None, None, 0)
    with pytest.raises(FormatError, match="curve"):
        OffsetRecord(0, 0.0, 0.0, "released", "", None, None, 0, (1.0,), ())


def test_retained_round_trip_and_manifest(tmp_path: Path) -> None:
    path = tmp_path / "retained.json"
    write_retained(
        path,
        {KEY_A: ((0, 20), (30, 50)), KEY_B: ()},
        dropped={
            KEY_A: (DroppedRange(20, 30, "idle"), DroppedRange(50, 60, "low_coverage")),
            KEY_B: (DroppedRange(0, 40, "disagreement"),),
        },
        offsets={KEY_A: 4.25, KEY_B: 0.0},
        parameters={"min_coverage": 0.5},
    )
    assert json.loads(path.read_text())["schema"] == RETAINED_SCHEMA.id
    assert load_retained(path) == {KEY_A: ((0, 20), (30, 50)), KEY_B: ()}
    full = read_retained(path)
    assert full.dropped[KEY_A][0] == DroppedRange(20, 30, "idle")
    assert full.offsets[KEY_A] == 4.25
    assert full.header["parameters"] == {"min_coverage": 0.5}
    # the same file is a cohort episode manifest with retained intervals
    man = load_manifest(path)
    assert man.kind == "intervals"
    assert man.keys == (KEY_A,)  # nothing retained: not in the cohort
    assert man.retained_frames(KEY_A) == 40


def test_retained_checks(tmp_path: Path) -> None:
    path = tmp_path / "retained.json"
    write_retained(path, {KEY_A: ((0, 20),)})
    obj = json.loads(path.read_text())
    obj["retained"][KEY_A] = [[0, 20], [10, 30]]
    path.write_text(json.dumps(obj))
    with pytest.raises(FormatError, match="overlap"):
        load_retained(path)
    obj["retained"][KEY_A] = [[5, 5]]
    path.write_text(json.dumps(obj))
    with pytest.raises(FormatError, match="start < stop"):
        load_retained(path)
    obj["retained"][KEY_A] = [[0, "x"]]
    path.write_text(json.dumps(obj))
    with pytest.raises(FormatError, match=KEY_A.split("/")[0]):
        load_retained(path)
