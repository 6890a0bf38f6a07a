"""Validation calibration after stages 2 and 3: position gains ``G_p`` and the affine jaw map.

Private to :mod:`openh_kin.train`; import these names from :mod:`openh_kin.train.staged`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from openh_kin.train._loop import _all_reduce, _loader
from openh_kin.train.objectives import (
    has_heads,
    model_inputs,
    prepare_batch,
)

GAIN_RANGE = (0.1, 10.0)
"""Bounds of the validation-calibrated position gains ``G_p``."""


def calibrate(
    model: nn.Module,
    ds: Any,
    *,
    batch_size: int = 4,
    jaw: bool = True,
    device: str = "cpu",
) -> dict[str, Any]:
    """Validation calibration: position gains ``G_p`` and the affine jaw map (module docstring).

    Returns:
        ``{"position_gain": [3 floats], "jaw_affine": [α, β]}`` (``α`` > 0, radians).
    """
    model.eval()
    sums = [0.0] * 3 + [0.0] * 3 + [0.0] * 6  # |Δ|, |d̄|, jaw: n, Σx, Σy, Σxx, Σxy, Σyy
    with torch.no_grad():
        for batch in _loader(ds, batch_size, shuffle=False, seed=0, pad=False):
            b = prepare_batch(batch, ds.stats, device)
            out = model(*model_inputs(b))
            pm = b.pairs[..., None]
            if has_heads(out):
                d_true = (b.position[..., 1:, :] - b.position[..., :-1, :]).abs()
                d_bar = out.incr_position_refined.abs()
                for k in range(3):
                    sums[k] += float((d_true[..., k] * pm[..., 0]).sum())
                    sums[3 + k] += float((d_bar[..., k] * pm[..., 0]).sum())
            std, mean = float(ds.stats.jaw_std_rad), float(ds.stats.jaw_mean_rad)
            x = out.jaw.double()[b.valid] * std + mean
            y = b.jaw.double()[b.valid] * std + mean
            sums[6] += float(x.numel())
            sums[7] += float(x.sum())
            sums[8] += float(y.sum())
            sums[9] += float((x * x).sum())
            sums[10] += float((x * y).sum())
            sums[11] += float((y * y).sum())
    sums = _all_reduce(sums)
    gain = [
        float(np.clip(sums[k] / sums[3 + k], *GAIN_RANGE)) if sums[3 + k] > 0 else 1.0
        for k in range(3)
    ]
    alpha, beta = 1.0, 0.0
    n = sums[6]
    if jaw and n > 1:
        mx, my = sums[7] / n, sums[8] / n
        vxx = sums[9] / n - mx * mx
        vxy = sums[10] / n - mx * my
        if vxx > 1e-12 and vxy / vxx > 1e-3:
            alpha = vxy / vxx
            beta = my - alpha * mx
        else:
            beta = my - mx
    return {"position_gain": gain, "jaw_affine": [float(alpha), float(beta)]}


def _apply_gain(model: nn.Module, gain: Sequence[float]) -> None:
    buf = getattr(model, "stat_position_gain", None)
    if isinstance(buf, torch.Tensor):
        with torch.no_grad():
            buf.copy_(torch.as_tensor(gain, dtype=buf.dtype))
