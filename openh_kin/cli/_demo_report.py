"""The demo's Markdown report: stages, episodes per split, offsets, repairs, a sample, metrics.

:func:`render_report` turns a :class:`~openh_kin.cli.demo.DemoResult` (and its settings) into
the report :func:`~openh_kin.cli.demo.run_demo` prints; :func:`split_rows` and
:func:`sample_rows` gather the figures it shows.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from openh_kin.cli.demo import DemoConfig, DemoResult
    from openh_kin.dataset import OpenHKinematics

__all__ = ["STAGES", "render_report", "sample_rows", "split_rows"]

STAGES = (
    "synthetic cohort",
    "landmarks",
    "sync estimate",
    "sync review",
    "splits",
    "dataset",
    "ridge baseline",
)
"""The demo's stages, in the order of the report's table."""


def split_rows(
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


def sample_rows(ds: OpenHKinematics, i: int) -> list[dict[str, str]]:
    """Field, shape and dtype (or value) of every entry of sample ``i`` of ``ds``."""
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
    """A share in [0, 1] as a percentage (``n/a`` when not finite)."""
    return "n/a" if not math.isfinite(x) else f"{100 * x:.1f} %"


def render_report(res: DemoResult, cfg: DemoConfig, metrics_md: str) -> str:
    """The Markdown report of a demo run (``metrics_md``: the baseline's metrics table)."""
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
