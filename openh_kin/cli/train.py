"""``openh-kin train`` and ``openh-kin predict`` over :mod:`openh_kin.train.staged`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from openh_kin.cli._common import Formatter, add_force

__all__ = ["register", "run_predict", "run_train"]

TRAIN_DESCRIPTION = """\
Train the reference reconstruction network (or another model of the registry) on one fold,
in the paper's four stages:

  1  the visual network (needs --features; writes RUN/visual.pt and RUN/visual.h5)
  2  the Transformer encoder and the initial observation and motion heads
  3  the position and jaw refinement heads (encoder frozen)
  4  the displacement magnitude-direction branch and lambda_p

Each stage runs on the fold's training groups with its validation loss recorded every
--eval-every steps; the duration of least validation loss is selected and the stage is refit
on training + validation for that duration. Validation also calibrates the position gains G_p
and the affine jaw calibration. Every stage writes RUN/stage<k>.pt; RUN/train.log.jsonl gets
one JSON object per logged step and validation. Run the same command again to resume after
the last complete stage; --force starts over.

Under torchrun the ranks share the episodes (the dataset's sampler) and train one
DistributedDataParallel model (gloo on CPU, nccl on CUDA); rank 0 writes the files.
"""

TRAIN_EPILOG = """\
examples:
  openh-kin train --root synth --cohort main --fold 1 --landmarks stores/landmarks.h5 \\
      --features stores/features.h5 --out runs/main-fold1
  openh-kin train --root synth --cohort main --fold 1 --landmarks stores/landmarks.h5 \\
      --visual runs/main-fold1/visual.h5 --stages 2 3 4 --epochs 5 --out runs/quick
  torchrun --nproc_per_node=2 -m openh_kin.cli.main train --root synth --cohort main \\
      --fold 1 --landmarks stores/landmarks.h5 --visual stores/visual.h5 --stages 2 \\
      --out runs/ddp
"""

PREDICT_DESCRIPTION = """\
Predict one split of a trained run's fold and write the predictions file (HDF5, schema
openh_kin.predictions) that openh-kin evaluate reads: whole episodes, positions in metres
(centred; the metrics remove translation), unit quaternions, jaw in radians after the
validation-calibrated affine map and the projection onto the training jaw range.
"""

PREDICT_EPILOG = """\
examples:
  openh-kin predict --run runs/main-fold1 --split test --out preds/ours-fold1.h5
  openh-kin evaluate --pred preds/ours-fold1.h5 --root synth --splits synth/splits/main.json \\
      --fold 1 --out results/fold1
"""


def register(subparsers: Any) -> None:
    """Add the ``train`` and ``predict`` subcommands."""
    p = subparsers.add_parser(
        "train",
        help="train the reference network (stages 1-4) on one fold",
        description=TRAIN_DESCRIPTION,
        epilog=TRAIN_EPILOG,
        formatter_class=Formatter,
    )
    add_train_arguments(p)
    p.set_defaults(func=run_train)
    q = subparsers.add_parser(
        "predict",
        help="write a trained run's predictions of one split",
        description=PREDICT_DESCRIPTION,
        epilog=PREDICT_EPILOG,
        formatter_class=Formatter,
    )
    add_predict_arguments(q)
    q.set_defaults(func=run_predict)


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``openh-kin train``."""
    d = p.add_argument_group("data")
    d.add_argument("--root", required=True, help="Open-H root (holds Surgical/)")
    d.add_argument("--cohort", required=True, help="cohort name or cohort JSON file")
    d.add_argument("--fold", required=True, type=int, help="test fold (1..K)")
    d.add_argument("--splits", help="splits file (default: ROOT/splits/COHORT.json)")
    d.add_argument("--offsets", help="offsets file (openh-sync estimate); default released")
    d.add_argument("--retained", help="retained-intervals file (openh-sync review)")
    d.add_argument("--landmarks", required=True, help="landmark store (openh-kin landmarks)")
    d.add_argument("--features", help="backbone feature store (openh-kin features), stage 1")
    d.add_argument("--visual", help="an existing visual store: skips stage 1")
    m = p.add_argument_group("model and schedule")
    m.add_argument("--model", default="proposed", help="model name of the registry")
    m.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="model configuration field (JSON value), e.g. --set d_model=64; repeatable",
    )
    m.add_argument(
        "--stages", type=int, nargs="+", default=[1, 2, 3, 4], help="stages to run, in order"
    )
    m.add_argument("--epochs", type=int, default=20, help="epochs per stage (selection run)")
    m.add_argument("--max-steps", type=int, help="steps per stage instead of --epochs")
    m.add_argument("--eval-every", type=int, help="steps between validations (default: 1 epoch)")
    m.add_argument("--batch-size", type=int, default=4, help="samples per step and rank")
    m.add_argument("--lr", type=float, default=3e-4, help="AdamW learning rate")
    m.add_argument("--window", type=float, help="training windows, seconds (default: episodes)")
    m.add_argument("--seed", type=int, default=0, help="seed of weights and sample order")
    m.add_argument("--stage1-epochs", type=int, default=30, help="stage 1 epochs")
    m.add_argument("--no-jaw-calibration", action="store_true", help="identity jaw map")
    o = p.add_argument_group("run")
    o.add_argument("--out", required=True, type=Path, help="run folder")
    o.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    o.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_force(p)


def add_predict_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``openh-kin predict``."""
    p.add_argument("--run", required=True, type=Path, help="run folder (openh-kin train --out)")
    p.add_argument("--split", default="test", help="train, val, trainval, test or all")
    p.add_argument("--out", required=True, type=Path, help="predictions file (.h5)")
    p.add_argument("--root", help="Open-H root, if it moved since training")
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_force(p)


def _overrides(items: list[str]) -> dict[str, Any]:
    from openh_kin.errors import ArgumentError

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ArgumentError(f"--set {item!r}: write KEY=VALUE, e.g. --set d_model=64")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def run_train(args: argparse.Namespace) -> int:
    """Run ``openh-kin train``; returns the exit status."""
    from openh_kin.train.objectives import LossWeights
    from openh_kin.train.staged import (
        DataSpec,
        StageSchedule,
        TrainConfig,
        init_distributed,
        train_run,
    )

    rank, world = init_distributed(args.device)
    sched = StageSchedule(
        max_steps=args.max_steps, epochs=args.epochs, eval_every=args.eval_every, lr=args.lr
    )
    cfg = TrainConfig(
        model=args.model,
        config_overrides=_overrides(args.set),
        stages=tuple(args.stages),
        schedules={2: sched, 3: sched, 4: sched},
        batch_size=args.batch_size,
        window_s=args.window,
        seed=args.seed,
        weights=LossWeights(),
        jaw_calibration=not args.no_jaw_calibration,
        stage1={"max_epochs": args.stage1_epochs, "seed": args.seed},
    )
    spec = DataSpec(
        root=str(Path(args.root).expanduser()),
        cohort=args.cohort,
        fold=args.fold,
        landmarks=str(Path(args.landmarks).expanduser()),
        splits=args.splits,
        offsets=args.offsets,
        retained=args.retained,
        features=args.features,
        visual=args.visual,
    )
    res = train_run(
        spec, args.out, cfg, device=args.device, force=args.force, progress=not args.no_progress
    )
    if rank == 0:
        done = ", ".join(f"stage {k}: {v} steps" for k, v in sorted(res.selected_steps.items()))
        print(f"run {res.out_dir} (world size {world}): {done or 'nothing trained'}")
        if res.resumed:
            print(f"resumed stages: {', '.join(map(str, res.resumed))}", file=sys.stderr)
    return 0


def run_predict(args: argparse.Namespace) -> int:
    """Run ``openh-kin predict``; returns the exit status."""
    from openh_kin.train.staged import predict_run

    path = predict_run(
        args.run,
        args.out,
        split=args.split,
        root=args.root,
        device=args.device,
        force=args.force,
        progress=not args.no_progress,
    )
    print(path)
    return 0
