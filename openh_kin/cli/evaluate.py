"""``openh-kin evaluate``: score reconstructions of one fold's test episodes like the paper.

Reads the fold's recorded test episodes through the cohort's leaves, each method's predictions
file (HDF5, see :mod:`openh_kin.evaluate`), derives the jaw and motion thresholds from the fold's
training episodes (``trainval``: every training episode of the fold), trains (or loads) the
MS-TCN motion classifier on the recorded training kinematics, and writes ``tables.md`` (Tables 2
and 5 layout, per group and worst group), ``episodes.csv`` (tidy per episode and arm),
``summary.csv`` and ``summary.json`` into ``--out``; with ``--plots DIR`` also PNG plots.

A loaded ``--segmenter`` must record this cohort, fold, splits checksum and training-episode
set (written by ``--save-segmenter`` of the same fold); ``--allow-foreign-segmenter`` skips the
check. A prediction with a NaN frame where the reference is usable is an error unless
``--allow-missing`` is given (see docs/metrics.md, "Missing predictions").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from openh_kin.cli._common import Formatter, add_force, progress

__all__ = ["register", "run"]

EPILOG = """\
examples:
  openh-kin evaluate --pred ours.h5 --pred baseline.h5 --root ~/data/open-h --cohort main \\
      --splits splits/main.json --fold 1 --out results/main-fold1
  openh-kin evaluate --pred ours.h5 --root synth --cohort main --splits splits.json --fold 2 \\
      --segmenter seg-fold2.pt --plots results/plots --out results/fold2 --force
"""


def register(subparsers: Any) -> None:
    """Add the ``evaluate`` subcommand."""
    p = subparsers.add_parser(
        "evaluate",
        help="score reconstructions with the paper's metrics and motion segmentation",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=Formatter,
    )
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``openh-kin evaluate`` (shared with tests)."""
    io_ = p.add_argument_group("inputs")
    io_.add_argument(
        "--pred",
        action="append",
        required=True,
        metavar="FILE",
        help="predictions file (HDF5, schema openh_kin.predictions); repeat for more methods",
    )
    io_.add_argument("--root", required=True, type=Path, help="Open-H root (holds Surgical/)")
    io_.add_argument("--cohort", required=True, help="cohort name or cohort JSON file")
    io_.add_argument("--splits", required=True, type=Path, help="splits file (openh-split make)")
    io_.add_argument("--fold", required=True, type=int, help="test fold (1..K)")
    seg = p.add_argument_group("motion segmentation")
    seg.add_argument("--segmenter", type=Path, help="trained classifier to load (else trained)")
    seg.add_argument(
        "--allow-foreign-segmenter",
        action="store_true",
        help="use a --segmenter whose recorded cohort, fold, splits checksum or training set "
        "differs from this evaluation (or is not recorded); by default that is an error, since "
        "it may have been trained on this fold's test episodes",
    )
    seg.add_argument("--save-segmenter", type=Path, help="write the trained classifier here")
    seg.add_argument("--no-segmentation", action="store_true", help="skip MS-TCN and mAP")
    seg.add_argument("--epochs", type=int, default=None, help="MS-TCN epochs (default: config)")
    seg.add_argument("--seed", type=int, default=0, help="MS-TCN training seed")
    out = p.add_argument_group("outputs")
    out.add_argument("--out", required=True, type=Path, help="output folder")
    out.add_argument("--plots", type=Path, help="also write PNG plots here (needs matplotlib)")
    out.add_argument("--baseline", help="method on the x axis of paired plots (default: 2nd)")
    add_force(p)
    p.add_argument("--time-tol", type=float, default=1e-4, help="timestamp tolerance, seconds")
    p.add_argument(
        "--allow-missing",
        action="store_true",
        help="score predictions with NaN frames on the predicted frames only (the reference "
        "is unchanged); excluded frames are counted per method and column and marked in the "
        "tables. By default a missing frame is an error",
    )


def _read_episodes(root: Path, cohort: Any, keys: set[str]) -> dict[str, Any]:
    """Read the episodes with these keys from the cohort's leaves (LeafReader)."""
    from openh_kin.cohorts import open_leaf, resolve_leaves

    found: dict[str, Any] = {}
    leaves = resolve_leaves(root, cohort)
    for _, path in progress(leaves, desc="leaves"):
        reader = open_leaf(path, root=root, cohort=cohort.name)
        for meta in reader.episodes:
            key = reader.episode_key(meta.episode_index)
            if key in keys and meta.episode_index not in reader.rejected:
                found[key] = reader.read_episode(meta.episode_index)
    return found


def run(args: argparse.Namespace) -> int:
    """Run ``openh-kin evaluate``; returns the exit status."""
    import numpy as np

    from openh_kin import evaluate as ev
    from openh_kin.cohorts import load_manifest, resolve_cohort
    from openh_kin.errors import FormatError, SplitError
    from openh_kin.files import check_output, write_json
    from openh_kin.metrics import Trajectory, jaw_threshold_from_trajectories
    from openh_kin.splits import load_splits

    out_dir: Path = args.out
    targets = ["tables.md", "episodes.csv", "summary.csv", "summary.json"]
    for name in targets:
        check_output(out_dir / name, args.force)
    cohort = resolve_cohort(args.cohort)
    splits = load_splits(args.splits)
    if splits.cohort != cohort.name:
        raise SplitError(
            f"{args.splits} splits cohort {splits.cohort!r}, not {cohort.name!r}; pass the "
            "splits file made for this cohort"
        )
    test_keys = splits.keys(args.fold, "test")
    train_keys = splits.keys(args.fold, "trainval")
    if not test_keys:
        raise SplitError(f"fold {args.fold} of {args.splits} has no test episodes")
    manifest = load_manifest(cohort.episode_manifest) if cohort.episode_manifest else None
    episodes = _read_episodes(args.root, cohort, set(test_keys) | set(train_keys))
    missing = [k for k in test_keys if k not in episodes]
    if missing:
        raise FormatError(
            f"{len(missing)} test episodes of fold {args.fold} cannot be read under "
            f"{args.root}, e.g. {missing[:3]}; check --root and the splits file"
        )

    def traj(key: str) -> tuple[Any, Any]:
        tr = Trajectory.from_episode(episodes[key])
        keep = None
        if manifest is not None and manifest.intervals is not None and key in manifest.intervals:
            keep = np.zeros(tr.n_frames, dtype=bool)
            for a, b in manifest.intervals[key]:
                keep[a:b] = True
            tr = ev.restrict_trajectory(tr, keep)
        return tr, keep

    refs, keeps = [], {}
    for k in test_keys:
        tr, keep = traj(k)
        refs.append(tr)
        if keep is not None:
            keeps[k] = keep
    used_train_keys = [k for k in train_keys if k in episodes]
    train = [traj(k)[0] for k in used_train_keys]
    if not train:
        raise SplitError(f"fold {args.fold}: no readable training episode for the thresholds")
    groups = [splits.episodes[k].stratum for k in test_keys]

    methods: dict[str, list[Trajectory]] = {}
    sources: dict[str, str] = {}
    for path in args.pred:
        name, preds = ev.read_predictions(path)
        if name in methods:
            name = f"{name} ({Path(path).name})"
        sources[name] = str(path)
        methods[name] = ev.align_predictions(
            preds, refs, time_tol_s=args.time_tol, full_frames=keeps or None
        )

    segmenter = None
    if not args.no_segmentation:
        from openh_kin.segmentation import (
            MotionSegmenter,
            MotionThresholds,
            MSTCNConfig,
            train_segmenter,
            training_keys_hash,
        )

        provenance = {
            "cohort": cohort.name,
            "fold": int(args.fold),
            "splits_checksum": splits.checksum,
            "training_keys_sha256": training_keys_hash(used_train_keys),
        }
        if args.segmenter is not None:
            segmenter = MotionSegmenter.load(args.segmenter)
            if args.allow_foreign_segmenter:
                print(
                    f"warning: --allow-foreign-segmenter: {args.segmenter} is not checked against "
                    f"fold {args.fold} (recorded: {segmenter.provenance or 'nothing'})",
                    file=sys.stderr,
                )
            else:
                segmenter.check_provenance(
                    cohort=cohort.name,
                    fold=args.fold,
                    splits_checksum=splits.checksum,
                    training_keys=used_train_keys,
                    source=str(args.segmenter),
                )
        else:
            th = MotionThresholds.from_training(train)
            cfg = MSTCNConfig(seed=args.seed)
            if args.epochs is not None:
                cfg = MSTCNConfig(seed=args.seed, epochs=args.epochs)
            print(f"training the motion classifier on {len(train)} episodes", file=sys.stderr)
            segmenter = train_segmenter(train, th, cfg, provenance=provenance)
            if args.save_segmenter is not None:
                segmenter.save(args.save_segmenter, force=args.force)
        jaw_thr = segmenter.thresholds.jaw_rad
    else:
        # the frames MotionThresholds.from_training uses for its jaw threshold (same value)
        jaw_thr = jaw_threshold_from_trajectories(train)

    report = ev.evaluate(
        refs,
        methods,
        jaw_thr,
        segmenter=segmenter,
        groups=groups,
        allow_missing=args.allow_missing,
        sources=sources,
    )
    title = f"{cohort.name}, fold {args.fold}"
    from openh_kin.files import atomic_write_text, hash_file

    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        out_dir / "tables.md", ev.render_markdown(report, title=title) + "\n", force=args.force
    )
    ev.write_tidy_csv(report, out_dir / "episodes.csv", force=args.force)
    ev.write_summary_csv(report, out_dir / "summary.csv", force=args.force)
    write_json(
        out_dir / "summary.json",
        report.to_dict(),
        schema=ev.EVALUATION_SCHEMA,
        schema_version=ev.EVALUATION_SCHEMA_VERSION,
        parameters={
            **report.parameters,
            "cohort": cohort.name,
            "fold": args.fold,
            "allow_foreign_segmenter": bool(args.allow_foreign_segmenter),
        },
        inputs={
            "splits": {"path": str(args.splits), "checksum": splits.checksum},
            "predictions": {str(p): hash_file(p) for p in args.pred},
            "segmenter": hash_file(args.segmenter) if args.segmenter else None,
            "segmenter_provenance": segmenter.provenance if segmenter is not None else None,
        },
        force=args.force,
    )
    if args.plots is not None:
        _plots(args, report, refs, methods)
    print(ev.render_markdown(report, title=title))
    return 0


def _plots(args: argparse.Namespace, report: Any, refs: list[Any], methods: dict[str, Any]) -> None:
    from openh_kin import evaluate as ev

    names = list(methods)
    plots: Path = args.plots
    plots.mkdir(parents=True, exist_ok=True)
    if len(names) >= 2:
        base = args.baseline or names[1]
        ours = names[0] if names[0] != base else names[1]
        for metric in ("calibrated_cm", "orientation_deg", "path_cm"):
            ev.plot_paired_errors(
                report, metric, base, ours, plots / f"paired_{metric}.png", force=args.force
            )
    # trajectory traces of the episode with the most recorded motion
    import numpy as np

    path = np.array([np.nansum(r) for r in report.methods[names[0]].motion.reference.path_m])
    i = int(np.argmax(path)) if path.size else 0
    if refs:
        ev.plot_trajectory(
            refs[i], {n: methods[n][i] for n in names}, plots / "trajectory.png", force=args.force
        )
