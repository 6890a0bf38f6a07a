"""Benchmark: making the splits of 1k / 5k / 20k episodes, against a baseline, side by side.

Ours: ``build_cohort_table`` (in-memory leaf inventories of a main-like cohort, three
settings in the proportions 80 / 17.5 / 2.5 %), ``make_splits_from_table`` (folds, validation,
the ``Splits`` object) and ``Splits.to_json`` (canonical JSON and checksum), best of three.

Reading back: ``load_splits`` (checksum, the pydantic model of every field, leakage check)
against the bare minimum, ``json.loads`` of the same file and a walk over its episodes.

``--leaf-episodes N`` also times the leaf inventory that ``openh-split make`` and ``check``
take (``LeafInventory.from_reader``: every episode read with ``LeafReader.read_episode``) on a
v2.1 and a v3.0 leaf of N episodes of 150 frames written to a temporary folder, against the
metadata-only inventory of earlier versions (declared lengths from the episode table).

Baseline: scikit-learn's ``StratifiedGroupKFold`` when it is importable (3 outer folds, and
for validation an inner 5-fold ``StratifiedGroupKFold`` of each training part, keeping its
first fold), else a naive pure-Python version of our greedy assignment that recomputes fold
loads by summation at every step. Balance columns report the spread (max - min) of test-fold
sizes in groups and of the smallest stratum's count per test fold.

Run: ``python tools/bench_splits.py`` (add ``--sizes 1000 5000 20000``, ``--leaf-episodes 500``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

# Measure this checkout's package, not whichever openh_kin the environment has installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from openh_kin.cohorts import get_cohort
from openh_kin.inventory import LeafInventory, build_cohort_table
from openh_kin.splits import load_splits, make_splits_from_table


def inventories(n: int, seed: int = 0) -> list[LeafInventory]:
    main = get_cohort("main")
    rng = np.random.default_rng(seed)
    shares = (0.8, 0.175, 0.025)
    counts = [round(n * s) for s in shares]
    counts[0] += n - sum(counts)
    return [
        LeafInventory(spec.path, spec.stratum, dict(enumerate(rng.integers(50, 400, m).tolist())))
        for spec, m in zip(main.leaves, counts, strict=True)
    ]


def best_of(fn: Callable[[], Any], repeats: int = 3) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def ours(invs: list[LeafInventory]) -> tuple[list[int], list[str]]:
    table = build_cohort_table(get_cohort("main"), invs)
    splits = make_splits_from_table(table, n_folds=3, seed=0)
    splits.to_json()
    folds = [a.fold or 0 for a in splits.episodes.values()]
    strata = [a.stratum for a in splits.episodes.values()]
    return folds, strata


def bare_load(path: Path) -> int:
    obj = json.loads(path.read_text(encoding="utf-8"))
    return sum(1 for v in obj["episodes"].values() if v["fold"] is not None)


def write_leaf(path: Path, n_episodes: int, version: str) -> None:
    """A leaf of ``n_episodes`` zero-state episodes of 150 frames, no video."""
    from openh_kin.episode import ArmStates, Episode, Intervals
    from openh_kin.io.lerobot import LeafWriter

    t = 150
    arm = ArmStates(
        np.zeros((t, 3)), np.tile([0, 0, 0, 1.0], (t, 1)), np.zeros(t), np.ones(t, dtype=bool)
    )
    ep = Episode(
        key="k",
        leaf="l",
        episode_index=0,
        fps=30.0,
        timestamp_s=np.arange(t) / 30.0,
        frame_index=np.arange(t),
        arms={"psm1": arm, "psm2": arm},
        intervals=Intervals.single(t),
    )
    with LeafWriter(path, version=version) as w:
        for _ in range(n_episodes):
            w.add_episode(ep)


def bench_leaves(n: int) -> None:
    from openh_kin.io.lerobot import LeafReader

    print(f"\nleaf inventory, {n} episodes of 150 frames (best of 3)")
    print(f"{'format':>7} {'read every episode':>19} {'ep/s':>8} {'metadata only':>14} {'ep/s':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for version in ("v2.1", "v3.0"):
            leaf = Path(tmp) / version
            write_leaf(leaf, n, version)

            def full(leaf: Path = leaf) -> int:
                with LeafReader(leaf) as r:
                    return len(LeafInventory.from_reader(r, stratum="s", camera_key=None).lengths)

            def meta(leaf: Path = leaf) -> int:
                with LeafReader(leaf) as r:
                    return len({m.episode_index: m.length for m in r.episodes})

            t_full, k_full = best_of(full)
            t_meta, k_meta = best_of(meta)
            assert k_full == k_meta == n
            print(
                f"{version:>7} {t_full:>18.3f}s {n / t_full:>8.0f} {t_meta:>13.3f}s "
                f"{n / t_meta:>8.0f}"
            )


def sklearn_baseline(invs: list[LeafInventory]) -> tuple[list[int], list[str]]:
    from sklearn.model_selection import StratifiedGroupKFold

    keys, strata, frames = [], [], []
    for inv in invs:
        for i, n in inv.lengths.items():
            keys.append(f"{inv.leaf}/episode_{i:06d}")
            strata.append(inv.stratum)
            frames.append(n)
    y = np.unique(np.asarray(strata), return_inverse=True)[1]
    groups = np.arange(len(keys))
    x = np.zeros((len(keys), 1))
    folds = np.zeros(len(keys), dtype=int)
    outer = StratifiedGroupKFold(n_splits=3, shuffle=True, random_state=0)
    for k, (train, test) in enumerate(outer.split(x, y, groups), start=1):
        folds[test] = k
        inner = StratifiedGroupKFold(n_splits=5, shuffle=True, random_state=0)
        _, val = next(inner.split(x[train], y[train], groups[train]))
        del val
    return folds.tolist(), strata


def naive_baseline(invs: list[LeafInventory]) -> tuple[list[int], list[str]]:
    rows = [
        (f"{inv.leaf}/episode_{i:06d}", inv.stratum, n)
        for inv in invs
        for i, n in inv.lengths.items()
    ]
    rng = np.random.default_rng(0)
    order = rng.permutation(len(rows)).tolist()
    assigned: dict[int, list[int]] = {1: [], 2: [], 3: []}
    for stratum in sorted({r[1] for r in rows}):
        members = [i for i in order if rows[i][1] == stratum]
        members.sort(key=lambda i: -rows[i][2])
        for i in members:
            best = min(
                assigned,
                key=lambda k: (
                    sum(1 for j in assigned[k] if rows[j][1] == stratum),
                    sum(rows[j][2] for j in assigned[k]),
                    k,
                ),
            )
            assigned[best].append(i)
    folds = [0] * len(rows)
    for k, members in assigned.items():
        for i in members:
            folds[i] = k
    return folds, [r[1] for r in rows]


def spreads(folds: list[int], strata: list[str]) -> tuple[int, int]:
    sizes = Counter(folds)
    rare = Counter(strata).most_common()[-1][0]
    rare_per = Counter(f for f, s in zip(folds, strata, strict=True) if s == rare)
    return max(sizes.values()) - min(sizes.values()), max(rare_per.values()) - min(
        rare_per.get(k, 0) for k in sizes
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 20000])
    parser.add_argument("--leaf-episodes", type=int, default=0)
    args = parser.parse_args()
    try:
        import sklearn

        base_name, base = f"sklearn {sklearn.__version__} StratifiedGroupKFold", sklearn_baseline
    except ImportError:
        base_name, base = "naive pure-Python greedy", naive_baseline
    print(f"baseline: {base_name}")
    head = (
        f"{'episodes':>9} {'ours s':>8} {'base s':>8} {'base/ours':>9} "
        f"{'fold spread ours/base':>22} {'rare-stratum spread ours/base':>30}"
    )
    print(head)
    for n in args.sizes:
        invs = inventories(n)
        t_ours, (f_ours, s_ours) = best_of(lambda invs=invs: ours(invs))
        reps = 1 if (base is naive_baseline and n > 5000) else 3
        t_base, (f_base, s_base) = best_of(lambda invs=invs: base(invs), repeats=reps)
        so, sb = spreads(f_ours, s_ours), spreads(f_base, s_base)
        print(
            f"{n:>9} {t_ours:>8.3f} {t_base:>8.3f} {t_base / t_ours:>9.2f} "
            f"{f'{so[0]} / {sb[0]}':>22} {f'{so[1]} / {sb[1]}':>30}"
        )
    print(f"\n{'episodes':>9} {'load_splits s':>14} {'json.loads + walk s':>20} {'ratio':>7}")
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            table = build_cohort_table(get_cohort("main"), inventories(n))
            path = make_splits_from_table(table, n_folds=3, seed=0).save(Path(tmp) / f"{n}.json")
            t_load, loaded = best_of(partial(load_splits, path))
            t_bare, n_test = best_of(partial(bare_load, path))
            assert len(loaded) == n_test == n
            print(f"{n:>9} {t_load:>14.3f} {t_bare:>20.3f} {t_load / t_bare:>7.2f}")
    if args.leaf_episodes:
        bench_leaves(args.leaf_episodes)


if __name__ == "__main__":
    main()
