"""Staged training of the reference network and prediction from a run (``openh-kin train``).

The paper's protocol (Method, "Training objectives"; Data, "Training and evaluation splits"):

1. Stage 1, the visual network (:func:`openh_kin.train.stage1.train_stage1`), writes
   ``visual.pt`` and the visual store ``visual.h5``; stages 2-4 read ``x`` (2, T, 215),
   ``q^v`` and ``a^v`` through :class:`~openh_kin.dataset.OpenHKinematics`.
2. Stage 2 trains the encoder and the initial heads, stage 3 the position and jaw refinement
   heads (encoder and initial heads frozen), stage 4 the displacement branch and ``λ_p``
   (everything else frozen); objectives in :mod:`openh_kin.train.objectives`.
3. Each stage: a **selection** run on the fold's training groups records the stage's loss on
   the validation groups every ``eval_every`` steps; the duration with the least validation loss
   is selected; a **refit** run on training + validation (statistics of train + val) trains the
   stage for exactly that many steps. The two chains are kept apart: the selection chain starts
   each stage from its own previous stage (train only) and the refit chain from its own, so
   validation never selects a duration for a model that has seen it.
4. After stages 2 and 3, the selection chain's model calibrates on the validation groups the
   position gains ``G_p`` (per coordinate, ``Σ|Δp_k| / Σ|d̄^p_k|`` over validation pairs, in
   ``[0.1, 10]``; they enter ``eq:magnitude``) and the positive affine jaw calibration
   ``a ↦ α a + β`` (radians; least squares, ``α`` > 0, else ``α = 1`` and the mean
   offset). Both go to the refit chain; at inference the calibrated jaw is projected onto the
   training jaw range (``NormStats.jaw_range_rad``).

Checkpoints ``stage<k>.pt`` (schema :data:`TRAIN_CHECKPOINT`) hold both chains' weights, the
configuration, fold, splits checksum, statistics, selected durations, curves and calibration; a
run resumes after its last complete stage. ``train.log.jsonl`` gets one JSON object per logged
step and per validation. Under ``torchrun`` (``torch.distributed`` initialised) each rank
reads its shard of the episodes (the dataset's sampler), gradients are averaged by DDP,
validation sums are all-reduced, and rank 0 alone writes files.

The code lives in private modules, re-exported here (import from this module): configuration
(``_config``), the stage loop (``_loop``), calibration (``_calibration``), checkpoints and the
log (``_checkpoints``), the validation RTS (``_rts``) and prediction (``_predict``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from openh_kin.errors import ArgumentError, OutputExistsError
from openh_kin.files import hash_file
from openh_kin.train._calibration import GAIN_RANGE, _apply_gain, calibrate
from openh_kin.train._checkpoints import (
    LOG_NAME,
    TRAIN_CHECKPOINT,
    _load_checkpoint,
    _log_to,
    _save,
    _stage_path,
)
from openh_kin.train._config import DataSpec, StageSchedule, TrainConfig
from openh_kin.train._config import _stage1_config as _stage1_config  # read by tools
from openh_kin.train._loop import (
    FitResult,
    _barrier,
    _build,
    _dist,
    _is_reference,
    evaluate_stage,
    fit_stage,
    init_distributed,
    set_trainable,
    zero_init,
)
from openh_kin.train._loop import _dataset as _dataset  # read by the tests
from openh_kin.train._predict import load_run, predict_run
from openh_kin.train._rts import RTS_GRIDS, select_rts

__all__ = [
    "GAIN_RANGE",
    "LOG_NAME",
    "RTS_GRIDS",
    "TRAIN_CHECKPOINT",
    "DataSpec",
    "FitResult",
    "RunResult",
    "StageSchedule",
    "TrainConfig",
    "calibrate",
    "evaluate_stage",
    "fit_stage",
    "init_distributed",
    "load_run",
    "predict_run",
    "select_rts",
    "set_trainable",
    "train_run",
    "zero_init",
]


@dataclass
class RunResult:
    """What :func:`train_run` did.

    Attributes:
        out_dir: The run folder.
        checkpoints: ``stage -> checkpoint`` of the stages now complete.
        selected_steps: ``stage -> selected duration``.
        resumed: Stages taken from existing checkpoints.
        calibration: The last calibration.
    """

    out_dir: Path
    checkpoints: dict[int, Path]
    selected_steps: dict[int, int]
    resumed: list[int]
    calibration: dict[str, Any]


def train_run(
    spec: DataSpec,
    out_dir: str | os.PathLike[str],
    config: TrainConfig | None = None,
    *,
    device: str = "cpu",
    force: bool = False,
    progress: bool = True,
) -> RunResult:
    """Run the configured stages of one fold into ``out_dir`` (resuming when possible).

    Without ``force``, existing checkpoints of the same configuration (digest) and splits are
    reused and the run continues after the last complete stage; a checkpoint of another
    configuration is an error. With ``force`` the run starts over and overwrites.

    Raises:
        OutputExistsError: ``out_dir`` holds a checkpoint of another run (without ``force``).
        ArgumentError, FormatError, SplitError: see the messages.
    """
    cfg = config or TrainConfig()
    out = Path(out_dir).expanduser()
    rank, _world = _dist()
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    _barrier()
    log_path = out / LOG_NAME
    if force and rank == 0:
        for k in (2, 3, 4):
            _stage_path(out, k).unlink(missing_ok=True)
        log_path.unlink(missing_ok=True)
    _barrier()
    log = _log_to(log_path)
    resumed: list[int] = []

    # Stage 1 (rank 0 alone; the others wait for the visual store).
    visual = spec.visual or str(out / "visual.h5")
    if 1 in cfg.stages and spec.visual is None:
        done = (out / "visual.pt").exists() and (out / "visual.h5").exists()
        if done and not force:
            resumed.append(1)
        elif rank == 0:
            from openh_kin.train.stage1 import train_stage1

            if spec.features is None:
                raise ArgumentError(
                    "stage 1 needs the backbone feature store (--features), or pass an existing "
                    "visual store (--visual) and leave stage 1 out"
                )
            res1 = train_stage1(
                spec.root,
                spec.cohort,
                spec.fold,
                features=spec.features,
                landmarks=spec.landmarks,
                out_dir=out,
                config=_stage1_config(cfg.stage1),
                splits=spec.splits,
                offsets=spec.offsets,
                retained=spec.retained,
                device=device,
                force=force,
                progress=progress,
            )
            log({"stage": 1, "selected_epochs": res1.selected_epochs, "val": res1.val_curve})
        _barrier()
    if not Path(visual).exists():
        raise ArgumentError(
            f"no visual store at {visual}: run stage 1 (--stages 1 ...) or pass --visual"
        )
    stages = [s for s in cfg.stages if s > 1]
    if not stages:
        return RunResult(out, {}, {}, resumed, {})

    cache = out / "stats"
    common: dict[str, Any] = {"visual": visual, "cache": cache, "progress": progress and rank == 0}
    train_ds = _dataset(spec, "train", window_s=cfg.window_s, **common)
    val_ds = _dataset(spec, "val", stats=train_ds.stats, **common)
    tv_ds = _dataset(spec, "trainval", window_s=cfg.window_s, **common)
    checksum = train_ds.splits_checksum
    inputs = {
        "landmarks": {"path": str(spec.landmarks), "sha256": hash_file(spec.landmarks)},
        "visual": {"path": str(visual), "sha256": hash_file(visual)},
        "splits_checksum": checksum,
    }

    sel = _build(cfg, train_ds.stats, device)
    ref = _build(cfg, tv_ds.stats, device)
    calibration: dict[str, Any] = {"position_gain": [1.0, 1.0, 1.0], "jaw_affine": [1.0, 0.0]}
    checkpoints: dict[int, Path] = {}
    selected: dict[int, int] = {}
    first = stages[0]
    if first > 2:  # continue from an earlier run's checkpoint of stage first - 1
        prev = _stage_path(out, first - 1)
        if not prev.exists():
            raise ArgumentError(f"stage {first} starts from {prev}, which does not exist")
        ck = _load_checkpoint(prev, device)
        sel.load_state_dict(ck["state_select"])
        ref.load_state_dict(ck["state_refit"])
        calibration = dict(ck["calibration"])
        selected.update({int(k): int(v) for k, v in ck["selected_steps"].items()})
    for stage in stages:
        if stage > 2 and not _is_reference(sel):
            log({"stage": stage, "skipped": f"model {cfg.model!r} has no stage-{stage} heads"})
            continue
        path = _stage_path(out, stage)
        digest = cfg.digest(stage)
        if path.exists() and not force:
            ck = _load_checkpoint(path, device)
            if ck.get("digest") != digest or ck.get("splits_checksum") != checksum:
                raise OutputExistsError(
                    f"{path} belongs to another run (configuration or splits differ); pass "
                    "--force to start over or choose another --out"
                )
            sel.load_state_dict(ck["state_select"])
            ref.load_state_dict(ck["state_refit"])
            calibration = dict(ck["calibration"])
            selected[stage] = int(ck["selected_steps"][str(stage)])
            checkpoints[stage] = path
            resumed.append(stage)
            continue
        sched = cfg.schedule(stage)
        kw: dict[str, Any] = {
            "batch_size": cfg.batch_size,
            "seed": cfg.seed,
            "weights": cfg.weights,
            "device": device,
            "log": log,
            "log_every": cfg.log_every,
            "progress": progress,
        }
        res = fit_stage(sel, stage, train_ds, sched, val_ds=val_ds, chain="select", **kw)
        if res.best_state is not None:
            sel.load_state_dict(res.best_state)
        selected[stage] = res.best_step
        refit = fit_stage(
            ref,
            stage,
            tv_ds,
            sched,
            steps=res.best_step,
            ramp_steps=res.ramp_steps,
            chain="refit",
            **kw,
        )
        if stage == 2:
            # "No position refinement" restores the λ_p learned before refinement (both chains)
            for m in (sel, ref):
                snapshot = getattr(m, "snapshot_lambda_p", None)
                if callable(snapshot):
                    snapshot()
        if stage in (2, 3):
            calibration = calibrate(
                sel, val_ds, batch_size=cfg.batch_size, jaw=cfg.jaw_calibration, device=device
            )
            _apply_gain(sel, calibration["position_gain"])
            _apply_gain(ref, calibration["position_gain"])
            if stage == 2 and getattr(sel, "postprocess", "none") == "rts":
                # only stage 2 trains a model without heads, so its calibration is final
                calibration["rts"] = select_rts(sel, val_ds, calibration, device=device)
        if rank == 0:
            log(
                {
                    "stage": stage,
                    "selected_steps": res.best_step,
                    "refit_steps": refit.steps,
                    "validation": res.metrics,
                    "calibration": calibration,
                }
            )
        payload = {
            **TRAIN_CHECKPOINT.header(cfg.to_dict(), inputs),
            "digest": digest,
            "stage": stage,
            "model": cfg.model,
            "config_overrides": dict(cfg.to_dict()["config_overrides"]),
            "data": spec.to_dict() | {"visual": visual},
            "cohort": train_ds.cohort.name,
            "fold": int(spec.fold),
            "splits_checksum": checksum,
            "stats_train": train_ds.stats.to_dict(),
            "stats_trainval": tv_ds.stats.to_dict(),
            "selected_steps": {str(k): v for k, v in selected.items()},
            "curve": res.curve,
            "validation": res.metrics,
            "calibration": calibration,
            "position_source": "model" if stage == 4 else "refined",
            "state_select": {k: v.detach().cpu() for k, v in sel.state_dict().items()},
            "state_refit": {k: v.detach().cpu() for k, v in ref.state_dict().items()},
        }
        if rank == 0:
            _save(path, payload, force=True)
        _barrier()
        checkpoints[stage] = path
    return RunResult(out, checkpoints, selected, resumed, calibration)
