"""The :class:`Splits` object and its file: models, checksum, writing and :func:`load_splits`.

The splits file's pydantic models (schema :data:`SPLITS`, versions 1 and 2), the in-memory
:class:`Splits` and :class:`EpisodeAssignment`, the canonical checksum, and the reader that
verifies it. Import these from :mod:`openh_kin.splits`.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openh_kin.cohorts import SPLIT_NAMES, FitOn, FitOnModel
from openh_kin.errors import FormatError, SplitError
from openh_kin.files import (
    Schema,
    atomic_write_text,
    dumps_json,
    hash_bytes,
    package_version,
    validate_model,
)
from openh_kin.manifests import (
    EpisodeKey,
    check_schema,
    decode_json,
    read_user_file,
)
from openh_kin.splitters import SplitArgumentError

__all__ = [
    "SPLITS",
    "SPLITS_SCHEMA",
    "SPLITS_SCHEMA_VERSION",
    "AssignmentModel",
    "EpisodeAssignment",
    "InputsModel",
    "LeafRecordModel",
    "ManifestRecordModel",
    "Splits",
    "SplitsFileModel",
    "checksum_of",
    "load_splits",
]

SPLITS = Schema("openh_kin.splits", 2)
"""Schema of the splits file. Version 2: id ``openh_kin.splits``, frame counts are the rows the
reader returns, ``parameters.allow_empty_val``, ``inputs.leaves.*.checked``. Version 1: id
``openh-kin.splits``."""
SPLITS_SCHEMA = SPLITS.id
SPLITS_SCHEMA_VERSION = SPLITS.version
_LEGACY_SPLITS_ID = "openh-kin.splits"


# --------------------------------------------------------------------------- file model


class AssignmentModel(BaseModel):
    """One entry of ``episodes``."""

    model_config = ConfigDict(extra="forbid", strict=True)
    group: str
    stratum: str
    n_frames: int = Field(ge=0)
    fold: Annotated[int, Field(ge=1)] | None
    val: list[Annotated[int, Field(ge=1)]] = Field(default_factory=list)


class LeafRecordModel(BaseModel):
    """One entry of ``inputs.leaves``: what the leaf held when the splits were made."""

    model_config = ConfigDict(extra="forbid", strict=True)
    stratum: str
    episodes: int = Field(ge=0)
    excluded: int = Field(ge=0)
    indices: list[Annotated[list[int], Field(min_length=2, max_length=2)]]
    hash: str
    checked: str = "given"


class ManifestRecordModel(BaseModel):
    """``inputs.manifest``: the episode manifest that narrowed the cohort."""

    model_config = ConfigDict(extra="forbid", strict=True)
    path: str
    kind: Literal["keys", "intervals"]
    episodes: int = Field(ge=0)
    hash: str


class InputsModel(BaseModel):
    """``inputs``: hashes and counts of what the splits were made from."""

    model_config = ConfigDict(extra="forbid", strict=True)
    episode_table: str = ""
    episodes: int = Field(default=0, ge=0)
    frames: int = Field(default=0, ge=0)
    cohort_definition: str = ""
    manifest: ManifestRecordModel | None = None
    leaves: dict[str, LeafRecordModel] = Field(default_factory=dict)
    excluded: dict[str, int] = Field(default_factory=dict)


class SplitsFileModel(BaseModel):
    """A splits file (versions 1 and 2), validated; see ``docs/splits.md``."""

    model_config = ConfigDict(extra="forbid", strict=True, populate_by_name=True)
    schema_id: str = Field(alias="schema")
    schema_version: int
    openh_kin_version: str
    parameters: dict[str, Any]
    inputs: InputsModel
    cohort: str
    policy: Literal["kfold", "evaluate_only", "fixed"]
    seed: int
    n_folds: int = Field(ge=1)
    val_every: Annotated[int, Field(ge=2)] | None
    fit_on: FitOnModel | None
    cohort_definition: dict[str, Any]
    episodes: dict[EpisodeKey, AssignmentModel]
    checksum: str = ""


# --------------------------------------------------------------------------- splits objects


@dataclass(frozen=True)
class EpisodeAssignment:
    """Where one episode goes.

    Attributes:
        group: Its group.
        stratum: Its stratum (setting or task).
        n_frames: Frames used.
        fold: The fold whose test set holds it; ``None`` for the training and validation
            partitions of a fixed partition (never tested).
        val: Folds whose validation set holds it.
    """

    group: str
    stratum: str
    n_frames: int
    fold: int | None
    val: tuple[int, ...] = ()

    def split_in(self, fold: int) -> str:
        """``"train"``, ``"val"`` or ``"test"`` when ``fold`` is the test fold."""
        if self.fold == fold:
            return "test"
        return "val" if fold in self.val else "train"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "group": self.group,
            "stratum": self.stratum,
            "n_frames": self.n_frames,
            "fold": self.fold,
            "val": list(self.val),
        }


@dataclass(frozen=True)
class Splits:
    """Folds of one cohort: what a splits file holds.

    Attributes:
        cohort: Cohort name.
        n_folds: Number of folds (1 for ``evaluate_only`` and ``fixed``).
        seed: Seed used.
        policy: ``"kfold"``, ``"evaluate_only"`` or ``"fixed"``.
        val_every: Validation spacing (``kfold``), else ``None``.
        episodes: Episode key -> :class:`EpisodeAssignment`, sorted by key.
        fit_on: For ``evaluate_only``: the split of another cohort the evaluated networks
            were fitted on.
        cohort_definition: The cohort's definition as used (``Cohort.to_dict``).
        inputs: Input hashes: ``episode_table``, ``cohort_definition``, ``manifest``,
            ``leaves`` (per leaf: episodes, index runs, hash) and ``excluded`` counts.
        checksum: ``sha256:`` of the canonical JSON of the file without ``checksum``.
        path: Where it was loaded from or saved to.
        allow_empty_val: The splits were made accepting an empty validation set.
    """

    cohort: str
    n_folds: int
    seed: int
    policy: str = "kfold"
    val_every: int | None = 5
    episodes: Mapping[str, EpisodeAssignment] = field(default_factory=dict)
    fit_on: FitOn | None = None
    cohort_definition: Mapping[str, Any] = field(default_factory=dict)
    inputs: Mapping[str, Any] = field(default_factory=dict)
    checksum: str = ""
    path: Path | None = None
    allow_empty_val: bool = False

    def __len__(self) -> int:
        return len(self.episodes)

    def __contains__(self, key: object) -> bool:
        return key in self.episodes

    @property
    def folds(self) -> tuple[int, ...]:
        """Fold numbers ``1..n_folds``."""
        return tuple(range(1, self.n_folds + 1))

    def _check_fold(self, fold: int, split: str) -> None:
        if split not in SPLIT_NAMES:
            raise SplitArgumentError(f"split {split!r} is not one of {list(SPLIT_NAMES)}")
        if (
            not isinstance(fold, (int, np.integer))
            or isinstance(fold, bool)
            or not 1 <= fold <= self.n_folds
        ):
            raise SplitArgumentError(
                f"fold {fold!r} is not a fold of {self.cohort!r}: folds are 1..{self.n_folds}"
            )

    def keys(self, fold: int, split: str) -> tuple[str, ...]:
        """Episode keys of ``split`` (``train``, ``val``, ``test``, ``trainval``), sorted.

        Raises:
            SplitError: unknown split or fold (quoted).
        """
        self._check_fold(fold, split)
        if split == "trainval":
            return tuple(k for k, a in self.episodes.items() if a.fold != fold)
        return tuple(k for k, a in self.episodes.items() if a.split_in(fold) == split)

    def fold_of(self, key: str) -> int:
        """The fold whose test set holds ``key``.

        Raises:
            SplitError: ``key`` is not in the splits, or is never tested (fixed partition).
        """
        a = self._get(key)
        if a.fold is None:
            raise SplitError(f"{key} is in the fixed training/validation partition, not a fold")
        return a.fold

    def split_of(self, key: str, fold: int) -> str:
        """``"train"``, ``"val"`` or ``"test"`` of ``key`` when ``fold`` is the test fold."""
        self._check_fold(fold, "train")
        return self._get(key).split_in(fold)

    def group_of(self, key: str) -> str:
        """The group of ``key``."""
        return self._get(key).group

    def stratum_of(self, key: str) -> str:
        """The stratum of ``key``."""
        return self._get(key).stratum

    def _get(self, key: str) -> EpisodeAssignment:
        try:
            return self.episodes[key]
        except KeyError:
            where = f" ({self.path})" if self.path else ""
            raise SplitArgumentError(
                f"episode {key!r} is not in the splits of cohort {self.cohort!r}{where}"
            ) from None

    @property
    def strata(self) -> tuple[str, ...]:
        """Strata present, sorted."""
        return tuple(sorted({a.stratum for a in self.episodes.values()}))

    # ---------------------------------------------------------------- file form

    def to_json_obj(self) -> dict[str, Any]:
        """The file's JSON object, checksum included (recomputed from the content)."""
        obj = self._body()
        obj["checksum"] = checksum_of(obj)
        return obj

    def _body(self) -> dict[str, Any]:
        return {
            "schema": SPLITS.id,
            "schema_version": SPLITS.version,
            "openh_kin_version": package_version(),
            "parameters": {
                "cohort": self.cohort,
                "policy": self.policy,
                "n_folds": self.n_folds,
                "seed": self.seed,
                "val_every": self.val_every,
                "grouping": self.cohort_definition.get("grouping"),
                "balance": self.cohort_definition.get("balance"),
                "allow_empty_val": self.allow_empty_val,
            },
            "inputs": dict(self.inputs),
            "cohort": self.cohort,
            "policy": self.policy,
            "seed": self.seed,
            "n_folds": self.n_folds,
            "val_every": self.val_every,
            "fit_on": self.fit_on.to_dict() if self.fit_on is not None else None,
            "cohort_definition": dict(self.cohort_definition),
            "episodes": {k: a.to_dict() for k, a in self.episodes.items()},
        }

    def to_json(self) -> str:
        """The file's text: sorted keys, two-space indent, one line per episode, newline.

        Deterministic: the same splits give the same bytes. (One line per episode keeps files
        of tens of thousands of episodes fast to write and easy to diff.)
        """
        obj = self.to_json_obj()
        episodes = obj.pop("episodes")
        marker = "\u0000episodes\u0000"
        obj["episodes"] = marker
        lines = [
            f"    {json.dumps(k, ensure_ascii=False)}: "
            + json.dumps(v, sort_keys=True, ensure_ascii=False, allow_nan=False)
            for k, v in sorted(episodes.items())
        ]
        block = "{\n" + ",\n".join(lines) + "\n  }" if lines else "{}"
        return dumps_json(obj).replace(json.dumps(marker), block, 1)

    def save(self, path: str | os.PathLike[str], *, force: bool = False) -> Path:
        """Write the splits file atomically; an existing file needs ``force=True``.

        Raises:
            OutputExistsError: ``path`` exists and ``force`` is false.
        """
        atomic_write_text(path, self.to_json(), force=force)
        return Path(path)

    def validate(self) -> None:
        """Check coverage and leakage of the assignment itself (no disk access).

        Raises:
            SplitError: an episode's fold is out of range or it validates its own test fold;
                a group lies in two test folds or is split between train and val; an
                ``evaluate_only`` file has training data or a ``fixed`` one has several folds.
        """
        where = f"{self.path}: " if self.path else ""
        group_fold: dict[str, int | None] = {}
        group_val: dict[str, tuple[int, ...]] = {}
        group_stratum: dict[str, str] = {}
        for key, a in self.episodes.items():
            if a.fold is not None and not 1 <= a.fold <= self.n_folds:
                raise SplitError(f"{where}{key} has fold {a.fold}, outside 1..{self.n_folds}")
            if a.fold is None and self.policy != "fixed":
                raise SplitError(f"{where}{key} has no test fold (policy {self.policy})")
            bad = [v for v in a.val if not 1 <= v <= self.n_folds or v == a.fold]
            if bad or len(set(a.val)) != len(a.val):
                raise SplitError(f"{where}{key} has invalid validation folds {list(a.val)}")
            if self.policy == "evaluate_only" and (a.val or a.fold != 1):
                raise SplitError(f"{where}{key}: an evaluate_only split is all test data")
            if self.policy == "fixed" and a.fold is not None and a.val:
                raise SplitError(f"{where}{key} is both test and validation")
            if a.group in group_fold:
                if group_fold[a.group] != a.fold:
                    raise SplitError(
                        f"{where}leakage: group {a.group!r} lies in test folds "
                        f"{group_fold[a.group]} and {a.fold} (episode {key})"
                    )
                if group_val[a.group] != a.val:
                    raise SplitError(
                        f"{where}leakage: group {a.group!r} is split between train and val "
                        f"(episode {key} validates folds {list(a.val)}, another episode "
                        f"{list(group_val[a.group])})"
                    )
                if group_stratum[a.group] != a.stratum:
                    raise SplitError(f"{where}group {a.group!r} lies in two strata")
            else:
                group_fold[a.group] = a.fold
                group_val[a.group] = a.val
                group_stratum[a.group] = a.stratum
        if not self.episodes:
            raise SplitError(f"{where}the splits hold no episodes")
        if self.policy == "kfold":
            empty = [k for k in self.folds if k not in set(group_fold.values())]
            if empty:
                raise SplitError(f"{where}folds {empty} have no test episodes")

    # ---------------------------------------------------------------- summaries

    def summary(self) -> list[dict[str, Any]]:
        """One row per fold and split: episodes, groups, frames, episodes per stratum."""
        strata = self.strata
        rows: list[dict[str, Any]] = []
        for fold in self.folds:
            for split in SPLIT_NAMES:
                keys = self.keys(fold, split)
                recs = [self.episodes[k] for k in keys]
                per = Counter(a.stratum for a in recs)
                rows.append(
                    {
                        "fold": fold,
                        "split": split,
                        "episodes": len(recs),
                        "groups": len({a.group for a in recs}),
                        "frames": sum(a.n_frames for a in recs),
                        "strata": {s: per.get(s, 0) for s in strata},
                    }
                )
        return rows

    def overview(self) -> dict[str, Any]:
        """What ``openh-split show --json`` prints: the policy, totals and :meth:`summary`."""
        recs = list(self.episodes.values())
        d = self.cohort_definition
        return {
            "file": str(self.path) if self.path else None,
            "cohort": self.cohort,
            "policy": self.policy,
            "n_folds": self.n_folds,
            "seed": self.seed,
            "val_every": self.val_every,
            "grouping": d.get("grouping"),
            "balance": d.get("balance"),
            "fit_on": self.fit_on.to_dict() if self.fit_on else None,
            "episodes": len(recs),
            "groups": len({a.group for a in recs}),
            "frames": sum(a.n_frames for a in recs),
            "checksum": self.checksum,
            "rows": self.summary(),
        }


def checksum_of(obj: Mapping[str, Any], where: str = "<splits>") -> str:
    """``sha256:`` of the compact canonical JSON of ``obj`` without ``checksum``.

    Canonical: sorted keys, separators ``","`` and ``":"``, UTF-8, no NaN. It does not depend
    on how the file is laid out, only on its content.
    """
    body = {k: v for k, v in obj.items() if k != "checksum"}
    try:
        text = json.dumps(
            body, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
        )
    except ValueError as exc:
        raise FormatError(f"{where}: holds a value JSON does not allow ({exc})") from None
    return hash_bytes(text.encode("utf-8"))


def _splits_from_model(m: SplitsFileModel, path: Path | None, checksum: str) -> Splits:
    fit = m.fit_on
    return Splits(
        cohort=m.cohort,
        n_folds=m.n_folds,
        seed=m.seed,
        policy=m.policy,
        val_every=m.val_every,
        episodes={
            k: EpisodeAssignment(a.group, a.stratum, a.n_frames, a.fold, tuple(a.val))
            for k, a in m.episodes.items()
        },
        fit_on=FitOn(fit.cohort, fit.fold, fit.split) if fit is not None else None,
        cohort_definition=m.cohort_definition,
        inputs=m.inputs.model_dump(),
        checksum=checksum,
        path=path,
        allow_empty_val=m.parameters.get("allow_empty_val") is True,
    )


def load_splits(path: str | os.PathLike[str], *, verify: bool = True) -> Splits:
    """Read a splits file (versions 1 and 2).

    Args:
        path: The file written by :meth:`Splits.save` / ``openh-split make``.
        verify: Check the checksum and the assignment's coverage and leakage.

    Raises:
        DatasetNotFoundError: no such file.
        FormatError: unreadable, not JSON, wrong schema or version (newer: upgrade
            openh-kin), or a field missing or of the wrong type (the message names the file,
            the field, the value and the rule).
        SplitError: the checksum does not match (the file was edited or damaged; expected and
            found checksums are quoted), or the assignment leaks.
    """
    p = Path(path)
    data = read_user_file(p, what="splits file", hint="; make it with openh-split make")
    obj = decode_json(data, what="splits file", path=p)
    if not isinstance(obj, dict):
        raise FormatError(
            f"{p}: schema is {type(obj).__name__!r}, expected {SPLITS.id!r}: a splits file "
            "is a JSON object made by openh-split make"
        )
    check_schema(SPLITS, obj, where=str(p), legacy_id=_LEGACY_SPLITS_ID)
    if verify:
        stored = obj.get("checksum")
        actual = checksum_of(obj, str(p))
        if stored != actual:
            raise SplitError(
                f"splits file {p} fails its checksum: the file says {stored!r}, its content "
                f"hashes to {actual!r}; it was edited or damaged — remake it with openh-split make"
            )
    try:
        model = validate_model(SplitsFileModel, obj, where=f"splits file {p}")
    except FormatError as exc:
        raise FormatError(
            f"{exc}; the file is damaged or was not made by openh-split: remake it with "
            "openh-split make"
        ) from None
    splits = _splits_from_model(model, p, str(obj.get("checksum", "")))
    if verify:
        splits.validate()
    return splits
