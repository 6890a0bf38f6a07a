"""Benchmark: making the splits of 1k / 5k / 20k episodes, against a baseline, side by side.

Ours: ``build_cohort_table`` (in-memory leaf inventories of a main-like cohort, three
settings in the proportions 80 / 17.5 / 2.5 %), ``make_splits_from_table`` (folds, validation,
the ``Splits`` object) and ``Splits.to_json`` (canonical JSON and checksum), best of three.

Baseline: scikit-learn's ``StratifiedGroupKFold`` when it is importable (3 outer folds, and
for validation an inner 5-fold ``StratifiedGroupKFold`` of each training part, keeping its
first fold), else a naive pure-Python version of our greedy assignment that recomputes fold
loads by summation at every step. Balance columns report the spread (max - min) of test-fold
sizes in groups and of the smallest stratum's count per test fold.

Run: ``python tools/bench_splits.py`` (add ``--sizes 1000 5000 20000``).
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from openh_kin.cohorts import LeafInventory, build_cohort_table, get_cohort
from openh_kin.splits import make_splits_from_table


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


if __name__ == "__main__":
    main()
