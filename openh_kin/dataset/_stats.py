"""Training-only normalisation statistics of :class:`~openh_kin.dataset.OpenHKinematics`.

Everything here is fitted on the training partition of one fold (``train``, or ``trainval``
when the model is refitted on train + val) and never sees validation or test frames (paper,
"Training and evaluation splits": "learned visual features and normalization follow the same
training partitions"). The quantities, with the paper's names:

* positions centred within each training episode, then standardised per coordinate
  (``position_std_m``, ``S_p`` of Eq. ``eq:magnitude``);
* jaw angles standardised (``jaw_mean_rad``, ``jaw_std_rad``);
* RMS increments ``s_Δ`` of consecutive pairs inside intervals, in standardised units
  (``increment_rms_position``, ``increment_rms_jaw``; Eqs. ``eq:position_refinement`` and
  ``eq:euclidean``) and the RMS displacement in metres (``displacement_rms_m``, the scale of the
  magnitude head ``m_i``);
* the quaternion anchor ``q_anchor`` and the scales ``s_q^2``, ``s_Δq^2`` of Eq.
  ``eq:quaternion``: training means of ``ℓ_q(q_t, q_anchor)`` and ``ℓ_q(q_i, q_j)`` with
  ``ℓ_q(u, v) = 4 (1 - (u^T v)^2)``. ``q_anchor`` is the minimiser of the first mean, the
  principal eigenvector of ``Σ q_t q_t^T`` (sign-invariant mean rotation), with ``w >= 0``;
* the training jaw range over both arms (the projection interval at inference) and the jaw
  closure threshold (:func:`openh_kin.metrics.jaw_threshold_from_trajectories`);
* store features imputed with training means and standardised (availability bits unscaled).

Choices the paper leaves open (docs/dataset.md says them too): position and jaw statistics pool
both arms (the temporal network shares its parameters across arms); the quaternion anchor and
its two scales are per arm, because the arms' base frames differ. Standard deviations below
:data:`STD_FLOOR` are replaced by 1 so a constant coordinate normalises to 0 instead of NaN.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from openh_kin.errors import FormatError, SplitError
from openh_kin.files import Schema

__all__ = [
    "STATS_SCHEMA",
    "STD_FLOOR",
    "NormStats",
    "StatsAccumulator",
    "denormalize_values",
    "quat_loss",
    "read_cached_stats",
]

STATS_SCHEMA = Schema("openh_kin.dataset.stats", 1)
"""The JSON cache of fitted statistics (``<cache>/<cohort>-fold<k>-<split>-<digest>.json``)."""

STD_FLOOR = 1e-9
"""A standard deviation below this (metres, radians or feature units) is replaced by 1.

Synthetic or zero-state leaves can hold a constant coordinate; dividing by its zero spread would
give NaN for every frame, while a unit scale gives the centred value (0) and keeps it finite.
"""

FloatArray = NDArray[np.float64]


def quat_loss(u: NDArray[Any], v: NDArray[Any]) -> NDArray[np.float64]:
    """``ℓ_q(u, v) = 4 (1 - (u^T v)^2)`` over the last axis (paper, Eq. ``eq:quaternion``)."""
    d = np.sum(np.asarray(u, np.float64) * np.asarray(v, np.float64), axis=-1)
    return np.asarray(4.0 * (1.0 - d * d), dtype=np.float64)


def _floor(std: FloatArray) -> FloatArray:
    s = np.asarray(std, dtype=np.float64)
    return np.where(np.isfinite(s) & (s >= STD_FLOOR), s, 1.0)


def _arr(x: Any, like: Any) -> Any:
    """``x`` (numpy) as the kind of ``like``: a tensor on its device and dtype, or numpy."""
    if type(like).__module__.startswith("torch"):
        import torch

        dtype = like.dtype if like.is_floating_point() else torch.float32
        if isinstance(x, torch.Tensor):
            return x.to(device=like.device, dtype=dtype)
        return torch.as_tensor(np.array(x, dtype=np.float64), dtype=dtype, device=like.device)
    return np.asarray(x, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class NormStats:
    """Fitted normalisation statistics (see the module docstring for definitions).

    Attributes:
        position_std_m: ``(3,)`` metres, std of episode-centred training positions (both arms).
        jaw_mean_rad: Training jaw mean, radians (both arms).
        jaw_std_rad: Training jaw std, radians.
        increment_rms_position: ``(3,)`` ``s_Δp``: RMS of consecutive-pair position increments in
            standardised units.
        increment_rms_jaw: ``s_Δa``: RMS jaw increment in standardised units.
        displacement_rms_m: RMS of ``|p_j - p_i|`` over consecutive pairs, metres.
        q_anchor_xyzw: ``(2, 4)`` per-arm anchor quaternion, ``w >= 0``.
        s_q2: ``(2,)`` per-arm training mean of ``ℓ_q(q_t, q_anchor)``.
        s_dq2: ``(2,)`` per-arm training mean of ``ℓ_q(q_i, q_j)`` over consecutive pairs.
        jaw_range_rad: ``(2,)`` ``[min, max]`` training jaw over both arms.
        jaw_threshold_rad: Training-derived jaw closure threshold (metrics' definition).
        feature_names: ``(F,)`` names of the ``features`` vector.
        feature_mean: ``(F,)`` training means (the imputation values).
        feature_std: ``(F,)`` training stds (1 for availability bits and constant features).
        n_episodes: Training episodes fitted.
        n_frames: Valid training arm-frames fitted.
        n_pairs: Valid consecutive training arm-pairs fitted.
        fit_split: ``"train"`` or ``"trainval"``.
        fold: The fold.
        inputs: What the statistics are keyed by (splits checksum, fold, stores' hashes, ...).
    """

    position_std_m: FloatArray
    jaw_mean_rad: float
    jaw_std_rad: float
    increment_rms_position: FloatArray
    increment_rms_jaw: float
    displacement_rms_m: float
    q_anchor_xyzw: FloatArray
    s_q2: FloatArray
    s_dq2: FloatArray
    jaw_range_rad: FloatArray
    jaw_threshold_rad: float
    feature_names: tuple[str, ...] = ()
    feature_mean: FloatArray = field(default_factory=lambda: np.zeros(0))
    feature_std: FloatArray = field(default_factory=lambda: np.zeros(0))
    n_episodes: int = 0
    n_frames: int = 0
    n_pairs: int = 0
    fit_split: str = "train"
    fold: int = 1
    inputs: Mapping[str, Any] = field(default_factory=dict)
    _mean32: NDArray[np.float32] = field(init=False, repr=False, compare=False)
    _inv_std32: NDArray[np.float32] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in (
            "position_std_m",
            "increment_rms_position",
            "q_anchor_xyzw",
            "s_q2",
            "s_dq2",
            "jaw_range_rad",
            "feature_mean",
            "feature_std",
        ):
            a = np.array(getattr(self, name), dtype=np.float64, copy=True)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        object.__setattr__(self, "feature_names", tuple(self.feature_names))
        object.__setattr__(self, "_mean32", self.feature_mean.astype(np.float32))
        object.__setattr__(self, "_inv_std32", (1.0 / self.feature_std).astype(np.float32))

    # -- transforms ---------------------------------------------------------------------
    def normalize_position(self, position_m: Any, center_m: Any) -> Any:
        """``(p - center) / S_p``; ``position_m (..., 3)``, ``center_m`` broadcastable."""
        return (position_m - _arr(center_m, position_m)) / _arr(self.position_std_m, position_m)

    def denormalize_position(self, position_norm: Any, center_m: Any = None) -> Any:
        """Metres from standardised positions: ``x S_p + center`` (``center`` default 0).

        Without ``center_m`` the result is known up to a translation, which the paper's
        position metrics remove (Kabsch alignment, first-second translation calibration).
        """
        out = position_norm * _arr(self.position_std_m, position_norm)
        return out if center_m is None else out + _arr(center_m, position_norm)

    def normalize_jaw(self, jaw_rad: Any) -> Any:
        """``(a - mean) / std``."""
        return (jaw_rad - self.jaw_mean_rad) / self.jaw_std_rad

    def denormalize_jaw(self, jaw_norm: Any, *, clip: bool = False) -> Any:
        """Radians from standardised jaw angles; ``clip`` projects onto the training range."""
        out = jaw_norm * self.jaw_std_rad + self.jaw_mean_rad
        if clip:
            lo, hi = float(self.jaw_range_rad[0]), float(self.jaw_range_rad[1])
            out = out.clamp(lo, hi) if hasattr(out, "clamp") else np.clip(out, lo, hi)
        return out

    def normalize_features(self, raw: NDArray[Any]) -> tuple[NDArray[np.float32], NDArray[Any]]:
        """Impute non-finite entries with the training mean, then standardise.

        Args:
            raw: ``(..., F)`` features in store units, NaN where unavailable.

        Returns:
            ``(features (..., F) float32, available (..., F) bool)``; imputed entries are 0
            (the standardised training mean). Computed in float32.
        """
        x = np.asarray(raw, dtype=np.float32)
        ok = np.isfinite(x)
        z = (x - self._mean32) * self._inv_std32
        z[~ok] = 0.0
        return z, ok

    def denormalize_features(self, features: Any) -> Any:
        """Store units from standardised features (imputed entries come back as the mean)."""
        return features * _arr(self.feature_std, features) + _arr(self.feature_mean, features)

    # -- file form ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready payload (floats as lists)."""
        return {
            "position_std_m": self.position_std_m.tolist(),
            "jaw_mean_rad": self.jaw_mean_rad,
            "jaw_std_rad": self.jaw_std_rad,
            "increment_rms_position": self.increment_rms_position.tolist(),
            "increment_rms_jaw": self.increment_rms_jaw,
            "displacement_rms_m": self.displacement_rms_m,
            "q_anchor_xyzw": self.q_anchor_xyzw.tolist(),
            "s_q2": self.s_q2.tolist(),
            "s_dq2": self.s_dq2.tolist(),
            "jaw_range_rad": self.jaw_range_rad.tolist(),
            "jaw_threshold_rad": self.jaw_threshold_rad,
            "feature_names": list(self.feature_names),
            "feature_mean": self.feature_mean.tolist(),
            "feature_std": self.feature_std.tolist(),
            "n_episodes": self.n_episodes,
            "n_frames": self.n_frames,
            "n_pairs": self.n_pairs,
            "fit_split": self.fit_split,
            "fold": self.fold,
        }

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any], inputs: Mapping[str, Any]) -> NormStats:
        """Rebuild from :meth:`to_dict` (raises ``KeyError``/``TypeError`` when malformed)."""
        return cls(
            position_std_m=np.asarray(obj["position_std_m"], np.float64).reshape(3),
            jaw_mean_rad=float(obj["jaw_mean_rad"]),
            jaw_std_rad=float(obj["jaw_std_rad"]),
            increment_rms_position=np.asarray(obj["increment_rms_position"]).reshape(3),
            increment_rms_jaw=float(obj["increment_rms_jaw"]),
            displacement_rms_m=float(obj["displacement_rms_m"]),
            q_anchor_xyzw=np.asarray(obj["q_anchor_xyzw"], np.float64).reshape(2, 4),
            s_q2=np.asarray(obj["s_q2"], np.float64).reshape(2),
            s_dq2=np.asarray(obj["s_dq2"], np.float64).reshape(2),
            jaw_range_rad=np.asarray(obj["jaw_range_rad"], np.float64).reshape(2),
            jaw_threshold_rad=float(obj["jaw_threshold_rad"]),
            feature_names=tuple(str(n) for n in obj["feature_names"]),
            feature_mean=np.asarray(obj["feature_mean"], np.float64).reshape(-1),
            feature_std=np.asarray(obj["feature_std"], np.float64).reshape(-1),
            n_episodes=int(obj["n_episodes"]),
            n_frames=int(obj["n_frames"]),
            n_pairs=int(obj["n_pairs"]),
            fit_split=str(obj["fit_split"]),
            fold=int(obj["fold"]),
            inputs=dict(inputs),
        )

    def same_values(self, other: NormStats) -> bool:
        """Whether every fitted value equals ``other``'s (``inputs`` ignored)."""
        a, b = self.to_dict(), other.to_dict()
        return a == b

    def __repr__(self) -> str:
        return (
            f"NormStats(fold={self.fold}, fit_split={self.fit_split!r}, "
            f"episodes={self.n_episodes}, frames={self.n_frames}, "
            f"features={len(self.feature_names)})"
        )


class StatsAccumulator:
    """One pass over training episodes; :meth:`finish` gives the :class:`NormStats`.

    Sums are float64; positions are centred per episode before they are accumulated, so the
    pooled standard deviation is that of episode-centred positions.

    Args:
        feature_names: Names of the feature vector (``F`` entries; may be empty).
        standardize: ``(F,)`` bool, false for entries kept unscaled (availability bits).
    """

    def __init__(self, feature_names: Sequence[str], standardize: NDArray[np.bool_]) -> None:
        f = len(feature_names)
        self.feature_names = tuple(feature_names)
        self.standardize = np.asarray(standardize, dtype=bool).reshape(f)
        self.n_episodes = 0
        self.n_frames = 0
        self.pos_sq = np.zeros(3)
        self.jaw_sum = 0.0
        self.jaw_sq = 0.0
        self.jaws: list[FloatArray] = []
        self.n_pairs = 0
        self.dpos_sq = np.zeros(3)
        self.djaw_sq = 0.0
        self.disp_sq = 0.0
        self.qq = np.zeros((2, 4, 4))
        self.q_count = np.zeros(2)
        self.dq_sum = np.zeros(2)
        self.dq_count = np.zeros(2)
        self.f_sum = np.zeros(f)
        self.f_sq = np.zeros(f)
        self.f_count = np.zeros(f)

    def add(
        self,
        position_m: FloatArray,
        quat_xyzw: FloatArray,
        jaw_rad: FloatArray,
        valid: NDArray[np.bool_],
        pair_mask: NDArray[np.bool_],
        features: NDArray[Any] | None = None,
    ) -> None:
        """Add one training episode.

        Args:
            position_m: ``(2, T, 3)`` metres.
            quat_xyzw: ``(2, T, 4)`` unit quaternions.
            jaw_rad: ``(2, T)`` radians.
            valid: ``(2, T)`` usable states.
            pair_mask: ``(T-1,)`` consecutive pairs inside intervals.
            features: ``(2, T, F)`` raw features (NaN where unavailable), or ``None``.
        """
        v = np.asarray(valid, dtype=bool)
        p = np.asarray(position_m, dtype=np.float64)
        q = np.asarray(quat_xyzw, dtype=np.float64)
        j = np.asarray(jaw_rad, dtype=np.float64)
        self.n_episodes += 1
        if features is not None and features.shape[-1]:
            x = np.asarray(features, dtype=np.float64).reshape(-1, features.shape[-1])
            ok = np.isfinite(x)
            xz = np.where(ok, x, 0.0)
            self.f_sum += xz.sum(axis=0)
            self.f_sq += (xz * xz).sum(axis=0)
            self.f_count += ok.sum(axis=0)
        n = int(v.sum())
        if n == 0:
            return
        self.n_frames += n
        for a in range(2):
            if v[a].any():
                c = p[a][v[a]].mean(axis=0)
                d = p[a][v[a]] - c
                self.pos_sq += (d * d).sum(axis=0)
        jv = j[v]
        self.jaw_sum += float(jv.sum())
        self.jaw_sq += float((jv * jv).sum())
        self.jaws.append(jv)
        for a in range(2):
            qa = q[a][v[a]]
            self.qq[a] += qa.T @ qa
            self.q_count[a] += qa.shape[0]
        pm = np.asarray(pair_mask, dtype=bool)
        if pm.size:
            pairs = pm[None, :] & v[:, :-1] & v[:, 1:]
            dp = (p[:, 1:] - p[:, :-1])[pairs]
            dj = (j[:, 1:] - j[:, :-1])[pairs]
            self.n_pairs += int(pairs.sum())
            self.dpos_sq += (dp * dp).sum(axis=0)
            self.djaw_sq += float((dj * dj).sum())
            self.disp_sq += float((dp * dp).sum())
            for a in range(2):
                sel = pairs[a]
                if sel.any():
                    self.dq_sum[a] += float(quat_loss(q[a, 1:][sel], q[a, :-1][sel]).sum())
                    self.dq_count[a] += int(sel.sum())

    def finish(self, *, fold: int, fit_split: str, inputs: Mapping[str, Any]) -> NormStats:
        """The statistics.

        Raises:
            SplitError: no valid training frame (the message names the fold and partition).
        """
        from openh_kin.metrics import jaw_threshold_from_training

        if self.n_frames == 0:
            raise SplitError(
                f"the {fit_split!r} partition of fold {fold} has no valid training frame "
                f"({self.n_episodes} episodes); normalisation cannot be fitted: check the splits "
                "and the offsets/retained intervals, or pass normalize=False"
            )
        pos_std = _floor(np.sqrt(self.pos_sq / self.n_frames))
        jaw_mean = self.jaw_sum / self.n_frames
        jaw_std = float(
            _floor(np.asarray(math.sqrt(max(self.jaw_sq / self.n_frames - jaw_mean**2, 0.0))))
        )
        npairs = max(self.n_pairs, 1)
        inc_pos = np.sqrt(self.dpos_sq / npairs) / pos_std
        inc_jaw = math.sqrt(self.djaw_sq / npairs) / jaw_std
        disp = math.sqrt(self.disp_sq / npairs)
        anchors = np.zeros((2, 4))
        s_q2 = np.zeros(2)
        for a in range(2):
            if self.q_count[a] == 0:
                anchors[a] = (0.0, 0.0, 0.0, 1.0)
                s_q2[a] = 0.0
                continue
            w, vec = np.linalg.eigh(self.qq[a])
            top = vec[:, -1]
            if top[3] < 0 or (top[3] == 0 and top[np.flatnonzero(top)[0]] < 0):
                top = -top
            anchors[a] = top
            # mean of 4 (1 - (q^T a)^2) = 4 (1 - a^T M a / N) with a the top eigenvector
            s_q2[a] = max(4.0 * (1.0 - float(w[-1]) / float(self.q_count[a])), 0.0)
        s_dq2 = np.where(self.dq_count > 0, self.dq_sum / np.maximum(self.dq_count, 1), 0.0)
        jaws = np.concatenate(self.jaws)
        cnt = np.maximum(self.f_count, 1)
        f_mean = np.where(self.f_count > 0, self.f_sum / cnt, 0.0)
        f_var = np.maximum(self.f_sq / cnt - f_mean**2, 0.0)
        f_std = np.where(self.standardize & (self.f_count > 1), _floor(np.sqrt(f_var)), 1.0)
        f_mean = np.where(self.standardize, f_mean, 0.0)
        return NormStats(
            position_std_m=pos_std,
            jaw_mean_rad=float(jaw_mean),
            jaw_std_rad=jaw_std,
            increment_rms_position=inc_pos,
            increment_rms_jaw=float(inc_jaw),
            displacement_rms_m=float(disp),
            q_anchor_xyzw=anchors,
            s_q2=s_q2,
            s_dq2=s_dq2,
            jaw_range_rad=np.array([float(jaws.min()), float(jaws.max())]),
            jaw_threshold_rad=jaw_threshold_from_training(jaws),
            feature_names=self.feature_names,
            feature_mean=f_mean,
            feature_std=f_std,
            n_episodes=self.n_episodes,
            n_frames=self.n_frames,
            n_pairs=self.n_pairs,
            fit_split=fit_split,
            fold=fold,
            inputs=dict(inputs),
        )


def read_cached_stats(path: Path, inputs: Mapping[str, Any]) -> NormStats | None:
    """The statistics cached in ``path`` if they were fitted from ``inputs``, else ``None``.

    An unreadable cache file is ignored with a warning (its stack level is the dataset's
    caller), so the statistics are refitted.
    """
    if not path.is_file():
        return None
    try:
        obj = STATS_SCHEMA.read_json(path)
        if obj.get("inputs") != dict(inputs):
            return None
        return NormStats.from_dict(obj["stats"], inputs)
    except (FormatError, KeyError, TypeError, ValueError) as exc:
        warnings.warn(
            f"ignoring the unreadable statistics cache {path} ({exc}); refitting",
            UserWarning,
            stacklevel=4,
        )
        return None


def denormalize_values(
    st: NormStats, values: Mapping[str, Any], *, center_m: Any = None, clip_jaw: bool = False
) -> dict[str, Any]:
    """Physical units from normalised ``values`` (see ``OpenHKinematics.denormalize``)."""
    out: dict[str, Any] = {}
    if "position_norm" in values:
        c = center_m
        if c is not None:
            c = c.unsqueeze(-2) if hasattr(c, "unsqueeze") else np.asarray(c)[..., None, :]
        out["position_m"] = st.denormalize_position(values["position_norm"], c)
    if "jaw_norm" in values:
        out["jaw_rad"] = st.denormalize_jaw(values["jaw_norm"], clip=clip_jaw)
    if "features" in values:
        out["features_raw"] = st.denormalize_features(values["features"])
    if "quat_xyzw" in values:
        from openh_kin.quaternion import normalize

        out["quat_xyzw"] = normalize(values["quat_xyzw"])
    return out
