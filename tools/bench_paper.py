"""The paper's Tables 2 and 3 and Fig. 4 (d-f) on a synthetic main cohort, models trained alike.

1. A synthetic main cohort (:func:`openh_kin.synth.make_cohort`, the paper's setting
   proportions, recording gaps, released pairing exact: ``offset_range=(0, 0)``) and its
   splits (:func:`openh_kin.splits.make_splits`, seed ``--seed``).
2. The landmark and descriptor store from the classical segmenter with rendered depth
   (:func:`openh_kin.perception.run_landmarks`) and the ``pixels`` feature store
   (:func:`openh_kin.features.extract_features`).
3. Per fold, stage 1 once (:func:`openh_kin.train.stage1.train_stage1`); its visual store is
   shared by every model.
4. Per fold and model, stages 2-4 through :func:`openh_kin.train.staged.train_run` (the same
   function as ``openh-kin train --model NAME``: duration selected on validation, refit on
   train + val) and :func:`~openh_kin.train.staged.predict_run` on the test fold (as
   ``openh-kin predict``); wall and process CPU seconds per model are printed and recorded.
5. :func:`openh_kin.evaluate.evaluate_fold` scores every model's predictions; the output folder
   gets, per fold, the full evaluation (``tables.md``, ``episodes.csv``, ``summary.csv``,
   ``summary.json``), ``table2.md`` / ``table3.md`` (the paper's ``tab:main`` and
   ``tab:ablation`` rows, state columns of :data:`openh_kin.report.STATE_COLUMNS`, bold best),
   the Fig. 4-style paired plots (:func:`openh_kin.plots.plot_paired_errors`: the proposed
   model against direct regression + RTS, as in the paper, and against the Transformer
   encoder) and ``ordering.md`` (whether the paper's ordering holds, with the numbers).
   With several folds, ``all/`` holds the same tables over the pooled test episodes.

Everything under ``--work`` is reused when present (the cohort if its settings match,
stores, stage 1, trained runs, predictions); ``--force`` retrains the models.

    python tools/bench_paper.py --work bench-paper --episodes 300 --folds 1 2 3
    python tools/bench_paper.py --work bench-paper --episodes 120 --frames 60 100 --max-steps 300
    python tools/bench_paper.py --work bench-paper --models proposed transformer direct_rts

The printed report is also written to ``<out>/report.md``; ``<out>/bench.json`` holds the
settings, the per-model times and the table values.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

COHORT = "main"

LABELS: dict[str, str] = {
    "proposed": "Proposed",
    "transformer": "Transformer encoder, 4 blocks",
    "mstcn": "MS-TCN",
    "patchtst": "PatchTST",
    "gru": "GRU, 2 layers",
    "lstm": "LSTM, 2 layers",
    "tcn": "Dilated TCN",
    "direct": "Direct state regression",
    "direct_rts": "Direct regression + RTS",
    "uniform_weights": "Uniform weights",
    "no_refinement": "Neither refinement",
    "no_position_refinement": "No position refinement",
    "no_jaw_refinement": "No jaw refinement",
    "no_reconstruction": "Without reconstruction",
}
"""Registry name -> the paper's row label."""

TABLE2: tuple[str, ...] = ("mstcn", "patchtst", "transformer", "proposed")
"""Rows of ``tab:main`` (instrument-state reconstruction; LiveMAE is not in the registry)."""

TABLE3: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Alternative temporal regressors", ("gru", "lstm", "tcn", "mstcn", "patchtst", "transformer")),
    ("Training before position and jaw refinement", ("direct", "direct_rts", "uniform_weights")),
    (
        "Component removal",
        (
            "no_refinement",
            "no_position_refinement",
            "no_jaw_refinement",
            "no_reconstruction",
            "proposed",
        ),
    ),
)
"""Panels and rows of ``tab:ablation``."""

PAIRED_METRICS: tuple[str, ...] = ("calibrated_cm", "orientation_deg", "path_cm")
"""The Fig. 4 (d-f) metrics."""


@dataclass(frozen=True)
class BenchConfig:
    """Settings of one benchmark run.

    Attributes:
        work: Cache folder (cohort, stores, stage 1, runs, predictions).
        out: Output folder (tables, plots, report); default ``<work>/results``.
        episodes: Synthetic main-cohort episodes.
        frames: ``(lo, hi)`` frames per episode.
        fps: Frame rate of the synthetic recordings (``None``: the generator's).
        resolution: ``(width, height)`` of the synthetic video.
        image_size: ``(height, width)`` the ``pixels`` backbone resizes to.
        patch_size: Patch size of the ``pixels`` backbone.
        folds: Test folds to run.
        models: Registry names, in table order.
        seed: Cohort, splits and training seed.
        stage1_epochs: Stage 1's longest duration (selected on validation).
        stage1_options: Other :class:`~openh_kin.train.stage1.Stage1Config` fields (``network``:
            a dict of :class:`~openh_kin.models.visual.VisualConfig` fields); ``{}``: defaults.
        max_steps: Selection steps per stage 2-4 (``None``: ``epochs``).
        epochs: Epochs per stage when ``max_steps`` is ``None``.
        eval_every: Steps between validations (candidate durations).
        batch_size: Episodes per step.
        lr: AdamW learning rate of stages 2-4.
        model_overrides: Configuration overrides per model (``{}``: paper sizes).
        workers: Rendering processes of the synthetic cohort.
        segmentation: Also train the MS-TCN classifier and score mAP.
        plots: Write the paired plots.
        force: Retrain and repredict every model (stores and stage 1 are kept).
        progress: Progress bars.
        threads: torch intra-op threads of this process (``0``: torch's default). One thread
            per process is the efficient setting on a shared CPU; run two processes with
            disjoint ``--models`` for two cores (everything under ``work`` is reused).
    """

    work: str
    out: str | None = None
    episodes: int = 300
    frames: tuple[int, int] = (90, 150)
    fps: float | None = None
    resolution: tuple[int, int] = (96, 54)
    image_size: tuple[int, int] = (48, 80)
    patch_size: int = 8
    folds: tuple[int, ...] = (1,)
    models: tuple[str, ...] = ()
    seed: int = 0
    stage1_epochs: int = 8
    stage1_options: Mapping[str, Any] = field(default_factory=dict)
    max_steps: int | None = 300
    epochs: int = 20
    eval_every: int | None = 50
    batch_size: int = 4
    lr: float = 3e-4
    model_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    workers: int = 2
    segmentation: bool = False
    plots: bool = True
    force: bool = False
    progress: bool = True
    threads: int = 1

    def data_key(self) -> dict[str, Any]:
        """What the synthetic cohort and its stores depend on."""
        return {
            "episodes": self.episodes,
            "frames": list(self.frames),
            "fps": self.fps,
            "resolution": list(self.resolution),
            "image_size": list(self.image_size),
            "patch_size": self.patch_size,
            "seed": self.seed,
        }


@dataclass
class ModelTiming:
    """Wall and process CPU seconds of one model on one fold (train and predict)."""

    model: str
    fold: int
    train_wall_s: float
    train_cpu_s: float
    predict_wall_s: float
    predict_cpu_s: float
    reused: bool


@dataclass
class BenchResult:
    """What :func:`run_bench` did.

    Attributes:
        out: The output folder.
        report: The Markdown report (also ``<out>/report.md``).
        timings: One :class:`ModelTiming` per model and fold.
        phases: ``phase -> (wall s, cpu s)`` of the data phases.
        tables: ``fold ("1", ..., "all") -> method -> metric -> value``.
        ordering: ``fold -> list of (claim, holds, detail)``.
        files: Files written under ``out``.
    """

    out: Path
    report: str = ""
    timings: list[ModelTiming] = field(default_factory=list)
    phases: dict[str, tuple[float, float]] = field(default_factory=dict)
    tables: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    ordering: dict[str, list[tuple[str, bool | None, str]]] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)


def _cpu_s() -> float:
    """Process CPU seconds (user + system, all threads) of this process and its children."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime


class _Clock:
    def __enter__(self) -> _Clock:
        self.w0, self.c0 = time.perf_counter(), _cpu_s()
        self.wall = self.cpu = 0.0
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.w0
        self.cpu = _cpu_s() - self.c0


# ---------------------------------------------------------------------- data
def prepare_data(cfg: BenchConfig, say: Callable[[str], None]) -> dict[str, Any]:
    """Cohort, splits, landmark store and feature store under ``cfg.work`` (reused if present).

    Returns:
        ``{"root", "splits", "landmarks", "features", "phases"}`` (paths; phase times).

    Raises:
        OutputExistsError: ``work`` holds a cohort made with other settings.
    """
    from openh_kin.errors import OutputExistsError
    from openh_kin.features import extract_features
    from openh_kin.files import Schema, read_json
    from openh_kin.perception import run_landmarks
    from openh_kin.splits import make_splits
    from openh_kin.synth import make_cohort

    work = Path(cfg.work)
    root = work / "root"
    stamp = work / "bench_data.json"
    schema = Schema("openh_kin.bench_paper_data", 1)
    splits = root / "splits" / f"{COHORT}.json"
    phases: dict[str, tuple[float, float]] = {}
    if stamp.is_file():
        old = read_json(stamp)
        if old.get("parameters") != cfg.data_key():
            raise OutputExistsError(
                f"{work} holds a benchmark cohort made with other settings ({stamp}: "
                f"{old.get('parameters')}); choose another --work or delete it"
            )
    with _Clock() as c:
        if not splits.is_file():
            work.mkdir(parents=True, exist_ok=True)
            make_cohort(
                root,
                COHORT,
                episodes=cfg.episodes,
                seed=cfg.seed,
                resolution=cfg.resolution,
                fps=cfg.fps,
                codec="libx264",
                episode_frames=cfg.frames,
                offset_range=(0, 0),
                workers=cfg.workers,
                force=True,
                progress=cfg.progress,
            )
            make_splits(root, COHORT, seed=cfg.seed).save(splits, force=True)
            schema.write_json(
                stamp,
                {"note": "tools/bench_paper.py cohort"},
                parameters=cfg.data_key(),
                force=True,
            )
            say(f"cohort: generated {cfg.episodes} episodes under {root}")
        else:
            say(f"cohort: reused {root}")
    phases["cohort"] = (c.wall, c.cpu)
    lm = work / "landmarks.h5"
    lm_done = work / "bench_landmarks.json"
    with _Clock() as c:
        # a complete store is not reopened for writing: other bench processes may be reading it
        if not (lm.is_file() and lm_done.is_file()):
            run_landmarks(
                root,
                COHORT,
                lm,
                segmenter="classical",
                depth="gt",
                resume=True,
                progress=cfg.progress,
            )
            Schema("openh_kin.bench_paper_landmarks", 1).write_json(
                lm_done,
                {"note": "tools/bench_paper.py landmark store complete"},
                parameters=cfg.data_key(),
                force=True,
            )
    phases["landmarks"] = (c.wall, c.cpu)
    ft = work / "features.h5"
    with _Clock() as c:
        if not ft.is_file():
            extract_features(
                root,
                COHORT,
                ft,
                backbone="pixels",
                image_size=cfg.image_size,
                patch_size=cfg.patch_size,
                resume=True,
                progress=cfg.progress,
            )
    phases["features"] = (c.wall, c.cpu)
    return {"root": root, "splits": splits, "landmarks": lm, "features": ft, "phases": phases}


def run_stage1(cfg: BenchConfig, data: Mapping[str, Any], fold: int) -> tuple[Path, float, float]:
    """Stage 1 of ``fold`` once (reused when its store exists); ``(visual.h5, wall s, cpu s)``."""
    from openh_kin.errors import OutputExistsError
    from openh_kin.files import Schema, read_json
    from openh_kin.train.stage1 import train_stage1
    from openh_kin.train.staged import _stage1_config

    out = Path(cfg.work) / f"fold{fold}" / "stage1"
    store = out / "visual.h5"
    stamp = out / "bench_stage1.json"
    settings = {**cfg.stage1_options, "max_epochs": cfg.stage1_epochs, "seed": cfg.seed}
    if stamp.is_file() and read_json(stamp).get("parameters") != settings:
        raise OutputExistsError(
            f"{out} holds a stage 1 trained with other settings ({stamp}); choose another "
            "--work or delete that folder"
        )
    with _Clock() as c:
        if not (store.is_file() and (out / "visual.pt").is_file()):
            train_stage1(
                data["root"],
                COHORT,
                fold,
                features=data["features"],
                landmarks=data["landmarks"],
                out_dir=out,
                config=_stage1_config(settings),
                splits=data["splits"],
                force=True,
                progress=cfg.progress,
            )
            Schema("openh_kin.bench_paper_stage1", 1).write_json(
                stamp, {"note": "tools/bench_paper.py stage 1"}, parameters=settings, force=True
            )
    return store, c.wall, c.cpu


def train_model(
    cfg: BenchConfig, data: Mapping[str, Any], fold: int, visual: Path, model: str
) -> tuple[Path, ModelTiming]:
    """Stages 2-4 of ``model`` and its test predictions; ``(predictions file, timing)``."""
    from openh_kin.models.registry import MODEL_SPECS
    from openh_kin.train.staged import DataSpec, StageSchedule, TrainConfig, predict_run, train_run

    base = Path(cfg.work) / f"fold{fold}"
    run_dir = base / "runs" / model
    pred = base / "preds" / f"{model}.h5"
    pred.parent.mkdir(parents=True, exist_ok=True)
    spec = DataSpec(
        root=str(data["root"]),
        cohort=COHORT,
        fold=fold,
        landmarks=str(data["landmarks"]),
        splits=str(data["splits"]),
        visual=str(visual),
    )
    sched = StageSchedule(
        max_steps=cfg.max_steps, epochs=cfg.epochs, eval_every=cfg.eval_every, lr=cfg.lr
    )
    tc = TrainConfig(
        model=model,
        config_overrides=dict(cfg.model_overrides.get(model, {})),
        stages=(2, 3, 4),
        schedules={2: sched, 3: sched, 4: sched},
        batch_size=cfg.batch_size,
        seed=cfg.seed,
    )
    removal = MODEL_SPECS[model].inference_removal
    if removal:  # the paper's component removal: the proposed checkpoint, not refitted
        run_dir = base / "runs" / "proposed"
        tc = replace(
            tc, model="proposed", config_overrides=dict(cfg.model_overrides.get("proposed", {}))
        )
    with _Clock() as ct:
        # resumes from the run's checkpoints when their configuration matches (else refuses)
        rr = train_run(spec, run_dir, tc, force=cfg.force and not removal, progress=cfg.progress)
    reused = removal or (bool(rr.checkpoints) and set(rr.checkpoints) <= set(rr.resumed))
    with _Clock() as cp:
        predict_run(run_dir, pred, split="test", force=True, progress=cfg.progress, model=model)
    return pred, ModelTiming(model, fold, ct.wall, ct.cpu, cp.wall, cp.cpu, reused)


# ---------------------------------------------------------------------- tables
def _cell(v: float, dec: int, best: float | None) -> str:
    if not math.isfinite(v):
        return "n/a"
    s = f"{v:.{dec}f}"
    if best is not None and round(v, dec) == round(best, dec):
        s = f"**{s}**"
    return s


def state_table(
    values: Mapping[str, Mapping[str, float]],
    panels: Sequence[tuple[str, Sequence[str]]],
    title: str,
) -> str:
    """Markdown of the paper's state columns for ``panels`` of rows (registry names).

    Rows absent from ``values`` are left out; the lowest value per column is bold.
    """
    from openh_kin.report import STATE_COLUMNS

    rows = [m for _, ms in panels for m in ms if m in values]
    best = {
        metric: min(
            (values[m][metric] for m in rows if math.isfinite(values[m][metric])), default=None
        )
        for metric, *_ in STATE_COLUMNS
    }
    head = ["Method"] + [f"{h} ↓" for _, h, _, _ in STATE_COLUMNS]
    out = [
        f"### {title}",
        "",
        "| " + " | ".join(head) + " |",
        "| " + " | ".join([""] + [u for _, _, u, _ in STATE_COLUMNS]) + " |",
        "|---|" + "---:|" * len(STATE_COLUMNS),
    ]
    for panel, ms in panels:
        present = [m for m in ms if m in values]
        if not present:
            continue
        if panel:
            out.append(f"| *{panel}* |" + " |" * len(STATE_COLUMNS))
        for m in present:
            cells = [
                _cell(values[m][metric], dec, best[metric] if len(rows) > 1 else None)
                for metric, _, _, dec in STATE_COLUMNS
            ]
            out.append(f"| {LABELS.get(m, m)} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def ordering_checks(
    values: Mapping[str, Mapping[str, float]],
) -> list[tuple[str, bool | None, str]]:
    """The paper's ordering claims on path-length MAE and calibrated position MAE.

    ``(claim, holds, numbers)``; ``holds`` is ``None`` when a model of the claim was not run.
    "Far worse" is read as at least twice the proposed model's path MAE (the paper: 30x).
    """
    out: list[tuple[str, bool | None, str]] = []
    p = values.get("proposed")
    for other in ("transformer", "direct_rts"):
        for metric in ("path_cm", "calibrated_cm"):
            claim = f"proposed < {other} on {metric}"
            o = values.get(other)
            if p is None or o is None:
                out.append((claim, None, "not run"))
                continue
            a, b = p[metric], o[metric]
            out.append(
                (claim, bool(a < b), f"{a:.4f} vs {b:.4f} ({b / a:.2f}x)" if a else f"{a} vs {b}")
            )
    o = values.get("no_reconstruction")
    claim = "no_reconstruction far worse on path_cm (>= 2x proposed)"
    if p is None or o is None:
        out.append((claim, None, "not run"))
    else:
        a, b = p["path_cm"], o["path_cm"]
        out.append(
            (claim, bool(b >= 2 * a), f"{b:.4f} vs {a:.4f} ({b / a:.2f}x)" if a else f"{b} vs {a}")
        )
    return out


def _ordering_md(checks: Sequence[tuple[str, bool | None, str]], title: str) -> str:
    out = [f"### {title}", "", "| claim | holds | values (cm) |", "|---|---|---|"]
    for claim, holds, detail in checks:
        mark = "not run" if holds is None else ("yes" if holds else "**no**")
        out.append(f"| {claim} | {mark} | {detail} |")
    return "\n".join(out) + "\n"


def _write_plots(report: Any, folder: Path, models: Sequence[str]) -> list[Path]:
    from openh_kin.plots import plot_paired_errors

    written: list[Path] = []
    if "proposed" not in report.methods:
        return written
    folder.mkdir(parents=True, exist_ok=True)
    for base in ("direct_rts", "transformer"):
        if base not in report.methods:
            continue
        for metric in PAIRED_METRICS:
            path = folder / f"paired_{metric}_proposed_vs_{base}.png"
            written.append(plot_paired_errors(report, metric, base, "proposed", path, force=True))
    return written


# ---------------------------------------------------------------------- main
def run_bench(cfg: BenchConfig, *, echo: Callable[[str], None] | None = None) -> BenchResult:
    """Run the benchmark (module docstring) and write its outputs.

    Raises:
        ArgumentError: an unknown model or fold.
    """
    from openh_kin.errors import ArgumentError
    from openh_kin.evaluate import evaluate, evaluate_fold
    from openh_kin.files import Schema, atomic_write_text
    from openh_kin.models.registry import MODEL_NAMES

    say = echo or (lambda line: print(line, flush=True))
    if cfg.threads > 0:
        import torch

        torch.set_num_threads(cfg.threads)
    models = tuple(cfg.models) or tuple(MODEL_NAMES)
    bad = [m for m in models if m not in MODEL_NAMES]
    if bad:
        raise ArgumentError(f"models {bad} are not in the registry; choose among {MODEL_NAMES}")
    if "proposed" in models:  # the inference-time removals reuse its checkpoint
        models = ("proposed", *(m for m in models if m != "proposed"))
    out = Path(cfg.out) if cfg.out else Path(cfg.work) / "results"
    res = BenchResult(out=out)
    data = prepare_data(cfg, say)
    res.phases.update(data["phases"])
    from openh_kin.splits import load_splits

    sp = load_splits(data["splits"])
    bad_folds = [k for k in cfg.folds if k not in range(1, sp.n_folds + 1)]
    if bad_folds:
        raise ArgumentError(f"folds {bad_folds}: the splits have folds 1..{sp.n_folds}")
    md: list[str] = []
    pooled_refs: list[Any] = []
    pooled: dict[str, list[Any]] = {m: [] for m in models}
    pooled_groups: list[str] = []
    thresholds: list[float] = []
    for fold in cfg.folds:
        visual, w1, c1 = run_stage1(cfg, data, fold)
        res.phases[f"stage1 fold {fold}"] = (w1, c1)
        say(f"fold {fold}: stage 1 {w1:.1f} s wall, {c1:.1f} s CPU")
        preds: list[Path] = []
        for model in models:
            pred, t = train_model(cfg, data, fold, visual, model)
            res.timings.append(t)
            preds.append(pred)
            say(
                f"fold {fold}: {model}: train {t.train_wall_s:.1f} s wall / {t.train_cpu_s:.1f} s "
                f"CPU, predict {t.predict_wall_s:.1f} s / {t.predict_cpu_s:.1f} s"
                + (" (reused)" if t.reused else "")
            )
        ev = evaluate_fold(
            data["root"],
            [str(p) for p in preds],
            splits=data["splits"],
            fold=fold,
            segmentation=cfg.segmentation,
            progress=cfg.progress,
        )
        fdir = out / f"fold{fold}"
        res.files += list(ev.write(fdir, force=True).values())
        values = {n: m.summary() for n, m in ev.report.methods.items()}
        res.tables[str(fold)] = values
        res.ordering[str(fold)] = ordering_checks(values)
        t2 = state_table(values, (("", TABLE2),), f"Table 2 (tab:main), fold {fold}")
        t3 = state_table(values, TABLE3, f"Table 3 (tab:ablation), fold {fold}")
        om = _ordering_md(res.ordering[str(fold)], f"Ordering, fold {fold}")
        for name, text in (("table2.md", t2), ("table3.md", t3), ("ordering.md", om)):
            atomic_write_text(fdir / name, text, force=True)
            res.files.append(fdir / name)
        md += [t2, t3, om]
        if cfg.plots:
            res.files += _write_plots(ev.report, fdir / "plots", models)
        pooled_refs += ev.references
        for m in models:
            pooled[m] += ev.methods[m]
        pooled_groups += list(ev.report.groups)
        thresholds.append(float(ev.report.parameters.get("jaw_threshold_rad", math.nan)))
    if len(cfg.folds) > 1:
        # state metrics and path do not depend on the closure threshold; closures use the mean
        thr = float(sum(thresholds) / len(thresholds))
        rep = evaluate(pooled_refs, pooled, thr, groups=pooled_groups)
        values = {n: m.summary() for n, m in rep.methods.items()}
        res.tables["all"] = values
        res.ordering["all"] = ordering_checks(values)
        adir = out / "all"
        folds_s = ", ".join(str(k) for k in cfg.folds)
        t2 = state_table(values, (("", TABLE2),), f"Table 2 (tab:main), folds {folds_s} pooled")
        t3 = state_table(values, TABLE3, f"Table 3 (tab:ablation), folds {folds_s} pooled")
        om = _ordering_md(res.ordering["all"], f"Ordering, folds {folds_s} pooled")
        for name, text in (("table2.md", t2), ("table3.md", t3), ("ordering.md", om)):
            atomic_write_text(adir / name, text, force=True)
            res.files.append(adir / name)
        md += [t2, t3, om]
        if cfg.plots:
            res.files += _write_plots(rep, adir / "plots", models)
    res.report = _render(cfg, models, res, md)
    atomic_write_text(out / "report.md", res.report, force=True)
    Schema("openh_kin.bench_paper", 1).write_json(
        out / "bench.json",
        {
            "timings": [asdict(t) for t in res.timings],
            "phases": {k: {"wall_s": w, "cpu_s": c} for k, (w, c) in res.phases.items()},
            "tables": {
                k: {
                    m: {x: (y if math.isfinite(y) else None) for x, y in v.items()}
                    for m, v in t.items()
                }
                for k, t in res.tables.items()
            },
            "ordering": {k: [list(x) for x in v] for k, v in res.ordering.items()},
        },
        parameters=_config_dict(cfg) | {"models": list(models)},
        force=True,
    )
    res.files += [out / "report.md", out / "bench.json"]
    for line in res.report.splitlines():
        say(line)
    return res


def _config_dict(cfg: BenchConfig) -> dict[str, Any]:
    d = asdict(cfg)
    for k in ("frames", "resolution", "image_size", "folds", "models"):
        d[k] = list(d[k])
    d["model_overrides"] = {k: dict(v) for k, v in cfg.model_overrides.items()}
    d["stage1_options"] = dict(cfg.stage1_options)
    return d


def _render(cfg: BenchConfig, models: Sequence[str], res: BenchResult, tables: list[str]) -> str:
    lines = [
        "## Paper benchmark (synthetic)",
        "",
        f"Synthetic main cohort: {cfg.episodes} episodes of {cfg.frames[0]}-{cfg.frames[1]} "
        f"frames, video {cfg.resolution[0]}x{cfg.resolution[1]} H.264, seed {cfg.seed}; "
        f"classical-segmenter landmarks, `pixels` {cfg.image_size[0]}x{cfg.image_size[1]} "
        f"patch {cfg.patch_size}; folds {', '.join(str(k) for k in cfg.folds)}; stage 1 up to "
        f"{cfg.stage1_epochs} epochs"
        + (
            f" ({json.dumps(dict(cfg.stage1_options), sort_keys=True)})"
            if cfg.stage1_options
            else ""
        )
        + "; stages 2-4 up to "
        + (f"{cfg.max_steps} steps" if cfg.max_steps is not None else f"{cfg.epochs} epochs")
        + f" each (validation every {cfg.eval_every or 'epoch'}), batch {cfg.batch_size}, "
        f"lr {cfg.lr:g}; torch threads {cfg.threads or 'default'}; models: {', '.join(models)}.",
        "",
        "| phase | wall s | CPU s |",
        "|---|---:|---:|",
    ]
    for k, (w, c) in res.phases.items():
        lines.append(f"| {k} | {w:.1f} | {c:.1f} |")
    lines += [
        "",
        "| fold | model | train wall s | train CPU s | predict wall s | predict CPU s |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for t in res.timings:
        r = " (reused)" if t.reused else ""
        lines.append(
            f"| {t.fold} | {t.model}{r} | {t.train_wall_s:.1f} | {t.train_cpu_s:.1f} | "
            f"{t.predict_wall_s:.1f} | {t.predict_cpu_s:.1f} |"
        )
    lines.append("")
    return "\n".join(lines) + "\n" + "\n".join(tables)


def _pair(text: str) -> tuple[int, int]:
    a, b = (int(v) for v in text.lower().replace("x", " ").split())
    return a, b


def parse_args(argv: Sequence[str] | None = None) -> BenchConfig:
    """The command line as a :class:`BenchConfig`."""
    d = BenchConfig(work="")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--work", required=True, help="cache folder (cohort, stores, runs)")
    ap.add_argument("--out", default=None, help="output folder (default <work>/results)")
    ap.add_argument("--episodes", type=int, default=d.episodes)
    ap.add_argument("--frames", type=int, nargs=2, default=d.frames, metavar=("LO", "HI"))
    ap.add_argument("--fps", type=float, default=d.fps)
    ap.add_argument("--resolution", type=_pair, default=d.resolution, help="video WxH")
    ap.add_argument("--image-size", type=_pair, default=d.image_size, help="pixels HxW")
    ap.add_argument("--patch-size", type=int, default=d.patch_size)
    ap.add_argument("--folds", type=int, nargs="+", default=list(d.folds), help="1, or 1 2 3")
    ap.add_argument("--models", nargs="+", default=None, help="registry names (default all)")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--stage1-epochs", type=int, default=d.stage1_epochs)
    ap.add_argument(
        "--stage1-options",
        default=None,
        help='JSON of other Stage1Config fields, e.g. \'{"frames_per_episode": 48, '
        '"network": {"coord_scale": 10}}\'',
    )
    ap.add_argument("--max-steps", type=int, default=d.max_steps, help="0: use --epochs")
    ap.add_argument("--epochs", type=int, default=d.epochs)
    ap.add_argument("--eval-every", type=int, default=d.eval_every, help="0: once an epoch")
    ap.add_argument("--batch-size", type=int, default=d.batch_size)
    ap.add_argument("--lr", type=float, default=d.lr)
    ap.add_argument(
        "--overrides",
        default=None,
        help='JSON {"model": {"field": value}} of model configuration overrides',
    )
    ap.add_argument("--workers", type=int, default=d.workers)
    ap.add_argument("--segmentation", action="store_true", help="also score mAP (MS-TCN)")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--force", action="store_true", help="retrain every model")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument(
        "--threads", type=int, default=d.threads, help="torch threads (0: torch's default)"
    )
    a = ap.parse_args(argv)
    return BenchConfig(
        work=a.work,
        out=a.out,
        episodes=a.episodes,
        frames=(int(a.frames[0]), int(a.frames[1])),
        fps=a.fps,
        resolution=tuple(a.resolution),
        image_size=tuple(a.image_size),
        patch_size=a.patch_size,
        folds=tuple(a.folds),
        models=tuple(a.models or ()),
        seed=a.seed,
        stage1_epochs=a.stage1_epochs,
        stage1_options=json.loads(a.stage1_options) if a.stage1_options else {},
        max_steps=a.max_steps or None,
        epochs=a.epochs,
        eval_every=a.eval_every or None,
        batch_size=a.batch_size,
        lr=a.lr,
        model_overrides=json.loads(a.overrides) if a.overrides else {},
        workers=max(1, a.workers),
        segmentation=a.segmentation,
        plots=not a.no_plots,
        force=a.force,
        progress=not a.quiet,
        threads=a.threads,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse, run, print."""
    run_bench(parse_args(argv))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    raise SystemExit(main())
