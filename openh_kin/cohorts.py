"""The paper's evaluation cohorts, as data: which leaves, which strata, which split policy.

A *cohort* names a set of Open-H leaves, the stratum of each leaf (the main cohort's *setting*
or Hamlyn's *task*), how episodes are grouped so that a group never straddles two folds, what
the folds balance, and the split policy. The built-in cohorts live in the package data file
``openh_kin/data/cohorts.json``: ``main``, ``cao``, ``hamlyn``, ``jhu_extra`` and
``sanoscience`` (paper, "Open-H evaluation cohorts", "Training and evaluation splits",
"Additional recordings", "Rendered depth data", Table ``tab:data``). Users add their own with
:func:`register_cohort`. This module is the registry only: it reads definitions and never
touches leaves. Episode manifests are :mod:`openh_kin.manifests`; the episodes of a cohort on
disk (what the reader accepts) are :mod:`openh_kin.inventory`.

Conventions (stated once here, tested in ``tests/test_cohorts.py``):

* Leaf paths are POSIX paths **relative to the Open-H root**, the folder that holds
  ``Surgical/``, ``Ultrasound/`` and ``Endoscopy/``; so the main cohort's first leaf is
  ``Surgical/jhu/lcsr/arcade/cholecystectomy``. A path may hold ``*`` wildcards (one path
  segment each), which expand to the leaves found under the root, sorted.
* An episode key is ``f"{leaf}/episode_{episode_index:06d}"``
  (:func:`openh_kin.episode.episode_key`; :func:`parse_episode_key` is its inverse).
* *Source order* is the rank of an episode's ``episode_index`` among **all** episodes of its
  leaf on disk (usable, rejected or not), so narrowing by a manifest never shifts blocks.
* Grouping ``"episode"``: every episode is its own group (its frames and both arms stay
  together). ``"block:N"``: blocks of ``N`` consecutive source episodes of one leaf; block
  ``b`` holds source positions ``[b*N, (b+1)*N)`` and is named ``f"{leaf}/block_{b:05d}"``.
  ``"leaf"``: the whole leaf is one group.

The registry file format (schema :data:`COHORTS`, ``openh_kin.cohorts`` version 2; version 1
files used the id ``openh-kin.cohorts`` and are read unchanged) is validated by
:class:`CohortModel`; a failure names the file, the cohort, the field, the value and the rule.
"""

from __future__ import annotations

import fnmatch
import importlib
import os
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationInfo, field_validator
from pydantic_core import PydanticCustomError

from openh_kin.episode import episode_key
from openh_kin.errors import FormatError, SplitError
from openh_kin.files import Schema, dumps_json, hash_bytes, validate_model
from openh_kin.manifests import check_schema, decode_json, parse_episode_key, read_user_file

__all__ = [
    "BALANCES",
    "COHORTS",
    "COHORTS_SCHEMA",
    "DEFAULT_ENTRY_SIDES",
    "ENTRY_SIDES",
    "PAIRINGS",
    "POLICIES",
    "SPLIT_NAMES",
    "Cohort",
    "CohortModel",
    "FitOn",
    "LeafSpec",
    "episode_key",
    "get_cohort",
    "known_cohorts",
    "parse_episode_key",
    "register_cohort",
    "resolve_cohort",
    "unregister_cohort",
]

COHORTS = Schema("openh_kin.cohorts", 2)
"""Schema of the registry file (built-in ``data/cohorts.json`` or a user file)."""
COHORTS_SCHEMA = COHORTS.id
"""``schema`` of the registry file (the id of :data:`COHORTS`)."""
COHORTS_SCHEMA_VERSION = COHORTS.version
_LEGACY_COHORTS_ID = "openh-kin.cohorts"  # version 1 files
_HEADER_KEYS = ("schema", "schema_version", "openh_kin_version", "parameters", "inputs")

POLICIES: tuple[str, ...] = ("kfold", "evaluate_only", "fixed")
"""``kfold``: grouped K-fold CV; ``evaluate_only``: every episode is test data for networks
fitted on another cohort's split (``fit_on``); ``fixed``: one fixed train/val/test partition
of groups with given counts."""

ENTRY_SIDES: tuple[str, ...] = ("left", "right", "top", "bottom")
"""Image sides an instrument can enter from (``entry_sides``)."""

DEFAULT_ENTRY_SIDES: dict[str, str] = {"psm1": "right", "psm2": "left"}
"""Side convention of a cohort without ``entry_sides``: PSM1 from the right, PSM2 the left."""

_OPPOSITE_SIDE = {"left": "right", "right": "left", "top": "bottom", "bottom": "top"}

PAIRINGS: tuple[str, ...] = ("estimate", "released")
"""How a cohort pairs video frames with states: offsets estimated by ``openh-sync estimate``,
or the released pairing kept (the paper: "CAO and Hamlyn keep released pairings")."""

BALANCES: tuple[str, ...] = ("setting", "task", "none")
"""What the stratum of a leaf means and whether folds balance it (``none``: they do not)."""

SPLIT_NAMES: tuple[str, ...] = ("train", "val", "test", "trainval")

_GROUPING_RE = re.compile(r"^(episode|leaf|block:(?P<n>[1-9]\d*))$")
_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")

_MOVED = {
    "MANIFEST_SCHEMA": "openh_kin.manifests",
    "EpisodeManifest": "openh_kin.manifests",
    "load_manifest": "openh_kin.manifests",
    "CohortTable": "openh_kin.inventory",
    "EpisodeRow": "openh_kin.inventory",
    "LeafInventory": "openh_kin.inventory",
    "build_cohort_table": "openh_kin.inventory",
    "episode_table": "openh_kin.inventory",
    "iter_cohort_leaves": "openh_kin.inventory",
    "open_leaf": "openh_kin.inventory",
    "resolve_leaves": "openh_kin.inventory",
    "scan_cohort": "openh_kin.inventory",
}
"""Names that lived here before the registry, manifests and inventory were split."""


def __getattr__(name: str) -> Any:
    """Deprecated names: import them from :mod:`openh_kin.manifests` / :mod:`~.inventory`."""
    target = _MOVED.get(name)
    if target is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    warnings.warn(
        f"openh_kin.cohorts.{name} moved to {target}.{name}; import it from there "
        "(the old location goes in the next minor version)",
        DeprecationWarning,
        stacklevel=2,
    )
    # A dynamic import: the inventory sits above the registry (it imports this module).
    return getattr(importlib.import_module(target), name)


# --------------------------------------------------------------------------- definitions


@dataclass(frozen=True)
class LeafSpec:
    """One leaf (or wildcard pattern of leaves) of a cohort.

    Attributes:
        path: POSIX path relative to the Open-H root; may hold ``*`` wildcards.
        stratum: The leaf's setting (main) or task (Hamlyn); what folds balance.
        camera_key: Video feature the cohort uses, e.g. ``observation.images.endoscope.left``;
            ``None`` when the cohort needs no video.
    """

    path: str
    stratum: str
    camera_key: str | None

    @property
    def is_pattern(self) -> bool:
        """Whether ``path`` holds a wildcard."""
        return any(c in self.path for c in "*?[")


@dataclass(frozen=True)
class FitOn:
    """For ``evaluate_only`` cohorts: the split whose fitted networks are evaluated."""

    cohort: str
    fold: int
    split: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"cohort": self.cohort, "fold": self.fold, "split": self.split}


@dataclass(frozen=True)
class Cohort:
    """A cohort definition (see the module docstring for the conventions).

    Attributes:
        name: Registry name (``main``, ``cao``, ...).
        leaves: Leaf specifications, in registry order.
        grouping: ``"episode"``, ``"leaf"`` or ``"block:N"``.
        balance: ``"setting"``, ``"task"`` or ``"none"``.
        episode_manifest: Path of a manifest narrowing the episodes, or ``None``.
        policy: ``"kfold"``, ``"evaluate_only"`` or ``"fixed"``.
        n_folds: Default number of folds (``kfold``).
        val_every: Every ``val_every``-th training group is validation (``kfold``).
        camera_key: Default camera key of the leaves.
        description: One paragraph for ``openh-split cohorts``.
        fit_on: For ``evaluate_only``: the split the evaluated networks were fitted on.
        partition: For ``fixed``: group counts per split, ``(("train", 18), ...)``.
        default_stratum: Stratum of leaves derived from manifest keys (cohorts without leaves).
        paper: What the paper reports for the cohort (``episodes``, ``frames``, ``section``).
        source: Where the definition came from (``"builtin"`` or a file path).
        pairing: ``"estimate"``: video-to-state offsets are estimated (``openh-sync``);
            ``"released"``: the released pairing is kept (the paper's CAO and Hamlyn).
        entry_sides: Image side each arm's instrument enters from, ``{"psm1": side,
            "psm2": side}`` with opposite sides among ``left``/``right``/``top``/``bottom``,
            for instrument perception's arm assignment; ``None``: PSM1 from the right, PSM2
            from the left (:data:`DEFAULT_ENTRY_SIDES`).
    """

    name: str
    leaves: tuple[LeafSpec, ...]
    grouping: str
    balance: str
    episode_manifest: str | None = None
    policy: str = "kfold"
    n_folds: int = 3
    val_every: int = 5
    camera_key: str | None = None
    description: str = ""
    fit_on: FitOn | None = None
    partition: tuple[tuple[str, int], ...] | None = None
    default_stratum: str | None = None
    paper: Mapping[str, Any] = field(default_factory=dict)
    source: str = "builtin"
    pairing: str = "estimate"
    entry_sides: Mapping[str, str] | None = None

    def sides(self) -> dict[str, str]:
        """:attr:`entry_sides`, or :data:`DEFAULT_ENTRY_SIDES` when the cohort sets none."""
        return dict(self.entry_sides if self.entry_sides is not None else DEFAULT_ENTRY_SIDES)

    @property
    def block_size(self) -> int | None:
        """``N`` of ``"block:N"`` grouping, else ``None``."""
        if self.grouping.startswith("block:"):
            return int(self.grouping.split(":", 1)[1])
        return None

    @property
    def strata(self) -> tuple[str, ...]:
        """Declared strata in registry order, without repeats."""
        return tuple(dict.fromkeys(spec.stratum for spec in self.leaves))

    def with_manifest(self, manifest: str | os.PathLike[str] | None) -> Cohort:
        """A copy whose episodes are narrowed by ``manifest`` (``None``: no manifest)."""
        return replace(self, episode_manifest=None if manifest is None else str(manifest))

    def group_of(self, leaf: str, key: str, source_order: int) -> str:
        """The group of an episode (``key``) of ``leaf`` at ``source_order`` in its leaf."""
        if self.grouping == "episode":
            return key
        if self.grouping == "leaf":
            return leaf
        n = self.block_size
        if n is None:  # unreachable for a validated definition
            raise FormatError(f"cohort {self.name!r}: grouping {self.grouping!r} is invalid")
        return f"{leaf}/block_{source_order // n:05d}"

    def camera_of(self, leaf: str) -> str | None:
        """Camera key of ``leaf``: its spec's (exact path, or a wildcard spec it expands from)."""
        parts = leaf.split("/")
        for spec in self.leaves:
            pat = spec.path.split("/")
            if spec.path == leaf or (
                spec.is_pattern
                and len(parts) >= len(pat)
                and all(fnmatch.fnmatchcase(a, b) for a, b in zip(parts, pat, strict=False))
            ):
                return spec.camera_key
        return self.camera_key

    def describe(self) -> list[str]:
        """Lines for ``openh-split cohorts``: the policy, then one line per leaf."""
        paper = self.paper.get("episodes")
        extra = f", paper: {paper:,} episodes" if isinstance(paper, int) else ""
        lines = [
            f"{self.name}: {self.policy}, grouping {self.grouping}, balance {self.balance}{extra}"
        ]
        lines += [f"    {spec.path}  [{spec.stratum}]" for spec in self.leaves]
        if not self.leaves:
            lines.append("    (no leaves: give the episodes with --manifest)")
        return lines

    def to_dict(self) -> dict[str, Any]:
        """The definition as stored in registry files and in splits files."""
        out: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "policy": self.policy,
            "grouping": self.grouping,
            "balance": self.balance,
            "camera_key": self.camera_key,
            "leaves": [
                {"path": s.path, "stratum": s.stratum, "camera_key": s.camera_key}
                for s in self.leaves
            ],
            "episode_manifest": self.episode_manifest,
            "paper": dict(self.paper),
        }
        if self.policy == "kfold":
            out["n_folds"] = self.n_folds
            out["val_every"] = self.val_every
        if self.fit_on is not None:
            out["fit_on"] = self.fit_on.to_dict()
        if self.partition is not None:
            out["partition"] = dict(self.partition)
        if self.default_stratum is not None:
            out["default_stratum"] = self.default_stratum
        if self.pairing != "estimate":
            out["pairing"] = self.pairing
        if self.entry_sides is not None:
            out["entry_sides"] = dict(self.entry_sides)
        return out

    def definition_hash(self) -> str:
        """``sha256:`` of the canonical JSON of :meth:`to_dict` (the manifest path excluded)."""
        d = self.to_dict()
        d.pop("episode_manifest")
        d.pop("pairing", None)  # how videos are paired does not change which episodes split how
        d.pop("entry_sides", None)  # nor does the perception side convention
        return hash_bytes(dumps_json(d).encode("utf-8"))

    @classmethod
    def from_dict(
        cls, obj: Mapping[str, Any], *, source: str = "<mapping>", base_dir: Path | None = None
    ) -> Cohort:
        """Validate one cohort object (the registry file format) and build a :class:`Cohort`.

        Relative ``episode_manifest`` paths are resolved against ``base_dir`` when given.

        Raises:
            FormatError: a field is missing, unknown or holds an unsupported value; the message
                names the source, the cohort, the field, the value and the rule.
        """
        name = obj.get("name", "?") if isinstance(obj, Mapping) else "?"
        m = validate_model(CohortModel, obj, where=f"{source}: cohort {name!r}")
        manifest = m.episode_manifest
        if manifest is not None and base_dir is not None and not Path(manifest).is_absolute():
            manifest = str(base_dir / manifest)
        leaves = tuple(
            LeafSpec(
                path=lf.path,
                stratum=lf.stratum if lf.stratum is not None else PurePosixPath(lf.path).name,
                camera_key=lf.camera_key if "camera_key" in lf.model_fields_set else m.camera_key,
            )
            for lf in m.leaves
        )
        return cls(
            name=m.name,
            leaves=leaves,
            grouping=m.grouping,
            balance=m.balance,
            episode_manifest=manifest,
            policy=m.policy,
            n_folds=m.n_folds,
            val_every=m.val_every,
            camera_key=m.camera_key,
            description=m.description,
            fit_on=(
                FitOn(m.fit_on.cohort, m.fit_on.fold, m.fit_on.split)
                if m.fit_on is not None and m.policy == "evaluate_only"
                else None
            ),
            partition=(
                (("train", m.partition.train), ("val", m.partition.val), ("test", m.partition.test))
                if m.partition is not None and m.policy == "fixed"
                else None
            ),
            default_stratum=m.default_stratum,
            paper=dict(m.paper),
            source=source,
            pairing=m.pairing,
            entry_sides=dict(m.entry_sides) if m.entry_sides is not None else None,
        )


# --------------------------------------------------------------------------- the file model


def _custom(kind: str, template: str, **ctx: Any) -> PydanticCustomError:
    return PydanticCustomError(kind, template, {k: repr(v) for k, v in ctx.items()})


def _choice(name: str, choices: tuple[str, ...]) -> Any:
    def check(value: Any) -> str:
        if not isinstance(value, str) or value not in choices:
            raise _custom(name, name + " {value} is not one of " + str(list(choices)), value=value)
        return value

    return BeforeValidator(check)


def _int_at_least(name: str, low: int) -> Any:
    def check(value: Any) -> int:
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise _custom(
                name, name + " is {value}, expected an integer >= " + str(low), value=value
            )
        return value

    return BeforeValidator(check)


def _grouping(value: Any) -> str:
    if not isinstance(value, str) or not _GROUPING_RE.match(value):
        raise _custom(
            "grouping",
            "grouping {value} is not 'episode', 'leaf' or 'block:N' (N >= 1)",
            value=value,
        )
    return value


def _leaf_entry(value: Any) -> Any:
    if isinstance(value, str):
        return {"path": value}
    if not isinstance(value, Mapping) or not isinstance(value.get("path"), str):
        raise _custom("leaf", "leaf entry {value} needs a string 'path'", value=value)
    return value


class LeafModel(BaseModel):
    """One entry of ``leaves``: a path, its stratum (default: the folder name), its camera.

    A ``camera_key`` left out inherits the cohort's; ``null`` means no video.
    """

    model_config = ConfigDict(extra="forbid", strict=True)
    path: str
    stratum: str | None = None
    camera_key: str | None = None

    @field_validator("path")
    @classmethod
    def _relative(cls, value: str) -> str:
        path = value.rstrip("/")
        pp = PurePosixPath(path)
        if not path or pp.is_absolute() or ".." in pp.parts or "\\" in path:
            raise _custom(
                "leaf_path",
                "leaf path {value} must be a relative POSIX path under the Open-H root, e.g. "
                "'Surgical/jhu/lcsr/arcade/cholecystectomy'",
                value=value,
            )
        return path

    @field_validator("stratum")
    @classmethod
    def _nonempty(cls, value: str | None) -> str | None:
        if value is not None and not value:
            raise _custom(
                "stratum", "a leaf's stratum must not be empty, found {value}", value=value
            )
        return value


class FitOnModel(BaseModel):
    """``fit_on`` of an ``evaluate_only`` cohort."""

    model_config = ConfigDict(extra="forbid", strict=True)
    cohort: str
    fold: int = Field(ge=1)
    split: Literal["train", "val", "test", "trainval"]


class PartitionModel(BaseModel):
    """``partition`` of a ``fixed`` cohort: group counts."""

    model_config = ConfigDict(extra="forbid", strict=True)
    train: int = Field(ge=1)
    val: int = Field(ge=0)
    test: int = Field(ge=1)


_FIT_ON_HELP = '{"cohort": ..., "fold": ..., "split": ...}'
_PARTITION_HELP = '{"train": n >= 1, "val": n >= 0, "test": n >= 1}'


class CohortModel(BaseModel):
    """One cohort object of a registry file, validated (fields as in :class:`Cohort`).

    Unknown fields are errors (a misspelt ``val_every`` must not be ignored). Fields are
    validated in this order, so the rules that involve ``policy`` see it.
    """

    model_config = ConfigDict(extra="forbid", strict=True)
    name: str
    description: str = ""
    policy: Annotated[str, _choice("policy", POLICIES)] = "kfold"
    grouping: Annotated[str, BeforeValidator(_grouping)] = "episode"
    balance: Annotated[str, _choice("balance", BALANCES)] = "none"
    camera_key: str | None = None
    episode_manifest: str | None = None
    leaves: list[Annotated[LeafModel, BeforeValidator(_leaf_entry)]] = Field(
        default_factory=list, validate_default=True
    )
    n_folds: Annotated[int, _int_at_least("n_folds", 2)] = 3
    val_every: Annotated[int, _int_at_least("val_every", 2)] = 5
    fit_on: FitOnModel | None = Field(default=None, validate_default=True)
    partition: PartitionModel | None = Field(default=None, validate_default=True)
    default_stratum: str | None = None
    paper: dict[str, Any] = Field(default_factory=dict)
    pairing: Annotated[str, _choice("pairing", PAIRINGS)] = "estimate"
    entry_sides: dict[str, str] | None = None

    @field_validator("entry_sides")
    @classmethod
    def _entry_sides(cls, value: dict[str, str] | None) -> dict[str, str] | None:
        if value is None:
            return None
        if set(value) != {"psm1", "psm2"}:
            raise _custom(
                "entry_sides",
                "entry_sides {value} must name exactly psm1 and psm2",
                value=sorted(value),
            )
        bad = sorted(v for v in value.values() if v not in ENTRY_SIDES)
        if bad:
            raise _custom(
                "entry_sides",
                "entry_sides {value}: sides must be among " + str(list(ENTRY_SIDES)),
                value=bad,
            )
        if _OPPOSITE_SIDE[value["psm1"]] != value["psm2"]:
            raise _custom(
                "entry_sides",
                "entry_sides {value}: psm1 and psm2 must enter from opposite sides "
                "(left/right or top/bottom)",
                value=dict(value),
            )
        return value

    @field_validator("name")
    @classmethod
    def _name(cls, value: str) -> str:
        if not _NAME_RE.match(value):
            raise _custom("name", "name {value} may only use letters, digits, _ . -", value=value)
        return value

    @field_validator("leaves")
    @classmethod
    def _leaves(cls, value: list[LeafModel], info: ValidationInfo) -> list[LeafModel]:
        paths = [lf.path for lf in value]
        twice = sorted({p for p in paths if paths.count(p) > 1})
        if twice:
            raise _custom("leaves", "a leaf path is listed twice: {paths}", paths=twice)
        policy = info.data.get("policy", "kfold")
        if not value and info.data.get("episode_manifest") is None and policy != "evaluate_only":
            raise _custom(
                "leaves",
                "lists no leaves and no episode_manifest; a {policy} cohort needs one of them",
                policy=policy,
            )
        return value

    @field_validator("fit_on")
    @classmethod
    def _fit_on(cls, value: FitOnModel | None, info: ValidationInfo) -> FitOnModel | None:
        if value is None and info.data.get("policy") == "evaluate_only":
            raise _custom("fit_on", "an evaluate_only cohort needs fit_on " + _FIT_ON_HELP)
        return value

    @field_validator("partition")
    @classmethod
    def _partition(
        cls, value: PartitionModel | None, info: ValidationInfo
    ) -> PartitionModel | None:
        if value is None and info.data.get("policy") == "fixed":
            raise _custom("partition", "a fixed cohort needs partition " + _PARTITION_HELP)
        return value


def _named_items(value: Any) -> Any:
    if isinstance(value, Mapping):
        return [{"name": k, **v} if isinstance(v, Mapping) else v for k, v in value.items()]
    return value


class RegistryModel(BaseModel):
    """A registry file: the provenance header and ``cohorts`` (a list, or ``name -> object``)."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    schema_id: str | None = Field(default=None, alias="schema")
    schema_version: int | None = None
    openh_kin_version: str | None = None
    parameters: dict[str, Any] | None = None
    inputs: dict[str, Any] | None = None
    notes: str | None = None
    cohorts: Annotated[list[dict[str, Any]], BeforeValidator(_named_items)]


# --------------------------------------------------------------------------- registry

_BUILTIN: dict[str, Cohort] | None = None
_USER: dict[str, Cohort] = {}


def _builtin() -> dict[str, Cohort]:
    global _BUILTIN
    if _BUILTIN is None:
        text = resources.files("openh_kin").joinpath("data/cohorts.json").read_bytes()
        obj = decode_json(text, what="cohort registry", path="openh_kin/data/cohorts.json")
        _BUILTIN = {c.name: c for c in _parse_registry(obj, "builtin", None)}
    return _BUILTIN


def _parse_registry(obj: Any, source: str, base_dir: Path | None) -> list[Cohort]:
    """The cohorts of a registry object, or of a single cohort object."""
    if not isinstance(obj, Mapping):
        raise FormatError(f"{source}: expected a cohort object, found {type(obj).__name__}")
    if "schema" in obj:
        check_schema(COHORTS, obj, where=source, legacy_id=_LEGACY_COHORTS_ID)
    if "cohorts" in obj:
        items: list[Any] = validate_model(RegistryModel, obj, where=source).cohorts
    else:
        items = [{k: v for k, v in obj.items() if k not in _HEADER_KEYS}]
    out = [Cohort.from_dict(it, source=source, base_dir=base_dir) for it in items]
    names = [c.name for c in out]
    if len(set(names)) != len(names):
        raise FormatError(f"{source}: cohort names repeat: {names}")
    return out


def known_cohorts() -> tuple[str, ...]:
    """Names of the built-in cohorts (registry order), then registered ones (sorted)."""
    return tuple(_builtin()) + tuple(sorted(set(_USER) - set(_builtin())))


def get_cohort(name: str) -> Cohort:
    """The cohort registered as ``name`` (a user cohort shadows a built-in one it replaced).

    Raises:
        SplitError: no cohort is called ``name``; the message lists the known ones.
    """
    if name in _USER:
        return _USER[name]
    builtin = _builtin()
    if name in builtin:
        return builtin[name]
    raise SplitError(
        f"unknown cohort {name!r}; known cohorts: {', '.join(known_cohorts())} "
        "(register your own with register_cohort(path) or --cohort path/to/cohort.json)"
    )


def read_cohort_file(path: str | os.PathLike[str]) -> Cohort:
    """Parse a JSON file that defines exactly one cohort (manifest paths relative to the file).

    Raises:
        DatasetNotFoundError: no such file.
        FormatError: unreadable, not JSON, an invalid definition, or several cohorts.
    """
    p = Path(path)
    obj = decode_json(read_user_file(p, what="cohort file"), what="cohort file", path=p)
    parsed = _parse_registry(obj, str(p), p.resolve().parent)
    if len(parsed) != 1:
        raise FormatError(f"cohort file {p} holds {len(parsed)} cohorts, expected exactly one")
    return parsed[0]


def register_cohort(
    source: str | os.PathLike[str] | Mapping[str, Any] | Cohort, *, replace: bool = False
) -> Cohort:
    """Register a user cohort from a JSON file, a mapping or a :class:`Cohort`.

    A file holds one cohort object (the format of one entry of ``data/cohorts.json``) or a
    registry ``{"schema": "openh_kin.cohorts", "schema_version": 2, "cohorts": [one cohort]}``.
    Relative ``episode_manifest`` paths in a file are relative to the file's folder.

    Args:
        source: The definition.
        replace: Allow replacing a cohort of the same name (built-in or registered).

    Returns:
        The registered cohort.

    Raises:
        DatasetNotFoundError: the file does not exist.
        FormatError: the definition is invalid, or a file holds several cohorts.
        SplitError: the name is taken and ``replace`` is false.
    """
    if isinstance(source, Cohort):
        cohort = source
    elif isinstance(source, Mapping):
        parsed = _parse_registry(source, "<mapping>", None)
        if len(parsed) != 1:
            raise FormatError(f"register_cohort takes one cohort, found {len(parsed)}")
        cohort = parsed[0]
    else:
        cohort = read_cohort_file(source)
    taken = cohort.name in _USER or cohort.name in _builtin()
    if taken and not replace:
        raise SplitError(
            f"cohort {cohort.name!r} is already registered ({get_cohort(cohort.name).source}); "
            "pass replace=True or choose another name"
        )
    _USER[cohort.name] = cohort
    return cohort


def unregister_cohort(name: str) -> None:
    """Forget a user cohort (built-in cohorts come back if it shadowed one)."""
    _USER.pop(name, None)


def resolve_cohort(cohort: str | os.PathLike[str] | Cohort) -> Cohort:
    """A :class:`Cohort` from a cohort, a registered name, or a path to a cohort JSON file.

    A path (anything ending in ``.json`` or naming an existing file) is read without
    registering it.
    """
    if isinstance(cohort, Cohort):
        return cohort
    text = os.fspath(cohort)
    if text.endswith(".json") or (os.sep in text and Path(text).is_file()):
        return read_cohort_file(text)
    return get_cohort(text)
