"""Episode manifests: which episodes of a cohort are kept, optionally with retained frames.

A manifest narrows a cohort's episodes (the main cohort keeps 930 of 15,608 released
episodes). It is a list of episode keys or, as a tracking review writes it, the retained frame
intervals of each key. Accepted forms (see ``docs/splits.md``):

* a text file, one episode key per line (blank lines and ``#`` comments ignored);
* a JSON list of episode keys;
* a JSON object whose ``"episodes"`` (or ``"retained"``) is a list of keys, or a mapping
  ``key -> [[start, stop], ...]`` of retained frame intervals, half open, in **frame indices**
  of the episode (``frame_index``, not row positions: they differ after a recording gap); a
  key mapped to no interval is dropped.

A JSON object may carry the provenance header of :data:`EPISODE_MANIFEST`
(``openh_kin.episode_manifest``, written by :func:`write_manifest`); its version is then
checked. Objects with another ``schema`` (a review tool's own) are accepted by their shape.

Episode keys are ``f"{leaf}/episode_{episode_index:06d}"`` with ``leaf`` relative to the
Open-H root; :func:`openh_kin.episode.episode_key` builds them and :func:`parse_episode_key`
takes them apart. This module reads files only; it knows nothing of leaves on disk.
"""

from __future__ import annotations

import itertools
import os
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict
from pydantic_core import PydanticCustomError

from openh_kin.errors import FormatError
from openh_kin.files import Schema, hash_bytes, validate_model
from openh_kin.user_files import decode_json, read_user_file

__all__ = [
    "EPISODE_MANIFEST",
    "MANIFEST_SCHEMA",
    "EpisodeManifest",
    "check_schema",
    "decode_json",
    "load_manifest",
    "parse_episode_key",
    "read_user_file",
    "write_manifest",
]

EPISODE_MANIFEST = Schema("openh_kin.episode_manifest", 2)
"""Schema of the JSON episode manifests :func:`write_manifest` writes. Version 1 files used the
id ``openh-kin.episode-manifest``; both are read."""
MANIFEST_SCHEMA = EPISODE_MANIFEST.id
"""The ``schema`` id of an episode manifest (kept as a plain string for older callers)."""
_LEGACY_MANIFEST_ID = "openh-kin.episode-manifest"

_KEY_RE = re.compile(r"^(?P<leaf>.+)/episode_(?P<index>\d{6,})$")
_KEY_HELP = (
    "expected '<leaf>/episode_<index:06d>', e.g. "
    "'Surgical/jhu/lcsr/arcade/cholecystectomy/episode_000012'"
)


# --------------------------------------------------------------------------- shared helpers


def check_schema(
    schema: Schema,
    obj: Mapping[str, Any],
    *,
    where: str,
    legacy_id: str | None = None,
) -> int:
    """The version of a JSON object's header if this openh-kin reads it (:meth:`Schema.check`).

    ``legacy_id`` is the id the format had before the ``openh_kin.<name>`` style; a file
    carrying it is read as its version (those files are version 1). A version out of range
    raises a message naming ``schema_version``, the value and the fix (upgrade openh-kin for a
    newer file, regenerate an older one).

    Raises:
        FormatError: another schema id, or a version this code does not read.
    """
    found = obj.get("schema")
    ver = obj.get("schema_version")
    if legacy_id is not None and found == legacy_id:
        found = schema.id
    if found == schema.id and isinstance(ver, int) and not isinstance(ver, bool):
        if schema.oldest <= ver <= schema.version:
            return ver
        return schema.check(found, ver, where=f"{where}: schema_version {ver!r} is not supported")
    return schema.check(found, ver, where=where)


# --------------------------------------------------------------------------- keys


def _key_problem(key: str) -> str | None:
    if _KEY_RE.match(key) is None:
        return f"{key!r} is not an episode key; {_KEY_HELP}"
    return None


def parse_episode_key(key: str) -> tuple[str, int]:
    """Split an episode key into ``(leaf, episode_index)``.

    The inverse of :func:`openh_kin.episode.episode_key`.

    Raises:
        FormatError: ``key`` does not end in ``/episode_NNNNNN``.
    """
    m = _KEY_RE.match(key)
    if m is None:
        raise FormatError(f"{key!r} is not an episode key; {_KEY_HELP}")
    return m.group("leaf"), int(m.group("index"))


def _as_key(value: Any) -> str:
    if not isinstance(value, str):
        raise PydanticCustomError(
            "episode_key", "{value} is not an episode key string", {"value": repr(value)}
        )
    if _KEY_RE.match(value) is None:
        raise PydanticCustomError(
            "episode_key", "{value} is not an episode key; " + _KEY_HELP, {"value": repr(value)}
        )
    return value


def _as_interval(value: Any) -> tuple[int, int]:
    ok = (
        isinstance(value, (list, tuple))
        and len(value) == 2
        and all(isinstance(x, int) and not isinstance(x, bool) for x in value)
        and 0 <= value[0] < value[1]
    )
    if not ok:
        raise PydanticCustomError(
            "interval",
            "interval {run} is not [start, stop] with 0 <= start < stop (frame indices, stop "
            "exclusive)",
            {"run": repr(list(value)) if isinstance(value, (list, tuple)) else repr(value)},
        )
    return int(value[0]), int(value[1])


def _sorted_disjoint(runs: list[tuple[int, int]]) -> tuple[tuple[int, int], ...]:
    out = sorted(runs)
    for (_, b), (c, _) in itertools.pairwise(out):
        if c < b:
            raise PydanticCustomError(
                "overlap", "intervals {runs} overlap", {"runs": repr([list(r) for r in out])}
            )
    return tuple(out)


def _unique(keys: list[str]) -> list[str]:
    if len(set(keys)) != len(keys):
        dup = sorted(k for k, n in Counter(keys).items() if n > 1)
        raise PydanticCustomError("duplicate", "keys listed twice: {dup}", {"dup": repr(dup[:5])})
    return keys


def _as_intervals(value: Any) -> tuple[tuple[int, int], ...]:
    if not isinstance(value, (list, tuple)):
        raise PydanticCustomError(
            "intervals", "{value} is not a list of [start, stop] intervals", {"value": repr(value)}
        )
    return _sorted_disjoint([_as_interval(x) for x in value])


EpisodeKey = Annotated[str, BeforeValidator(_as_key)]
"""An episode key (validated: ``<leaf>/episode_<index:06d>``)."""
RetainedIntervals = Annotated[tuple[tuple[int, int], ...], BeforeValidator(_as_intervals)]
"""Sorted, disjoint half-open ``(start, stop)`` frame-index intervals."""


class _KeyList(BaseModel):
    episodes: list[EpisodeKey]


class _IntervalMap(BaseModel):
    episodes: dict[EpisodeKey, RetainedIntervals]


class _ManifestObject(BaseModel):
    """A JSON manifest object: an optional header and ``episodes`` or ``retained``."""

    model_config = ConfigDict(extra="allow")
    episodes: Any = None
    retained: Any = None


def _keys(keys: Any, where: str) -> list[str]:
    """Validate a list of episode keys (each a key, none twice)."""
    model = validate_model(_KeyList, {"episodes": keys}, where=where)
    try:
        return _unique(list(model.episodes))
    except PydanticCustomError as exc:
        raise FormatError(f"{where}: {exc.message()}") from None


def _intervals(obj: Mapping[Any, Any], where: str) -> dict[str, tuple[tuple[int, int], ...]]:
    """Validate ``key -> [[start, stop], ...]``; keys mapped to no interval are dropped."""
    model = validate_model(_IntervalMap, {"episodes": dict(obj)}, where=where)
    return {k: v for k, v in model.episodes.items() if v}


# --------------------------------------------------------------------------- manifests


@dataclass(frozen=True)
class EpisodeManifest:
    """Episodes kept by a cohort, optionally with retained frame intervals.

    Attributes:
        path: The file it was read from.
        kind: ``"keys"`` (a list of episode keys) or ``"intervals"`` (retained intervals).
        keys: The episode keys, sorted.
        intervals: For ``"intervals"``: key -> ``((start, stop), ...)`` frame-index intervals,
            half open, sorted and non-overlapping; ``None`` for ``"keys"``.
        hash: ``sha256:`` of the file's bytes.
    """

    path: str
    kind: str
    keys: tuple[str, ...]
    intervals: Mapping[str, tuple[tuple[int, int], ...]] | None
    hash: str

    def retained_frames(self, key: str) -> int | None:
        """Frame indices retained for ``key`` (sum of interval lengths), ``None`` for a key list.

        This counts frame indices, not rows: an episode whose ``frame_index`` jumps over a
        recording gap has fewer rows in an interval than its length. The episode table counts
        the rows (:func:`openh_kin.inventory.retained_rows`).
        """
        if self.intervals is None:
            return None
        return sum(b - a for a, b in self.intervals[key])

    def to_dict(self) -> dict[str, Any]:
        """What a splits file records about the manifest."""
        return {"path": self.path, "kind": self.kind, "episodes": len(self.keys), "hash": self.hash}


def load_manifest(path: str | os.PathLike[str]) -> EpisodeManifest:
    """Read an episode manifest (the forms are in the module docstring).

    Raises:
        DatasetNotFoundError: the file does not exist.
        FormatError: the file cannot be read, is not UTF-8, or its content is none of the
            accepted forms (the message names the file, the field, the value and the rule).
    """
    p = Path(path)
    data = read_user_file(p, what="episode manifest")
    digest = hash_bytes(data)
    where = f"episode manifest {p}"
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(f"{where} is not UTF-8 text: {exc}") from exc
    obj: Any
    if p.suffix.lower() == ".json" or text.lstrip().startswith(("[", "{")):
        obj = decode_json(data, what="episode manifest", path=p)
    else:
        obj = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
        obj = [ln for ln in obj if ln]
    if isinstance(obj, Mapping):
        if isinstance(obj.get("schema"), str) and obj["schema"] in (
            EPISODE_MANIFEST.id,
            _LEGACY_MANIFEST_ID,
        ):
            check_schema(EPISODE_MANIFEST, obj, where=where, legacy_id=_LEGACY_MANIFEST_ID)
        body = validate_model(_ManifestObject, obj, where=where)
        if body.episodes is not None:
            obj = body.episodes
        elif body.retained is not None:
            obj = body.retained
        else:
            raise FormatError(
                f"{where}: a JSON object needs an 'episodes' (or 'retained') field, found "
                f"{sorted(obj)[:8]}"
            )
    intervals: dict[str, tuple[tuple[int, int], ...]] | None = None
    if isinstance(obj, list):
        keys = _keys(obj, where)
        kind = "keys"
    elif isinstance(obj, Mapping):
        kind = "intervals"
        intervals = _intervals(obj, where)
        keys = list(intervals)
    else:
        raise FormatError(
            f"{where}: expected a list or mapping of episode keys, found {type(obj).__name__}"
        )
    return EpisodeManifest(
        path=str(p), kind=kind, keys=tuple(sorted(keys)), intervals=intervals, hash=digest
    )


def write_manifest(
    path: str | os.PathLike[str],
    episodes: Sequence[str] | Mapping[str, Sequence[Sequence[int]]],
    *,
    parameters: Mapping[str, Any] | None = None,
    inputs: Mapping[str, Any] | None = None,
    force: bool = False,
) -> Path:
    """Write a JSON episode manifest with the :data:`EPISODE_MANIFEST` header, atomically.

    Args:
        path: The file to write (``.json``).
        episodes: Episode keys, or ``key -> [[start, stop], ...]`` retained frame-index
            intervals (half open).
        parameters: Recorded in the header (what made the selection).
        inputs: Input hashes recorded in the header.
        force: Replace an existing file.

    Returns:
        ``path``; :func:`load_manifest` reads it back.

    Raises:
        FormatError: a key or interval is invalid (named as :func:`load_manifest` would).
        OutputExistsError: ``path`` exists and ``force`` is false.
    """
    where = f"episode manifest {path} (to write)"
    payload: Any
    if isinstance(episodes, Mapping):
        payload = {k: [list(r) for r in v] for k, v in sorted(_intervals(episodes, where).items())}
    else:
        payload = sorted(_keys(list(episodes), where))
    return EPISODE_MANIFEST.write_json(
        path, {"episodes": payload}, parameters=parameters, inputs=inputs, force=force
    )
