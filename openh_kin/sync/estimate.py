"""One offset per clip from detected landmarks and recorded kinematics.

For a candidate offset ``k`` (whole frames) landmark frame ``t`` is paired with the state recorded
at clock ``clock[t] + k`` (:func:`~openh_kin.sync.align.recording_clock`: the repaired recording
clock, so no pairing crosses a recording gap, in either gap encoding). All candidates of one
curve are scored on the **same** frames: those whose partner exists and is valid for every
candidate of the curve. Each arm's landmark image coordinates are regressed on that arm's
kinematic features by ridge regression, scored by blocked K-fold CV in time with the penalty of
each outer fold chosen by an inner blocked CV (:mod:`openh_kin.sync.ridge`); the curve is the
held-out mean squared error over both arms.

**Score.** Each coordinate's curve is its held-out mean squared error; the clip's curve is
their weighted geometric mean, each coordinate weighted by the split-half reliability of its own
curve (:func:`reliability_weights`: the correlation of the curves from alternate CV blocks), so
coordinates whose curve shape does not repeat across the clip (noise, detector failure modes)
weigh little. Before scoring, detections that no candidate pairing explains
(:func:`detection_outliers`: an in-sample residual beyond ``outlier_z`` robust deviations at
every candidate) are dropped; the test favours no candidate.

**Search.** A coarse curve spans ``-max_offset_s .. +max_offset_s``; its argmin ``k1`` is refined
on a second curve over ``k1 - refine_frames .. k1 + refine_frames``, whose common frame set is
larger (fewer frames lose a partner at the ends and next to gaps). A refined argmin on the
edge of its window or more than ``max_refine_shift`` frames from its centre gets one new refined
curve centred on it (``rerefine``) when it lies within ``ambiguity_exclusion`` frames of ``k1``
(the same minimum), else the clip is ``unstable_minimum``, as it is when the recentred curve
does not settle either. The sub-frame offset is the
vertex of the parabola through the argmin and its neighbours on a narrow curve
(``k +- local_frames``, scoring nearly every frame), then ``subframe_steps`` Gauss-Newton steps
(:func:`subframe_step`) on the interpolated pairing; the integer offset is its rounding. Inner CV
chooses the penalties at the working offset (first 0, then the coarse argmin) so that all
candidates of a curve are compared at equal penalties.

**Features** (:data:`ARM_FEATURE_SETS`; default ``"axis"``): per arm the tool-tip position, the
tool axis (third rotation-matrix column) and the jaw angle, standardised over the episode's valid
rows; ``"pose"`` uses all nine rotation-matrix entries and ``"pose_quadratic"`` adds the six
quadratic products of the position (a second-order expansion of the perspective division).
A landmark of the instrument is ``R_cb (p + R d) + t_cb`` in the camera frame for a body offset
``d``: affine in the position and rotation entries **whatever** the base frame, and products of
affine functions of ``p`` stay in the span of ``{1, p, p ⊗ p}``; so every set spans the same
space in the camera frame and in any rigid base frame, and nothing assumes states in the camera
frame (real JHU states are in the PSM base frame; synthetic Hamlyn states in a rotated,
translated base). With ``cross_arm=True`` each landmark is regressed on both arms' features
(robust to swapped arm labels, less efficient). The richer sets fit better in sample but
extrapolate worse to held-out blocks; docs/sync.md and docs/benchmarks.md give the measurements
behind the default.

**Confidence test** (the first that applies decides; every record keeps its reason and curve):

* ``not_in_store`` / ``no_landmarks``: no landmark frame;
* ``constant_kinematics``: the recorded states do not vary;
* ``no_pairable_frames``: no landmark frame has a valid partner for every candidate (all in or
  next to gaps, or beyond the ends); ``too_few_frames``: fewer than ``min_frames``;
* ``poor_fit``: even the best candidate leaves more than ``max_unexplained`` of the landmark
  variance unexplained;
* ``flat_curve``: fewer than ``flat_share`` of the candidates are clearly worse than the best
  (jackknife z of at least ``significance``, :meth:`Curve.z_scores`);
* ``boundary_minimum``: the argmin is within ``boundary_margin`` frames of the search edge;
* ``ambiguous_minimum``: another local minimum of the coarse curve more than
  ``ambiguity_exclusion`` frames from the best is not clearly worse (jackknife z below
  ``significance``), and the best does not beat it on a retest (``retest_ambiguous``,
  :func:`_retest`: the two minima's neighbourhoods only, scored on the many more frames
  pairable for those few candidates);
* ``unstable_minimum``: the refined argmin lies on the edge of its window or more than
  ``max_refine_shift`` frames from its centre, and recentring (see **Search**) does not settle
  it within ``ambiguity_exclusion`` frames of the coarse argmin;
* otherwise ``estimated`` with reason ``confident``.

When gaps or a short clip leave fewer than ``min_frames`` pairable frames over the whole range,
the coarse range is narrowed (never below ``min_range_s``) to the widest that leaves enough; the
range used is recorded, and a true offset beyond it shows as a boundary minimum.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin import quaternion as quat
from openh_kin.episode import ARMS, Episode
from openh_kin.errors import ArgumentError, SyncError
from openh_kin.sync.align import clock_lookup, recording_clock, split_offset
from openh_kin.sync.records import OffsetRecord
from openh_kin.sync.ridge import (
    cv_curve,
    cv_curve_naive,
    heldout_predictions,
    insample_predictions,
    mask_groups,
    merge_masks,
)

__all__ = [
    "ARM_FEATURE_SETS",
    "ClipEstimate",
    "Curve",
    "SyncParams",
    "arm_features",
    "estimate_offset",
    "grippers_for",
    "landmark_targets",
    "predictions_at",
    "subframe_vertex",
    "targets_per_arm",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

ARM_FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "axis": ("px", "py", "pz", "ax", "ay", "az", "jaw"),
    "pose": ("px", "py", "pz", *(f"r{i}{j}" for i in range(3) for j in range(3)), "jaw"),
    "pose_quadratic": (
        "px",
        "py",
        "pz",
        *(f"r{i}{j}" for i in range(3) for j in range(3)),
        "jaw",
        "px_px",
        "px_py",
        "px_pz",
        "py_py",
        "py_pz",
        "pz_pz",
    ),
}
"""Kinematic features of one arm, by set name: position ``p*`` (m), the tool axis ``a*`` (third
column of the rotation matrix: the direction of the shaft and closed jaws), rotation-matrix
entries ``r_ij``, jaw (rad), quadratic products of the position (m²)."""

N_LANDMARKS = 6
"""Landmarks per arm (``openh_kin.perception.LANDMARK_NAMES``)."""


@dataclass(frozen=True)
class SyncParams:
    """Parameters of offset estimation (defaults documented in ``docs/sync.md``).

    Attributes:
        max_offset_s: The coarse curve spans ``-max_offset_s .. +max_offset_s`` (whole frames).
        min_range_s: The coarse range is never narrowed below this.
        refine: Refine the coarse argmin on a second curve (else the coarse curve decides).
        refine_frames: Half-width of the refined curve around the coarse argmin (frames).
        max_refine_shift: ``unstable_minimum`` when the refined argmin is further than this
            from the coarse one (frames).
        vertex_frames: Half-width of the least-squares parabola of the sub-frame vertex
            (:func:`curve_vertex`; 1: through the argmin and its two neighbours).
        local_frames: The vertex is taken on a curve over ``argmin +- local_frames`` scored on
            the frames pairable over that narrow range (0: on the refined curve).
        subframe_steps: Gauss-Newton steps of the sub-frame offset (:func:`subframe_step`).
        rerefine: When the refined argmin is on the edge of its window or more than
            ``max_refine_shift`` from the window's centre, but within ``ambiguity_exclusion``
            of the coarse argmin (the same minimum), centre a new refined curve on it, at most
            this many times (0: release as ``unstable_minimum`` at once).
        refine_margin_frames: The refined curve scores the frames that have a partner for every
            offset within this many frames of the coarse argmin (>= ``refine_frames``; a
            margin keeps out the frames nearest the clip's ends, whose held-out blocks
            extrapolate the most).
        features: Feature set per arm (:data:`ARM_FEATURE_SETS`).
        grippers: Gripper targets (:func:`landmark_targets`): ``"midpoint"`` (their midpoint and
            distance, unchanged by a left/right swap) or ``"sides"`` (both as detected). The
            cohort runner picks it by the landmark store's segmenter when not given
            (:func:`grippers_for`).
        cross_arm: Regress each landmark on both arms' features.
        criterion: ``"log"``: the curve is the geometric mean over landmark coordinates of
            their held-out mean squared errors (each coordinate weighs by how well it can be
            predicted at all); ``"mse"``: the pooled mean squared error.
        weighting: ``"reliability"``: each coordinate weighs in the score by the split-half
            reliability of its own curve (:func:`reliability_weights`, computed on the coarse
            curve and reused by the refined one); ``"equal"``: all weigh the same.
        weight_power: Exponent of the reliability weights.
        block_s: Target duration of one CV block (s); the number of blocks is
            ``frames / (block_s * fps)`` clipped to ``[min_folds, max_folds]``.
        min_folds: Fewest blocks (>= 4).
        max_folds: Most blocks.
        score_ends: Also score the first and last block (they are held out and predicted by
            extrapolation); by default they are training data only.
        inner_folds: Inner folds per outer fold (contiguous groups of the other blocks).
        penalties: Ridge penalties tried by the inner CV (per frame, standardised features).
        penalty_per_candidate: Choose the penalties by inner CV at every candidate (slower);
            by default they are chosen at the working offset and shared by the curve.
        reselect_coarse: Recompute the coarse curve with the penalties chosen at its argmin
            (first they are chosen at offset 0).
        reference: Score with :func:`~openh_kin.sync.ridge.cv_curve_naive` (a fresh fit per
            candidate, fold, inner fold, penalty and target; the same numbers, far slower; for
            tests and the benchmark baseline).
        outlier_z: Detections whose robust standardised residual exceeds this at every
            candidate are not used (:func:`detection_outliers`; 0: keep all).
        outlier_penalty: Ridge penalty of the outlier fits (per frame).
        merge_availability: Landmarks whose availability patterns share at least this fraction
            of frames share one Gram (1: only identical patterns).
        min_frames: Fewer scored frames than this: ``too_few_frames``.
        min_frame_share: The coarse range is narrowed (down to ``min_range_s``) until at least
            this share of the frames with landmarks is scored.
        min_target_frames: A landmark coordinate available on fewer scored frames is not used.
        max_unexplained: ``poor_fit`` above this share of unexplained landmark variance.
        significance: Jackknife z-score (over CV blocks) above which a candidate is clearly
            worse than the best.
        flat_share: ``flat_curve`` when fewer than this share of the candidates is clearly worse
            than the best.
        boundary_margin: ``boundary_minimum`` within this many frames of the edge.
        ambiguity_exclusion: Minima within this many frames of the best are the same minimum.
        retest_ambiguous: Compare an ambiguous argmin with each rival minimum again on the
            frames pairable for just those two (:func:`_retest`); ``confident`` when it beats
            them all.
    """

    max_offset_s: float = 1.0
    min_range_s: float = 0.4
    refine: bool = True
    refine_frames: int = 5
    max_refine_shift: int = 2
    vertex_frames: int = 1
    local_frames: int = 2
    subframe_steps: int = 3
    refine_margin_frames: int = 10
    features: str = "axis"
    grippers: str = "sides"
    cross_arm: bool = False
    criterion: str = "log"
    weighting: str = "reliability"
    weight_power: float = 1.0
    block_s: float = 0.2
    min_folds: int = 5
    max_folds: int = 20
    score_ends: bool = False
    inner_folds: int = 4
    penalties: tuple[float, ...] = (1e-4, 1e-3, 1e-2, 1e-1)
    penalty_per_candidate: bool = False
    reselect_coarse: bool = False
    reference: bool = False
    merge_availability: float = 0.9
    outlier_z: float = 3.0
    outlier_penalty: float = 1e-3
    min_frames: int = 40
    min_frame_share: float = 0.6
    min_target_frames: int = 10
    max_unexplained: float = 0.8
    significance: float = 2.0
    flat_share: float = 0.5
    boundary_margin: int = 1
    ambiguity_exclusion: int = 3
    retest_ambiguous: bool = True
    rerefine: int = 1
    pool: str = "auto"
    pool_min_clips: int = 8
    pool_penalty: float = 1e-6
    pool_min_evidence: float = 5.0
    pool_local_frames: int = 3
    pool_min_frame_share: float = 0.3
    pool_max_misfit: float = 2.5
    pool_max_group_misfit: float = 2.0

    def __post_init__(self) -> None:
        checks = [
            (self.max_offset_s > 0, "max_offset_s", "> 0"),
            (0 < self.min_range_s <= self.max_offset_s, "min_range_s", "in (0, max_offset_s]"),
            (self.refine_frames >= 1, "refine_frames", ">= 1"),
            (self.max_refine_shift >= 0, "max_refine_shift", ">= 0"),
            (self.rerefine >= 0, "rerefine", ">= 0"),
            (self.vertex_frames >= 1, "vertex_frames", ">= 1"),
            (self.local_frames >= 0, "local_frames", ">= 0"),
            (self.subframe_steps >= 0, "subframe_steps", ">= 0"),
            (self.outlier_z >= 0, "outlier_z", ">= 0"),
            (self.outlier_penalty > 0, "outlier_penalty", "> 0"),
            (
                self.refine_margin_frames >= self.refine_frames,
                "refine_margin_frames",
                ">= refine_frames",
            ),
            (self.grippers in ("midpoint", "sides"), "grippers", "'midpoint' or 'sides'"),
            (self.features in ARM_FEATURE_SETS, "features", f"one of {sorted(ARM_FEATURE_SETS)}"),
            (self.criterion in ("log", "mse"), "criterion", "'log' or 'mse'"),
            (self.weighting in ("reliability", "equal"), "weighting", "'reliability' or 'equal'"),
            (self.weight_power > 0, "weight_power", "> 0"),
            (self.block_s > 0, "block_s", "> 0"),
            (self.min_folds >= 4, "min_folds", ">= 4"),
            (self.max_folds >= self.min_folds, "max_folds", ">= min_folds"),
            (self.inner_folds >= 2, "inner_folds", ">= 2"),
            (
                len(self.penalties) >= 1 and all(p > 0 for p in self.penalties),
                "penalties",
                "non-empty and positive",
            ),
            (0 < self.merge_availability <= 1, "merge_availability", "in (0, 1]"),
            (self.min_frames >= 2 * self.min_folds, "min_frames", ">= 2 * min_folds"),
            (0 <= self.min_frame_share <= 1, "min_frame_share", "in [0, 1]"),
            (self.min_target_frames >= 1, "min_target_frames", ">= 1"),
            (0 < self.max_unexplained <= 1, "max_unexplained", "in (0, 1]"),
            (self.significance >= 0, "significance", ">= 0"),
            (0 <= self.flat_share <= 1, "flat_share", "in [0, 1]"),
            (self.boundary_margin >= 0, "boundary_margin", ">= 0"),
            (self.ambiguity_exclusion >= 1, "ambiguity_exclusion", ">= 1"),
            (
                self.pool in ("auto", "leaf", "cohort", "none"),
                "pool",
                "'auto', 'leaf', 'cohort' or 'none'",
            ),
            (self.pool_max_group_misfit > 0, "pool_max_group_misfit", "> 0"),
            (self.pool_min_clips >= 2, "pool_min_clips", ">= 2"),
            (self.pool_penalty > 0, "pool_penalty", "> 0"),
            (self.pool_max_misfit > 0, "pool_max_misfit", "> 0"),
            (self.pool_min_evidence >= 0, "pool_min_evidence", ">= 0"),
            (self.pool_local_frames >= 1, "pool_local_frames", ">= 1"),
            (0 <= self.pool_min_frame_share <= 1, "pool_min_frame_share", "in [0, 1]"),
        ]
        for ok, name, rule in checks:
            if not ok:
                raise ArgumentError(f"sync parameter {name}={getattr(self, name)!r} must be {rule}")

    @property
    def targets_per_arm(self) -> int:
        """Target columns per arm (:func:`targets_per_arm`)."""
        return targets_per_arm(self.grippers)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready parameters."""
        d = asdict(self)
        d["penalties"] = list(self.penalties)
        return d

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> SyncParams:
        """Build from keyword arguments, naming any unknown one."""
        known = set(cls.__dataclass_fields__)
        bad = sorted(set(kwargs) - known)
        if bad:
            raise ArgumentError(f"unknown sync parameters {bad}; known: {sorted(known)}")
        if "penalties" in kwargs:
            kwargs["penalties"] = tuple(float(x) for x in kwargs["penalties"])
        return cls(**kwargs)


def arm_features(
    position_m: FloatArray, quat_xyzw: FloatArray, jaw_rad: FloatArray, features: str = "axis"
) -> list[FloatArray]:
    """Per arm ``(T, F)`` features of ``(A, T, 3)``, ``(A, T, 4)``, ``(A, T)`` states.

    Columns as named by ``ARM_FEATURE_SETS[features]``.
    """
    p = np.asarray(position_m, dtype=np.float64)
    jaw = np.asarray(jaw_rad, dtype=np.float64)[..., None]
    r = np.asarray(quat.to_matrix(np.asarray(quat_xyzw, dtype=np.float64)))  # (A, T, 3, 3)
    if features == "axis":
        full = np.concatenate([p, r[..., 2], jaw], axis=-1)
    else:
        cols = [p, r.reshape(*r.shape[:2], 9), jaw]
        if features == "pose_quadratic":
            cols.append(
                np.stack([p[..., i] * p[..., j] for i in range(3) for j in range(i, 3)], -1)
            )
        full = np.concatenate(cols, axis=-1)
    return [full[a] for a in range(full.shape[0])]


def _row_ok(episode: Episode) -> BoolArray:
    ok = np.asarray(episode.valid.all(axis=0))
    for arm in ARMS:
        st = episode.arms[arm]
        ok &= np.all(np.isfinite(st.position_m), axis=1)
        ok &= np.all(np.isfinite(st.quat_xyzw), axis=1) & np.isfinite(st.jaw_rad)
        ok &= np.linalg.norm(st.quat_xyzw, axis=1) > quat.ZERO_NORM_TOL
    return ok


def _standardise(f: FloatArray, ok: BoolArray) -> FloatArray | None:
    """``(T, 1 + F)`` design: intercept, then features standardised over ``ok`` rows.

    Constant features are zeroed; ``None`` when nothing varies.
    """
    if ok.sum() < 2:
        return None
    mean = f[ok].mean(axis=0)
    sd = f[ok].std(axis=0)
    varies = sd > 1e-9
    if not np.any(varies):
        return None
    z = (f - mean) / np.where(varies, sd, 1.0)
    z[:, ~varies] = 0.0
    return np.concatenate([np.ones((f.shape[0], 1)), z], axis=1)


GROUND_TRUTH_SEGMENTERS: tuple[str, ...] = ("gt", "gt_noisy")
"""Landmark-store segmenters whose gripper landmarks know which jaw is which."""


def grippers_for(segmenter: str) -> str:
    """The gripper targets (``SyncParams.grippers``) for a landmark store's segmenter.

    ``"sides"`` for ground truth (:data:`GROUND_TRUTH_SEGMENTERS`); ``"midpoint"`` for every
    image segmenter, which tells the mirror-image jaws apart by appearance alone and swaps them
    (the classical segmenter in about half the frames of the synthetic cohorts).
    """
    return "sides" if segmenter in GROUND_TRUTH_SEGMENTERS else "midpoint"


def targets_per_arm(grippers: str = "sides") -> int:
    """Target columns per arm of :func:`landmark_targets` (12 for ``"sides"``, 11 else)."""
    return 2 * N_LANDMARKS if grippers == "sides" else 2 * (N_LANDMARKS - 2) + 3


def landmark_targets(
    landmarks: Mapping[str, NDArray[Any]], grippers: str = "sides"
) -> tuple[FloatArray, BoolArray]:
    """``(T, D)`` regression targets and their availability from a store episode.

    ``grippers="sides"`` (the default): the 24 landmark coordinates, column ``(arm * 6 +
    landmark) * 2 + coord``. ``grippers="midpoint"``: per arm the first
    four landmarks' coordinates (centroid, distal, entry, wrist: columns ``arm * 11 + 2 *
    landmark + coord``), then the midpoint of the two gripper landmarks (2 columns) and their
    distance (1), which do not change when a detector swaps left and right (the jaws are
    mirror images, so it often does); available where both grippers are. A coordinate is
    available where the store says so and the value is finite. Normalised image units.
    """
    lm = np.asarray(landmarks["landmarks"], dtype=np.float64)
    av = np.asarray(landmarks["available"], dtype=bool)
    t = lm.shape[0]
    if grippers == "sides":
        y = lm.reshape(t, -1)
        m = np.repeat(av.reshape(t, -1), 2, axis=1) & np.isfinite(y)
        return np.where(m, y, 0.0), m
    if grippers != "midpoint":
        raise ArgumentError(f"grippers={grippers!r} must be 'midpoint' or 'sides'")
    head = lm[:, :, :4].reshape(t, 2, 8)
    mh = np.repeat(av[:, :, :4], 2, axis=2)
    g_ok = av[:, :, 4] & av[:, :, 5]
    mid = 0.5 * (lm[:, :, 4] + lm[:, :, 5])
    sep = np.linalg.norm(lm[:, :, 4] - lm[:, :, 5], axis=-1)[..., None]
    y = np.concatenate([head, mid, sep], axis=2)  # (T, 2, 11)
    m = np.concatenate([mh, np.repeat(g_ok[..., None], 3, axis=2)], axis=2) & np.isfinite(y)
    return np.where(m, y, 0.0).reshape(t, -1), m.reshape(t, -1)


def curve_vertex(offsets: IntArray, error: FloatArray, i: int, half: int = 1) -> float:
    """Sub-frame minimum of a curve near its argmin ``i`` (frames).

    The vertex of the least-squares parabola through the ``2 half + 1`` points around ``i``
    (fewer at the curve's ends), fitted to the log of the error (a product of per-coordinate
    errors under ``criterion="log"``); clipped to ``i +- 0.5`` frames for ``half = 1``
    (:func:`subframe_vertex`), else to the fitted window. Falls back to ``offsets[i]`` when
    the fit has no interior minimum or fewer than three points.
    """
    lo, hi = max(0, i - half), min(error.size, i + half + 1)
    x = offsets[lo:hi].astype(np.float64) - float(offsets[i])
    e = np.log(np.maximum(error[lo:hi], 1e-300))
    if x.size < 3:
        return float(offsets[i])
    if half == 1 and x.size == 3:
        return float(offsets[i]) + subframe_vertex(float(e[0]), float(e[1]), float(e[2]))
    c2, c1, _ = np.polyfit(x, e, 2)
    if not (math.isfinite(c2) and c2 > 0):
        return float(offsets[i])
    v = float(np.clip(-c1 / (2.0 * c2), x[0], x[-1]))
    return float(offsets[i]) + v


def subframe_vertex(e_minus: float, e0: float, e_plus: float) -> float:
    """Vertex of the parabola through ``(-1, e_minus), (0, e0), (1, e_plus)``, in ``[-0.5, 0.5]``.

    0 when the three points are not convex (no interior minimum).
    """
    den = e_minus - 2.0 * e0 + e_plus
    if not (math.isfinite(den) and den > 0):
        return 0.0
    return float(np.clip(0.5 * (e_minus - e_plus) / den, -0.5, 0.5))


@dataclass(frozen=True, eq=False)
class Curve:
    """One score curve and the per-block errors it is made of.

    Attributes:
        offsets: ``(K,)`` candidate offsets (frames).
        error: ``(K,)`` held-out error (normalised image units squared; see
            ``SyncParams.criterion``).
        frames: ``(N,)`` video-frame rows scored (the same for every candidate).
        folds: CV blocks used.
        block_sse: ``(K, D, B)`` held-out squared errors per candidate, coordinate and block.
        block_count: ``(D, B)`` held-out values per coordinate and block.
        target_ss: ``(D,)`` sum of squared deviations of each coordinate from its mean over the
            scored frames.
        criterion: ``"log"`` or ``"mse"``.
        weights: ``(D,)`` weight of each coordinate in the score (0 for coordinates not
            scored; :func:`reliability_weights`).
    """

    offsets: IntArray
    error: FloatArray
    frames: IntArray
    folds: int
    block_sse: FloatArray
    block_count: IntArray
    target_ss: FloatArray
    criterion: str
    weights: FloatArray

    @property
    def argmin(self) -> int:
        """Index of the smallest error."""
        return int(np.argmin(self.error))

    @property
    def unexplained(self) -> FloatArray:
        """``(K,)`` pooled held-out squared error over the pooled landmark variance.

        All coordinates together, so dominated by the ones that move.
        """
        used = self.block_count.sum(axis=1) > 0
        var = float(self.target_ss[used].sum())
        return np.asarray(self.block_sse[:, used].sum(axis=(1, 2)) / max(var, 1e-300))

    def z_scores(self) -> FloatArray:
        """``(K,)`` how clearly each candidate is worse than the best.

        The difference of its log score from the best's, over the jackknife (leave one block
        out) standard error of that difference; 0 at the best, ``inf`` where the difference has
        no spread.
        """
        return _jackknife_z(
            self.block_sse, self.block_count, self.argmin, self.criterion, self.weights
        )


def _score(
    sse: FloatArray, cnt: FloatArray, criterion: str, weights: FloatArray | None = None
) -> FloatArray:
    """Curve values from per-coordinate SSE ``(..., D)``, counts (> 0) and weights ``(D,)``."""
    w = np.ones(sse.shape[-1]) if weights is None else weights
    if criterion == "log":
        return np.asarray(np.exp(np.sum(w * np.log(sse / cnt + 1e-30), axis=-1) / np.sum(w)))
    return np.asarray(np.sum(w * sse, axis=-1) / np.sum(w * cnt, axis=-1))


def reliability_weights(b_sse: FloatArray, b_cnt: NDArray[Any], power: float = 1.0) -> FloatArray:
    """``(D,)`` weight of each coordinate's curve by its split-half reliability.

    The scored blocks are dealt alternately (in time order) into two halves; each coordinate's
    log held-out error is computed per candidate from either half, and its weight is
    ``max(0, r) ** power`` for ``r`` the correlation over candidates of the two half curves: a
    coordinate whose curve shape repeats in independent halves of the clip carries the offset,
    one whose shape does not is noise (or an outlier regime of the detector). Coordinates
    without scored values, or all weights zero: equal weights over the scored coordinates.

    Args:
        b_sse: ``(K, D, B)`` held-out squared errors per candidate, coordinate and block.
        b_cnt: ``(D, B)`` held-out values per coordinate and block.
        power: Exponent of the correlation.
    """
    k, d, _ = b_sse.shape
    used = b_cnt.sum(axis=1) > 0
    blocks = np.flatnonzero(b_cnt.sum(axis=0) > 0)
    w = np.zeros(d)
    if k < 3 or blocks.size < 2:
        w[used] = 1.0
        return w
    halves = [blocks[0::2], blocks[1::2]]
    logs = []
    for h in halves:
        c = b_cnt[:, h].sum(axis=1).astype(np.float64)
        s = b_sse[:, :, h].sum(axis=2)
        logs.append(np.log(s / np.maximum(c, 1.0) + 1e-30))  # (K, D)
    a = logs[0] - logs[0].mean(axis=0)
    b = logs[1] - logs[1].mean(axis=0)
    den = np.sqrt(np.sum(a * a, axis=0) * np.sum(b * b, axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(den > 0, np.sum(a * b, axis=0) / den, 0.0)
    ok = used & (b_cnt[:, halves[0]].sum(axis=1) > 0) & (b_cnt[:, halves[1]].sum(axis=1) > 0)
    w[ok] = np.maximum(r[ok], 0.0) ** power
    if not np.any(w > 0):
        w[:] = 0.0
        w[used] = 1.0
    return w


def _jackknife_z(
    b_sse: FloatArray, b_cnt: IntArray, best: int, criterion: str, weights: FloatArray
) -> FloatArray:
    used = b_cnt.sum(axis=1) > 0
    wu = weights[used]
    bs = b_sse[:, used]  # (K, D, B)
    bc = b_cnt[used].astype(np.float64)  # (D, B)
    blocks = np.flatnonzero(bc.sum(axis=0) > 0)
    s_all = bs.sum(axis=2)
    c_all = bc.sum(axis=1)

    def logscore(sse: FloatArray, cnt: FloatArray) -> FloatArray:
        # compare on the log scale for both criteria (relative differences)
        return np.log(_score(sse, np.broadcast_to(cnt, sse.shape), criterion, wu))

    full = logscore(s_all, c_all)
    diff = full - full[best]
    jack = []
    for b in blocks:
        c = np.maximum(c_all - bc[:, b], 1.0)
        v = logscore(np.maximum(s_all - bs[:, :, b], 1e-300), c)
        jack.append(v - v[best])
    if len(jack) < 2:
        return np.full(diff.shape, np.inf)
    j = np.asarray(jack)  # (B', K)
    nb = j.shape[0]
    se = np.sqrt((nb - 1) / nb * np.sum((j - j.mean(axis=0)) ** 2, axis=0))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(se > 0, diff / se, np.where(diff > 0, np.inf, 0.0))
    z[best] = 0.0
    return np.asarray(z)


@dataclass(frozen=True, eq=False)
class ClipEstimate:
    """The estimate of one clip with what produced it (for plots and the review).

    Attributes:
        record: The offsets-file entry.
        coarse: The coarse curve (``None`` when not scored).
        refined: The refined curve (``None`` when not reached).
        best_offset_frames: Argmin of the final curve, also when not accepted (``None`` when not
            scored).
        search_range_frames: Half-width of the coarse range used (frames; 0 when not scored).
    """

    record: OffsetRecord
    coarse: Curve | None = None
    refined: Curve | None = None
    best_offset_frames: int | None = None
    search_range_frames: int = 0

    def extra(self) -> dict[str, Any]:
        """Fields the offsets file stores next to the record (diagnostics)."""
        out: dict[str, Any] = {"search_range_frames": self.search_range_frames}
        if self.best_offset_frames is not None:
            out["best_offset_frames"] = self.best_offset_frames
        if self.refined is not None:
            out["refined_curve"] = {
                "offsets": [float(x) for x in self.refined.offsets],
                "cv_error": [float(x) for x in self.refined.error],
                "frames_used": int(self.refined.frames.size),
            }
        return out


def _released(reason: str, frames: int = 0, curve: Curve | None = None) -> OffsetRecord:
    at_zero = None
    if curve is not None and np.any(curve.offsets == 0):
        at_zero = float(curve.error[int(np.flatnonzero(curve.offsets == 0)[0])])
    return OffsetRecord(
        offset_frames=0,
        offset_subframe=0.0,
        offset_s=0.0,
        status="released",
        reason=reason,
        cv_error_at_offset=at_zero,
        cv_error_at_zero=at_zero,
        frames_used=frames,
        curve_offsets=() if curve is None else tuple(float(c) for c in curve.offsets),
        curve_cv_error=() if curve is None else tuple(float(e) for e in curve.error),
    )


def _minima_prominence(e: FloatArray) -> list[tuple[int, float]]:
    """Local minima of ``e`` ``(K,)`` (strict on at least one side) with their prominence.

    The prominence is the rise from the minimum to the lower of the highest points on either
    side before the curve drops below it (the curve's end counts as infinitely high).
    """
    out = []
    k = e.size
    for j in range(k):
        left = e[j - 1] if j > 0 else np.inf
        right = e[j + 1] if j < k - 1 else np.inf
        if not (e[j] <= left and e[j] <= right and (e[j] < left or e[j] < right)):
            continue
        peaks = []
        for step in (-1, 1):
            hi, i = -np.inf, j + step
            while 0 <= i < k and e[i] >= e[j]:
                hi = max(hi, float(e[i]))
                i += step
            peaks.append(np.inf if not 0 <= i < k else hi)
        out.append((j, float(min(peaks) - e[j])))
    return out


def _decide(curve: Curve, params: SyncParams) -> str:
    """The confidence test on the coarse curve (see the module docstring)."""
    e = curve.error
    i = curve.argmin
    if float(curve.unexplained[i]) > params.max_unexplained:
        return "poor_fit"
    z = curve.z_scores()
    others = np.arange(e.size) != i
    if np.mean(z[others] >= params.significance) < params.flat_share:
        return "flat_curve"
    r = int(np.max(np.abs(curve.offsets)))
    if abs(int(curve.offsets[i])) >= r - params.boundary_margin:
        return "boundary_minimum"
    if _competitors(curve, params, z):
        return "ambiguous_minimum"
    return "confident"


def _competitors(curve: Curve, params: SyncParams, z: FloatArray | None = None) -> list[int]:
    """Offsets of the local minima of ``curve`` that make it ambiguous.

    Those more than ``ambiguity_exclusion`` frames from the argmin whose jackknife z-score
    (:meth:`Curve.z_scores`) is below ``significance``.
    """
    z = curve.z_scores() if z is None else z
    i = curve.argmin
    far = np.abs(curve.offsets - curve.offsets[i]) > params.ambiguity_exclusion
    return [
        int(curve.offsets[j])
        for j, _ in _minima_prominence(curve.error)
        if far[j] and z[j] < params.significance
    ]


def _retest(
    pr: _Problem, best: int, rivals: list[int], k_max: int, params: SyncParams, weights: FloatArray
) -> bool:
    """Whether the argmin ``best`` of an ambiguous coarse curve beats every rival minimum.

    Each rival ``j`` is compared with ``best`` on a curve over ``best +- 1`` and ``j +- 1``
    only, scored on the frames pairable for those six candidates: many more than the coarse
    curve's frames (pairable over the whole range), so the comparison has more power. The
    rival is dismissed when that curve's argmin lies in ``best``'s window and every candidate
    of the rival's window is clearly worse (jackknife z of at least ``significance``).
    """
    for j in rivals:
        wins = [
            np.arange(max(-k_max, c - 1), min(k_max, c + 1) + 1, dtype=np.int64) for c in (best, j)
        ]
        cand = np.unique(np.concatenate(wins))
        frames = np.flatnonzero(_pairable(pr, cand)).astype(np.int64)
        cur = _curve(pr, cand, frames, params, int(np.flatnonzero(cand == best)[0]), weights)
        if cur is None:
            return False
        if not np.isin(cur.offsets[cur.argmin], wins[0]):
            return False
        z = cur.z_scores()
        rival = np.isin(cur.offsets, wins[1]) & ~np.isin(cur.offsets, wins[0])
        if np.any(z[rival] < params.significance):
            return False
    return True


@dataclass(frozen=True, eq=False)
class _Problem:
    """What every curve of one clip shares."""

    designs: list[FloatArray]  # per arm (T, 1 + F), or one (cross_arm)
    target_cols: list[IntArray]  # columns of the 24 targets each design predicts
    y: FloatArray  # (T, 24)
    m: BoolArray  # (T, 24)
    clock: IntArray
    ok: BoolArray
    has_lm: BoolArray
    fps: float


def _partner_ok(pr: _Problem, cand: IntArray) -> BoolArray:
    """``(K, T)`` whether frame ``t`` has a usable partner state at candidate ``cand[k]``."""
    rows = clock_lookup(pr.clock, pr.clock[None, :] + np.asarray(cand, dtype=np.int64)[:, None])
    return np.asarray((rows >= 0) & pr.ok[np.maximum(rows, 0)], dtype=bool)


def _pairable(pr: _Problem, cand: IntArray) -> BoolArray:
    """``(T,)`` frames with landmarks and a usable partner at every candidate of ``cand``."""
    return np.asarray(pr.has_lm & np.all(_partner_ok(pr, cand), axis=0), dtype=bool)


def detection_outliers(
    xk: FloatArray, y: FloatArray, mask: BoolArray, z: float, penalty: float = 1e-3
) -> BoolArray:
    """``(N, D)`` detections no candidate pairing explains: outliers of the detector.

    For every candidate design ``xk`` ``(K, N, p)`` each target of ``y`` ``(N, D)`` is fitted
    in sample by ridge regression (``penalty`` per frame) on its available frames (``mask``);
    a value's standardised residual at a candidate is its residual over ``1.4826`` times the
    median absolute residual of its target there. A value is an outlier when its standardised
    residual exceeds ``z`` at **every** candidate: a fast motion paired at a wrong offset is
    explained at the right one, a detector error (a swapped or merged mask, a landmark on the
    wrong part) at none, so the test does not favour any candidate.
    """
    from openh_kin.sync import _kernels

    _, _, p = xk.shape
    out = np.zeros(y.shape, dtype=bool)
    x = np.ascontiguousarray(xk, dtype=np.float64)
    yz = np.ascontiguousarray(np.where(mask, y, 0.0), dtype=np.float64)
    for cols in mask_groups(mask):
        rows = np.flatnonzero(mask[:, cols[0]]).astype(np.int64)
        if rows.size <= p:
            continue
        flag = _kernels.outlier_flags(x, yz, rows, cols, penalty, 1e-9, z)
        out[np.ix_(rows, cols)] = flag
    return out & mask


def _curve(
    pr: _Problem,
    cand: IntArray,
    frames: IntArray,
    params: SyncParams,
    select_at: int,
    weights: FloatArray | None = None,
) -> Curve | None:
    """The CV curve over ``cand`` on ``frames``; ``None`` when fewer than ``min_frames`` remain."""
    y, m = pr.y[frames], pr.m[frames].copy()
    m &= (m.sum(axis=0) >= params.min_target_frames)[None, :]
    keep = m.any(axis=1)
    frames, y, m = frames[keep], y[keep], m[keep]
    if frames.size < params.min_frames:
        return None
    folds = int(
        np.clip(round(frames.size / (params.block_s * pr.fps)), params.min_folds, params.max_folds)
    )
    rows_k = clock_lookup(pr.clock, pr.clock[frames][None, :] + cand[:, None])
    d_all = pr.y.shape[1]
    b_sse = np.zeros((cand.size, d_all, folds))
    b_cnt = np.zeros((d_all, folds), dtype=np.int64)
    t_ss = np.zeros(d_all)
    for x_rows, cols in zip(pr.designs, pr.target_cols, strict=True):
        xk = x_rows[rows_k]  # (K, N, p): the design at every candidate pairing
        mc = m[:, cols]
        if params.outlier_z > 0 and mc.any():
            mc = mc & ~detection_outliers(
                xk, y[:, cols], mc, params.outlier_z, params.outlier_penalty
            )
        ma = merge_masks(mc, params.merge_availability)
        if not ma.any():
            continue
        ya = y[:, cols]
        ybar = np.where(ma, ya, 0.0).sum(axis=0) / np.maximum(ma.sum(axis=0), 1)
        yc = np.where(ma, ya - ybar, 0.0)
        res = (cv_curve_naive if params.reference else cv_curve)(
            xk,
            yc,
            ma,
            folds=folds,
            penalties=params.penalties,
            inner=params.inner_folds,
            select_at=None if params.penalty_per_candidate else select_at,
            score_ends=params.score_ends,
        )
        b_sse[:, cols] = res.block_sse
        b_cnt[cols] = res.block_count
        t_ss[cols] = np.sum(yc**2, axis=0)
    used = b_cnt.sum(axis=1) > 0
    if not used.any():
        return None
    if weights is None:
        if params.weighting == "reliability":
            weights = reliability_weights(b_sse, b_cnt, params.weight_power)
        else:
            weights = used.astype(np.float64)
    w = np.where(used, weights, 0.0)
    if not np.any(w > 0):
        w = used.astype(np.float64)
    err = _score(
        b_sse[:, used].sum(axis=2), b_cnt[used].sum(axis=1)[None, :], params.criterion, w[used]
    )
    return Curve(cand, err, frames, folds, b_sse, b_cnt, t_ss, params.criterion, w)


def _problem(
    episode: Episode, landmarks: Mapping[str, NDArray[Any]], params: SyncParams
) -> _Problem | str:
    y, m = landmark_targets(landmarks, params.grippers)
    t = episode.n_frames
    if y.shape[0] != t:
        raise SyncError(
            f"{episode.key}: the landmark store has {y.shape[0]} frames, the episode {t}; "
            "the store was made from another copy of the leaf (re-run the landmarks)"
        )
    has_lm: BoolArray = np.asarray(m.any(axis=1), dtype=bool)
    if not has_lm.any():
        return "no_landmarks"
    ok = _row_ok(episode)
    feats = arm_features(episode.position_m, episode.quat_xyzw, episode.jaw_rad, params.features)
    per_arm = targets_per_arm(params.grippers)
    if params.cross_arm:
        x = _standardise(np.concatenate(feats, axis=1), ok)
        if x is None:
            return "constant_kinematics"
        designs, cols = [x], [np.arange(2 * per_arm, dtype=np.int64)]
    else:
        designs, cols = [], []
        for a, f in enumerate(feats):
            x = _standardise(f, ok)
            if x is not None:
                designs.append(x)
                cols.append(np.arange(a * per_arm, (a + 1) * per_arm, dtype=np.int64))
        if not designs:
            return "constant_kinematics"
    return _Problem(designs, cols, y, m, recording_clock(episode), ok, has_lm, float(episode.fps))


def estimate_offset(
    episode: Episode,
    landmarks: Mapping[str, NDArray[Any]] | None,
    params: SyncParams | None = None,
) -> ClipEstimate:
    """Estimate the video-to-state offset of one clip.

    Args:
        episode: The recorded states (rows = video frames as released).
        landmarks: The clip's landmark-store arrays (at least ``landmarks`` ``(T, 2, 6, 2)`` and
            ``available`` ``(T, 2, 6)``), or ``None`` when the store has no such episode.
        params: :class:`SyncParams` (defaults when ``None``).

    Returns:
        :class:`ClipEstimate` whose ``record`` is ``estimated`` or ``released`` with the reason
        (see the module docstring).

    Raises:
        SyncError: The landmark arrays do not have the episode's frame count.
    """
    p = params or SyncParams()
    if landmarks is None:
        return ClipEstimate(_released("not_in_store"))
    pr = _problem(episode, landmarks, p)
    if isinstance(pr, str):
        return ClipEstimate(_released(pr))
    fps = pr.fps
    k_max = max(1, math.floor(p.max_offset_s * fps + 1e-9))
    k_min = max(1, min(k_max, math.ceil(p.min_range_s * fps - 1e-9)))
    # widest range whose common frame set is large enough (min_frames, and a share of the
    # frames with landmarks); failing that, the widest with min_frames
    good = _partner_ok(pr, np.arange(-k_max, k_max + 1, dtype=np.int64))
    pair_r = good[k_max:] & good[k_max::-1]  # (k_max + 1, T): partners at +r and -r
    run = np.logical_and.accumulate(pair_r, axis=0) & pr.has_lm[None]  # at every |k| <= r
    counts = {r: int(c) for r, c in enumerate(run.sum(axis=1))}
    want = max(p.min_frames, p.min_frame_share * int(pr.has_lm.sum()))
    r_use = next((r for r in range(k_max, k_min - 1, -1) if counts[r] >= want), None)
    if r_use is None:
        r_use = next((r for r in range(k_max, k_min - 1, -1) if counts[r] >= p.min_frames), None)
    if r_use is None:
        n_min = counts[k_min]
        return ClipEstimate(
            _released("no_pairable_frames" if n_min == 0 else "too_few_frames", n_min),
            search_range_frames=k_min,
        )
    cand = np.arange(-r_use, r_use + 1, dtype=np.int64)
    frames = np.flatnonzero(_pairable(pr, cand)).astype(np.int64)
    coarse = _curve(pr, cand, frames, p, select_at=r_use)  # penalties chosen at offset 0
    if coarse is None:
        return ClipEstimate(
            _released("too_few_frames", int(frames.size)), search_range_frames=r_use
        )
    if p.reselect_coarse and coarse.argmin != r_use:  # re-choose penalties at the argmin
        again = _curve(pr, cand, frames, p, select_at=coarse.argmin)
        coarse = again if again is not None else coarse
    reason = _decide(coarse, p)
    best = int(coarse.offsets[coarse.argmin])
    if (
        reason == "ambiguous_minimum"
        and p.retest_ambiguous
        and _retest(pr, best, _competitors(coarse, p), k_max, p, coarse.weights)
    ):
        reason = "confident"
    base = ClipEstimate(
        _released(reason, int(coarse.frames.size), coarse),
        coarse=coarse,
        best_offset_frames=best,
        search_range_frames=r_use,
    )
    if reason != "confident":
        return base
    refined: Curve | None = None
    final = coarse
    if p.refine:
        centre = best
        for attempt in range(1 + p.rerefine):
            lo, hi = max(-k_max, centre - p.refine_frames), min(k_max, centre + p.refine_frames)
            cand2 = np.arange(lo, hi + 1, dtype=np.int64)
            pad = p.refine_margin_frames
            frames2 = np.flatnonzero(
                _pairable(pr, np.arange(max(-k_max, centre - pad), min(k_max, centre + pad) + 1))
            ).astype(np.int64)
            refined = (
                _curve(pr, cand2, frames2, p, select_at=int(centre - lo), weights=coarse.weights)
                or coarse  # None cannot happen (a superset of the coarse frames); for safety
            )
            i = refined.argmin
            k2 = int(refined.offsets[i])
            edge = (i == 0 and lo > -k_max) or (i == refined.error.size - 1 and hi < k_max)
            if not edge and abs(k2 - centre) <= p.max_refine_shift:
                break
            far = abs(k2 - best) > p.ambiguity_exclusion  # not the coarse curve's minimum
            if attempt == p.rerefine or far or not -k_max < k2 < k_max:
                return ClipEstimate(
                    _released("unstable_minimum", int(coarse.frames.size), coarse),
                    coarse=coarse,
                    refined=refined,
                    best_offset_frames=k2,
                    search_range_frames=r_use,
                )
            centre = k2
        final = refined or coarse  # set by the loop (refine_frames >= 1)
    i = final.argmin
    v = curve_vertex(final.offsets, final.error, i, p.vertex_frames)
    if p.local_frames > 0:  # the vertex on a narrow curve around the argmin (more frames)
        k0 = int(final.offsets[i])
        h = p.local_frames
        cand3 = np.arange(max(-k_max, k0 - h), min(k_max, k0 + h) + 1, dtype=np.int64)
        frames3 = np.flatnonzero(_pairable(pr, cand3)).astype(np.int64)
        local = _curve(pr, cand3, frames3, p, select_at=int(k0 - cand3[0]), weights=final.weights)
        if local is not None and local.offsets[local.argmin] == k0:
            v = curve_vertex(local.offsets, local.error, local.argmin, p.vertex_frames)
    v0 = v
    pairing = _StatePairing(episode, p.features) if p.subframe_steps else None
    for _ in range(p.subframe_steps):  # never more than a frame from the curve's vertex
        step = subframe_step(episode, landmarks, v, p, pairing=pairing)
        v = float(np.clip(v + step, v0 - 1.0, v0 + 1.0))
    k_best = int(np.clip(round(v), final.offsets[0], final.offsets[-1]))
    delta = v - k_best
    zero = np.flatnonzero(coarse.offsets == 0)
    rec = OffsetRecord(
        offset_frames=k_best,
        offset_subframe=k_best + delta,
        offset_s=(k_best + delta) / fps,
        status="estimated",
        reason="confident",
        cv_error_at_offset=float(final.error[int(np.flatnonzero(final.offsets == k_best)[0])]),
        cv_error_at_zero=float(coarse.error[int(zero[0])]) if zero.size else None,
        frames_used=int(coarse.frames.size),
        curve_offsets=tuple(float(c) for c in coarse.offsets),
        curve_cv_error=tuple(float(e) for e in coarse.error),
    )
    return ClipEstimate(rec, coarse, refined, k_best, r_use)


class _StatePairing:
    """One clip's states prepared for pairing at many fractional offsets (sub-frame steps).

    :func:`~openh_kin.sync.apply_offsets` builds a whole paired episode (intervals, provenance)
    and interpolates the rotations from scratch at every call; the Gauss-Newton steps need only
    the paired features, at nine offsets per clip. This keeps what every call shares: the
    recording clock, each row's successor on it, the normalised rotations and the relative
    rotation vector from each row to its successor, so a pairing costs a lookup, a linear blend
    and one exponential map. The arithmetic is :func:`~openh_kin.sync.apply_offsets`'s (tested
    against it): the same rows kept, slerp ``q0 ⊗ exp(w log(q0⁻¹ ⊗ q1))`` in ``q0``'s hemisphere
    on valid partners, the lower partner's rotation where one is invalid.
    """

    def __init__(self, episode: Episode, features: str) -> None:
        self.features = features
        self.clock = recording_clock(episode)
        self.ids = np.asarray(episode.intervals.interval_id)
        self.next = clock_lookup(self.clock, self.clock + 1)
        self.pos = np.asarray(episode.position_m, dtype=np.float64)  # (A, T, 3)
        self.quat = np.asarray(episode.quat_xyzw, dtype=np.float64)  # (A, T, 4)
        self.jaw = np.asarray(episode.jaw_rad, dtype=np.float64)  # (A, T)
        self.valid = np.asarray(episode.valid, dtype=bool)  # (A, T)
        nxt = np.maximum(self.next, 0)
        q, q1 = self.quat, self.quat[:, nxt]
        use = (self.next >= 0)[None] & self.valid & self.valid[:, nxt]
        for qq in (q, q1):
            use &= np.all(np.isfinite(qq), axis=2)
            use &= np.linalg.norm(qq, axis=2) > quat.ZERO_NORM_TOL
        self.rel = np.zeros((*q.shape[:2], 3))  # rotation vector to the successor row
        if np.any(use):
            a, b = np.asarray(quat.normalize(q[use])), np.asarray(quat.normalize(q1[use]))
            rel = np.asarray(quat.multiply(quat.inverse(a), b))
            self.rel[use] = np.asarray(quat.to_rotvec(rel))

    def at(self, offset: float) -> tuple[IntArray, list[FloatArray], BoolArray]:
        """The pairing at ``offset`` (frames).

        Returns:
            Kept video rows ``(N,)``, per arm the ``(N, F)`` features of their partner states,
            and ``(N,)`` whether each paired row is usable (``_row_ok`` of the paired episode).
        """
        base, frac = split_offset(offset)
        lo = clock_lookup(self.clock, self.clock + base)
        keep = lo >= 0
        if frac > 0.0:
            hi = self.next[np.maximum(lo, 0)]
            keep &= (hi >= 0) & (self.ids[np.maximum(lo, 0)] == self.ids[np.maximum(hi, 0)])
        rows = np.flatnonzero(keep).astype(np.int64)
        lo = lo[rows]
        hi = self.next[lo] if frac > 0.0 else lo
        if self.features == "axis":  # compiled: the default features
            from openh_kin.sync import _kernels

            x, ok = _kernels.paired_axis_features(
                lo,
                hi,
                frac,
                self.pos,
                self.quat,
                self.jaw,
                self.valid,
                self.rel,
                quat.ZERO_NORM_TOL,
            )
            return rows, [x[a] for a in range(x.shape[0])], ok
        if frac == 0.0:
            pos, q, jaw = self.pos[:, lo], self.quat[:, lo], self.jaw[:, lo]
            valid = self.valid[:, lo]
        else:
            pos = (1.0 - frac) * self.pos[:, lo] + frac * self.pos[:, hi]
            jaw = (1.0 - frac) * self.jaw[:, lo] + frac * self.jaw[:, hi]
            valid = self.valid[:, lo] & self.valid[:, hi]
            q = self.quat[:, lo]  # a copy (fancy indexing)
        if frac > 0.0 and np.any(valid):
            q0 = np.asarray(quat.normalize(q[valid]))
            step = np.asarray(quat.from_rotvec(self.rel[:, lo][valid] * frac))
            moved = np.asarray(quat.multiply(q0, step))
            q[valid] = np.asarray(quat.align_hemisphere(moved, q0))
        ok = np.all(
            valid
            & np.all(np.isfinite(pos), axis=2)
            & np.all(np.isfinite(q), axis=2)
            & np.isfinite(jaw)
            & (np.linalg.norm(q, axis=2) > quat.ZERO_NORM_TOL),
            axis=0,
        )
        return rows, arm_features(pos, q, jaw, self.features), ok


def subframe_step(
    episode: Episode,
    landmarks: Mapping[str, NDArray[Any]],
    offset_frames: float,
    params: SyncParams | None = None,
    *,
    h: float = 0.5,
    pairing: _StatePairing | None = None,
) -> float:
    """One Gauss-Newton step of the sub-frame offset from ``offset_frames`` (frames).

    At the pairing ``offset_frames`` (interpolated states, as :func:`~openh_kin.sync.apply_offsets`
    pairs them) each arm's landmark targets are fitted by ridge regression on the arm's features
    in sample, ``y ~ X(v) b``; the derivative of the fit with respect to the offset is taken from
    the pairings ``v +- h``, ``d = (X(v + h) - X(v - h)) b / (2 h)``, and the step is the
    least-squares shift of the residual along it, ``sum(r d / s2) / sum(d d / s2)`` over the
    available values (``s2``: each coordinate's residual variance). Uses every frame paired at
    all three offsets. Returns the step, clipped to ``[-1, 1]``; 0 when nothing is fitted.
    ``pairing``: the clip's prepared states, when the caller takes several steps.
    """
    from openh_kin.sync import _kernels

    p = params or SyncParams()
    pair = pairing or _StatePairing(episode, p.features)
    y_all, m_all = landmark_targets(landmarks, p.grippers)
    als = [pair.at(offset_frames + d) for d in (0.0, -h, h)]
    common = np.intersect1d(np.intersect1d(als[0][0], als[1][0]), als[2][0])
    feats = []
    for rows_i, f, ok_i in als:
        sel = np.searchsorted(rows_i, common)
        feats.append(([x[sel] for x in f], ok_i[sel]))
    ok = feats[0][1] & feats[1][1] & feats[2][1]
    rows = common[ok]
    if rows.size < p.min_frames:
        return 0.0
    per_arm = targets_per_arm(p.grippers)
    num = den = 0.0
    for a in range(len(ARMS)):
        f0, fm, fp = (fs[0][a][ok] for fs in feats)
        mean, sd = f0.mean(axis=0), f0.std(axis=0)
        varies = sd > 1e-9
        if not np.any(varies):
            continue

        def z(f: FloatArray, mean: FloatArray = mean, sd: FloatArray = sd) -> FloatArray:
            out = (f - mean) / np.where(sd > 1e-9, sd, 1.0)
            out[:, sd <= 1e-9] = 0.0
            return np.ascontiguousarray(np.concatenate([np.ones((f.shape[0], 1)), out], axis=1))

        cols = np.arange(a * per_arm, (a + 1) * per_arm)
        y = np.ascontiguousarray(y_all[np.ix_(rows, cols)])
        m = np.ascontiguousarray(m_all[np.ix_(rows, cols)])
        n_a, d_a = _kernels.gauss_newton_terms(z(f0), z(fm), z(fp), y, m, min(p.penalties), 1e-9, h)
        num += n_a
        den += d_a
    if den <= 0:
        return 0.0
    return float(np.clip(num / den, -1.0, 1.0))


def predictions_at(
    episode: Episode,
    landmarks: Mapping[str, NDArray[Any]],
    offset_frames: float,
    params: SyncParams | None = None,
    *,
    heldout: bool = True,
) -> tuple[IntArray, FloatArray, FloatArray, BoolArray]:
    """Held-out landmark predictions of the states paired at ``offset_frames`` (any real value).

    With ``heldout=False`` the in-sample fit instead: one ridge fit per arm on all the frames
    (the penalty chosen by the same blocked inner CV), a smooth function of the states that
    has no jumps at block edges (the shape of the motion the states predict; the review's
    visible-motion test uses it).

    States are paired with :func:`~openh_kin.sync.apply_offsets` (interpolated for a fractional
    offset); each arm's landmarks are predicted by the ridge model fitted without the frame's
    CV block (nested penalty choice, as in the estimate).

    Returns:
        ``(rows (N,), predicted (N, 24), observed (N, 24) NaN where unavailable, mask (N, 24))``
        over the video frames that have a valid partner state.
    """
    from openh_kin.sync.align import apply_offsets

    p = params or SyncParams()
    al = apply_offsets(episode, offset_frames)
    y_all, m_all = landmark_targets(landmarks, p.grippers)
    rows = al.rows
    ok = _row_ok(al.episode)
    rows = rows[ok]
    ep = al.episode
    feats = arm_features(ep.position_m, ep.quat_xyzw, ep.jaw_rad, p.features)
    feats = [f[ok] for f in feats]
    y, m = y_all[rows], m_all[rows]
    pred = np.full(y.shape, np.nan)
    n = rows.size
    folds = int(np.clip(round(n / (p.block_s * episode.fps)), p.min_folds, p.max_folds))
    per_arm = targets_per_arm(p.grippers)
    parts: list[tuple[FloatArray | None, IntArray]]
    if p.cross_arm:
        both = np.concatenate(feats, axis=1)
        parts = [(_standardise(both, np.ones(n, dtype=bool)), np.arange(2 * per_arm))]
    else:
        parts = [
            (_standardise(f, np.ones(n, dtype=bool)), np.arange(a * per_arm, (a + 1) * per_arm))
            for a, f in enumerate(feats)
        ]
    if n >= 2 * folds:
        for x, cols in parts:
            if x is None:
                continue
            mc = m[:, cols]
            ybar = np.where(mc, y[:, cols], 0.0).sum(axis=0) / np.maximum(mc.sum(axis=0), 1)
            yc = np.where(mc, y[:, cols] - ybar, 0.0)
            if heldout:
                pc = heldout_predictions(
                    x, yc, mc, folds=folds, penalties=p.penalties, inner=p.inner_folds
                )
            else:
                pc = insample_predictions(
                    x, yc, mc, folds=folds, penalties=p.penalties, inner=p.inner_folds
                )
            pred[:, cols] = pc + ybar
    return rows, pred, np.where(m, y, np.nan), m
