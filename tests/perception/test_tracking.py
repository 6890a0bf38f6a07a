"""Arm assignment by entry point and tracking: crossings, one instrument, re-entry, blobs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from openh_kin.cohorts import Cohort
from openh_kin.errors import ArgumentError, FormatError
from openh_kin.perception.geometry import instance_geometry
from openh_kin.perception.tracking import ArmTracker, TrackerConfig, entry_side

W, H = 320, 180


def inst(p0: tuple[float, float], p1: tuple[float, float], width: int = 9):  # type: ignore[no-untyped-def]
    m = np.zeros((H, W), np.uint8)
    cv2.line(m, (round(p0[0]), round(p0[1])), (round(p1[0]), round(p1[1])), 1, width)
    return instance_geometry(m.astype(bool))


def blob(x: int, y: int, r: int = 3):  # type: ignore[no-untyped-def]
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (x, y), r, 1, -1)
    return instance_geometry(m.astype(bool))


def right_tool(tip_x: float, tip_y: float = 90.0):  # type: ignore[no-untyped-def]
    return inst((W + 30, 70), (tip_x, tip_y))


def left_tool(tip_x: float, tip_y: float = 100.0):  # type: ignore[no-untyped-def]
    return inst((-30, 110), (tip_x, tip_y))


def test_entry_side_comes_from_the_cohort_registry(tmp_path: Path) -> None:
    from openh_kin.cohorts import get_cohort

    for name in ("main", "cao", "hamlyn", "jhu_extra"):
        assert get_cohort(name).entry_sides == {"psm1": "right", "psm2": "left"}
        assert entry_side(name) == {"psm1": "right", "psm2": "left"}
    assert entry_side("some-new-cohort") == {"psm1": "right", "psm2": "left"}
    with pytest.raises(ArgumentError, match="opposite sides"):
        ArmTracker(TrackerConfig(sides={"psm1": "right", "psm2": "top"}))
    # a cohort file with its own convention, and one without the field
    obj = {
        "name": "from_above",
        "leaves": ["Surgical/x/y"],
        "entry_sides": {"psm1": "top", "psm2": "bottom"},
    }
    path = tmp_path / "from_above.json"
    path.write_text(json.dumps(obj))
    assert entry_side(str(path)) == {"psm1": "top", "psm2": "bottom"}
    c = Cohort.from_dict({"name": "plain", "leaves": ["Surgical/x/y"]})
    assert c.entry_sides is None and entry_side(c) == {"psm1": "right", "psm2": "left"}
    # the field stays out of the definition hash (splits files keep matching)
    with_sides = Cohort.from_dict({**obj, "name": "plain"})
    assert with_sides.definition_hash() == c.definition_hash()
    assert Cohort.from_dict(with_sides.to_dict()).entry_sides == obj["entry_sides"]


@pytest.mark.parametrize(
    ("sides", "message"),
    [
        ({"psm1": "right"}, "must name exactly psm1 and psm2"),
        ({"psm1": "right", "psm2": "up"}, "sides must be among"),
        ({"psm1": "right", "psm2": "top"}, "opposite sides"),
        ({"psm1": "left", "psm2": "left"}, "opposite sides"),
    ],
)
def test_registry_entry_sides_are_validated(sides: dict[str, str], message: str) -> None:
    obj = {"name": "bad", "leaves": ["Surgical/x/y"], "entry_sides": sides}
    with pytest.raises(FormatError, match=f"cohort 'bad'.*entry_sides.*{message}"):
        Cohort.from_dict(obj, source="bad.json")


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_two_instruments_by_side_in_any_order(order: tuple[int, int]) -> None:
    tr = ArmTracker()
    geoms = [right_tool(180), left_tool(140)]
    shuffled = [geoms[i] for i in order]
    got = tr.update(0, shuffled)
    assert [shuffled[i] for i in got] == geoms  # type: ignore[index]
    assert [e["event"] for e in tr.events] == ["enter", "enter"]


def test_side_convention_can_be_flipped() -> None:
    tr = ArmTracker(TrackerConfig(sides={"psm1": "left", "psm2": "right"}))
    geoms = [right_tool(180), left_tool(140)]
    assert tr.update(0, geoms) == [1, 0]


def test_crossing_keeps_identities() -> None:
    # the tips sweep past each other: PSM1's tip moves far left, PSM2's far right; entries stay
    tr = ArmTracker()
    for t, s in enumerate(np.linspace(0.0, 1.0, 30)):
        a = right_tool(200 - 170 * s, 90 + 20 * s)
        b = left_tool(120 + 170 * s, 100 - 20 * s)
        order = [a, b] if t % 2 else [b, a]
        got = tr.update(t, order)
        assert order[got[0]] is a and order[got[1]] is b, t  # type: ignore[index]


def test_one_instrument_leaving_and_reentering() -> None:
    tr = ArmTracker()
    for t in range(5):
        assert tr.update(t, [left_tool(140), right_tool(180)]) == [1, 0]
    for t in range(5, 30):  # PSM1 has left the view
        assert tr.update(t, [left_tool(140 + t)]) == [None, 0]
    got = tr.update(30, [right_tool(220), left_tool(170)])  # PSM1 back after 25 frames
    assert got == [0, 1]
    kinds = [(e["event"], e.get("arm")) for e in tr.events]
    assert ("lost", "psm1") in kinds
    assert kinds[-1] == ("enter", "psm1")


def test_single_instrument_from_the_start_goes_by_image_half() -> None:
    tr = ArmTracker()
    assert tr.update(0, [left_tool(120)]) == [None, 0]
    tr2 = ArmTracker()
    assert tr2.update(0, [right_tool(200)]) == [0, None]


def test_empty_frames_and_short_gaps() -> None:
    tr = ArmTracker()
    assert tr.update(0, []) == [None, None]
    tr.update(1, [right_tool(200), left_tool(120)])
    for t in range(2, 6):
        assert tr.update(t, []) == [None, None]
    # a short gap: the tracks still match even with only one instrument back, on PSM2's side
    assert tr.update(6, [left_tool(125)]) == [None, 0]


def test_instrument_not_touching_the_border() -> None:
    tr = ArmTracker()
    tr.update(0, [right_tool(200), left_tool(110)])
    # PSM1's shaft near the border is hidden (e.g. by the other instrument): the visible piece
    # does not touch the border; it continues PSM1's track by centroid
    piece = inst((300, 74), (200, 90))
    assert piece is not None and not piece.entry_on_border
    assert tr.update(1, [left_tool(110), piece]) == [1, 0]


def test_spurious_blob_is_dropped() -> None:
    tr = ArmTracker()
    spot = blob(160, 30)
    got = tr.update(0, [spot, right_tool(200), left_tool(110)])
    assert got == [1, 2]
    assert tr.update(1, [blob(60, 160)]) == [None, None]
    assert sum(e["event"] == "spurious" for e in tr.events) == 2
    assert ArmTracker.summarise(tr.events)["spurious"] == 2


def test_new_instance_on_the_wrong_side_of_the_other_arm_is_not_assigned() -> None:
    tr = ArmTracker()
    tr.update(0, [left_tool(110)])  # PSM2 only
    # a big instrument-like piece entering from the left, left of PSM2's entry: cannot be PSM1
    other = inst((-30, 20), (90, 40))
    got = tr.update(1, [left_tool(111), other])
    assert got[1] == 0 and got[0] is None
    assert any(e["event"] == "side_conflict" for e in tr.events)
