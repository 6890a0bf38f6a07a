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
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from openh_kin.errors import ArgumentError, FormatError, OutputExistsError
from openh_kin.files import Schema, atomic_path, hash_bytes, hash_file
from openh_kin.models.reference import ReferenceOutput, ReferenceStats
from openh_kin.models.registry import build_model
from openh_kin.train.objectives import (
    STAGE_MODULES,
    ZERO_INIT,
    LossWeights,
    has_heads,
    model_inputs,
    prepare_batch,
    stage_loss,
    stage_position,
    validation_sums,
)

__all__ = [
    "LOG_NAME",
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
    "set_trainable",
    "train_run",
    "zero_init",
]

TRAIN_CHECKPOINT = Schema("openh_kin.checkpoints.train", 1)
"""Schema of ``stage<k>.pt`` (a ``torch.save`` dict with the provenance header)."""

LOG_NAME = "train.log.jsonl"
"""The run's JSON-lines log."""

GAIN_RANGE = (0.1, 10.0)
"""Bounds of the validation-calibrated position gains ``G_p``."""


# ------------------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class StageSchedule:
    """How long and how one stage trains.

    Attributes:
        max_steps: Steps of the selection run (the longest duration considered); ``None``:
            ``epochs`` epochs of the training groups.
        epochs: Used when ``max_steps`` is ``None``.
        eval_every: Steps between validation losses (candidate durations); ``None``: once per
            epoch.
        lr: AdamW learning rate (constant, so a refit for ``n`` steps repeats the selection
            run's schedule up to ``n``).
        weight_decay: AdamW weight decay.
        ramp_steps: Stage 2's motion terms rise linearly from 0 to full weight over these steps
            (``None``: a third of the selection run).
        grad_clip: Gradient norm clip.
    """

    max_steps: int | None = None
    epochs: int = 20
    eval_every: int | None = None
    lr: float = 3e-4
    weight_decay: float = 1e-4
    ramp_steps: int | None = None
    grad_clip: float = 1.0

    def resolve(self, steps_per_epoch: int) -> tuple[int, int, int]:
        """``(max_steps, eval_every, ramp_steps)`` for ``steps_per_epoch`` batches an epoch."""
        spe = max(int(steps_per_epoch), 1)
        total = int(self.max_steps) if self.max_steps is not None else int(self.epochs) * spe
        if total < 1:
            raise ArgumentError(f"a stage needs at least 1 step, got {total}")
        every = int(self.eval_every) if self.eval_every is not None else spe
        ramp = int(self.ramp_steps) if self.ramp_steps is not None else max(total // 3, 1)
        return total, max(1, min(every, total)), max(ramp, 1)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a run (its digest names the run; a resume must match it).

    Attributes:
        model: Registry name (:data:`openh_kin.models.registry.MODEL_NAMES`).
        config_overrides: Model configuration fields to change.
        stages: Stages to run, in order (a subset of 1-4; later stages need the earlier
            checkpoints).
        schedules: One :class:`StageSchedule` per stage 2, 3, 4.
        batch_size: Samples per step (per rank).
        window_s: Training windows in seconds (``None``: whole episodes); validation and
            prediction always use whole episodes.
        seed: Seed of the weights and the sample order.
        weights: Loss multipliers.
        jaw_calibration: Fit the affine jaw calibration on validation (the paper does on main
            endoscopy); otherwise the identity.
        stage1: Keyword arguments of :class:`openh_kin.train.stage1.Stage1Config`.
        log_every: Steps between training log lines.
    """

    model: str = "proposed"
    config_overrides: Mapping[str, Any] = field(default_factory=dict)
    stages: tuple[int, ...] = (1, 2, 3, 4)
    schedules: Mapping[int, StageSchedule] = field(
        default_factory=lambda: {2: StageSchedule(), 3: StageSchedule(), 4: StageSchedule()}
    )
    batch_size: int = 4
    window_s: float | None = None
    seed: int = 0
    weights: LossWeights = field(default_factory=LossWeights)
    jaw_calibration: bool = True
    stage1: Mapping[str, Any] = field(default_factory=dict)
    log_every: int = 10

    def __post_init__(self) -> None:
        bad = [s for s in self.stages if s not in (1, 2, 3, 4)]
        if bad or not self.stages or list(self.stages) != sorted(set(self.stages)):
            raise ArgumentError(
                f"stages={self.stages}: give increasing stages among 1, 2, 3, 4 (e.g. 1 2 3 4)"
            )
        if self.batch_size < 1:
            raise ArgumentError(f"batch_size={self.batch_size} must be >= 1")

    def schedule(self, stage: int) -> StageSchedule:
        """The schedule of ``stage`` (default :class:`StageSchedule`)."""
        return self.schedules.get(stage, StageSchedule())

    def to_dict(self) -> dict[str, Any]:
        """Plain values (checkpoints, the digest)."""
        return {
            "model": self.model,
            "config_overrides": {
                k: list(v) if isinstance(v, tuple) else v for k, v in self.config_overrides.items()
            },
            "stages": list(self.stages),
            "schedules": {str(k): asdict(v) for k, v in sorted(self.schedules.items())},
            "batch_size": self.batch_size,
            "window_s": self.window_s,
            "seed": self.seed,
            "weights": self.weights.to_dict(),
            "jaw_calibration": self.jaw_calibration,
            "stage1": _stage1_dict(self.stage1),
            "log_every": self.log_every,
        }

    def digest(self, stage: int) -> str:
        """Hash of what stages ``<= stage`` depend on (a resume must match it)."""
        d = self.to_dict()
        d.pop("stages")
        d.pop("log_every")
        d["schedules"] = {k: v for k, v in d["schedules"].items() if int(k) <= stage}
        return hash_bytes(json.dumps(d, sort_keys=True).encode())


def _stage1_dict(d: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(d)
    net = out.get("network")
    if net is not None and hasattr(net, "to_dict"):
        out["network"] = net.to_dict()
    return out


def _stage1_config(d: Mapping[str, Any]) -> Any:
    from openh_kin.models.visual import VisualConfig
    from openh_kin.train.stage1 import Stage1Config

    kw = dict(d)
    net = kw.get("network")
    if isinstance(net, Mapping):
        kw["network"] = VisualConfig(**net)
    return Stage1Config(**kw)


@dataclass(frozen=True)
class DataSpec:
    """Where the run's data come from.

    Attributes:
        root: The Open-H root.
        cohort: Cohort name or file.
        fold: The test fold.
        splits: Splits file (default ``<root>/splits/<cohort>.json``).
        offsets: Offsets file (``openh-sync estimate``) or ``None`` (released pairing).
        retained: Retained-intervals file or ``None``.
        landmarks: The landmark store.
        features: The backbone feature store (stage 1's input; ``None`` with ``visual``).
        visual: An existing visual store (skips stage 1); default the run's ``visual.h5``.
    """

    root: str
    cohort: str
    fold: int
    landmarks: str
    splits: str | None = None
    offsets: str | None = None
    retained: str | None = None
    features: str | None = None
    visual: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain values."""
        return asdict(self)


# ------------------------------------------------------------------------------ distributed


def init_distributed(device: str = "cpu") -> tuple[int, int]:
    """Initialise ``torch.distributed`` under ``torchrun`` (``WORLD_SIZE`` > 1); ``(rank, world)``.

    gloo on CPU, nccl on CUDA. Outside ``torchrun`` (or already initialised) nothing is done.
    """
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1 or not dist.is_available():
        return 0, 1
    backend = "nccl" if device.startswith("cuda") else "gloo"
    dist.init_process_group(backend)
    if device.startswith("cuda"):
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    return dist.get_rank(), dist.get_world_size()


def _dist() -> tuple[int, int]:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _barrier() -> None:
    import torch.distributed as dist

    if _dist()[1] > 1:
        dist.barrier()


def _all_reduce(values: list[float]) -> list[float]:
    import torch.distributed as dist

    if _dist()[1] <= 1:
        return values
    t = torch.tensor(values, dtype=torch.float64)
    dist.all_reduce(t)
    return [float(v) for v in t]


# ------------------------------------------------------------------------------ data


def _dataset(
    spec: DataSpec,
    split: str,
    *,
    visual: str,
    stats: Any = None,
    window_s: float | None = None,
    cache: Path | None = None,
    progress: bool = False,
) -> Any:
    from openh_kin.dataset import OpenHKinematics
    from openh_kin.temporal_input import with_temporal_input

    ds = OpenHKinematics(
        spec.root,
        spec.cohort,
        spec.fold,
        split,
        splits=spec.splits,
        offsets=spec.offsets,
        retained=spec.retained,
        stores=[spec.landmarks, visual],
        window_s=window_s,
        stats=stats,
        stats_cache=cache if cache is not None else False,
        progress=progress,
    )
    return with_temporal_input(ds)


def _loader(ds: Any, batch_size: int, *, shuffle: bool, seed: int, pad: bool = True) -> Any:
    from torch.utils.data import DataLoader

    from openh_kin.temporal_input import collate_temporal

    sampler = ds.batch_sampler(batch_size, shuffle=shuffle, seed=seed, pad=pad)
    return DataLoader(ds, batch_sampler=sampler, collate_fn=collate_temporal, num_workers=0)


def _reference_stats(stats: Any) -> ReferenceStats:
    from types import SimpleNamespace

    names = (
        "q_anchor_xyzw",
        "s_q2",
        "s_dq2",
        "increment_rms_position",
        "increment_rms_jaw",
        "position_std_m",
        "displacement_rms_m",
    )
    # copies: the dataset's arrays may be read-only views
    return ReferenceStats.from_norm_stats(
        SimpleNamespace(**{n: np.array(getattr(stats, n), dtype=np.float64) for n in names})
    )


# ------------------------------------------------------------------------------ model helpers


def set_trainable(model: nn.Module, stage: int) -> list[nn.Parameter]:
    """Freeze everything but ``stage``'s parameters; returns the trainable ones."""
    named = dict(model.named_parameters())
    if not _is_reference(model):
        if stage != 2:
            raise ArgumentError(f"stage {stage} exists only for the reference network")
        prefixes: tuple[str, ...] = ("",)
    else:
        prefixes = STAGE_MODULES[stage]
    out = []
    for name, p in named.items():
        on = any(name == pre or name.startswith(pre + ".") or pre == "" for pre in prefixes)
        p.requires_grad_(on)
        if on:
            out.append(p)
    if not out:
        raise ArgumentError(f"stage {stage}: the model has no parameters to train")
    return out


def _is_reference(model: nn.Module) -> bool:
    return all(hasattr(model, m) for m in STAGE_MODULES[3] + STAGE_MODULES[4])


def zero_init(model: nn.Module) -> None:
    """The refinement and displacement corrections start as the identity (``ZERO_INIT``)."""
    for name in ZERO_INIT:
        mod = getattr(model, name, None)
        if mod is None:
            continue
        last = [m for m in mod.modules() if isinstance(m, nn.Linear)][-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.zero_()


def _train_mode(model: nn.Module, stage: int) -> None:
    model.eval()
    if not _is_reference(model):
        model.train()
        return
    for name in STAGE_MODULES[stage]:
        mod = getattr(model, name, None)
        if isinstance(mod, nn.Module):
            mod.train()


def _build(config: TrainConfig, stats: Any, device: str) -> nn.Module:
    torch.manual_seed(config.seed)
    model = build_model(config.model, _reference_stats(stats), dict(config.config_overrides))
    zero_init(model)
    return model.to(device)


# ------------------------------------------------------------------------------ fitting


@dataclass
class FitResult:
    """One stage run.

    Attributes:
        steps: Steps trained.
        curve: ``(step, validation loss)`` at every evaluation (selection runs).
        best_step: The selected duration (steps); ``steps`` without validation.
        best_state: The model's state at ``best_step`` (selection runs).
        metrics: Validation metrics at ``best_step``.
        ramp_steps: Stage 2's ramp length used.
    """

    steps: int
    curve: list[tuple[int, float]]
    best_step: int
    best_state: dict[str, torch.Tensor] | None
    metrics: dict[str, float]
    ramp_steps: int


def _batches(loader: Any, seed: int) -> Iterator[Any]:
    epoch = 0
    while True:
        sampler = loader.batch_sampler
        if hasattr(sampler, "set_epoch"):
            sampler.set_epoch(epoch)
        n = 0
        for batch in loader:
            n += 1
            yield batch
        if n == 0:
            raise ArgumentError("the training split has no samples on this rank")
        epoch += 1


def evaluate_stage(
    model: nn.Module,
    stage: int,
    ds: Any,
    *,
    batch_size: int,
    weights: LossWeights,
    device: str = "cpu",
) -> dict[str, float]:
    """Validation loss of ``stage`` (``ramp = 1``) and metrics over ``ds`` (all ranks' shards)."""
    model.eval()
    names = ("calibrated_cm", "orientation_deg", "jaw_deg", "path_cm")
    sums = [0.0] * (2 + 2 * len(names))
    with torch.no_grad():
        for batch in _loader(ds, batch_size, shuffle=False, seed=0, pad=False):
            b = prepare_batch(batch, ds.stats, device)
            out = model(*model_inputs(b))
            loss, _ = stage_loss(stage, model, out, b, ds.stats, ramp=1.0, weights=weights)
            w = float(b.valid.sum())
            sums[0] += float(loss) * w
            sums[1] += w
            vs = validation_sums(stage, model, out, b, ds.stats)
            for i, n in enumerate(names):
                sums[2 + 2 * i] += vs[n][0]
                sums[3 + 2 * i] += vs[n][1]
    sums = _all_reduce(sums)
    res = {"loss": sums[0] / max(sums[1], 1.0)}
    for i, n in enumerate(names):
        res[n] = sums[2 + 2 * i] / max(sums[3 + 2 * i], 1.0)
    return res


def fit_stage(
    model: nn.Module,
    stage: int,
    train_ds: Any,
    schedule: StageSchedule,
    *,
    steps: int | None = None,
    ramp_steps: int | None = None,
    val_ds: Any = None,
    batch_size: int = 4,
    seed: int = 0,
    weights: LossWeights | None = None,
    device: str = "cpu",
    log: Callable[[dict[str, Any]], None] | None = None,
    chain: str = "select",
    log_every: int = 10,
    progress: bool = False,
) -> FitResult:
    """Train ``stage`` of ``model`` in place.

    Args:
        model: The model (its other stages' parameters are frozen here).
        stage: 2, 3 or 4.
        train_ds: Training samples (``OpenHKinematics`` with the temporal input).
        schedule: The stage's :class:`StageSchedule`.
        steps: Train exactly this many steps (a refit); default the schedule's ``max_steps``.
        ramp_steps: Stage 2's ramp length (a refit repeats its selection run's); default the
            schedule's.
        val_ds: Validation samples: evaluate every ``eval_every`` steps and keep the best
            state (a selection run).
        batch_size: Samples per step and rank.
        seed: Seed of the sample order.
        weights: Loss multipliers.
        device: Torch device.
        log: Called with every log record (rank 0).
        chain: ``"select"`` or ``"refit"`` (in the log).
        log_every: Steps between training log records.
        progress: Show a progress bar.

    Returns:
        :class:`FitResult`.
    """
    from tqdm import tqdm

    w = weights or LossWeights()
    rank, world = _dist()
    loader = _loader(train_ds, batch_size, shuffle=True, seed=seed + 1000 * stage)
    total, every, ramp_default = schedule.resolve(len(loader.batch_sampler))
    ramp_len = int(ramp_steps) if ramp_steps is not None else ramp_default
    n_steps = total if steps is None else int(steps)
    if n_steps < 1:
        raise ArgumentError(f"stage {stage}: steps={n_steps} must be >= 1")
    params = set_trainable(model, stage)
    opt = torch.optim.AdamW(params, lr=schedule.lr, weight_decay=schedule.weight_decay)
    net: nn.Module = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, find_unused_parameters=not _is_reference(model))
    say = log if (log is not None and rank == 0) else None
    curve: list[tuple[int, float]] = []
    best: tuple[float, int, dict[str, torch.Tensor] | None, dict[str, float]] = (
        math.inf,
        n_steps,
        None,
        {},
    )
    it = _batches(loader, seed)
    bar = tqdm(
        total=n_steps,
        desc=f"stage {stage} ({chain})",
        unit="step",
        disable=None if (progress and rank == 0) else True,
    )
    for step in range(1, n_steps + 1):
        _train_mode(model, stage)
        batch = next(it)
        b = prepare_batch(batch, train_ds.stats, device)
        out = net(*model_inputs(b))
        ramp = min(1.0, step / ramp_len) if stage == 2 else 1.0
        loss, parts = stage_loss(stage, model, out, b, train_ds.stats, ramp=ramp, weights=w)
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        if schedule.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, schedule.grad_clip)
        opt.step()
        bar.update(1)
        bar.set_postfix(loss=f"{parts['loss']:.4g}")
        if say is not None and (step % log_every == 0 or step == n_steps):
            say({"stage": stage, "chain": chain, "step": step, "losses": parts})
        if val_ds is not None and (step % every == 0 or step == n_steps):
            vm = evaluate_stage(
                model, stage, val_ds, batch_size=batch_size, weights=w, device=device
            )
            curve.append((step, vm["loss"]))
            if say is not None:
                say({"stage": stage, "chain": chain, "step": step, "validation": vm})
            if vm["loss"] < best[0]:
                state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                best = (vm["loss"], step, state, vm)
    bar.close()
    for p in model.parameters():
        p.requires_grad_(False)
    model.eval()
    if val_ds is None:
        return FitResult(n_steps, curve, n_steps, None, {}, ramp_len)
    return FitResult(n_steps, curve, best[1], best[2], best[3], ramp_len)


# ------------------------------------------------------------------------------ calibration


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


# ------------------------------------------------------------------------------ checkpoints


def _save(path: Path, payload: Mapping[str, Any], force: bool) -> None:
    with atomic_path(path, force=force) as tmp:
        torch.save(dict(payload), tmp)


def _load_checkpoint(path: Path, device: str = "cpu") -> dict[str, Any]:
    try:
        ck = torch.load(path, map_location=device, weights_only=False)
    except Exception as exc:  # a truncated or foreign file
        raise FormatError(f"{path}: not a readable training checkpoint ({exc})") from exc
    if not isinstance(ck, dict):
        raise FormatError(f"{path}: not a {TRAIN_CHECKPOINT.id} checkpoint")
    TRAIN_CHECKPOINT.check(ck.get("schema"), ck.get("schema_version"), where=str(path))
    return ck


def _stage_path(out: Path, stage: int) -> Path:
    return out / f"stage{stage}.pt"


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


def _log_to(path: Path) -> Callable[[dict[str, Any]], None]:
    def log(record: dict[str, Any]) -> None:
        with path.open("a", encoding="utf-8") as fh:
            fh.write(json.dumps(record, sort_keys=True) + "\n")

    return log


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
        if stage in (2, 3):
            calibration = calibrate(
                sel, val_ds, batch_size=cfg.batch_size, jaw=cfg.jaw_calibration, device=device
            )
            _apply_gain(sel, calibration["position_gain"])
            _apply_gain(ref, calibration["position_gain"])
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
) -> Path:
    """Write the predictions file of ``split`` (``openh_kin.predictions``) from a trained run.

    Whole episodes, physical units: positions in metres (centred; the metrics remove the
    translation), unit quaternions, jaw in radians after the affine calibration and the
    projection onto the training jaw range.

    Raises:
        OutputExistsError: ``out`` exists and ``force`` is false.
        FormatError: the run has no readable checkpoint.
    """
    from tqdm import tqdm

    from openh_kin.files import check_output
    from openh_kin.predictions import Prediction, write_predictions
    from openh_kin.temporal_input import collate_temporal

    check_output(out, force)
    model, ck = load_run(run_dir, device)
    data = dict(ck["data"])
    if root is not None:
        data["root"] = root
    spec = DataSpec(**data)
    stats = ck["norm_stats"]
    ds = _dataset(spec, split, visual=str(data["visual"]), stats=stats)
    alpha, beta = (float(v) for v in ck["calibration"]["jaw_affine"])
    lo, hi = float(stats.jaw_range_rad[0]), float(stats.jaw_range_rad[1])
    preds = []
    with torch.no_grad():
        for i in tqdm(
            range(len(ds)), desc="predict", unit="ep", disable=None if progress else True
        ):
            s = ds[i]
            b = prepare_batch(collate_temporal([s]), stats, device)
            o = model(*model_inputs(b))
            if isinstance(o, ReferenceOutput) and ck["position_source"] == "refined":
                pos = stage_position(model, o, b)
            else:
                pos = o.position
            p = pos[0].double().cpu().numpy() * np.asarray(stats.position_std_m)
            q = o.quat_xyzw[0].double().cpu().numpy()
            jaw = o.jaw[0].double().cpu().numpy() * float(stats.jaw_std_rad)
            jaw = np.clip(alpha * (jaw + float(stats.jaw_mean_rad)) + beta, lo, hi)
            preds.append(Prediction(str(s["key"]), s["timestamp_s"].numpy(), p, q, jaw))
    return write_predictions(
        out,
        preds,
        method=str(ck["model"]),
        parameters={
            "run": str(Path(run_dir)),
            "stage": int(ck["stage"]),
            "split": split,
            "calibration": ck["calibration"],
        },
        inputs={
            "checkpoint": {"path": ck["path"], "sha256": hash_file(ck["path"])},
            "splits_checksum": ck["splits_checksum"],
        },
        force=force,
    )
