"""Where each arm's position, quaternion and jaw live in a leaf's columns.

An :class:`ArmMap` names, for ``psm1`` and ``psm2``, the column and element of every
component. It is found from feature ``names`` (JHU ``psmN_pose.position.x``, Hamlyn
``observation.state.left_arm_cartesian``/``right_arm_cartesian`` with left = PSM2 and
right = PSM1), else from ``meta/modality.json`` slices, else it must be passed explicitly
(``ArmMap.from_json``). The quaternion order is read from the names (``orientation.x..w``,
``qx qy qz qw``, ``qw qx qy qz``, bare ``w x y z``); when nothing says it, the reader refuses to
guess and raises :class:`~openh_kin.errors.FormatError` explaining the override.

Convention: a quaternion field lists its elements *as stored*; ``order`` says which component
each stored element is (``"xyzw"`` or ``"wxyz"``, any permutation of those letters is
accepted). Readers convert to scalar-last ``xyzw``. ``scale`` converts stored units to SI
(metres, radians); JHU leaves are SI already (scale 1).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.episode import ARMS
from openh_kin.errors import DatasetNotFoundError, FormatError

from ._leaf_meta import FeatureSpec

__all__ = ["ArmMap", "ArmSource", "FieldRef", "locate_arms"]

OVERRIDE_HINT = (
    "pass quat_order='xyzw' or 'wxyz' to LeafReader (or --quat-order to openh-kin inspect) when "
    "only the quaternion order is unknown, or a full mapping with "
    "arm_map=ArmMap.from_json('arm_map.json') (--arm-map), format in docs/formats.md "
    "'ArmMap override'"
)


@dataclass(frozen=True)
class FieldRef:
    """The stored elements of one arm quantity.

    Attributes:
        elements: ``((column, element), ...)`` in stored order; ``element`` is the position in
            the column's flattened vector, or ``None`` for a scalar column.
        scale: Multiplier from stored units to SI (metres or radians).
    """

    elements: tuple[tuple[str, int | None], ...]
    scale: float = 1.0

    @property
    def columns(self) -> tuple[str, ...]:
        """Distinct columns used, in first-use order."""
        return tuple(dict.fromkeys(c for c, _ in self.elements))

    def describe(self) -> str:
        """Short text such as ``observation.state[0:3]`` or ``a, b, c``."""
        cols = self.columns
        if len(cols) == 1 and all(e is not None for _, e in self.elements):
            idx = [int(e) for _, e in self.elements if e is not None]
            if idx == list(range(idx[0], idx[0] + len(idx))):
                body = f"{idx[0]}" if len(idx) == 1 else f"{idx[0]}:{idx[-1] + 1}"
            else:
                body = ",".join(str(i) for i in idx)
            text = f"{cols[0]}[{body}]"
        else:
            text = ", ".join(c if e is None else f"{c}[{e}]" for c, e in self.elements)
        return text if self.scale == 1.0 else f"{text} x{self.scale:g}"

    def to_dict(self) -> dict[str, Any]:
        """JSON form (see :meth:`ArmMap.from_dict`)."""
        out: dict[str, Any]
        cols = self.columns
        if len(cols) == 1 and all(e is not None for _, e in self.elements):
            out = {"column": cols[0], "index": [e for _, e in self.elements]}
        elif all(e is None for _, e in self.elements):
            out = {"columns": [c for c, _ in self.elements]}
        else:
            out = {"elements": [[c, e] for c, e in self.elements]}
        if self.scale != 1.0:
            out["scale"] = self.scale
        return out

    def gather(self, columns: Mapping[str, NDArray[Any]]) -> NDArray[np.float64]:
        """``(T, K)`` float64 of the elements from already-read 2-D column arrays, scaled."""
        parts = []
        for col, e in self.elements:
            a = columns[col]
            parts.append(a if a.ndim == 1 else a[:, 0 if e is None else e])
        out = np.stack(parts, axis=1).astype(np.float64)
        if self.scale != 1.0:
            out *= self.scale
        return out


@dataclass(frozen=True)
class ArmSource:
    """Where one arm's state is stored.

    Attributes:
        position: 3 elements in ``x, y, z`` order.
        quaternion: 4 elements in stored order.
        quat_order: The component of each stored quaternion element, e.g. ``"xyzw"``.
        jaw: 1 element (jaw angle or gripper opening).
    """

    position: FieldRef
    quaternion: FieldRef
    quat_order: str
    jaw: FieldRef

    def __post_init__(self) -> None:
        if len(self.position.elements) != 3:
            raise FormatError(f"position needs 3 elements, got {self.position.elements}")
        if len(self.quaternion.elements) != 4:
            raise FormatError(f"quaternion needs 4 elements, got {self.quaternion.elements}")
        if len(self.jaw.elements) != 1:
            raise FormatError(f"jaw needs 1 element, got {self.jaw.elements}")
        if sorted(self.quat_order) != sorted("wxyz"):
            raise FormatError(
                f"quaternion order {self.quat_order!r} must be a permutation of 'xyzw' "
                "(e.g. 'xyzw' scalar-last or 'wxyz' scalar-first)"
            )

    @property
    def to_xyzw(self) -> tuple[int, int, int, int]:
        """Stored-element positions of ``x, y, z, w``."""
        o = self.quat_order
        return (o.index("x"), o.index("y"), o.index("z"), o.index("w"))

    @property
    def columns(self) -> tuple[str, ...]:
        """Columns this arm reads."""
        return tuple(
            dict.fromkeys((*self.position.columns, *self.quaternion.columns, *self.jaw.columns))
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        q = self.quaternion.to_dict()
        q["order"] = self.quat_order
        return {"position": self.position.to_dict(), "quaternion": q, "jaw": self.jaw.to_dict()}


@dataclass(frozen=True)
class ArmMap:
    """Column mapping of both arms (``psm1``, ``psm2``).

    Attributes:
        psm1: Where PSM1's state is.
        psm2: Where PSM2's state is.
        source: ``"names"``, ``"modality.json"``, ``"layout"`` (known layout, order given) or
            ``"override"``.
    """

    psm1: ArmSource
    psm2: ArmSource
    source: str = "override"

    @property
    def arms(self) -> dict[str, ArmSource]:
        """``{"psm1": ..., "psm2": ...}``."""
        return {"psm1": self.psm1, "psm2": self.psm2}

    @property
    def columns(self) -> tuple[str, ...]:
        """Every column the map reads."""
        return tuple(dict.fromkeys((*self.psm1.columns, *self.psm2.columns)))

    @property
    def quat_order(self) -> dict[str, str]:
        """Stored quaternion order per arm."""
        return {"psm1": self.psm1.quat_order, "psm2": self.psm2.quat_order}

    def to_dict(self) -> dict[str, Any]:
        """JSON form, loadable by :meth:`from_dict`."""
        return {"psm1": self.psm1.to_dict(), "psm2": self.psm2.to_dict(), "source": self.source}

    def describe(self) -> dict[str, str]:
        """One line per arm, e.g. ``pos observation.state[0:3], quat ...[3:7] xyzw, jaw ...``."""
        return {
            arm: (
                f"position {s.position.describe()}, quaternion {s.quaternion.describe()} "
                f"({s.quat_order}), jaw {s.jaw.describe()}"
            )
            for arm, s in self.arms.items()
        }

    # -- loading ---------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, obj: Mapping[str, Any], *, where: str = "arm map") -> ArmMap:
        """Build from the JSON form.

        Format (one object per arm; ``scale`` optional, default 1)::

            {"psm1": {"position":   {"column": "observation.state", "index": [0, 1, 2]},
                      "quaternion": {"column": "observation.state", "index": [3, 4, 5, 6],
                                     "order": "xyzw"},
                      "jaw":        {"column": "observation.state", "index": [7], "scale": 1.0}},
             "psm2": {...}}

        A field may instead name one scalar column per element, ``{"columns": ["x", "y", "z"]}``,
        or mixed ``{"elements": [["col", 0], ["other", null]]}``.

        Raises:
            FormatError: a missing arm or field, a bad index, or a bad order.
        """
        if not isinstance(obj, Mapping):
            raise FormatError(f"{where}: expected an object with psm1 and psm2, found {obj!r}")
        arms = {}
        for arm in ARMS:
            spec = obj.get(arm)
            if not isinstance(spec, Mapping):
                raise FormatError(f"{where}: missing object for arm {arm!r}")
            fields = {}
            for name in ("position", "quaternion", "jaw"):
                f = spec.get(name)
                if not isinstance(f, Mapping):
                    raise FormatError(f"{where}: {arm}.{name} is missing")
                fields[name] = _field_from_dict(f, f"{where}: {arm}.{name}")
            order = spec["quaternion"].get("order")
            if not isinstance(order, str):
                raise FormatError(f"{where}: {arm}.quaternion.order must be 'xyzw' or 'wxyz'")
            try:
                arms[arm] = ArmSource(
                    fields["position"], fields["quaternion"], order.lower(), fields["jaw"]
                )
            except FormatError as exc:
                raise FormatError(f"{where}: {arm}: {exc}") from exc
        source = obj.get("source", "override")
        return cls(arms["psm1"], arms["psm2"], str(source))

    @classmethod
    def from_json(cls, path: str | os.PathLike[str]) -> ArmMap:
        """Load the JSON form from a file (see :meth:`from_dict`)."""
        p = Path(path)
        if not p.is_file():
            raise DatasetNotFoundError(f"arm map {p} does not exist")
        try:
            obj = json.loads(p.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise FormatError(f"{p} is not valid JSON: {exc}") from exc
        out = cls.from_dict(obj, where=str(p))
        return cls(out.psm1, out.psm2, "override")

    def check(self, features: Mapping[str, FeatureSpec], leaf: str) -> None:
        """Raise :class:`FormatError` when a column is not a feature or an index is too big."""
        for arm, s in self.arms.items():
            for fname, f in (
                ("position", s.position),
                ("quaternion", s.quaternion),
                ("jaw", s.jaw),
            ):
                for col, e in f.elements:
                    spec = features.get(col)
                    if spec is None:
                        raise FormatError(
                            f"{leaf}: arm map {arm}.{fname} names column {col!r}, which is not a "
                            f"feature of the leaf (features: {sorted(features)})"
                        )
                    if e is not None and not 0 <= e < spec.size:
                        raise FormatError(
                            f"{leaf}: arm map {arm}.{fname} uses element {e} of {col!r}, which "
                            f"has {spec.size} elements"
                        )


def _field_from_dict(f: Mapping[str, Any], where: str) -> FieldRef:
    scale = f.get("scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not np.isfinite(scale):
        raise FormatError(f"{where}: scale must be a finite number, found {scale!r}")
    elements: list[tuple[str, int | None]] = []
    if "column" in f:
        idx = f.get("index")
        if isinstance(idx, int) and not isinstance(idx, bool):
            idx = [idx]
        if not isinstance(idx, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in idx
        ):
            raise FormatError(f"{where}: index must be a list of element numbers, found {idx!r}")
        elements = [(str(f["column"]), int(i)) for i in idx]
    elif "columns" in f:
        cols = f["columns"]
        if not isinstance(cols, list) or not all(isinstance(c, str) for c in cols):
            raise FormatError(f"{where}: columns must be a list of names, found {cols!r}")
        elements = [(c, None) for c in cols]
    elif "elements" in f:
        for item in f["elements"]:
            if not (isinstance(item, list | tuple) and len(item) == 2 and isinstance(item[0], str)):
                raise FormatError(f"{where}: elements must be [column, index|null] pairs")
            elements.append((item[0], None if item[1] is None else int(item[1])))
    else:
        raise FormatError(f"{where}: give column+index, columns, or elements")
    return FieldRef(tuple(elements), float(scale))


# --------------------------------------------------------------------------------------------
# locating arms from names
# --------------------------------------------------------------------------------------------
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

    Args:
        features: The leaf's features.
        modality: Parsed ``meta/modality.json`` or ``None``.
        leaf: Leaf name for messages.
        quat_order: Stored quaternion order to use when names do not tell it.

    Raises:
        FormatError: an arm cannot be found, names are ambiguous, the orientation is not a
            quaternion (e.g. Euler RPY), or the quaternion order cannot be told; the message
            names the leaf, the feature, the names found and how to pass an override.
    """
    if quat_order is not None and sorted(quat_order.lower()) != sorted("wxyz"):
        raise FormatError(f"quat_order={quat_order!r} must be 'xyzw' or 'wxyz'")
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
