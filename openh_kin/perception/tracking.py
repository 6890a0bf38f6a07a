"""Arm assignment by image entry point and tracking by entry-point and centroid continuity.

Paper (Method): "We assign instrument masks to each PSM by image entry point and track each
instrument through entry-point and centroid continuity."

**Side convention.** Each arm enters from one side of the image: by default PSM1 from the
right and PSM2 from the left (the synthetic main cohort, and the dVRK set-up of the JHU
leaves; Hamlyn's instruments come from above, PSM1 on the right). The convention orders the
two instruments' *entry points* along the image's x axis (``left``/``right``) or y axis
(``top``/``bottom``): the arm whose side is ``right`` is the one whose entry lies further right.
Entry points stay on their arm's side when the instruments cross in the image (their remote
centres of motion do not move), which is why assignment uses them rather than centroids.
:func:`entry_side` reads the cohort registry's ``entry_sides`` field (``openh_kin.cohorts``).

**Per frame** (:meth:`ArmTracker.update`):

1. Instances smaller than ``min_area_frac`` of the image or scoring below ``min_score`` are
   dropped; small blobs (< ``spurious_area_frac``) that touch no border and continue no track
   are dropped as spurious.
2. Arms seen within the last ``max_gap`` frames are *tracks*. Cost of instance ``i`` for track
   ``a``: ``|entry_i - entry_a| + centroid_weight * |centroid_i - centroid_a|`` in units of the
   image diagonal; pairs above ``gate`` (plus ``gate_growth`` per frame since the track was
   last seen) are impossible. ``scipy.optimize.linear_sum_assignment`` matches tracks and
   instances.
3. Instances left over go to arms left over by the side convention: two by the order of their
   entries, one by the half of the image its entry lies in; while the other arm is assigned
   in this frame, a new instance must lie on its own side of that arm's entry (else it is
   left unassigned and a ``side_conflict`` event is recorded).
4. Events (``enter``, ``lost``, ``spurious``, ``side_conflict``, ``unassigned``) are recorded
   with the frame index.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from openh_kin.cohorts import DEFAULT_ENTRY_SIDES, Cohort
from openh_kin.errors import ArgumentError
from openh_kin.io.landmark_layout import ARMS
from openh_kin.perception.geometry import InstanceGeometry

__all__ = [
    "DEFAULT_SIDES",
    "ArmTracker",
    "TrackerConfig",
    "entry_side",
    "side_check",
]

DEFAULT_SIDES: dict[str, str] = dict(DEFAULT_ENTRY_SIDES)
"""PSM1 enters from the image right, PSM2 from the left (a cohort without ``entry_sides``)."""

_OPPOSITE = {"left": "right", "right": "left", "top": "bottom", "bottom": "top"}


def entry_side(cohort: str | os.PathLike[str] | Cohort) -> dict[str, str]:
    """The side each arm enters the image from in ``cohort``.

    The cohort registry's field ``entry_sides`` (``openh_kin.cohorts``; ``cohort`` is a name,
    a cohort JSON file or a :class:`Cohort`), or PSM1 from the right and PSM2 from the left
    when the cohort sets none or the name is not registered.
    """
    from openh_kin.cohorts import resolve_cohort
    from openh_kin.errors import SplitError

    try:
        c = resolve_cohort(cohort)
    except SplitError:  # an unknown name: the default convention
        return dict(DEFAULT_SIDES)
    return c.sides()


def _check_sides(sides: Mapping[str, str]) -> tuple[int, int]:
    """``(axis, sign)``: 0 for x, 1 for y; +1 when PSM1's side is right/bottom."""
    if set(sides) != set(ARMS):
        raise ArgumentError(f"sides must name {list(ARMS)}, got {dict(sides)}")
    a, b = sides["psm1"], sides["psm2"]
    if a not in _OPPOSITE or _OPPOSITE[a] != b:
        raise ArgumentError(
            f"sides {dict(sides)}: the arms must enter from opposite sides "
            "(left/right or top/bottom)"
        )
    axis = 0 if a in ("left", "right") else 1
    sign = 1 if a in ("right", "bottom") else -1
    return axis, sign


@dataclass(frozen=True)
class TrackerConfig:
    """Assignment and tracking parameters.

    Attributes:
        sides: Side per arm (:func:`entry_side`).
        min_area_frac: Smallest instance kept, fraction of the image.
        spurious_area_frac: Instances below this fraction that touch no border and continue
            no track are spurious.
        min_score: Smallest segmentation score kept.
        gate: Largest matching cost (image diagonals) one frame after the track was seen.
        gate_growth: Gate added per further frame since the track was last seen.
        centroid_weight: Weight of the centroid distance against the entry distance.
        max_gap: Frames after which a lost track is forgotten (re-entry then uses the side).
    """

    sides: Mapping[str, str] = field(default_factory=lambda: dict(DEFAULT_SIDES))
    min_area_frac: float = 1e-4
    spurious_area_frac: float = 1.5e-3
    min_score: float = 0.0
    gate: float = 0.12
    gate_growth: float = 0.01
    centroid_weight: float = 0.5
    max_gap: int = 15

    def to_dict(self) -> dict[str, Any]:
        """JSON form for the provenance header."""
        return {
            "sides": dict(self.sides),
            "min_area_frac": self.min_area_frac,
            "spurious_area_frac": self.spurious_area_frac,
            "min_score": self.min_score,
            "gate": self.gate,
            "gate_growth": self.gate_growth,
            "centroid_weight": self.centroid_weight,
            "max_gap": self.max_gap,
        }


@dataclass
class _Track:
    entry: np.ndarray
    centroid: np.ndarray
    last_seen: int


class ArmTracker:
    """Assign each frame's instances to PSM1/PSM2 and keep identities over one episode.

    Args:
        config: :class:`TrackerConfig`.

    Attributes:
        events: Tracking events so far: dicts with ``frame``, ``event`` and, where it applies,
            ``arm``, ``how`` (``track`` or ``side``) and ``n`` (instances).
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self._axis, self._sign = _check_sides(self.config.sides)
        self._tracks: list[_Track | None] = [None, None]
        self._present = [False, False]
        self.events: list[dict[str, Any]] = []
        self._by_side: set[int] = set()

    def _key(self, g: InstanceGeometry) -> float:
        """Position of the entry along the side axis, PSM1's side positive, in [-0.5, 0.5]."""
        size = g.width if self._axis == 0 else g.height
        return self._sign * (float(g.entry[self._axis]) / size - 0.5)

    def update(self, frame: int, geoms: Sequence[InstanceGeometry | None]) -> list[int | None]:
        """Assign one frame's instances.

        Args:
            frame: Frame index (increasing over calls).
            geoms: Geometry of each instance (``None`` for empty masks).

        Returns:
            Per arm (``ARMS`` order), the index into ``geoms`` assigned, or ``None``.
        """
        cfg = self.config
        cand: list[int] = []
        for i, g in enumerate(geoms):
            if g is None:
                continue
            frac = g.n_pixels / float(g.width * g.height)
            if frac < cfg.min_area_frac or g.score < cfg.min_score:
                continue
            cand.append(i)
        assigned: list[int | None] = [None, None]
        used: set[int] = set()
        active = [
            a
            for a in range(2)
            if (t := self._tracks[a]) is not None and frame - t.last_seen <= cfg.max_gap
        ]
        if active and cand:
            from scipy.optimize import linear_sum_assignment

            big = 1e6
            cost = np.full((len(active), len(cand)), big)
            for r, a in enumerate(active):
                tr = self._tracks[a]
                assert tr is not None
                gate = cfg.gate + cfg.gate_growth * max(frame - tr.last_seen - 1, 0)
                for c, i in enumerate(cand):
                    g = geoms[i]
                    assert g is not None
                    d = g.diagonal
                    ce = float(np.hypot(*(g.entry - tr.entry))) / d
                    cc = float(np.hypot(*(g.centroid - tr.centroid))) / d
                    val = ce + cfg.centroid_weight * cc
                    if val <= gate:
                        cost[r, c] = val
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=False):
                if cost[r, c] < big:
                    assigned[active[r]] = cand[c]
                    used.add(cand[c])
        free_arms = [a for a in range(2) if assigned[a] is None]
        rest = [i for i in cand if i not in used]
        # spurious: small, off the border, continuing nothing
        kept = []
        for i in rest:
            g = geoms[i]
            assert g is not None
            frac = g.n_pixels / float(g.width * g.height)
            if frac < cfg.spurious_area_frac and not g.entry_on_border:
                self.events.append({"frame": frame, "event": "spurious", "n": 1})
            else:
                kept.append(i)
        if free_arms and kept:

            def rank(i: int) -> tuple[bool, int]:
                g = geoms[i]
                assert g is not None
                return (g.entry_on_border, g.n_pixels)

            kept.sort(key=rank, reverse=True)
            if len(free_arms) == 2:
                if len(kept) >= 2:
                    a_i, b_i = kept[0], kept[1]
                    ka = self._key(geoms[a_i])  # type: ignore[arg-type]
                    kb = self._key(geoms[b_i])  # type: ignore[arg-type]
                    first, second = (a_i, b_i) if ka >= kb else (b_i, a_i)
                    assigned[0], assigned[1] = first, second
                    self._note_new(frame, 0, "side")
                    self._note_new(frame, 1, "side")
                    kept = kept[2:]
                else:
                    i = kept.pop(0)
                    arm = 0 if self._key(geoms[i]) >= 0 else 1  # type: ignore[arg-type]
                    assigned[arm] = i
                    self._note_new(frame, arm, "side")
            else:
                arm = free_arms[0]
                other = 1 - arm
                og = geoms[assigned[other]] if assigned[other] is not None else None  # type: ignore[index]
                for j, i in enumerate(kept):
                    g = geoms[i]
                    assert g is not None
                    if og is not None:
                        k_new, k_other = self._key(g), self._key(og)
                        ok = k_new < k_other if arm == 1 else k_new > k_other
                    else:
                        ok = True
                    if ok:
                        assigned[arm] = i
                        self._note_new(frame, arm, "side")
                        kept.pop(j)
                        break
                else:
                    self.events.append({"frame": frame, "event": "side_conflict", "arm": ARMS[arm]})
            if kept:
                self.events.append({"frame": frame, "event": "unassigned", "n": len(kept)})
        # update tracks and presence
        for a in range(2):
            idx = assigned[a]
            if idx is not None:
                g = geoms[idx]
                assert g is not None
                if not self._present[a] and a not in self._by_side:
                    self.events.append(
                        {"frame": frame, "event": "enter", "arm": ARMS[a], "how": "track"}
                    )
                self._tracks[a] = _Track(g.entry.copy(), g.centroid.copy(), frame)
                self._present[a] = True
            elif self._present[a]:
                self.events.append({"frame": frame, "event": "lost", "arm": ARMS[a]})
                self._present[a] = False
        self._by_side.clear()
        return assigned

    def _note_new(self, frame: int, arm: int, how: str) -> None:
        self._by_side.add(arm)
        kind = "reassign" if self._present[arm] else "enter"
        self.events.append({"frame": frame, "event": kind, "arm": ARMS[arm], "how": how})

    @staticmethod
    def summarise(events: Sequence[Mapping[str, Any]]) -> dict[str, int]:
        """Counts of each event kind."""
        out: dict[str, int] = {}
        for e in events:
            out[str(e["event"])] = out.get(str(e["event"]), 0) + int(e.get("n", 1))
        return out


def side_check(
    landmarks: np.ndarray,
    available: np.ndarray,
    positions_m: Sequence[np.ndarray],
    valid: Sequence[np.ndarray] | None = None,
    *,
    landmarks_used: Sequence[int] = (0, 1, 3),
    min_frames: int = 30,
) -> dict[str, Any]:
    """Check an episode's arm assignment against its recorded kinematics.

    For each landmark in ``landmarks_used`` (default centroid, distal and wrist) with at least
    ``min_frames`` frames where both arms have it, each arm's image point is regressed on its
    recorded position by least squares (``u ~ [p, 1]``, both image coordinates), once with
    the assignment as stored and once with the arms swapped; squared residuals are summed
    over the landmarks. The assignment agrees with the kinematics when it explains the image
    at least as well as the swap (``r2_* = 1 - SSE / SST``). Below ``min_frames`` (default
    30, one second at 30 fps) the eight-parameter fits explain a clip either way and no
    verdict is given. Rows and video frames are paired as released (a sync offset of a few
    frames barely matters at these speeds).

    Args:
        landmarks: ``(T, 2, 6, 2)`` normalised landmarks (store layout).
        available: ``(T, 2, 6)``.
        positions_m: Per arm ``(T, 3)`` recorded positions (``ARMS`` order).
        valid: Per arm ``(T,)`` validity of the recorded states.
        landmarks_used: Landmark indices used.
        min_frames: Fewest usable frames of a landmark for it to count.

    Returns:
        ``{"frames", "r2_assigned", "r2_swapped", "agree"}`` (JSON-ready; ``frames`` is the
        most frames any landmark had); ``agree`` and the ``r2`` values are ``None`` when no
        landmark has ``min_frames`` frames.
    """
    t = min(int(landmarks.shape[0]), *(int(p.shape[0]) for p in positions_m))
    base = np.ones(t, dtype=bool)
    for a in range(2):
        base &= np.isfinite(positions_m[a][:t]).all(axis=1)
        if valid is not None:
            base &= np.asarray(valid[a][:t], dtype=bool)
    sse_a = sse_s = sst = 0.0
    best = 0
    used = 0
    for k in landmarks_used:
        ok = base & available[:t, 0, k] & available[:t, 1, k]
        idx = np.flatnonzero(ok)
        n = int(idx.size)
        best = max(best, n)
        if n < min_frames:
            continue
        used += 1
        y_all = landmarks[idx][:, :, k].astype(np.float64)  # (n, 2 arms, 2)
        sst += float(((y_all - y_all.mean(axis=0)) ** 2).sum())
        for img in range(2):
            for arm in range(2):
                x = np.column_stack([positions_m[arm][idx], np.ones(n)])
                coef, *_ = np.linalg.lstsq(x, y_all[:, img], rcond=None)
                err = float(((y_all[:, img] - x @ coef) ** 2).sum())
                if img == arm:
                    sse_a += err
                else:
                    sse_s += err
    out: dict[str, Any] = {"frames": best, "r2_assigned": None, "r2_swapped": None}
    if used == 0:
        out["agree"] = None
        return out
    if sst > 0:
        out["r2_assigned"] = 1.0 - sse_a / sst
        out["r2_swapped"] = 1.0 - sse_s / sst
    out["agree"] = bool(sse_a <= sse_s)
    return out
