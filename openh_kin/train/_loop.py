"""The training loop of one stage: distributed helpers, datasets, trainable parameters, fitting.

:func:`fit_stage` trains one stage of a model in place (a selection run that validates every
``eval_every`` steps and keeps the best state, or a refit for a given number of steps);
:func:`evaluate_stage` gives the stage's validation loss and metrics. Private to
:mod:`openh_kin.train`; import these names from :mod:`openh_kin.train.staged`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from openh_kin.errors import ArgumentError
from openh_kin.models.reference import ReferenceStats
from openh_kin.models.registry import build_model
from openh_kin.train._config import DataSpec, StageSchedule, TrainConfig
from openh_kin.train.objectives import (
    STAGE_MODULES,
    ZERO_INIT,
    LossWeights,
    model_inputs,
    prepare_batch,
    stage_loss,
    validation_sums,
)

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
