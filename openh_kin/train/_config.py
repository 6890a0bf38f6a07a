"""What defines a training run: stage schedules, the run configuration and the data it reads.

Private to :mod:`openh_kin.train`; import these names from :mod:`openh_kin.train.staged`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from openh_kin.errors import ArgumentError
from openh_kin.files import hash_bytes
from openh_kin.train.objectives import (
    LossWeights,
)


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
