"""``openh-kin demo``: the whole path on an embedded synthetic main cohort, as one command.

Generates (or reuses) a small synthetic main cohort in a work folder, runs the landmarks stage
(classical segmenter), the sync stage (``openh-sync estimate`` and ``review``), makes the splits,
builds :class:`~openh_kin.dataset.OpenHKinematics` for one fold on the review's retained
intervals (``--no-review``: on every paired frame) and prints a report: episodes and retained
frames per split, offsets recovered against the generator's truth, repairs and rejections, one
sample's fields and shapes, and a landmark-to-state ridge baseline scored with the paper's
metrics through :mod:`openh_kin.evaluate` (with ``--out``, also the Fig. 4-style PNGs). A stage
whose module is not in this build is reported as ``skipped (not available)``, never imitated.

The work folder is ``--out DIR`` (everything is kept there) or
``${XDG_CACHE_HOME:-~/.cache}/openh-kin/demo``. It is an Open-H-style root: ``Surgical/...``
(leaves), ``synth/main.manifest.json`` (ground truth), ``landmarks/main.h5``,
``sync/offsets.json``, ``sync/retained.json``, ``splits/main.json``, ``stats/`` and
``demo.json`` (the settings it was made with). A second run with the same settings reuses every
stage.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from openh_kin.cli._common import Formatter
from openh_kin.errors import ArgumentError, OutputExistsError

if TYPE_CHECKING:
    from openh_kin.dataset import OpenHKinematics
    from openh_kin.trajectory import Trajectory

__all__ = ["DemoConfig", "DemoResult", "demo_dir", "register", "run", "run_demo"]

EPILOG = """\
examples:
  openh-kin demo                                   # work folder in ~/.cache/openh-kin/demo
  openh-kin demo --out demo-run                    # keep everything, PNGs included
  openh-kin demo --out demo-run --episodes 45 --force
  openh-kin demo --no-review                       # dataset on every paired frame

The report goes to stdout (and to <out>/report.md with --out); progress bars go to stderr.
"""

COHORT = "main"
STAGES = (
    "synthetic cohort",
    "landmarks",
    "sync estimate",
    "sync review",
    "splits",
    "dataset",
    "ridge baseline",
)


@dataclass(frozen=True)
class DemoConfig:
    """Settings of a demo run (recorded in ``demo.json``; a change regenerates the data).

    Attributes:
        episodes: Synthetic main-cohort episodes (over the three settings, paper proportions).
        seed: Generator and splits seed.
        fold: The fold the dataset and the baseline use.
        resolution: ``(width, height)`` of the synthetic video.
        episode_frames: ``(lo, hi)`` frames per episode.
        workers: Processes rendering the synthetic episodes.
        apply_review: Build the dataset on the review's retained intervals (default; else
            on every frame that keeps a partner under the estimated offsets: ``--no-review``).
    """

    episodes: int = 24
    seed: int = 0
    fold: int = 1
    resolution: tuple[int, int] = (160, 90)
    episode_frames: tuple[int, int] = (90, 150)
    workers: int = 2
    apply_review: bool = True

    def data_key(self) -> dict[str, Any]:
        """What the synthetic data depend on (the fold does not)."""
        d = asdict(self)
        d.pop("fold")
        d.pop("apply_review")
        d.pop("workers")  # never changes a byte of the output
        d["resolution"] = list(self.resolution)
        d["episode_frames"] = list(self.episode_frames)
        return d


@dataclass
class DemoResult:
    """What :func:`run_demo` did.

    Attributes:
        workdir: The work folder.
        report: The Markdown report that was printed.
        stages: ``stage -> status`` (``"generated ..."``, ``"reused ..."``,
            ``"skipped (not available)"``, ...).
        seconds: ``stage -> wall seconds``.
        summary: Figures of the report as data (splits, offsets, sample fields, metrics).
        figures: PNGs written (``--out`` only).
    """

    workdir: Path
    report: str = ""
    stages: dict[str, str] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    figures: list[Path] = field(default_factory=list)


def demo_dir(out: str | Path | None) -> Path:
    """``out``, else ``${XDG_CACHE_HOME:-~/.cache}/openh-kin/demo``."""
    if out is not None:
        return Path(out).expanduser()
    from openh_kin.dataset import default_cache_dir

    return default_cache_dir() / "demo"


def _bar(total: int, desc: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, leave=False, disable=not enabled or not sys.stderr.isatty())


def _optional(module: str, name: str) -> Any:
    """``module.name`` when this build has it, else ``None`` (the stage is then skipped)."""
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return None


@contextlib.contextmanager
def _review_hint(cfg: DemoConfig) -> Iterator[None]:
    """With ``apply_review``, say how to go on when the review leaves a partition empty."""
    from openh_kin.errors import SplitError

    try:
        yield
    except SplitError as exc:
        if not cfg.apply_review:
            raise
        raise SplitError(
            f"{exc} (the review's retained intervals leave this partition without frames; "
            "run with more --episodes, or with --no-review to use every paired frame)"
        ) from exc


class _Timer:
    def __init__(self, result: DemoResult, stage: str) -> None:
        self.result, self.stage = result, stage

    def __enter__(self) -> _Timer:
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.result.seconds[self.stage] = time.perf_counter() - self.t0


# ---------------------------------------------------------------------- stages
def _prepare(work: Path, config: DemoConfig, *, explicit: bool, force: bool) -> bool:
    """Whether the synthetic data must be (re)generated; clears stale outputs when so."""
    from openh_kin.files import Schema, read_json

    stamp = work / "demo.json"
    schema = Schema("openh_kin.demo", 1)
    if stamp.is_file() and not force:
        try:
            old = read_json(stamp)
            same = old.get("parameters") == config.data_key()
        except Exception:  # an unreadable stamp: treat as different settings
            same = False
        if same and (work / "synth" / f"{COHORT}.manifest.json").is_file():
            return False
        if explicit:
            raise OutputExistsError(
                f"{work} holds a demo made with other settings ({stamp}); pass --force to "
                "replace it or choose another --out"
            )
    elif work.exists() and any(work.iterdir()) and explicit and not force and not stamp.is_file():
        raise OutputExistsError(
            f"{work} exists and is not a demo folder (no demo.json); pass --force to use it "
            "anyway or choose another --out"
        )
    for name in ("Surgical", "synth", "landmarks", "sync", "splits", "stats", "figures"):
        p = work / name
        if p.exists():
            shutil.rmtree(p)
    work.mkdir(parents=True, exist_ok=True)
    schema.write_json(
        stamp, {"note": "openh-kin demo work folder"}, parameters=config.data_key(), force=True
    )
    return True


def _synth(work: Path, config: DemoConfig, progress: bool) -> str:
    from openh_kin.synth import make_cohort

    bar = _bar(config.episodes, "synthetic episodes", progress)
    try:
        m = make_cohort(
            work,
            COHORT,
            episodes=config.episodes,
            seed=config.seed,
            resolution=config.resolution,
            codec="libx264",
            episode_frames=config.episode_frames,
            workers=config.workers,
            force=True,
            on_episode=lambda _key: bar.update(1),
        )
    finally:
        bar.close()
    t = m.data["totals"]
    return f"generated {t['episodes']} episodes, {t['frames']} frames"


def _store_complete(work: Path, store: Path) -> bool:
    """Whether ``store`` holds every usable episode of the cohort (nothing to run)."""
    if not store.is_file():
        return False
    from openh_kin.inventory import scan_cohort
    from openh_kin.io.stores import LandmarkStore

    with LandmarkStore(store) as s:
        have = set(s.keys())
    return all(r.key in have for r in scan_cohort(work, COHORT).rows)


def _review_summary(retained: Path) -> dict[str, Any]:
    """Retained episodes and frames and the frames dropped by reason, from the review file."""
    from openh_kin.sync import read_retained

    rf = read_retained(retained)
    frames = sum(b - a for runs in rf.retained.values() for a, b in runs)
    dropped: Counter[str] = Counter()
    for ranges in rf.dropped.values():
        for d in ranges:
            dropped[d.reason] += d.stop - d.start
    return {
        "episodes": len(rf.retained),
        "episodes_retained": sum(1 for runs in rf.retained.values() if runs),
        "frames_retained": frames,
        "frames_dropped": dict(sorted(dropped.items())),
    }


def _reader_summary(work: Path) -> dict[str, Any]:
    from openh_kin.inventory import iter_cohort_leaves
    from openh_kin.io.inspect import summarize_leaf

    repairs: Counter[str] = Counter()
    rejected = 0
    gaps = 0
    for reader in iter_cohort_leaves(work, COHORT):
        s = summarize_leaf(reader, read_data=True)
        repairs.update(s["repairs"])
        rejected += len(s["rejected"])
        gaps += int((s.get("gaps") or {}).get("total", 0))
    return {"repairs": dict(repairs), "rejected": rejected, "gaps": gaps}


def _offsets_vs_truth(work: Path, offsets_path: Path) -> dict[str, Any]:
    from openh_kin.sync import load_offsets
    from openh_kin.synth import load_manifest, manifest_path

    true = load_manifest(manifest_path(work, COHORT)).offsets()
    recs = load_offsets(offsets_path)
    status = Counter(r.status for r in recs.values())
    errs = [abs(r.offset_subframe - true[k]) for k, r in recs.items() if r.status == "estimated"]
    within = sum(e <= 1.0 for e in errs)
    return {
        "episodes": len(recs),
        "status": dict(status),
        "estimated": len(errs),
        "within_one_frame": within,
        "share_within_one_frame": within / len(errs) if errs else float("nan"),
        "median_abs_error_frames": sorted(errs)[len(errs) // 2] if errs else float("nan"),
        "true_nonzero": sum(v != 0 for v in true.values()),
    }


# ---------------------------------------------------------------------- ridge baseline
def _design(ds: OpenHKinematics, i: int) -> tuple[Any, Any, Any]:
    """``X (2, T, F+1)``, ``Y (2, T, 8)`` and ``valid (2, T)`` of sample ``i`` (float64)."""
    import numpy as np

    s = ds[i]
    x = s["features"].double().numpy()
    ones = np.ones((*x.shape[:2], 1))
    y = np.concatenate(
        [
            s["position_norm"].double().numpy(),
            s["quat_xyzw"].double().numpy(),
            s["jaw_norm"].double().numpy()[..., None],
        ],
        axis=-1,
    )
    return np.concatenate([x, ones], axis=-1), y, s["state_valid"].numpy()


def _designs(ds: OpenHKinematics) -> list[tuple[Any, Any, Any]]:
    """:func:`_design` of every sample (one read of the split)."""
    return [_design(ds, i) for i in range(len(ds))]


def _stacked(designs: list[tuple[Any, Any, Any]], a: int) -> tuple[Any, Any]:
    """Valid rows of arm ``a`` over all samples: ``X (N, F+1)``, ``Y (N, 8)``."""
    import numpy as np

    xs = [x[a][v[a]] for x, _, v in designs]
    ys = [y[a][v[a]] for _, y, v in designs]
    return np.concatenate(xs), np.concatenate(ys)


def _fit_ridge(designs: list[tuple[Any, Any, Any]], lams: tuple[float, ...]) -> list[Any]:
    """Per-arm ridge weights ``(2, F+1, 8)`` for each ``λ``; the intercept is not penalised."""
    import numpy as np

    grams = []
    for a in range(2):
        x, y = _stacked(designs, a)
        grams.append((x.T @ x, x.T @ y))
    f = grams[0][0].shape[0]
    out = []
    for lam in lams:
        pen = lam * np.eye(f)
        pen[-1, -1] = 0.0
        out.append(np.stack([np.linalg.solve(g + pen, b) for g, b in grams]))
    return out


def _predict(design: tuple[Any, Any, Any], w: Any) -> Any:
    import numpy as np

    return np.einsum("atf,afk->atk", design[0], w)


def _val_error(designs: list[tuple[Any, Any, Any]], w: Any) -> float:
    """Mean squared error of the normalised state over valid frames."""
    import numpy as np

    err, n = 0.0, 0
    for a in range(2):
        x, y = _stacked(designs, a)
        err += float(np.sum((x @ w[a] - y) ** 2))
        n += y.shape[0]
    return err / max(n, 1)


def _as_trajectory(ds: OpenHKinematics, i: int, y: Any, ref: Trajectory) -> Trajectory:
    """A prediction ``y (2, T, 8)`` in normalised units as a physical-unit Trajectory."""
    import numpy as np

    from openh_kin.trajectory import Trajectory

    phys = ds.denormalize(
        {"position_norm": y[..., :3], "jaw_norm": y[..., 7], "quat_xyzw": y[..., 3:7]},
        clip_jaw=True,
    )
    return Trajectory(
        key=ref.key,
        timestamp_s=ref.timestamp_s,
        position_m=np.asarray(phys["position_m"], np.float64),
        quat_xyzw=np.asarray(phys["quat_xyzw"], np.float64),
        jaw_rad=np.asarray(phys["jaw_rad"], np.float64),
        interval_id=ref.interval_id,
    )


def _baseline(
    root: Path,
    fold: int,
    pairing: Mapping[str, Any],
    store: Path,
    stats_dir: Path,
    work: Path,
    plots: bool,
    progress: bool,
) -> tuple[str, dict[str, Any], list[Path]]:
    """Select λ on val (statistics of train), refit on train + val, score on test."""
    import numpy as np

    from openh_kin.dataset import OpenHKinematics
    from openh_kin.evaluate import evaluate, plot_paired_errors, plot_trajectory, render_markdown

    def ds(split: str, **kw: Any) -> OpenHKinematics:
        return OpenHKinematics(
            root,
            COHORT,
            fold,
            split,
            stores=[store],
            stats_cache=stats_dir,
            progress=progress,
            **pairing,
            **kw,
        )

    train = ds("train")
    val = ds("val", stats=train.stats)
    grid = (0.1, 1.0, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6)
    scores: dict[float, float] = {}
    if len(val):
        val_d = _designs(val)
        for lam, w_l in zip(grid, _fit_ridge(_designs(train), grid), strict=True):
            scores[lam] = _val_error(val_d, w_l)
    lam = min(scores, key=lambda k: scores[k]) if scores else 1.0
    trainval = ds("trainval")
    test = ds("test", stats=trainval.stats)
    st = trainval.stats
    assert st is not None
    w = _fit_ridge(_designs(trainval), (lam,))[0]
    test_d = _designs(test)
    refs = [test.trajectory(i) for i in range(len(test))]
    ridge, mean = [], []
    for i, ref in enumerate(refs):
        y = _predict(test_d[i], w)
        ridge.append(_as_trajectory(test, i, y, ref))
        c = np.zeros_like(y)
        c[..., 3:7] = st.q_anchor_xyzw[:, None, :]
        mean.append(_as_trajectory(test, i, c, ref))
    names = ("training mean state", "ridge (landmark features)")
    # openh_kin.trajectory.Trajectory is the one two-arm type the metrics read (Any: the
    # metrics module still annotates its own twin of it)
    methods: dict[str, Any] = {names[0]: mean, names[1]: ridge}
    references: Any = refs
    report = evaluate(
        references,
        methods,
        st.jaw_threshold_rad,
        groups=[test.splits.stratum_of(r.key) for r in refs],
    )
    md = render_markdown(report)
    figures: list[Path] = []
    if plots:
        fig = work / "figures"
        for metric in ("calibrated_cm", "orientation_deg", "jaw_deg"):
            figures.append(
                plot_paired_errors(
                    report, metric, names[0], names[1], fig / f"paired_{metric}.png", force=True
                )
            )
        best = int(np.argmax([r.n_frames for r in refs]))
        figures.append(
            plot_trajectory(
                references[best],
                {names[1]: methods[names[1]][best]},
                fig / "trajectory_psm1.png",
                force=True,
            )
        )
    for d in (train, val, trainval, test):
        d.close()  # no HDF5 handle stays open after the demo (a later run may write the store)
    summary = {
        "lambda": lam,
        "val_mse": {str(k): v for k, v in scores.items()},
        "train_episodes": len(trainval.keys),
        "test_episodes": len(refs),
        "methods": {n: report.methods[n].summary() for n in names},
    }
    return md, summary, figures


# ---------------------------------------------------------------------- the run
def run_demo(
    out: str | Path | None = None,
    *,
    config: DemoConfig | None = None,
    force: bool = False,
    progress: bool = True,
    plots: bool | None = None,
    echo: Callable[[str], None] | None = print,
) -> DemoResult:
    """Run the demo (see the module docstring) and return what it did.

    Args:
        out: Work folder to keep (``None``: the cache folder, :func:`demo_dir`).
        config: Settings (default :class:`DemoConfig`).
        force: Replace a work folder made with other settings (or not by the demo).
        progress: Progress bars on stderr.
        plots: Write the PNGs (default: only with ``out``).
        echo: Called with each report line when it is final (``None``: silent).

    Raises:
        OutputExistsError: ``out`` holds something else and ``force`` is false.
        ArgumentError: an invalid setting.
    """
    cfg = config or DemoConfig()
    if cfg.episodes < 9:
        raise ArgumentError(
            f"episodes={cfg.episodes}: the demo needs at least 9 episodes (3 folds, each with "
            "training, validation and test episodes)"
        )
    work = demo_dir(out)
    res = DemoResult(workdir=work)
    say = echo or (lambda _line: None)
    want_plots = (out is not None) if plots is None else plots
    with _Timer(res, "synthetic cohort"):
        fresh = _prepare(work, cfg, explicit=out is not None, force=force)
        if fresh:
            res.stages["synthetic cohort"] = _synth(work, cfg, progress)
        else:
            from openh_kin.synth import load_manifest, manifest_path

            t = load_manifest(manifest_path(work, COHORT)).data["totals"]
            res.stages["synthetic cohort"] = (
                f"reused {t['episodes']} episodes, {t['frames']} frames"
            )
    # -- landmarks
    store = work / "landmarks" / f"{COHORT}.h5"
    run_landmarks = _optional("openh_kin.perception", "run_landmarks")
    with _Timer(res, "landmarks"):
        if run_landmarks is None:
            res.stages["landmarks"] = "skipped (not available)"
        else:
            existed = store.is_file()
            run_landmarks(
                work,
                COHORT,
                store,
                segmenter="classical",
                depth="gt",
                resume=True,
                progress=progress,
            )
            res.stages["landmarks"] = (
                f"{'reused' if existed else 'written'} {store.relative_to(work)} "
                "(classical segmenter, rendered depth)"
            )
    have_store = store.is_file()
    # -- sync
    offsets = work / "sync" / "offsets.json"
    retained = work / "sync" / "retained.json"
    estimate = _optional("openh_kin.sync", "estimate_cohort")
    review = _optional("openh_kin.sync", "review_cohort")
    with _Timer(res, "sync estimate"):
        if estimate is None or not have_store:
            res.stages["sync estimate"] = "skipped (not available)"
        elif offsets.is_file():
            res.stages["sync estimate"] = f"reused {offsets.relative_to(work)}"
        else:
            estimate(work, COHORT, store, offsets, progress=progress)
            res.stages["sync estimate"] = f"written {offsets.relative_to(work)}"
    with _Timer(res, "sync review"):
        if review is None or not offsets.is_file():
            res.stages["sync review"] = "skipped (not available)"
        elif retained.is_file():
            res.stages["sync review"] = f"reused {retained.relative_to(work)}"
        else:
            review(work, COHORT, store, offsets, retained, progress=progress)
            res.stages["sync review"] = f"written {retained.relative_to(work)}"
    pairing: dict[str, Any] = {}
    if offsets.is_file():
        pairing["offsets"] = offsets
    if retained.is_file() and cfg.apply_review:
        pairing["retained"] = retained
    # -- splits
    from openh_kin.splits import load_splits, make_splits

    splits_path = work / "splits" / f"{COHORT}.json"
    with _Timer(res, "splits"):
        if splits_path.is_file():
            splits = load_splits(splits_path)
            res.stages["splits"] = f"reused {splits_path.relative_to(work)}"
        else:
            # over every episode: the review's retained intervals are applied (apply_review) by
            # the dataset, which leaves out the episodes the review dropped entirely
            splits = make_splits(work, COHORT, seed=cfg.seed)
            splits.save(splits_path)
            res.stages["splits"] = (
                f"made {splits_path.relative_to(work)} ({splits.n_folds} folds, seed {cfg.seed})"
            )
    # -- dataset
    from openh_kin.dataset import OpenHKinematics

    stats_dir = work / "stats"
    stores = [store] if have_store else []
    with _Timer(res, "dataset"), _review_hint(cfg):
        train = OpenHKinematics(
            work,
            COHORT,
            cfg.fold,
            "train",
            stores=stores,
            stats_cache=stats_dir,
            progress=progress,
            **pairing,
        )
        res.stages["dataset"] = (
            f"OpenHKinematics fold {cfg.fold}: {len(train)} training episodes"
            + (", landmark store" if stores else "")
            + (", offsets" if "offsets" in pairing else "")
            + (", retained intervals" if "retained" in pairing else "")
        )
    # -- baseline
    md_metrics = ""
    with _Timer(res, "ridge baseline"), _review_hint(cfg):
        if not have_store:
            res.stages["ridge baseline"] = "skipped (no landmark store: landmarks not available)"
        else:
            md_metrics, base, figs = _baseline(
                work, cfg.fold, pairing, store, stats_dir, work, want_plots, progress
            )
            res.summary["baseline"] = base
            res.figures += figs
            res.stages["ridge baseline"] = (
                f"fitted on {base['train_episodes']} train+val episodes (λ={base['lambda']:g} "
                f"chosen on val), scored on {base['test_episodes']} test episodes"
            )
    # -- report
    kept = None
    if retained.is_file():
        from openh_kin.sync import read_retained

        kept = read_retained(retained).retained
    res.summary["splits"] = _split_rows(splits, cfg.fold, kept)
    res.summary["reader"] = _reader_summary(work)
    if offsets.is_file():
        res.summary["offsets"] = _offsets_vs_truth(work, offsets)
    if retained.is_file():
        res.summary["review"] = _review_summary(retained)
    res.summary["excluded"] = dict(train.excluded)
    # show a sample whose offset was estimated, when there is one
    shown = next(
        (i for i, k in enumerate(train.keys) if train.pairing.offset_of(k)[1] == "estimated"), 0
    )
    res.summary["sample_index"] = shown
    res.summary["sample"] = _sample_rows(train, shown)
    train.close()
    res.report = _render(res, cfg, md_metrics)
    if out is not None:
        from openh_kin.files import atomic_write_text

        atomic_write_text(work / "report.md", res.report, force=True)
    for line in res.report.splitlines():
        say(line)
    return res


def _split_rows(
    splits: Any, fold: int, kept: Mapping[str, Any] | None = None
) -> list[dict[str, Any]]:
    """Episodes, frames and settings per split; with the review's ``kept`` rows, what it keeps."""
    rows = []
    for split in ("train", "val", "test", "trainval"):
        keys = splits.keys(fold, split)
        per = Counter(splits.stratum_of(k) for k in keys)
        row: dict[str, Any] = {
            "split": split,
            "episodes": len(keys),
            "frames": sum(splits.episodes[k].n_frames for k in keys),
            "strata": dict(sorted(per.items())),
        }
        if kept is not None:
            runs = {k: kept.get(k) or () for k in keys}
            row["retained_episodes"] = sum(1 for r in runs.values() if r)
            row["retained_frames"] = sum(b - a for r in runs.values() for a, b in r)
        rows.append(row)
    return rows


def _sample_rows(ds: OpenHKinematics, i: int) -> list[dict[str, str]]:
    import torch

    s = ds[i]
    rows = []
    for name, v in s.items():
        if isinstance(v, torch.Tensor):
            rows.append({"field": name, "shape": str(tuple(v.shape)), "dtype": str(v.dtype)})
        else:
            shown = repr(v)
            rows.append({"field": name, "shape": "", "dtype": type(v).__name__, "value": shown})
    return rows


def _fmt_share(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{100 * x:.1f} %"


def _render(res: DemoResult, cfg: DemoConfig, metrics_md: str) -> str:
    total = sum(res.seconds.values())
    out = [
        "# openh-kin demo",
        "",
        f"Work folder: `{res.workdir}` (synthetic main cohort, {cfg.episodes} episodes, seed "
        f"{cfg.seed}, {cfg.resolution[0]}x{cfg.resolution[1]}); fold {cfg.fold}; "
        f"{total:.1f} s in all.",
        "",
        "## Stages",
        "",
        "| stage | status | seconds |",
        "|---|---|---:|",
    ]
    for stage in STAGES:
        out.append(
            f"| {stage} | {res.stages.get(stage, 'not run')} | {res.seconds.get(stage, 0.0):.1f} |"
        )
    out += ["", f"## Episodes per split (fold {cfg.fold})", ""]
    rows = res.summary["splits"]
    with_review = bool(rows) and "retained_frames" in rows[0]
    if with_review:
        note = "used" if cfg.apply_review else "not used: --no-review"
        out += [
            f"| split | episodes | frames | retained episodes ({note}) | retained frames | "
            "per setting |",
            "|---|---:|---:|---:|---:|---|",
        ]
    else:
        out += ["| split | episodes | frames | per setting |", "|---|---:|---:|---|"]
    for r in rows:
        per = ", ".join(f"{k} {v}" for k, v in r["strata"].items())
        kept = f" {r['retained_episodes']} | {r['retained_frames']} |" if with_review else ""
        out.append(f"| {r['split']} | {r['episodes']} | {r['frames']} |{kept} {per} |")
    out += ["", "## Offsets recovered vs true", ""]
    off = res.summary.get("offsets")
    if off is None:
        out.append(
            f"- {res.stages.get('sync estimate', 'skipped (not available)')}: the released "
            "pairing (offset 0) is used for every episode."
        )
    else:
        st = ", ".join(f"{k} {v}" for k, v in sorted(off["status"].items()))
        out += [
            f"- {off['episodes']} episodes ({st}); {off['true_nonzero']} have a non-zero true "
            "offset.",
            f"- estimated offsets within one frame of the truth: {off['within_one_frame']} of "
            f"{off['estimated']} ({_fmt_share(off['share_within_one_frame'])}); median absolute "
            f"error {off['median_abs_error_frames']:.2f} frames.",
        ]
    rd = res.summary["reader"]
    reps = ", ".join(f"{k} {v}" for k, v in sorted(rd["repairs"].items())) or "none"
    out += [
        "",
        "## Repairs and rejections",
        "",
        f"- reader: {rd['rejected']} episodes rejected, {rd['gaps']} recording gaps found, "
        f"repairs: {reps}.",
    ]
    exc = res.summary["excluded"]
    if exc:
        why = Counter(v.split(":", 1)[0] for v in exc.values())
        out.append(
            f"- dataset: {len(exc)} training episodes left out: "
            + ", ".join(f"{k} ({n})" for k, n in why.items())
            + "."
        )
    else:
        out.append("- dataset: no training episode left out.")
    rv = res.summary.get("review")
    if rv is None:
        out.append(f"- review: {res.stages.get('sync review', 'skipped (not available)')}.")
    else:
        drops = ", ".join(f"{k} {v}" for k, v in rv["frames_dropped"].items()) or "none"
        used = (
            "applied to the dataset (--no-review builds it on every paired frame)"
            if cfg.apply_review
            else "reported, not applied to the dataset (--no-review)"
        )
        out.append(
            f"- review: {rv['episodes_retained']} of {rv['episodes']} episodes keep frames, "
            f"{rv['frames_retained']} frames retained; frames dropped by reason: {drops}; "
            f"the retained intervals are {used}."
        )
    out += [
        "",
        f"## One sample (`OpenHKinematics(work, 'main', {cfg.fold}, 'train', ...)"
        f"[{res.summary['sample_index']}]`)",
        "",
    ]
    out += ["| field | shape | dtype |", "|---|---|---|"]
    for r in res.summary["sample"]:
        shape = r["shape"] or f"value {r['value']}"
        out.append(f"| `{r['field']}` | {shape} | {r['dtype']} |")
    out += ["", "## Landmark-to-state ridge baseline", ""]
    if metrics_md:
        b = res.summary["baseline"]
        out += [
            f"Per-arm ridge regression from the 105 normalised landmark features to the "
            f"normalised state (λ = {b['lambda']:g} chosen on validation), refitted on "
            f"train + val ({b['train_episodes']} episodes) and scored on the "
            f"{b['test_episodes']} test episodes with the paper's metrics "
            "(`openh_kin.evaluate`). Its per-frame estimates are not smoothed, so path length, "
            "speed and closure counts include their frame-to-frame jitter.",
            "",
            metrics_md.strip(),
        ]
        if res.figures:
            out += [
                "",
                "Figures: " + ", ".join(f"`{p.relative_to(res.workdir)}`" for p in res.figures),
            ]
    else:
        out.append(f"- {res.stages.get('ridge baseline', 'skipped')}.")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------- CLI
def _pair(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.lower().replace("x", " ").split())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} must look like 160x90") from None
    return a, b


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``demo`` subcommand to ``openh-kin``'s subparsers."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "demo",
        help="run the whole path on a small synthetic main cohort and print a report",
        description=(
            "Generate (or reuse) a small synthetic main cohort, run landmarks, sync estimate and "
            "review, make the splits, build OpenHKinematics for one fold and score a "
            "landmark-to-state ridge baseline with the paper's metrics."
        ),
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    p.add_argument("--out", default=None, help="work folder to keep (default: the cache folder)")
    d = DemoConfig()
    p.add_argument("--episodes", type=int, default=d.episodes, help="synthetic episodes")
    p.add_argument("--seed", type=int, default=d.seed, help="generator and splits seed")
    p.add_argument("--fold", type=int, default=d.fold, choices=(1, 2, 3), help="fold to use")
    p.add_argument(
        "--resolution", type=_pair, default=d.resolution, help="video WIDTHxHEIGHT (160x90)"
    )
    p.add_argument(
        "--episode-frames",
        type=int,
        nargs=2,
        metavar=("LO", "HI"),
        default=d.episode_frames,
        help="frames per episode, lowest and highest",
    )
    p.add_argument("--workers", type=int, default=d.workers, help="rendering processes")
    p.add_argument(
        "--no-review",
        action="store_true",
        help="build the dataset on every paired frame; the review is still run and reported "
        "(default: on the review's retained intervals)",
    )
    p.add_argument("--no-plots", action="store_true", help="write no PNGs (with --out)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--force", action="store_true", help="replace a folder made otherwise")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``openh-kin demo`` from parsed arguments."""
    cfg = DemoConfig(
        episodes=args.episodes,
        seed=args.seed,
        fold=args.fold,
        resolution=tuple(args.resolution),
        episode_frames=(int(args.episode_frames[0]), int(args.episode_frames[1])),
        workers=max(1, args.workers),
        apply_review=not args.no_review,
    )
    run_demo(
        args.out,
        config=cfg,
        force=args.force,
        progress=not args.quiet,
        plots=False if args.no_plots else None,
    )
    return 0
