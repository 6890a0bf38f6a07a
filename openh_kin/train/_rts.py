"""Validation-selected constant-velocity RTS for the models whose ``postprocess`` is ``"rts"``.

:func:`select_rts` scores the model's validation predictions (physical units, as
:func:`openh_kin.train.staged.predict_run` writes them) smoothed with every setting of
:data:`RTS_GRIDS`; :func:`_episode_states` is one episode's prediction in those units.
Private to :mod:`openh_kin.train`; import these names from :mod:`openh_kin.train.staged`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from openh_kin.models.reference import ReferenceOutput
from openh_kin.train.objectives import (
    model_inputs,
    prepare_batch,
    stage_position,
)

RTS_GRIDS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "position": (
        tuple(float(v) for v in np.logspace(-9, 1, 11)),
        tuple(float(v) for v in np.logspace(-10, -4, 7)),
    ),
    "quaternion": (
        tuple(float(v) for v in np.logspace(-8, 2, 11)),
        tuple(float(v) for v in np.logspace(-8, -1, 8)),
    ),
    "jaw": (
        tuple(float(v) for v in np.logspace(-7, 3, 11)),
        tuple(float(v) for v in np.logspace(-7, -1, 7)),
    ),
}
"""``(process noise grid, measurement noise grid)`` of the validation RTS selection, in
metres, quaternion components and radians (per second cubed and squared)."""


def _episode_states(
    model: nn.Module,
    sample: Mapping[str, Any],
    stats: Any,
    calibration: Mapping[str, Any],
    position_source: str,
    device: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One episode's prediction in physical units.

    Returns ``p (2, T, 3)`` metres (centred), ``q (2, T, 4)`` unit xyzw and ``jaw (2, T)``
    radians after the affine calibration and the projection onto the training jaw range.
    """
    from openh_kin.temporal_input import collate_temporal

    b = prepare_batch(collate_temporal([sample]), stats, device)
    o = model(*model_inputs(b))
    if isinstance(o, ReferenceOutput) and position_source == "refined":
        pos = stage_position(model, o, b)
    else:
        pos = o.position
    p = pos[0].double().cpu().numpy() * np.asarray(stats.position_std_m)
    q = o.quat_xyzw[0].double().cpu().numpy()
    alpha, beta = (float(v) for v in calibration["jaw_affine"])
    lo, hi = float(stats.jaw_range_rad[0]), float(stats.jaw_range_rad[1])
    jaw = o.jaw[0].double().cpu().numpy() * float(stats.jaw_std_rad)
    jaw = np.clip(alpha * (jaw + float(stats.jaw_mean_rad)) + beta, lo, hi)
    return p, q, jaw


def _apply_rts(
    rts: Mapping[str, Sequence[float]],
    p: np.ndarray,
    q: np.ndarray,
    jaw: np.ndarray,
    timestamp_s: np.ndarray,
    pair_mask: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant-velocity RTS with the selected ``(q, r)`` of each state, never across a gap."""
    from openh_kin.smoothing import cv_rts_smooth, cv_rts_smooth_quaternion

    pm = pair_mask
    qp, rp = rts["position"]
    qq, rq = rts["quaternion"]
    qa, ra = rts["jaw"]
    return (
        cv_rts_smooth(p, timestamp_s, process_noise=qp, measurement_noise=rp, intervals=pm),
        cv_rts_smooth_quaternion(
            q, timestamp_s, process_noise=qq, measurement_noise=rq, intervals=pm
        ),
        cv_rts_smooth(
            jaw[..., None], timestamp_s, process_noise=qa, measurement_noise=ra, intervals=pm
        )[..., 0],
    )


def select_rts(
    model: nn.Module,
    ds: Any,
    calibration: Mapping[str, Any],
    *,
    position_source: str = "model",
    device: str = "cpu",
) -> dict[str, list[float]]:
    """Validation-selected RTS (``openh_kin.smoothing.select_rts_params``) for ``model``.

    The model's validation predictions (physical units, as :func:`predict_run` writes them)
    against the recorded states on valid frames: position by the translation-calibrated mean
    absolute error (the prediction's centring removed per arm), orientation by the mean
    geodesic angle, jaw by the mean absolute error; grids :data:`RTS_GRIDS`.

    Returns:
        ``{"position": [q, r], "quaternion": [q, r], "jaw": [q, r]}``.
    """
    from openh_kin.quaternion import geodesic_angle
    from openh_kin.smoothing import select_rts_params

    model.eval()
    preds: dict[str, list[np.ndarray]] = {"position": [], "quaternion": [], "jaw": []}
    refs: dict[str, list[np.ndarray]] = {"position": [], "quaternion": [], "jaw": []}
    ts, pms, valid = [], [], []
    with torch.no_grad():
        for i in range(len(ds)):
            s = ds[i]
            p, q, jaw = _episode_states(model, s, ds.stats, calibration, position_source, device)
            # the jaw as (2, T, 1): one coordinate per arm (the smoother reads (..., T, K))
            for k, v in (("position", p), ("quaternion", q), ("jaw", jaw[..., None])):
                preds[k].append(v)
            v = s["state_valid"].numpy().astype(bool)
            refs["position"].append(np.nan_to_num(s["position_m"].double().numpy()))
            qr = s["quat_xyzw"].double().numpy().copy()
            qr[~v] = (0.0, 0.0, 0.0, 1.0)
            refs["quaternion"].append(qr)
            refs["jaw"].append(np.nan_to_num(s["jaw_rad"].double().numpy())[..., None])
            ts.append(s["timestamp_s"].double().numpy())
            pms.append(s["pair_mask"].numpy().astype(bool))
            valid.append(v)

    def pos_score(sm: np.ndarray, ref: np.ndarray, e: int) -> float:
        m = valid[e]
        errs = []
        for a in range(sm.shape[0]):
            if m[a].any():
                r = sm[a][m[a]] - ref[a][m[a]]
                errs.append(np.abs(r - r.mean(axis=0)).mean())
        return float(np.mean(errs)) if errs else 0.0

    def quat_score(sm: np.ndarray, ref: np.ndarray, e: int) -> float:
        m = valid[e]
        return float(geodesic_angle(sm[m], ref[m]).mean()) if m.any() else 0.0

    def jaw_score(sm: np.ndarray, ref: np.ndarray, e: int) -> float:
        m = valid[e]
        return float(np.abs(sm[m] - ref[m]).mean()) if m.any() else 0.0

    out: dict[str, list[float]] = {}
    for k, fn in (("position", pos_score), ("quaternion", quat_score), ("jaw", jaw_score)):
        qg, rg = RTS_GRIDS[k]
        sel = select_rts_params(
            preds[k],
            refs[k],
            ts,
            pms,
            process_noise_grid=qg,
            measurement_noise_grid=rg,
            quaternion=k == "quaternion",
            score=fn,
        )
        out[k] = [sel.process_noise, sel.measurement_noise]
    return out
