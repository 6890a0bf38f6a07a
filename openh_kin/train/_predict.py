"""Prediction from a trained run (``openh-kin predict``): :func:`load_run`, :func:`predict_run`.

Private to :mod:`openh_kin.train`; import these names from :mod:`openh_kin.train.staged`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from openh_kin.errors import FormatError
from openh_kin.files import hash_file
from openh_kin.models.registry import build_model
from openh_kin.train._checkpoints import _load_checkpoint, _stage_path
from openh_kin.train._config import DataSpec
from openh_kin.train._loop import _dataset, _reference_stats
from openh_kin.train._rts import _apply_rts, _episode_states

# ------------------------------------------------------------------------------ prediction


def load_run(
    run_dir: str | os.PathLike[str], device: str = "cpu"
) -> tuple[nn.Module, dict[str, Any]]:
    """``(refit model, checkpoint)`` of a run's last complete stage.

    Raises:
        FormatError: no checkpoint in ``run_dir``, or one this code cannot read.
    """
    from openh_kin.dataset import NormStats

    out = Path(run_dir).expanduser()
    found = [k for k in (4, 3, 2) if _stage_path(out, k).exists()]
    if not found:
        raise FormatError(f"{out}: no stage checkpoint (stage2.pt ...); run `openh-kin train`")
    path = _stage_path(out, found[0])
    ck = _load_checkpoint(path, device)
    stats = NormStats.from_dict(ck["stats_trainval"], {})
    model = build_model(ck["model"], _reference_stats(stats), dict(ck["config_overrides"]))
    model.load_state_dict(ck["state_refit"])
    model.to(device).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    ck["path"] = str(path)
    ck["norm_stats"] = stats
    return model, ck


def predict_run(
    run_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    split: str = "test",
    root: str | None = None,
    device: str = "cpu",
    force: bool = False,
    progress: bool = True,
    model: str | None = None,
) -> Path:
    """Write the predictions file of ``split`` (``openh_kin.predictions``) from a trained run.

    Whole episodes, physical units: positions in metres (centred; the metrics remove the
    translation), unit quaternions, jaw in radians after the affine calibration and the
    projection onto the training jaw range; models whose ``postprocess`` is ``"rts"`` then get
    the validation-selected RTS of the run (``calibration["rts"]``, :func:`select_rts`).

    Args:
        run_dir: The run folder (``openh-kin train --out``).
        out: The predictions file to write.
        split: ``"test"``, ``"val"``, ``"train"`` or ``"trainval"`` of the run's fold.
        root: Another Open-H root than the run's.
        device: Torch device.
        force: Overwrite ``out``.
        progress: Progress bar.
        model: Another registry entry to build with the run's refit weights, e.g.
            ``"no_reconstruction"`` on a ``"proposed"`` run: the paper's component removal at
            inference "without refitting" (the parameters must match).

    Raises:
        OutputExistsError: ``out`` exists and ``force`` is false.
        FormatError: the run has no readable checkpoint.
    """
    from tqdm import tqdm

    from openh_kin.files import check_output
    from openh_kin.predictions import Prediction, write_predictions

    check_output(out, force)
    net, ck = load_run(run_dir, device)
    name = str(ck["model"])
    if model is not None and model != name:
        alt = build_model(model, _reference_stats(ck["norm_stats"]), dict(ck["config_overrides"]))
        alt.load_state_dict(ck["state_refit"])
        net = alt.to(device).eval()
        name = model
    data = dict(ck["data"])
    if root is not None:
        data["root"] = root
    spec = DataSpec(**data)
    stats = ck["norm_stats"]
    ds = _dataset(spec, split, visual=str(data["visual"]), stats=stats)
    rts = ck["calibration"].get("rts") if getattr(net, "postprocess", "none") == "rts" else None
    if getattr(net, "postprocess", "none") == "rts" and rts is None:
        raise FormatError(
            f"{ck['path']}: model {name!r} needs the validation-selected RTS parameters, which "
            "this checkpoint lacks; retrain it with this version (`openh-kin train --force`)"
        )
    preds = []
    with torch.no_grad():
        for i in tqdm(
            range(len(ds)), desc="predict", unit="ep", disable=None if progress else True
        ):
            s = ds[i]
            p, q, jaw = _episode_states(
                net, s, stats, ck["calibration"], ck["position_source"], device
            )
            ts = s["timestamp_s"].numpy()
            if rts is not None:
                p, q, jaw = _apply_rts(rts, p, q, jaw, ts, s["pair_mask"].numpy().astype(bool))
            preds.append(Prediction(str(s["key"]), ts, p, q, jaw))
    return write_predictions(
        out,
        preds,
        method=name,
        parameters={
            "run": str(Path(run_dir)),
            "stage": int(ck["stage"]),
            "split": split,
            "calibration": ck["calibration"],
            "trained_model": str(ck["model"]),
        },
        inputs={
            "checkpoint": {"path": ck["path"], "sha256": hash_file(ck["path"])},
            "splits_checksum": ck["splits_checksum"],
        },
        force=force,
    )
