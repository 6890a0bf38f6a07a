"""The paper's evaluation cohorts, as data: which leaves, which strata, which split policy.

A *cohort* names a set of Open-H leaves, the stratum of each leaf (the main cohort's *setting*
or Hamlyn's *task*), how episodes are grouped so that a group never straddles two folds, what
the folds balance, and the split policy. The built-in cohorts live in the package data file
``openh_kin/data/cohorts.json``: ``main``, ``cao``, ``hamlyn``, ``jhu_extra`` and
``sanoscience`` (paper, "Open-H evaluation cohorts", "Training and evaluation splits",
"Additional recordings", "Rendered depth data", Table ``tab:data``). Users add their own with
:func:`register_cohort`.

Conventions (stated once here, tested in ``tests/test_cohorts.py``):

* Leaf paths are POSIX paths **relative to the Open-H root**, the folder that holds
  ``Surgical/``, ``Ultrasound/`` and ``Endoscopy/``; so the main cohort's first leaf is
  ``Surgical/jhu/lcsr/arcade/cholecystectomy``. A path may hold ``*`` wildcards (one path
  segment each), which expand to the leaves found under the root, sorted.
* An episode key is ``f"{leaf}/episode_{episode_index:06d}"`` (what
  ``LeafReader.episode_key`` returns with ``root`` given).
* *Source order* is the rank of an episode's ``episode_index`` among **all** episodes of its
  leaf on disk (released, rejected or not), so narrowing by a manifest never shifts blocks.
* Grouping ``"episode"``: every episode is its own group (its frames and both arms stay
  together). ``"block:N"``: blocks of ``N`` consecutive source episodes of one leaf; block
  ``b`` holds source positions ``[b*N, (b+1)*N)`` and is named ``f"{leaf}/block_{b:05d}"``.
  ``"leaf"``: the whole leaf is one group.
* An episode manifest narrows the episodes (the main cohort keeps 930 of 15,608 released
  episodes). It is either a list of episode keys or, as written by ``openh-sync review``, the
  retained frame intervals of each key; with intervals an episode's frame count is its retained
  frame count. With no manifest every usable episode is used. Episodes the reader rejects, and
  episodes without the cohort's camera video, are excluded and counted by reason.
"""

from __future__ import annotations

import itertools
import json
import os
import re
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any

from openh_kin.errors import DatasetNotFoundError, FormatError, SplitError
from openh_kin.files import dumps_json, hash_bytes

if TYPE_CHECKING:
    from openh_kin.io.lerobot import LeafReader


__all__ = [
    "BALANCES",
    "COHORTS_SCHEMA",
    "PAIRINGS",
    "POLICIES",
    "Cohort",
    "CohortTable",
    "EpisodeManifest",
    "EpisodeRow",
    "FitOn",
    "LeafInventory",
    "LeafSpec",
    "build_cohort_table",
    "episode_key",
    "episode_table",
    "get_cohort",
    "iter_cohort_leaves",
    "known_cohorts",
    "load_manifest",
    "open_leaf",
    "parse_episode_key",
    "register_cohort",
    "resolve_cohort",
    "resolve_leaves",
    "scan_cohort",
    "unregister_cohort",
]

COHORTS_SCHEMA = "openh-kin.cohorts"
"""``schema`` of the registry file (built-in ``data/cohorts.json`` or a user file)."""

COHORTS_SCHEMA_VERSION = 1
MANIFEST_SCHEMA = "openh-kin.episode-manifest"
"""Optional ``schema`` of a JSON episode manifest (other schemas are accepted by shape)."""

POLICIES: tuple[str, ...] = ("kfold", "evaluate_only", "fixed")
"""``kfold``: grouped K-fold CV; ``evaluate_only``: every episode is test data for networks
fitted on another cohort's split (``fit_on``); ``fixed``: one fixed train/val/test partition
of groups with given counts."""

PAIRINGS: tuple[str, ...] = ("estimate", "released")
"""How a cohort pairs video frames with states: offsets estimated by ``openh-sync estimate``,
or the released pairing kept (the paper: "CAO and Hamlyn keep released pairings")."""

BALANCES: tuple[str, ...] = ("setting", "task", "none")
"""What the stratum of a leaf means and whether folds balance it (``none``: they do not)."""

SPLIT_NAMES: tuple[str, ...] = ("train", "val", "test", "trainval")

_KEY_RE = re.compile(r"^(?P<leaf>.+)/episode_(?P<index>\d{6,})$")
_GROUPING_RE = re.compile(r"^(episode|leaf|block:(?P<n>[1-9]\d*))$")


def episode_key(leaf: str, episode_index: int) -> str:
    """The episode key ``f"{leaf}/episode_{episode_index:06d}"``."""
    return f"{leaf}/episode_{episode_index:06d}"


def parse_episode_key(key: str) -> tuple[str, int]:
    """Split an episode key into ``(leaf, episode_index)``.

    Raises:
        FormatError: ``key`` does not end in ``/episode_NNNNNN``.
    """
    m = _KEY_RE.match(key)
    if m is None:
        raise FormatError(
            f"{key!r} is not an episode key; expected '<leaf>/episode_<index:06d>', e.g. "
            "'Surgical/jhu/lcsr/arcade/cholecystectomy/episode_000012'"
        )
    return m.group("leaf"), int(m.group("index"))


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
        return out

    def definition_hash(self) -> str:
        """``sha256:`` of the canonical JSON of :meth:`to_dict` (the manifest path excluded)."""
        d = self.to_dict()
        d.pop("episode_manifest")
        d.pop("pairing", None)  # how videos are paired does not change which episodes split how
        return hash_bytes(dumps_json(d).encode("utf-8"))

    @classmethod
    def from_dict(
        cls, obj: Mapping[str, Any], *, source: str = "<mapping>", base_dir: Path | None = None
    ) -> Cohort:
        """Validate one cohort object (the registry file format) and build a :class:`Cohort`.

        Relative ``episode_manifest`` paths are resolved against ``base_dir`` when given.

        Raises:
            FormatError: a field is missing or holds an unsupported value (quoted).
        """
        where = f"{source}: cohort {obj.get('name', '?')!r}"

        def need(key: str, kind: type | tuple[type, ...]) -> Any:
            if key not in obj:
                raise FormatError(f"{where}: missing field {key!r}")
            val = obj[key]
            if not isinstance(val, kind) or isinstance(val, bool):
                raise FormatError(f"{where}: field {key!r} is {val!r}, expected {kind}")
            return val

        name = need("name", str)
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+", name):
            raise FormatError(f"{where}: name {name!r} may only use letters, digits, _ . -")
        policy = obj.get("policy", "kfold")
        if policy not in POLICIES:
            raise FormatError(f"{where}: policy {policy!r} is not one of {list(POLICIES)}")
        grouping = obj.get("grouping", "episode")
        if not isinstance(grouping, str) or not _GROUPING_RE.match(grouping):
            raise FormatError(
                f"{where}: grouping {grouping!r} is not 'episode', 'leaf' or 'block:N' (N >= 1)"
            )
        balance = obj.get("balance", "none")
        if balance not in BALANCES:
            raise FormatError(f"{where}: balance {balance!r} is not one of {list(BALANCES)}")
        camera = obj.get("camera_key")
        if camera is not None and not isinstance(camera, str):
            raise FormatError(f"{where}: camera_key {camera!r} is not a string or null")
        raw_leaves = obj.get("leaves", [])
        if not isinstance(raw_leaves, list):
            raise FormatError(f"{where}: leaves is {raw_leaves!r}, expected a list")
        leaves: list[LeafSpec] = []
        for item in raw_leaves:
            if isinstance(item, str):
                item = {"path": item}
            if not isinstance(item, Mapping) or not isinstance(item.get("path"), str):
                raise FormatError(f"{where}: leaf entry {item!r} needs a string 'path'")
            path = item["path"].rstrip("/")
            pp = PurePosixPath(path)
            if not path or pp.is_absolute() or ".." in pp.parts or "\\" in path:
                raise FormatError(
                    f"{where}: leaf path {item['path']!r} must be a relative POSIX path under "
                    "the Open-H root, e.g. 'Surgical/jhu/lcsr/arcade/cholecystectomy'"
                )
            stratum = item.get("stratum", pp.name)
            if not isinstance(stratum, str) or not stratum:
                raise FormatError(f"{where}: leaf {path!r} has stratum {stratum!r}")
            leaf_cam = item.get("camera_key", camera)
            if leaf_cam is not None and not isinstance(leaf_cam, str):
                raise FormatError(f"{where}: leaf {path!r} camera_key {leaf_cam!r} is invalid")
            leaves.append(LeafSpec(path=path, stratum=stratum, camera_key=leaf_cam))
        if len({s.path for s in leaves}) != len(leaves):
            raise FormatError(f"{where}: a leaf path is listed twice")
        manifest = obj.get("episode_manifest")
        if manifest is not None:
            if not isinstance(manifest, str):
                raise FormatError(f"{where}: episode_manifest {manifest!r} is not a path")
            if base_dir is not None and not Path(manifest).is_absolute():
                manifest = str(base_dir / manifest)
        n_folds = obj.get("n_folds", 3)
        val_every = obj.get("val_every", 5)
        for key, val in (("n_folds", n_folds), ("val_every", val_every)):
            if not isinstance(val, int) or isinstance(val, bool) or val < 2:
                raise FormatError(f"{where}: {key} is {val!r}, expected an integer >= 2")
        fit_on = None
        if policy == "evaluate_only":
            raw = obj.get("fit_on")
            if not isinstance(raw, Mapping):
                raise FormatError(
                    f"{where}: an evaluate_only cohort needs fit_on "
                    '{"cohort": ..., "fold": ..., "split": ...}'
                )
            fold = raw.get("fold")
            if (
                not isinstance(raw.get("cohort"), str)
                or not isinstance(fold, int)
                or isinstance(fold, bool)
                or fold < 1
                or raw.get("split") not in SPLIT_NAMES
            ):
                raise FormatError(f"{where}: fit_on {dict(raw)!r} is invalid")
            fit_on = FitOn(cohort=raw["cohort"], fold=fold, split=raw["split"])
        partition = None
        if policy == "fixed":
            raw = obj.get("partition")
            if (
                not isinstance(raw, Mapping)
                or set(raw) != {"train", "val", "test"}
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in raw.values())
                or min(raw.values()) < 0
                or raw["train"] < 1
                or raw["test"] < 1
            ):
                raise FormatError(
                    f"{where}: a fixed cohort needs partition "
                    '{"train": n >= 1, "val": n >= 0, "test": n >= 1}, found ' + repr(raw)
                )
            partition = tuple((k, int(raw[k])) for k in ("train", "val", "test"))
        default_stratum = obj.get("default_stratum")
        if default_stratum is not None and not isinstance(default_stratum, str):
            raise FormatError(f"{where}: default_stratum {default_stratum!r} is not a string")
        if not leaves and manifest is None and policy != "evaluate_only":
            raise FormatError(f"{where}: lists no leaves and no episode_manifest")
        paper = obj.get("paper", {})
        pairing = obj.get("pairing", "estimate")
        if pairing not in PAIRINGS:
            raise FormatError(f"{where}: pairing {pairing!r} is not one of {list(PAIRINGS)}")
        return cls(
            name=name,
            leaves=tuple(leaves),
            grouping=grouping,
            balance=balance,
            episode_manifest=manifest,
            policy=policy,
            n_folds=n_folds,
            val_every=val_every,
            camera_key=camera,
            description=str(obj.get("description", "")),
            fit_on=fit_on,
            partition=partition,
            default_stratum=default_stratum,
            paper=dict(paper) if isinstance(paper, Mapping) else {},
            source=source,
            pairing=pairing,
        )


# --------------------------------------------------------------------------- registry

_BUILTIN: dict[str, Cohort] | None = None
_USER: dict[str, Cohort] = {}


def _builtin() -> dict[str, Cohort]:
    global _BUILTIN
    if _BUILTIN is None:
        text = resources.files("openh_kin").joinpath("data/cohorts.json").read_text("utf-8")
        _BUILTIN = {c.name: c for c in _parse_registry(json.loads(text), "builtin", None)}
    return _BUILTIN


def _parse_registry(obj: Any, source: str, base_dir: Path | None) -> list[Cohort]:
    if isinstance(obj, Mapping) and "cohorts" in obj:
        if obj.get("schema", COHORTS_SCHEMA) != COHORTS_SCHEMA:
            raise FormatError(f"{source}: schema {obj.get('schema')!r}, expected {COHORTS_SCHEMA}")
        items = obj["cohorts"]
        if isinstance(items, Mapping):
            items = [{"name": k, **v} for k, v in items.items()]
        if not isinstance(items, list):
            raise FormatError(f"{source}: 'cohorts' must be a list of cohort objects")
    elif isinstance(obj, Mapping):
        items = [obj]
    else:
        raise FormatError(f"{source}: expected a cohort object, found {type(obj).__name__}")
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


def _read_cohort_file(path: Path) -> Cohort:
    """Parse a JSON file that defines exactly one cohort (paths relative to the file)."""
    if not path.is_file():
        raise DatasetNotFoundError(f"cohort file {path} does not exist")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FormatError(f"cohort file {path} is not valid JSON: {exc}") from exc
    parsed = _parse_registry(obj, str(path), path.resolve().parent)
    if len(parsed) != 1:
        raise FormatError(f"cohort file {path} holds {len(parsed)} cohorts, expected exactly one")
    return parsed[0]


def register_cohort(
    source: str | os.PathLike[str] | Mapping[str, Any] | Cohort, *, replace: bool = False
) -> Cohort:
    """Register a user cohort from a JSON file, a mapping or a :class:`Cohort`.

    A file holds one cohort object (the format of one entry of ``data/cohorts.json``) or a
    registry ``{"schema": "openh-kin.cohorts", "cohorts": [one cohort]}``. Relative
    ``episode_manifest`` paths in a file are relative to the file's folder.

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
        cohort = _read_cohort_file(Path(source))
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
        return _read_cohort_file(Path(text))
    return get_cohort(text)


# --------------------------------------------------------------------------- manifests


@dataclass(frozen=True)
class EpisodeManifest:
    """Episodes kept by a cohort, optionally with retained frame intervals.

    Attributes:
        path: The file it was read from.
        kind: ``"keys"`` (a list of episode keys) or ``"intervals"`` (retained intervals).
        keys: The episode keys, sorted.
        intervals: For ``"intervals"``: key -> ``((start, stop), ...)`` frame intervals, half
            open, sorted and non-overlapping; ``None`` for ``"keys"``.
        hash: ``sha256:`` of the file's bytes.
    """

    path: str
    kind: str
    keys: tuple[str, ...]
    intervals: Mapping[str, tuple[tuple[int, int], ...]] | None
    hash: str

    def retained_frames(self, key: str) -> int | None:
        """Frames retained for ``key`` (sum of interval lengths), ``None`` for a key list."""
        if self.intervals is None:
            return None
        return sum(b - a for a, b in self.intervals[key])

    def to_dict(self) -> dict[str, Any]:
        """What a splits file records about the manifest."""
        return {"path": self.path, "kind": self.kind, "episodes": len(self.keys), "hash": self.hash}


def load_manifest(path: str | os.PathLike[str]) -> EpisodeManifest:
    """Read an episode manifest.

    Accepted forms:

    * a text file, one episode key per line (blank lines and ``#`` comments ignored);
    * a JSON list of episode keys;
    * a JSON object whose ``"episodes"`` (or ``"retained"``) is a list of keys, or a mapping
      ``key -> [[start, stop], ...]`` of retained frame intervals (half open, frame indices of
      the episode); a key mapped to no interval is dropped.

    Raises:
        DatasetNotFoundError: the file does not exist.
        FormatError: the content is none of the above (the offending value is quoted).
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"episode manifest {p} does not exist")
    data = p.read_bytes()
    digest = hash_bytes(data)
    text = data.decode("utf-8")
    obj: Any
    if p.suffix.lower() == ".json" or text.lstrip().startswith(("[", "{")):
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise FormatError(f"episode manifest {p} is not valid JSON: {exc}") from exc
    else:
        obj = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
        obj = [ln for ln in obj if ln]
    if isinstance(obj, Mapping):
        if "episodes" in obj:
            obj = obj["episodes"]
        elif "retained" in obj:
            obj = obj["retained"]
        else:
            raise FormatError(
                f"episode manifest {p}: a JSON object needs an 'episodes' (or 'retained') field"
            )
    intervals: dict[str, tuple[tuple[int, int], ...]] | None = None
    if isinstance(obj, list):
        keys = obj
        kind = "keys"
    elif isinstance(obj, Mapping):
        kind = "intervals"
        intervals = {}
        for key, runs in obj.items():
            if not isinstance(runs, list):
                raise FormatError(f"episode manifest {p}: {key!r} maps to {runs!r}, not a list")
            parsed: list[tuple[int, int]] = []
            for run in runs:
                ok = (
                    isinstance(run, (list, tuple))
                    and len(run) == 2
                    and all(isinstance(x, int) and not isinstance(x, bool) for x in run)
                    and 0 <= run[0] < run[1]
                )
                if not ok:
                    raise FormatError(
                        f"episode manifest {p}: interval {run!r} of {key!r} is not "
                        "[start, stop] with 0 <= start < stop (frames, stop exclusive)"
                    )
                parsed.append((int(run[0]), int(run[1])))
            parsed.sort()
            for (_, b), (c, _) in itertools.pairwise(parsed):
                if c < b:
                    raise FormatError(f"episode manifest {p}: intervals of {key!r} overlap")
            if parsed:
                intervals[key] = tuple(parsed)
        keys = list(intervals)
    else:
        raise FormatError(f"episode manifest {p}: expected a list or mapping of episode keys")
    for key in keys:
        if not isinstance(key, str):
            raise FormatError(f"episode manifest {p}: {key!r} is not an episode key string")
        parse_episode_key(key)
    if len(set(keys)) != len(keys):
        dup = sorted(k for k, n in Counter(keys).items() if n > 1)
        raise FormatError(f"episode manifest {p}: keys listed twice: {dup[:5]}")
    return EpisodeManifest(
        path=str(p), kind=kind, keys=tuple(sorted(keys)), intervals=intervals, hash=digest
    )


# --------------------------------------------------------------------------- episode tables


@dataclass(frozen=True)
class LeafInventory:
    """The episodes of one leaf on disk, from its metadata only (no parquet rows read).

    Attributes:
        leaf: Leaf path relative to the Open-H root (POSIX).
        stratum: The cohort stratum of this leaf.
        lengths: Usable episodes: ``episode_index -> n_frames``.
        excluded: Episodes on disk that cannot be used: ``episode_index -> reason`` (a
            reader rejection, or ``missing_video:<camera_key>``).
    """

    leaf: str
    stratum: str
    lengths: Mapping[int, int]
    excluded: Mapping[int, str] = field(default_factory=dict)

    def source_order(self) -> dict[int, int]:
        """``episode_index -> rank`` among all episodes of the leaf (usable or excluded)."""
        return {idx: pos for pos, idx in enumerate(sorted({*self.lengths, *self.excluded}))}

    def digest(self) -> str:
        """``sha256:`` over the usable ``(index, n_frames)`` and excluded ``(index, reason)``."""
        lines = [f"{i}\t{n}" for i, n in sorted(self.lengths.items())]
        lines += [f"{i}\tx\t{r}" for i, r in sorted(self.excluded.items())]
        return hash_bytes(("\n".join(lines) + "\n").encode("utf-8"))

    def to_dict(self) -> dict[str, Any]:
        """What a splits file records about the leaf (compact index runs)."""
        return {
            "stratum": self.stratum,
            "episodes": len(self.lengths),
            "excluded": len(self.excluded),
            "indices": _runs(sorted(self.lengths)),
            "hash": self.digest(),
        }

    @classmethod
    def from_reader(
        cls, reader: LeafReader, *, stratum: str, camera_key: str | None
    ) -> LeafInventory:
        """Inventory of an open ``LeafReader`` (its episode table; no data rows read)."""
        lengths: dict[int, int] = {}
        excluded: dict[int, str] = {int(i): str(r) for i, r in reader.rejected.items()}
        for meta in reader.episodes:
            idx = int(meta.episode_index)
            if idx in excluded:
                continue
            if camera_key is not None and camera_key not in meta.videos:
                excluded[idx] = f"missing_video:{camera_key}"
                continue
            lengths[idx] = int(meta.length)
        return cls(leaf=reader.leaf, stratum=stratum, lengths=lengths, excluded=excluded)


def _runs(indices: Sequence[int]) -> list[list[int]]:
    """Sorted integers as inclusive runs ``[[first, last], ...]``."""
    out: list[list[int]] = []
    for i in indices:
        if out and i == out[-1][1] + 1:
            out[-1][1] = i
        else:
            out.append([i, i])
    return out


@dataclass(frozen=True)
class EpisodeRow:
    """One episode of a cohort's episode table.

    Attributes:
        key: ``f"{leaf}/episode_{episode_index:06d}"``.
        leaf: Leaf path relative to the Open-H root.
        episode_index: The LeRobot episode index.
        n_frames: Frames used (retained frames under an interval manifest).
        stratum: Setting or task of the leaf.
        source_order: Rank of the episode among all episodes of its leaf on disk.
        group: The group the episode moves with (see the module docstring).
    """

    key: str
    leaf: str
    episode_index: int
    n_frames: int
    stratum: str
    source_order: int
    group: str


@dataclass(frozen=True)
class CohortTable:
    """A cohort's episode table and what it was built from.

    Attributes:
        cohort: The definition (with the manifest actually used).
        rows: Episodes sorted by key.
        inventories: The leaves read, in sorted leaf order.
        manifest: The manifest that narrowed the episodes, if any.
        excluded: Episodes on disk left out, counted by reason (``not_in_manifest``,
            ``missing_video:<key>``, reader rejection reasons).
    """

    cohort: Cohort
    rows: tuple[EpisodeRow, ...]
    inventories: tuple[LeafInventory, ...]
    manifest: EpisodeManifest | None
    excluded: Mapping[str, int]

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def n_frames(self) -> int:
        """Frames over all rows."""
        return sum(r.n_frames for r in self.rows)

    def digest(self) -> str:
        """``sha256:`` over ``key<TAB>n_frames`` lines of the rows (the input hash of a split)."""
        text = "".join(f"{r.key}\t{r.n_frames}\n" for r in self.rows)
        return hash_bytes(text.encode("utf-8"))


def _group_of(cohort: Cohort, leaf: str, key: str, source_order: int) -> str:
    if cohort.grouping == "episode":
        return key
    if cohort.grouping == "leaf":
        return leaf
    n = cohort.block_size
    assert n is not None  # validated in Cohort.from_dict
    return f"{leaf}/block_{source_order // n:05d}"


def build_cohort_table(
    cohort: Cohort,
    inventories: Iterable[LeafInventory],
    *,
    manifest: EpisodeManifest | None = None,
) -> CohortTable:
    """Build the episode table of ``cohort`` from leaf inventories (no disk access).

    Args:
        cohort: The cohort definition.
        inventories: One per leaf; ``stratum`` is taken from each inventory.
        manifest: Narrows the episodes (``None``: every usable episode).

    Returns:
        The table, rows sorted by key.

    Raises:
        SplitError: the manifest lists episodes that are not usable episodes of the leaves
            (quoted, with the reason when the episode is excluded), an interval runs past its
            episode's end, or a declared stratum has no episode left.
    """
    invs = tuple(sorted(inventories, key=lambda inv: inv.leaf))
    leaves = {inv.leaf: inv for inv in invs}
    if len(leaves) != len(invs):
        raise SplitError(f"cohort {cohort.name!r}: a leaf is listed twice")
    excluded: Counter[str] = Counter()
    rows: list[EpisodeRow] = []
    wanted: set[str] | None = set(manifest.keys) if manifest is not None else None
    for inv in invs:
        order = inv.source_order()
        for reason in inv.excluded.values():
            excluded[reason] += 1
        for idx, n in sorted(inv.lengths.items()):
            key = episode_key(inv.leaf, idx)
            if wanted is not None:
                if key not in wanted:
                    excluded["not_in_manifest"] += 1
                    continue
                wanted.discard(key)
                assert manifest is not None
                kept = manifest.retained_frames(key)
                if kept is not None:
                    last = manifest.intervals[key][-1][1] if manifest.intervals else 0
                    if last > n:
                        raise SplitError(
                            f"episode manifest {manifest.path}: retained interval of {key} ends "
                            f"at frame {last} but the episode has {n} frames"
                        )
                    n = kept
            src = order[idx]
            rows.append(
                EpisodeRow(
                    key=key,
                    leaf=inv.leaf,
                    episode_index=idx,
                    n_frames=int(n),
                    stratum=inv.stratum,
                    source_order=src,
                    group=_group_of(cohort, inv.leaf, key, src),
                )
            )
    if wanted:
        assert manifest is not None
        missing = sorted(wanted)
        why = []
        for key in missing[:5]:
            leaf, idx = parse_episode_key(key)
            owner = leaves.get(leaf)
            if owner is None:
                why.append(f"{key} (leaf not in cohort {cohort.name!r})")
            elif idx in owner.excluded:
                why.append(f"{key} ({owner.excluded[idx]})")
            else:
                why.append(f"{key} (no such episode on disk)")
        raise SplitError(
            f"episode manifest {manifest.path} lists {len(missing)} episodes that cohort "
            f"{cohort.name!r} cannot use: {'; '.join(why)}"
            + (" ..." if len(missing) > 5 else "")
            + "; fix the manifest or the leaves (keys are relative to the Open-H root)"
        )
    present = Counter(r.stratum for r in rows)
    declared = list(dict.fromkeys(inv.stratum for inv in invs))
    empty = [s for s in declared if present[s] == 0]
    if empty:
        which = [inv.leaf for inv in invs if inv.stratum in empty]
        raise SplitError(
            f"cohort {cohort.name!r}: stratum {empty[0]!r} has no episodes "
            f"(leaves {which}; excluded on disk: {dict(excluded) or 'none'}); "
            "fix the manifest, or register a cohort without that stratum"
        )
    rows.sort(key=lambda r: r.key)
    return CohortTable(
        cohort=cohort.with_manifest(manifest.path) if manifest is not None else cohort,
        rows=tuple(rows),
        inventories=invs,
        manifest=manifest,
        excluded=dict(sorted(excluded.items())),
    )


def _is_leaf(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def resolve_leaves(
    root: str | os.PathLike[str], cohort: Cohort, manifest: EpisodeManifest | None = None
) -> list[tuple[LeafSpec, Path]]:
    """The cohort's leaves on disk: ``(spec with concrete path, absolute folder)``, sorted.

    Wildcard specs expand to every leaf matching under ``root``. A cohort without leaves
    (``jhu_extra``) takes its leaves from the manifest keys, with ``default_stratum``.

    Raises:
        DatasetNotFoundError: ``root`` or a leaf does not exist (the message suggests the
            root one level up when ``root`` looks like the ``Surgical/`` folder itself).
        SplitError: a cohort without leaves is given no manifest.
    """
    base = Path(root).expanduser()
    if not base.is_dir():
        raise DatasetNotFoundError(f"Open-H root {base} does not exist")
    specs = list(cohort.leaves)
    if not specs:
        if manifest is None:
            expected = cohort.paper.get("episodes")
            raise SplitError(
                f"cohort {cohort.name!r} lists no leaves"
                + (f": its {expected} episodes" if expected else ": its episodes")
                + " are not identified in the release; pass an episode manifest with their "
                "keys (--manifest FILE), or register a cohort that lists their leaves"
            )
        stratum = cohort.default_stratum or cohort.name
        leaf_paths = sorted({parse_episode_key(k)[0] for k in manifest.keys})
        specs = [LeafSpec(p, stratum, cohort.camera_key) for p in leaf_paths]
    out: list[tuple[LeafSpec, Path]] = []
    for spec in specs:
        if spec.is_pattern:
            found: list[Path] = []
            for match in sorted(base.glob(spec.path)):
                if not match.is_dir():
                    continue
                if _is_leaf(match):
                    found.append(match)
                else:
                    found.extend(sorted(i.parent.parent for i in match.rglob("meta/info.json")))
            if not found:
                raise DatasetNotFoundError(
                    f"cohort {cohort.name!r}: no leaf under {base} matches {spec.path!r}"
                    + _root_hint(base, spec.path)
                )
            for p in found:
                rel = p.relative_to(base).as_posix()
                out.append((LeafSpec(rel, spec.stratum, spec.camera_key), p))
        else:
            p = base / spec.path
            if not _is_leaf(p):
                raise DatasetNotFoundError(
                    f"cohort {cohort.name!r}: leaf {spec.path} not found under {base} "
                    f"(no {p / 'meta' / 'info.json'})" + _root_hint(base, spec.path)
                )
            out.append((spec, p))
    out.sort(key=lambda sp: sp[0].path)
    return out


def _root_hint(base: Path, rel: str) -> str:
    head, _, tail = rel.partition("/")
    if tail and base.name == head:
        return f"; {base} looks like the {head}/ folder itself: pass its parent {base.parent}"
    if tail and (base / tail).exists():
        return f"; found {base / tail}: leaf paths include {head}/, pass the folder above it"
    return "; --root must be the Open-H root (the folder that holds Surgical/)"


def open_leaf(path: Path, *, root: Path, cohort: str) -> LeafReader:
    """``openh_kin.io.lerobot.LeafReader(path, root=root, cohort=cohort)`` (imported lazily)."""
    from openh_kin.io.lerobot import LeafReader

    return LeafReader(path, root=root, cohort=cohort)


def iter_cohort_leaves(
    root: str | os.PathLike[str],
    cohort: str | Cohort,
    *,
    manifest: EpisodeManifest | None = None,
) -> Iterator[LeafReader]:
    """Open each leaf of ``cohort`` under ``root`` with ``LeafReader`` (sorted by path)."""
    c = resolve_cohort(cohort)
    base = Path(root).expanduser()
    for _, path in resolve_leaves(base, c, manifest):
        yield open_leaf(path, root=base, cohort=c.name)


def scan_cohort(
    root: str | os.PathLike[str],
    cohort: str | os.PathLike[str] | Cohort,
    *,
    manifest: str | os.PathLike[str] | None = None,
) -> CohortTable:
    """Read the cohort's leaves' metadata under ``root`` and build its :class:`CohortTable`.

    Args:
        root: The Open-H root (or a synthetic leaf set written with the same layout).
        cohort: Name, path to a cohort JSON file, or a :class:`Cohort`.
        manifest: Overrides the cohort's ``episode_manifest``.

    Raises:
        DatasetNotFoundError, FormatError, SplitError: see :func:`resolve_leaves`,
            :func:`load_manifest` and :func:`build_cohort_table`.
    """
    c = resolve_cohort(cohort)
    mpath = manifest if manifest is not None else c.episode_manifest
    man = load_manifest(mpath) if mpath is not None else None
    base = Path(root).expanduser()
    invs = []
    for spec, path in resolve_leaves(base, c, man):
        reader = open_leaf(path, root=base, cohort=c.name)
        invs.append(
            LeafInventory.from_reader(reader, stratum=spec.stratum, camera_key=spec.camera_key)
        )
    return build_cohort_table(c, invs, manifest=man)


def episode_table(
    root: str | os.PathLike[str],
    cohort: str | os.PathLike[str] | Cohort,
    *,
    manifest: str | os.PathLike[str] | None = None,
) -> list[EpisodeRow]:
    """The cohort's episodes under ``root``, sorted by key (see :func:`scan_cohort`)."""
    return list(scan_cohort(root, cohort, manifest=manifest).rows)
