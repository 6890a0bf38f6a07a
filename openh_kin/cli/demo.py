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
``demo.json`` (the settings and the openh-kin version it was made with). A second run with the
same settings and version reuses every stage; another version regenerates the default folder
and refuses an explicit ``--out`` without ``--force`` (stale outputs are never reused). The
ridge baseline is in ``_demo_baseline`` and the report in ``_demo_report``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from openh_kin.cli._common import Formatter
from openh_kin.cli._demo_baseline import ridge_baseline
from openh_kin.cli._demo_report import STAGES as STAGES
from openh_kin.cli._demo_report import render_report, sample_rows, split_rows
from openh_kin.errors import ArgumentError, OutputExistsError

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
    from openh_kin._version import __version__
    from openh_kin.files import Schema, read_json

    stamp = work / "demo.json"
    schema = Schema("openh_kin.demo", 1)
    if stamp.is_file() and not force:
        made_by: object = None
        try:
            old = read_json(stamp)
            made_by = old.get("openh_kin_version")
            same = old.get("parameters") == config.data_key() and made_by == __version__
        except Exception:  # an unreadable stamp: treat as different settings
            same = False
        if same and (work / "synth" / f"{COHORT}.manifest.json").is_file():
            return False
        if explicit:
            raise OutputExistsError(
                f"{work} holds a demo made with other settings or by another openh-kin version "
                f"({stamp}: made by {made_by!r}, this is {__version__!r}); pass --force to "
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
            md_metrics, base, figs = ridge_baseline(
                work, COHORT, cfg.fold, pairing, store, stats_dir, work, want_plots, progress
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
    res.summary["splits"] = split_rows(splits, cfg.fold, kept)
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
    res.summary["sample"] = sample_rows(train, shown)
    train.close()
    res.report = render_report(res, cfg, md_metrics)
    if out is not None:
        from openh_kin.files import atomic_write_text

        atomic_write_text(work / "report.md", res.report, force=True)
    for line in res.report.splitlines():
        say(line)
    return res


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
