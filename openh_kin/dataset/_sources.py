"""What the dataset pairs with the recorded states: offsets, retained intervals, feature stores.

* Offsets and retained intervals come from the sync module's files (``openh-sync estimate`` and
  ``review``) or from mappings, and are applied only by :func:`openh_kin.sync.apply_offsets`.
* A *store* is an HDF5 file of per-video-frame arrays keyed by episode; each store kind turns
  its arrays into named sample fields ``(2, T, ...)`` and into a raw feature block
  ``(2, T, F)`` (NaN where unavailable) that the dataset imputes and standardises. The landmark
  store (schema ``openh_kin.stores.landmarks``) is the one kind so far.

Every source is picklable as its path and opens its file lazily in the process that reads it,
so DataLoader workers (fork or spawn) never share an HDF5 handle.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError
from openh_kin.files import dumps_json, hash_bytes, hash_file

__all__ = [
    "LANDMARKS_SCHEMA_ID",
    "VISUAL_SCHEMA_ID",
    "LandmarkSource",
    "Pairing",
    "StoreSource",
    "VisualSource",
    "open_source",
    "sync_module",
]

LANDMARKS_SCHEMA_ID = "openh_kin.stores.landmarks"
"""Schema id of the perception module's landmark store (contract, docs/dataset.md)."""

LANDMARK_FIELD_ARRAYS: tuple[str, ...] = ("landmarks", "available", "mask_desc", "depth_desc")
"""The landmark store's arrays a sample reads (``score`` and ``n_instances`` are not read)."""

VISUAL_SCHEMA_ID = "openh_kin.stores.visual"
"""Schema id of the stage-1 visual store (``openh_kin.train.stage1``, docs/features.md)."""


def sync_module() -> Any:
    """``openh_kin.sync``, or an :class:`ArgumentError` saying it is not in this build."""
    try:
        import openh_kin.sync as sync
    except ImportError as exc:  # pragma: no cover - a build without the sync stage
        raise ArgumentError(
            "offsets= and retained= are applied by openh_kin.sync.apply_offsets, and this "
            "openh-kin has no openh_kin.sync module yet; leave offsets and retained as None "
            "(the released video-state pairing is then used)"
        ) from exc
    return sync


@dataclass(frozen=True)
class Pairing:
    """Offsets and retained intervals per episode key, as the sync module gives them.

    Attributes:
        offsets: ``key -> (applied offset in frames, status)``, or ``None`` (released pairing).
        retained: ``key -> ((start, stop), ...)`` retained video-frame rows, or ``None`` (all).
        offsets_hash: Hash of the offsets' content (cache key), ``None`` without offsets.
        retained_hash: Hash of the retained intervals, ``None`` without them.
        offsets_source: File (or ``"<mapping>"``) named in messages.
        retained_source: File (or ``"<mapping>"``) named in messages.
        reviewed_offsets: ``key -> offset`` the retained intervals were reviewed at (from a
            retained file; empty for a mapping).
    """

    offsets: Mapping[str, tuple[float, str]] | None = None
    retained: Mapping[str, tuple[tuple[int, int], ...]] | None = None
    offsets_hash: str | None = None
    retained_hash: str | None = None
    offsets_source: str = ""
    retained_source: str = ""
    reviewed_offsets: Mapping[str, float] = field(default_factory=dict)

    @property
    def active(self) -> bool:
        """Whether :func:`apply_offsets` runs at all (offsets or retained intervals given)."""
        return self.offsets is not None or self.retained is not None

    @classmethod
    def build(cls, offsets: Any, retained: Any) -> Pairing:
        """From the dataset arguments: ``None``, a file path, or a mapping.

        ``offsets`` mappings hold ``OffsetRecord`` values (their ``applied_offset`` and
        ``status`` are used) or plain numbers (status ``"given"``).

        Raises:
            ArgumentError: a value of the wrong kind, or the sync module is missing.
            DatasetNotFoundError, FormatError: from the sync module's loaders.
        """
        off: dict[str, tuple[float, str]] | None = None
        ret: dict[str, tuple[tuple[int, int], ...]] | None = None
        off_hash = ret_hash = None
        source = ret_source = ""
        reviewed: dict[str, float] = {}
        if offsets is not None:
            sync = sync_module()
            if isinstance(offsets, (str, os.PathLike)):
                p = Path(offsets).expanduser()
                records = sync.load_offsets(p)
                source = str(p)
            elif isinstance(offsets, Mapping):
                records = offsets
                source = "<mapping>"
            else:
                raise ArgumentError(
                    f"offsets={offsets!r} must be None, an offsets file (openh-sync estimate) "
                    "or a mapping key -> OffsetRecord or offset in frames"
                )
            off = {}
            for k, r in records.items():
                if isinstance(r, (int, float, np.integer, np.floating)) and not isinstance(r, bool):
                    off[str(k)] = (float(r), "given")
                elif hasattr(r, "applied_offset") and hasattr(r, "status"):
                    off[str(k)] = (float(r.applied_offset), str(r.status))
                else:
                    raise ArgumentError(
                        f"offsets[{k!r}] = {r!r} is neither an OffsetRecord nor a number of frames"
                    )
            off_hash = hash_bytes(dumps_json({k: list(v) for k, v in sorted(off.items())}).encode())
        if retained is not None:
            sync = sync_module()
            if isinstance(retained, (str, os.PathLike)):
                rf = sync.read_retained(Path(retained).expanduser())
                loaded = rf.retained
                reviewed = {str(k): float(v) for k, v in rf.offsets.items()}
                ret_source = str(Path(retained).expanduser())
            elif isinstance(retained, Mapping):
                loaded = retained
                ret_source = "<mapping>"
            else:
                raise ArgumentError(
                    f"retained={retained!r} must be None, a retained-intervals file "
                    "(openh-sync review) or a mapping key -> [(start, stop), ...]"
                )
            ret = {}
            for k, runs in loaded.items():
                pairs = tuple((int(a), int(b)) for a, b in runs)
                if any(b <= a or a < 0 for a, b in pairs):
                    raise ArgumentError(f"retained[{k!r}] = {runs!r}: need 0 <= start < stop")
                ret[str(k)] = pairs
            ret_hash = hash_bytes(
                dumps_json({k: [list(x) for x in v] for k, v in sorted(ret.items())}).encode()
            )
        return cls(off, ret, off_hash, ret_hash, source, ret_source, reviewed)

    def review_mismatches(self, keys: Sequence[str], tol: float = 1e-6) -> list[str]:
        """Keys whose applied offset differs from the one their retained rows were reviewed at.

        Retained intervals are video-frame rows chosen under one pairing; applied under another
        they keep frames the review never checked.
        """
        out = []
        for k in keys:
            if k in self.reviewed_offsets:
                off, _ = self.offset_of(k)
                if abs(off - self.reviewed_offsets[k]) > tol:
                    out.append(k)
        return out

    def offset_of(self, key: str) -> tuple[float, str]:
        """``(offset_frames, status)`` of ``key``.

        ``(0, "released")`` without offsets, ``(0, "missing")`` for a key they do not list.
        """
        if self.offsets is None:
            return 0.0, "released"
        return self.offsets.get(key, (0.0, "missing"))

    def retained_of(self, key: str) -> tuple[tuple[int, int], ...] | None:
        """Retained rows of ``key`` (``None``: every row); ``()`` when the key is not retained."""
        if self.retained is None:
            return None
        return self.retained.get(key, ())


class StoreSource:
    """One HDF5 store read by the dataset (base class; see :class:`LandmarkSource`).

    Subclasses set :attr:`kind`, :attr:`schema_id`, :attr:`feature_names`,
    :attr:`feature_standardize` and implement :meth:`fields` and :meth:`features`.
    """

    kind = "store"
    schema_id = ""
    feature_names: tuple[str, ...] = ()
    feature_standardize: NDArray[np.bool_] = np.zeros(0, dtype=bool)

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path).expanduser()
        if not self.path.is_file():
            raise DatasetNotFoundError(f"store {self.path} does not exist")
        self._handle: Any = None
        self._pid = -1

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_handle"] = None
        state["_pid"] = -1
        return state

    def _open(self) -> Any:
        raise NotImplementedError

    def handle(self) -> Any:
        """The open store object of this process (opened on first use, reopened after fork)."""
        if self._handle is None or self._pid != os.getpid():
            # an inherited handle belongs to the parent: drop it without closing it here
            self._handle = self._open()
            self._pid = os.getpid()
        return self._handle

    def close(self) -> None:
        """Close this process's handle (a forked child's inherited one is only dropped)."""
        if self._handle is not None and self._pid == os.getpid():
            self._handle.close()
        self._handle = None
        self._pid = -1

    def _snapshot(self) -> None:
        """Read the complete keys and the root provenance once (the file is closed after)."""
        store = self.handle()
        try:
            self._keys = frozenset(store.keys())
            self._attrs = dict(store.attrs)
        finally:
            self.close()
        self._digest: str | None = None

    def keys(self) -> frozenset[str]:
        """Episode keys the store holds completely."""
        return self._keys

    def __contains__(self, key: object) -> bool:
        return key in self.keys()

    def digest(self) -> str:
        """``sha256:`` of the root provenance, the complete keys and the file size.

        The store's writer is deterministic for its parameters and inputs (both in the
        provenance), so this changes whenever the content can; it costs no pass over the file.
        It keys the cache of the training statistics.
        """
        if self._digest is None:
            body = {
                "schema": self.schema_id,
                "attrs": {k: _jsonable(v) for k, v in sorted(self._attrs.items())},
                "keys": sorted(self._keys),
                "size": self.path.stat().st_size,
            }
            self._digest = hash_bytes(json.dumps(body, sort_keys=True, default=str).encode())
        return self._digest

    def fields(self, key: str, rows: NDArray[np.int64], n_frames: int) -> dict[str, NDArray[Any]]:
        """Sample fields of ``key`` at video-frame ``rows``, each ``(2, N, ...)``.

        Raises:
            FormatError: the store holds another number of frames than the leaf's ``n_frames``.
        """
        raise NotImplementedError

    def missing_fields(self, n: int) -> dict[str, NDArray[Any]]:
        """The fields of an episode the store lacks: NaN values, nothing available."""
        raise NotImplementedError

    def features(self, fields: Mapping[str, NDArray[Any]]) -> NDArray[np.float32]:
        """``(2, N, F)`` raw features (NaN where unavailable) from :meth:`fields`' output."""
        raise NotImplementedError


class LandmarkSource(StoreSource):
    """A landmark store (``openh_kin.stores.landmarks``) through ``openh_kin.io.stores``.

    Fields (``L = 6`` landmarks, ``LANDMARK_NAMES`` order):

    * ``landmarks`` ``(2, N, 6, 2)`` float32 normalised image coordinates in ``[0, 1]``
      (x right, y down), NaN where unavailable;
    * ``landmarks_available`` ``(2, N, 6)`` bool;
    * ``mask_desc`` ``(2, N, 46)`` float32 mask descriptor (NaN without an instrument);
    * ``depth_desc`` ``(2, N, 41)`` float32 depth descriptor (NaN where unavailable).

    Raw features ``(2, N, 105)``: image-centred landmark coordinates ``landmarks - 0.5`` (12,
    ``c_t`` of the fusion network), availability bits (6, ``b_t``, never standardised),
    ``mask_desc`` (46, ``x^mask``) and ``depth_desc`` (41, ``x^depth``).
    """

    kind = "landmarks"
    schema_id = LANDMARKS_SCHEMA_ID

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(path)
        lm = _landmark_names()
        self.landmark_names = lm
        from openh_kin.io.landmark_layout import DEPTH_DESC_NAMES, MASK_DESC_NAMES

        mask = tuple(f"mask.{n}" for n in MASK_DESC_NAMES)
        depth = tuple(f"depth.{n}" for n in DEPTH_DESC_NAMES)
        coords = tuple(f"landmark.{n}.{c}" for n in lm for c in ("x", "y"))
        avail = tuple(f"available.{n}" for n in lm)
        self.feature_names = coords + avail + mask + depth
        self.feature_standardize = np.array(
            [True] * len(coords) + [False] * len(avail) + [True] * (len(mask) + len(depth))
        )
        self._snapshot()

    def _open(self) -> Any:
        from openh_kin.io.stores import LandmarkStore

        class _Fields(LandmarkStore):
            """The store read for samples: only the four arrays they use (same checks)."""

            arrays = LANDMARK_FIELD_ARRAYS

        return _Fields(self.path)

    def fields(self, key: str, rows: NDArray[np.int64], n_frames: int) -> dict[str, NDArray[Any]]:
        """Fields at ``rows`` (see the class docstring); store arrays are ``(T, 2, ...)``."""
        arr = self.handle().episode(key)
        t = int(np.asarray(arr["landmarks"]).shape[0])
        if t != n_frames:
            raise FormatError(
                f"store {self.path}: episode {key} has {t} frames, the leaf {n_frames}; the "
                "store was made from another copy of the leaf: rebuild it "
                "(openh-kin landmarks --force)"
            )

        def take(name: str, dtype: Any) -> NDArray[Any]:
            a = np.asarray(arr[name])[rows]
            return np.ascontiguousarray(np.moveaxis(a, 1, 0)).astype(dtype, copy=False)

        # the store guarantees landmarks are NaN exactly where ``available`` is false
        return {
            "landmarks": take("landmarks", np.float32),
            "landmarks_available": take("available", bool),
            "mask_desc": take("mask_desc", np.float32),
            "depth_desc": take("depth_desc", np.float32),
        }

    def missing_fields(self, n: int) -> dict[str, NDArray[Any]]:
        """NaN fields of ``n`` frames for an episode the store lacks."""
        nan = np.float32(np.nan)
        return {
            "landmarks": np.full((2, n, 6, 2), nan, np.float32),
            "landmarks_available": np.zeros((2, n, 6), bool),
            "mask_desc": np.full((2, n, 46), nan, np.float32),
            "depth_desc": np.full((2, n, 41), nan, np.float32),
        }

    def features(self, fields: Mapping[str, NDArray[Any]]) -> NDArray[np.float32]:
        """``(2, N, 105)`` float32: centred coordinates, availability, mask, depth descriptors.

        The statistics accumulate them in float64.
        """
        lm = np.asarray(fields["landmarks"], np.float32)
        a, n = lm.shape[:2]
        return np.concatenate(
            [
                (lm - np.float32(0.5)).reshape(a, n, -1),
                np.asarray(fields["landmarks_available"], np.float32),
                np.asarray(fields["mask_desc"], np.float32),
                np.asarray(fields["depth_desc"], np.float32),
            ],
            axis=-1,
        )


class VisualSource(StoreSource):
    """A stage-1 visual store (``openh_kin.stores.visual``) through ``openh_kin.io.array_stores``.

    Fields:

    * ``x_app`` ``(2, N, 128)`` float32 appearance descriptor ``x^app``;
    * ``q_v`` ``(2, N, 4)`` float32 visual orientation estimate ``q^v`` (unit, xyzw);
    * ``a_v`` ``(2, N)`` float32 visual jaw estimate ``a^v`` (radians).

    Raw features ``(2, N, 128)``: ``x^app`` (names ``app.000`` ... ``app.127``, standardised).
    ``q^v`` and ``a^v`` are fields only (they initialise the temporal network).
    """

    kind = "visual"
    schema_id = VISUAL_SCHEMA_ID

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(path)
        self.feature_names = tuple(f"app.{i:03d}" for i in range(128))
        self.feature_standardize = np.ones(128, dtype=bool)
        self._snapshot()

    def _open(self) -> Any:
        from openh_kin.io.array_stores import VisualStore

        return VisualStore(self.path)

    def fields(self, key: str, rows: NDArray[np.int64], n_frames: int) -> dict[str, NDArray[Any]]:
        """Fields at ``rows`` (class docstring); store arrays are ``(T, 2, ...)``."""
        arr = self.handle().episode(key)
        t = int(np.asarray(arr["x_app"]).shape[0])
        if t != n_frames:
            raise FormatError(
                f"store {self.path}: episode {key} has {t} frames, the leaf {n_frames}; the "
                "store was made from another copy of the leaf: rebuild it (stage 1)"
            )

        def take(name: str) -> NDArray[Any]:
            a = np.asarray(arr[name])[rows]
            return np.ascontiguousarray(np.moveaxis(a, 1, 0)).astype(np.float32, copy=False)

        return {"x_app": take("x_app"), "q_v": take("quat_xyzw"), "a_v": take("jaw_rad")}

    def missing_fields(self, n: int) -> dict[str, NDArray[Any]]:
        """NaN fields of ``n`` frames for an episode the store lacks."""
        nan = np.float32(np.nan)
        return {
            "x_app": np.full((2, n, 128), nan, np.float32),
            "q_v": np.full((2, n, 4), nan, np.float32),
            "a_v": np.full((2, n), nan, np.float32),
        }

    def features(self, fields: Mapping[str, NDArray[Any]]) -> NDArray[np.float32]:
        """``(2, N, 128)`` float32: ``x^app``."""
        return np.asarray(fields["x_app"], np.float32)


def _landmark_names() -> tuple[str, ...]:
    from openh_kin.io.landmark_layout import LANDMARK_NAMES

    return tuple(LANDMARK_NAMES)


def _jsonable(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


_KINDS: dict[str, type[StoreSource]] = {
    LANDMARKS_SCHEMA_ID: LandmarkSource,
    VISUAL_SCHEMA_ID: VisualSource,
}


def open_source(store: Any) -> StoreSource:
    """A :class:`StoreSource` for a store path or store object, chosen by its schema.

    Raises:
        DatasetNotFoundError: no such file.
        FormatError: not an HDF5 store of a kind the dataset reads.
    """
    if isinstance(store, StoreSource):
        return store
    path = getattr(store, "path", store)
    if not isinstance(path, (str, os.PathLike)):
        raise ArgumentError(
            f"stores entries must be store paths or LandmarkStore objects, got {store!r}"
        )
    p = Path(path).expanduser()
    if not p.is_file():
        raise DatasetNotFoundError(f"store {p} does not exist")
    import h5py

    try:
        with h5py.File(p, "r") as f:
            schema = f.attrs.get("schema")
    except OSError as exc:
        raise FormatError(f"store {p} is not an HDF5 file: {exc}") from exc
    if isinstance(schema, bytes):
        schema = schema.decode("utf-8", "replace")
    kind = _KINDS.get(str(schema))
    if kind is None:
        raise FormatError(
            f"store {p} has schema {schema!r}; OpenHKinematics reads stores of schema "
            f"{sorted(_KINDS)} (make one with openh-kin landmarks)"
        )
    return kind(p)


def file_digest(path: str | os.PathLike[str] | None) -> str | None:
    """``hash_file`` of an existing path, else ``None``."""
    if path is None:
        return None
    return hash_file(path)


def check_unique(sources: Sequence[StoreSource]) -> None:
    """Refuse two stores of one kind (their fields would collide)."""
    seen: dict[str, Path] = {}
    for s in sources:
        if s.kind in seen:
            raise ArgumentError(
                f"two {s.kind} stores given ({seen[s.kind]} and {s.path}); pass one per kind"
            )
        seen[s.kind] = s.path
