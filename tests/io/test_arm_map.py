"""ArmMap: arm columns from names, modality.json and layouts; quaternion order; overrides."""

from __future__ import annotations

import json

import numpy as np
import pytest
from factories import edit_json
from leaf_helpers import STATE, f32

from openh_kin.errors import (
    DatasetNotFoundError,
    FormatError,
)
from openh_kin.io.inspect import summarize_leaf
from openh_kin.io.lerobot import ArmMap, LeafReader


# --------------------------------------------------------------------------------------------
# quaternion order
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["jhu", "hamlyn"])
def test_wxyz_leaf_is_converted_to_xyzw(make_leaf, layout):
    built = make_leaf(n_episodes=1, layout=layout, quat_order="wxyz")
    r = LeafReader(built.path)
    assert r.arm_map.quat_order == {"psm1": "wxyz", "psm2": "wxyz"}
    ep = r.read_episode(0)
    src = built.episodes[0]
    np.testing.assert_array_equal(ep.arms["psm1"].quat_xyzw, f32(src.arms["psm1"].quat_xyzw))
    assert ep.provenance["quat_order"]["psm2"] == "wxyz"
    # the stored column really is scalar-first
    col = STATE if layout == "jhu" else "observation.state.right_arm_cartesian"
    stored = r.read_columns(0, [col])[col]
    np.testing.assert_array_equal(stored[:, 3], src.arms["psm1"].quat_xyzw[:, 3].astype(np.float32))


@pytest.mark.parametrize(
    ("names", "order"),
    [
        (["x", "y", "z", "w", "x", "y", "z", "gripper"], "wxyz"),
        (["x", "y", "z", "x", "y", "z", "w", "gripper"], "xyzw"),
        (["pos_x", "pos_y", "pos_z", "qw", "qx", "qy", "qz", "jaw"], "wxyz"),
        (
            [
                [
                    "position.x",
                    "position.y",
                    "position.z",
                    "quat_x",
                    "quat_y",
                    "quat_z",
                    "quat_w",
                    "jaw",
                ]
            ],
            "xyzw",
        ),
        ({"motors": ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"]}, "xyzw"),
    ],
)
def test_quaternion_order_from_names(make_leaf, names, order):
    built = make_leaf(n_episodes=1, layout="hamlyn", quat_order=order)

    def set_names(info):
        for k in ("observation.state.left_arm_cartesian", "observation.state.right_arm_cartesian"):
            info["features"][k]["names"] = names

    edit_json(built.path / "meta/info.json", set_names)
    r = LeafReader(built.path)
    assert r.arm_map.quat_order["psm1"] == order
    ep = r.read_episode(0)
    np.testing.assert_array_equal(
        ep.arms["psm2"].quat_xyzw, f32(built.episodes[0].arms["psm2"].quat_xyzw)
    )


def test_refuses_to_guess_quaternion_order_then_accepts_overrides(make_leaf, tmp_path):
    built = make_leaf(n_episodes=2, layout="hamlyn", with_modality=False, name="suturing_1")

    def drop_names(info):
        for k in ("observation.state.left_arm_cartesian", "observation.state.right_arm_cartesian"):
            info["features"][k]["names"] = None

    edit_json(built.path / "meta/info.json", drop_names)
    r = LeafReader(built.path)  # metadata still readable
    with pytest.raises(FormatError) as exc:
        r.read_episode(0)
    msg = str(exc.value)
    assert "suturing_1" in msg
    assert "observation.state.left_arm_cartesian" in msg
    assert "None" in msg  # the names found
    assert "refusing to guess" in msg
    assert "quat_order=" in msg and "ArmMap.from_json" in msg
    with pytest.raises(FormatError, match="refusing to guess"):
        list(r)
    assert "error" in summarize_leaf(r)["arms"]

    ok = LeafReader(built.path, quat_order="xyzw")
    assert ok.arm_map.source == "layout"
    np.testing.assert_array_equal(
        ok.read_episode(1).arms["psm1"].quat_xyzw, f32(built.episodes[1].arms["psm1"].quat_xyzw)
    )
    # an explicit ArmMap file, with a unit scale for positions stored in millimetres
    amap = ok.arm_map.to_dict()
    for arm in ("psm1", "psm2"):
        amap[arm]["position"]["scale"] = 1e-3
    path = tmp_path / "arm_map.json"
    path.write_text(json.dumps(amap))
    mm = LeafReader(built.path, arm_map=path)
    assert mm.arm_map.source == "override"
    np.testing.assert_allclose(
        mm.read_episode(0).arms["psm2"].position_m,
        1e-3 * f32(built.episodes[0].arms["psm2"].position_m),
        rtol=1e-15,
    )
    assert ArmMap.from_dict(mm.arm_map.to_dict()).arms == ArmMap.from_dict(amap).arms


def test_explicit_quat_order_conflicting_with_names_raises(make_leaf):
    built = make_leaf(n_episodes=1)  # names say xyzw
    assert LeafReader(built.path, quat_order="xyzw").arm_map.quat_order["psm1"] == "xyzw"
    with pytest.raises(FormatError, match=r"order is xyzw, but quat_order .* says wxyz"):
        _ = LeafReader(built.path, quat_order="wxyz").arm_map


def test_arm_map_override_validation(make_leaf):
    built = make_leaf(n_episodes=1)
    good = LeafReader(built.path).arm_map.to_dict()
    bad = json.loads(json.dumps(good))
    bad["psm1"]["quaternion"]["column"] = "observation.nope"
    with pytest.raises(FormatError, match="observation.nope"):
        LeafReader(built.path, arm_map=bad)
    bad = json.loads(json.dumps(good))
    bad["psm2"]["quaternion"]["order"] = "xyz"
    with pytest.raises(FormatError, match="permutation"):
        LeafReader(built.path, arm_map=bad)
    bad = json.loads(json.dumps(good))
    bad["psm2"]["jaw"]["index"] = [16]
    with pytest.raises(FormatError, match="element 16"):
        LeafReader(built.path, arm_map=bad)
    with pytest.raises(DatasetNotFoundError):
        ArmMap.from_json(built.path / "missing.json")


def test_euler_orientation_is_refused(make_leaf):
    built = make_leaf(n_episodes=1, with_modality=False)
    names = [
        f"psm{a}_{c}" for a in (1, 2) for c in ("x", "y", "z", "roll", "pitch", "yaw", "w", "jaw")
    ]
    edit_json(built.path / "meta/info.json", lambda i: i["features"][STATE].update(names=[names]))
    with pytest.raises(FormatError, match="Euler"):
        LeafReader(built.path).read_episode(0)


def test_modality_json_fallback(make_leaf):
    built = make_leaf(n_episodes=1)
    generic = [f"motor_{i}" for i in range(16)]
    edit_json(built.path / "meta/info.json", lambda i: i["features"][STATE].update(names=generic))
    r = LeafReader(built.path)
    with pytest.raises(FormatError, match=r"modality\.json.*refusing to guess"):
        r.read_episode(0)
    r = LeafReader(built.path, quat_order="xyzw")
    assert r.arm_map.source == "modality.json"
    assert r.arm_map.psm2.quaternion.describe() == "observation.state[11:15]"
    ep = r.read_episode(0)
    np.testing.assert_array_equal(
        ep.arms["psm2"].jaw_rad, f32(built.episodes[0].arms["psm2"].jaw_rad)
    )

    # a rotation_type that states the order needs no hint
    def state_order(m):
        for a in (1, 2):
            m["state"][f"psm{a}_pose"]["rotation_type"] = "quaternion_xyzw"

    edit_json(built.path / "meta/modality.json", state_order)
    assert LeafReader(built.path).arm_map.source == "modality.json"


# --------------------------------------------------------------------------------------------
# arm-map files: one schema layer, pydantic validation, messages naming file, field and value
# --------------------------------------------------------------------------------------------
def test_arm_map_file_round_trip_and_schema_header(make_leaf, tmp_path):
    from openh_kin.errors import OutputExistsError
    from openh_kin.io.arm_map import ARM_MAP_SCHEMA

    built = make_leaf(n_episodes=1)
    found = LeafReader(built.path).arm_map
    path = found.to_json(tmp_path / "arm_map.json")
    obj = json.loads(path.read_text())
    assert (obj["schema"], obj["schema_version"]) == ("openh_kin.arm_map", 1)
    assert ARM_MAP_SCHEMA.id == "openh_kin.arm_map"
    back = ArmMap.from_json(path)
    assert back.source == "override"
    assert {**back.to_dict(), "source": "names"} == found.to_dict()
    with pytest.raises(OutputExistsError):
        found.to_json(path)
    hand = tmp_path / "hand.json"  # hand-written: no header, as docs/formats.md shows
    hand.write_text(json.dumps({k: v for k, v in found.to_dict().items() if k != "source"}))
    assert ArmMap.from_json(hand) == back
    ep_names = LeafReader(built.path).read_episode(0)
    ep_file = LeafReader(built.path, arm_map=path).read_episode(0)
    np.testing.assert_array_equal(ep_file.arms["psm2"].quat_xyzw, ep_names.arms["psm2"].quat_xyzw)
    newer = tmp_path / "newer.json"
    newer.write_text(json.dumps({**obj, "schema_version": 2}))
    with pytest.raises(FormatError, match=r"newer\.json: openh_kin\.arm_map version 2 .*upgrade"):
        ArmMap.from_json(newer)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**obj, "schema": "openh_kin.splits"}))
    with pytest.raises(FormatError, match=r"schema is 'openh_kin\.splits', expected 'openh_kin"):
        ArmMap.from_json(other)


def _edited(good, edit):
    bad = json.loads(json.dumps(good))
    edit(bad)
    return bad


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.pop("psm2"), r"^bad\.json: psm2: value .*: Field required; the arm-map "),
        (
            lambda m: m["psm1"]["position"].update(index=[0, "1", 2]),
            r"psm1\.position\.index\.1: value '1': Input should be a valid integer",
        ),
        (
            lambda m: m["psm1"]["jaw"].update(index=[True]),
            r"psm1\.jaw\.index\.0: value True: Input should be a valid integer",
        ),
        (
            lambda m: m["psm2"]["jaw"].update(index=[-1]),
            r"psm2\.jaw\.index\.0: value -1: Input should be greater than or equal to 0",
        ),
        (
            lambda m: m["psm1"]["jaw"].update(scale=float("inf")),
            r"psm1\.jaw\.scale: value inf: Input should be a finite number",
        ),
        (
            lambda m: m["psm1"]["jaw"].update(scale="2"),
            r"psm1\.jaw\.scale: value '2': Input should be a valid number",
        ),
        (
            lambda m: m["psm1"]["position"].pop("index"),
            r"psm1\.position: .*column needs index",
        ),
        (
            lambda m: m["psm1"]["position"].update(columns=["x", "y", "z"]),
            r"give exactly one of column\+index, columns, or elements \(found column\+index "
            r"and columns\)",
        ),
        (
            lambda m: m["psm1"]["quaternion"].pop("order"),
            r"bad\.json: psm1\.quaternion\.order is missing: it must be 'xyzw' or 'wxyz'",
        ),
    ],
)
def test_arm_map_errors_name_the_file_field_and_value(make_leaf, edit, message):
    built = make_leaf(n_episodes=1)
    good = LeafReader(built.path).arm_map.to_dict()
    with pytest.raises(FormatError, match=message):
        ArmMap.from_dict(_edited(good, edit), where="bad.json")


def test_arm_map_file_errors_and_top_level(tmp_path):
    path = tmp_path / "m.json"
    path.write_text("[1, 2]")
    with pytest.raises(FormatError, match=r"m\.json: \(top level\): value \[1, 2\]: Input should"):
        ArmMap.from_json(path)
    path.write_text("{not json")
    with pytest.raises(FormatError, match=r"m\.json is not valid JSON"):
        ArmMap.from_json(path)


def test_bad_quat_order_argument_is_an_argument_error(make_leaf):
    from openh_kin.errors import ArgumentError

    built = make_leaf(n_episodes=1)
    with pytest.raises(ArgumentError, match="quat_order='xyz' must be 'xyzw' or 'wxyz'") as info:
        LeafReader(built.path, quat_order="xyz")
    assert isinstance(info.value, FormatError)  # what it was before: old handlers still work
