"""Locating each arm's columns in a leaf: from feature names, ``modality.json`` or a layout.

:func:`locate_arms` finds the :class:`~openh_kin.io.arm_map.ArmMap` of a leaf from feature
``names`` (JHU ``psmN_pose.position.x``, Hamlyn ``observation.state.left_arm_cartesian`` /
``right_arm_cartesian`` with left = PSM2 and right = PSM1), else from ``meta/modality.json``
slices, else from a known layout. The quaternion order is read from the names
(``orientation.x..w``, ``qx qy qz qw``, ``qw qx qy qz``, bare ``w x y z``); when nothing says it,
it refuses to guess and raises :class:`~openh_kin.errors.FormatError` explaining the override.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from openh_kin.episode import ARMS
from openh_kin.errors import FormatError
from openh_kin.io._errors import LeafArgumentError
from openh_kin.io.arm_map import OVERRIDE_HINT, ArmMap, ArmSource, FieldRef
from openh_kin.io.leaf_meta import FeatureSpec

__all__ = ["locate_arms"]

_ARM_TOKEN = re.compile(r"psm([12])\Z")
_SIDE = {"left": "psm2", "right": "psm1"}
"""Hamlyn convention: the left arm is PSM2, the right arm PSM1."""
_POS = frozenset({"position", "pos", "translation", "trans", "xyz", "p", "t", "tip"})
_ORI = frozenset(
    {"orientation", "ori", "orient", "quat", "quaternion", "quaternions", "rotation", "rot", "q"}
)
_JAW = frozenset({"jaw", "gripper", "grip", "jaw_angle", "jawangle"})
_EULER = frozenset({"roll", "pitch", "yaw", "rpy", "euler"})
_SKIP = frozenset(
    {"velocity", "vel", "effort", "torque", "twist", "setpoint", "sp", "wrench", "force", "acc"}
)
_QTOK = re.compile(r"q([xyzw])\Z")


def _tokens(s: str) -> list[str]:
    return [t for t in re.split(r"[^a-z0-9]+", s.lower()) if t]


def _arm_of(tokens: Sequence[str]) -> str | None:
    for t in tokens:
        m = _ARM_TOKEN.match(t)
        if m:
            return f"psm{m.group(1)}"
    for t in tokens:
        if t in _SIDE:
            return _SIDE[t]
    return None


def _component(tokens: Sequence[str]) -> tuple[str, str] | None:
    """``("pos"|"quat"|"jaw"|"bare"|"euler", axis)`` of one element name's tokens."""
    toks = [t for t in tokens if not _ARM_TOKEN.match(t) and t not in _SIDE]
    if any(t in _SKIP for t in toks):
        return None
    if any(t in _JAW for t in toks):
        return ("jaw", "")
    if any(t in _EULER for t in toks):
        return ("euler", "")
    for t in toks:
        m = _QTOK.match(t)
        if m:
            return ("quat", m.group(1))
    axes = [t for t in toks if t in ("x", "y", "z", "w")]
    if any(t in _ORI for t in toks):
        return ("quat", axes[-1] if axes else "?")
    if any(t in _POS for t in toks):
        return ("pos", axes[-1]) if axes and axes[-1] != "w" else None
    if len(axes) == 1 and len(toks) <= 3:
        return ("bare", axes[0])
    return None


@dataclass
class _Found:
    pos: list[tuple[str, int, str]]
    quat: list[tuple[str, int, str]]
    jaw: list[tuple[str, int]]
    bare: list[tuple[str, int, str]]
    euler: list[str]
    names: list[str]


def _candidate_features(features: Mapping[str, FeatureSpec]) -> list[FeatureSpec]:
    out = []
    for f in features.values():
        if f.is_video or f.dtype in ("string", "image") or f.name == "action":
            continue
        if f.name.startswith("action"):
            continue
        if f.name.startswith("observation.meta") or f.name in (
            "timestamp",
            "frame_index",
            "episode_index",
            "index",
            "task_index",
        ):
            continue
        out.append(f)
    return out


def _element_ref(spec: FeatureSpec, e: int) -> tuple[str, int | None]:
    return (spec.name, None if spec.size == 1 and spec.shape in ((1,), ()) else e)


def locate_arms(
    features: Mapping[str, FeatureSpec],
    modality: Mapping[str, Any] | None,
    *,
    leaf: str,
    quat_order: str | None = None,
) -> ArmMap:
    """Find both arms from feature names, else ``modality.json``, else a known layout.

    See :func:`_locate_arms` for the arguments. When the arms cannot be located and a
    feature's ``names`` do not match its ``shape`` (32 values, 16 names), the error says that
    first: the names cannot be matched to the values, whatever else the search reported.

    Raises:
        FormatError: see :func:`_locate_arms`.
    """
    try:
        return _locate_arms(features, modality, leaf=leaf, quat_order=quat_order)
    except FormatError as exc:
        bad = [
            f"{f.name} has shape {list(f.shape)} but {len(f.flat_names or ())} names"
            for f in _candidate_features(features)
            if f.flat_names is not None and len(f.flat_names) != f.size
        ]
        if not bad:
            raise
        raise FormatError(
            f"{leaf}: arms not located: {'; '.join(bad)} in info.json, so the names cannot be "
            "matched to the values; fix the shape or the names in meta/info.json, or pass an "
            f"arm map (--arm-map). (The search also reported: {exc})"
        ) from exc


def _locate_arms(
    features: Mapping[str, FeatureSpec],
    modality: Mapping[str, Any] | None,
    *,
    leaf: str,
    quat_order: str | None = None,
) -> ArmMap:
    """Find both arms from feature names, else ``modality.json``, else a known layout.

    Args:
        features: The leaf's features.
        modality: Parsed ``meta/modality.json`` or ``None``.
        leaf: Leaf name for messages.
        quat_order: Stored quaternion order to use when names do not tell it.

    Raises:
        ArgumentError: ``quat_order`` is not a permutation of ``xyzw`` (also a ``FormatError``).
        FormatError: an arm cannot be found, names are ambiguous, the orientation is not a
            quaternion (e.g. Euler RPY), or the quaternion order cannot be told; the message
            names the leaf, the feature, the names found and how to pass an override.
    """
    if quat_order is not None and (
        not isinstance(quat_order, str) or sorted(quat_order.lower()) != sorted("wxyz")
    ):
        raise LeafArgumentError(f"quat_order={quat_order!r} must be 'xyzw' or 'wxyz'")
    hint = quat_order.lower() if quat_order else None
    found: dict[str, _Found] = {a: _Found([], [], [], [], [], []) for a in ARMS}
    for spec in _candidate_features(features):
        names = spec.flat_names
        if names is None or len(names) != spec.size:
            continue
        ftoks = _tokens(spec.name)
        farm = _arm_of(ftoks)
        for e, name in enumerate(names):
            toks = _tokens(name)
            arm = _arm_of(toks) or farm
            if arm is None:
                continue
            comp = _component(toks)
            fd = found[arm]
            fd.names.append(f"{spec.name}:{name}")
            if comp is None:
                continue
            kind, axis = comp
            if kind == "pos":
                fd.pos.append((spec.name, e, axis))
            elif kind == "quat":
                fd.quat.append((spec.name, e, axis))
            elif kind == "jaw":
                fd.jaw.append((spec.name, e))
            elif kind == "bare":
                fd.bare.append((spec.name, e, axis))
            else:
                fd.euler.append(name)
    if all(found[a].pos or found[a].quat or found[a].bare for a in ARMS):
        arms = {a: _arm_from_found(a, found[a], features, leaf, hint) for a in ARMS}
        return ArmMap(arms["psm1"], arms["psm2"], "names")
    for a in ARMS:
        if found[a].euler:
            raise FormatError(
                f"{leaf}: {a} orientation is stored as Euler angles ({found[a].euler}); only "
                f"quaternions are supported; convert the leaf or {OVERRIDE_HINT}"
            )
    if modality is not None:
        mapped = _from_modality(modality, features, leaf, hint)
        if mapped is not None:
            return mapped
    layout = _from_known_layout(features, leaf, hint)
    if layout is not None:
        return layout
    missing = [a for a in ARMS if not (found[a].pos or found[a].quat or found[a].bare)]
    seen = {
        f.name: list(f.flat_names) if f.flat_names else None for f in _candidate_features(features)
    }
    raise FormatError(
        f"{leaf}: cannot find the state of {', '.join(missing)} from feature names "
        f"({seen}) or meta/modality.json; {OVERRIDE_HINT}"
    )


def _ordered_xyz(
    items: Sequence[tuple[str, int, str]], arm: str, what: str, leaf: str, names: list[str]
) -> list[tuple[str, int]]:
    by_axis: dict[str, tuple[str, int]] = {}
    for col, e, axis in items:
        if axis in by_axis:
            raise FormatError(
                f"{leaf}: {arm} {what} axis {axis!r} appears twice in the names {names}; "
                f"{OVERRIDE_HINT}"
            )
        by_axis[axis] = (col, e)
    if sorted(by_axis) != ["x", "y", "z"]:
        raise FormatError(
            f"{leaf}: {arm} {what} needs x, y and z; names give {sorted(by_axis)} in {names}; "
            f"{OVERRIDE_HINT}"
        )
    return [by_axis[a] for a in "xyz"]


def _arm_from_found(
    arm: str, fd: _Found, features: Mapping[str, FeatureSpec], leaf: str, hint: str | None
) -> ArmSource:
    if fd.euler:
        raise FormatError(
            f"{leaf}: {arm} orientation is stored as Euler angles ({fd.euler}); only quaternions "
            f"are supported; {OVERRIDE_HINT}"
        )
    pos = list(fd.pos)
    quat = list(fd.quat)
    bare = list(fd.bare)
    if bare:
        letters = "".join(b[2] for b in bare)
        if not pos and not quat and len(bare) == 7 and letters[:3] == "xyz":
            pos, quat = bare[:3], bare[3:]
        elif not pos and len(bare) == 3 and "w" not in letters:
            pos = bare
        elif not quat and len(bare) == 4:
            quat = bare
        else:
            raise FormatError(
                f"{leaf}: {arm}: cannot tell position from quaternion in the bare axis names "
                f"{[n for n in fd.names]}; {OVERRIDE_HINT}"
            )
    xyz = _ordered_xyz(pos, arm, "position", leaf, fd.names)
    if len(quat) != 4:
        raise FormatError(
            f"{leaf}: {arm} quaternion needs 4 elements; names give {len(quat)} in {fd.names}; "
            f"{OVERRIDE_HINT}"
        )
    quat.sort(key=lambda q: (q[0], q[1]))
    order = "".join(q[2] for q in quat)
    if "?" in order or sorted(order) != sorted("wxyz"):
        if hint is None:
            feats = sorted({q[0] for q in quat})
            raise FormatError(
                f"{leaf}: cannot tell the quaternion order of {arm} in feature "
                f"{', '.join(feats)}: the names {fd.names} do not say which element is w; "
                f"refusing to guess; {OVERRIDE_HINT}"
            )
        order = hint
    elif hint is not None and hint != order:
        feats = sorted({q[0] for q in quat})
        raise FormatError(
            f"{leaf}: {arm}: the names of {', '.join(feats)} say the quaternion order is "
            f"{order}, but quat_order (--quat-order) says {hint}; drop quat_order to use the "
            f"names, or pass an arm map (--arm-map) to override them"
        )
    if len(fd.jaw) != 1:
        raise FormatError(
            f"{leaf}: {arm} needs exactly one jaw/gripper element; names give "
            f"{len(fd.jaw)} in {fd.names}; {OVERRIDE_HINT}"
        )

    def ref(items: Sequence[tuple[str, int]]) -> FieldRef:
        return FieldRef(tuple(_element_ref(features[c], e) for c, e in items))

    position = ref(xyz)
    quaternion = ref([(c, e) for c, e, _ in quat])
    jaw = ref(fd.jaw)
    return ArmSource(position, quaternion, order, jaw)


def _modality_entries(modality: Mapping[str, Any]) -> list[tuple[str, str, int, int, Any]]:
    state = modality.get("state")
    out = []
    if isinstance(state, Mapping):
        for key, spec in state.items():
            if not isinstance(spec, Mapping):
                continue
            start, end = spec.get("start"), spec.get("end")
            if not isinstance(start, int) or not isinstance(end, int) or end <= start:
                continue
            col = spec.get("original_key", "observation.state")
            out.append((str(key), str(col), start, end, spec.get("rotation_type")))
    return out


def _order_from_rotation_type(rt: Any) -> str | None:
    if not isinstance(rt, str):
        return None
    m = re.search(r"(xyzw|wxyz)", rt.lower())
    return m.group(1) if m else None


def _from_modality(
    modality: Mapping[str, Any], features: Mapping[str, FeatureSpec], leaf: str, hint: str | None
) -> ArmMap | None:
    parts: dict[str, dict[str, tuple[str, list[int], str | None]]] = {a: {} for a in ARMS}
    for key, col, start, end, rt in _modality_entries(modality):
        toks = _tokens(key)
        arm = _arm_of(toks)
        if arm is None or col not in features:
            continue
        idx = list(range(start, end))
        order = _order_from_rotation_type(rt)
        n = end - start
        kinds = set(toks)
        if kinds & _JAW and n == 1:
            parts[arm]["jaw"] = (col, idx, None)
        elif ("pose" in kinds or "cartesian" in kinds) and n in (7, 8):
            parts[arm]["position"] = (col, idx[:3], None)
            parts[arm]["quaternion"] = (col, idx[3:7], order)
            if n == 8:
                parts[arm]["jaw"] = (col, idx[7:8], None)
        elif kinds & _POS and n == 3:
            parts[arm]["position"] = (col, idx, None)
        elif kinds & _ORI and n == 4:
            parts[arm]["quaternion"] = (col, idx, order)
    if not all({"position", "quaternion", "jaw"} <= set(parts[a]) for a in ARMS):
        return None
    arms = {}
    for a in ARMS:
        p = parts[a]
        qcol, qidx, qorder = p["quaternion"]
        order = qorder or hint
        if order is None:
            raise FormatError(
                f"{leaf}: meta/modality.json slices {a} pose from {qcol}[{qidx[0]}:{qidx[-1] + 1}]"
                " but declares no quaternion order (no rotation_type), and the feature names "
                f"({list(features[qcol].flat_names or [])}) do not say it; refusing to guess; "
                f"{OVERRIDE_HINT}"
            )
        arms[a] = ArmSource(
            FieldRef(tuple((p["position"][0], i) for i in p["position"][1])),
            FieldRef(tuple((qcol, i) for i in qidx)),
            order,
            FieldRef(tuple((p["jaw"][0], i) for i in p["jaw"][1])),
        )
    out = ArmMap(arms["psm1"], arms["psm2"], "modality.json")
    out.check(features, leaf)
    return out


def _from_known_layout(
    features: Mapping[str, FeatureSpec], leaf: str, hint: str | None
) -> ArmMap | None:
    """Hamlyn ``*left_arm_cartesian``/``*right_arm_cartesian`` (8: xyz, quaternion, gripper)."""
    cols: dict[str, str] = {}
    for f in features.values():
        m = re.search(r"(left|right)_arm_cartesian\Z", f.name)
        if m and f.size == 8:
            cols[_SIDE[m.group(1)]] = f.name
    if set(cols) != set(ARMS):
        return None
    if hint is None:
        raise FormatError(
            f"{leaf}: cannot tell the quaternion order of {cols['psm1']} and {cols['psm2']}: "
            f"their names are {features[cols['psm1']].names!r} and "
            f"{features[cols['psm2']].names!r}, which do not say xyzw or wxyz (Hamlyn is "
            f"reported both ways); refusing to guess; {OVERRIDE_HINT}"
        )
    arms = {
        a: ArmSource(
            FieldRef(tuple((cols[a], i) for i in range(3))),
            FieldRef(tuple((cols[a], i) for i in range(3, 7))),
            hint,
            FieldRef(((cols[a], 7),)),
        )
        for a in ARMS
    }
    return ArmMap(arms["psm1"], arms["psm2"], "layout")
