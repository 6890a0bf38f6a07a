"""Benchmark LeafReader against the strongest bare-pyarrow and lerobot paths; check memory is flat.

Writes synthetic state-only leaves with LeafWriter into a temporary folder:

* a leaf of ``--episodes`` (default 200) episodes of ``--frames`` (default 300) frames, in v2.1
  and v3.0, and times whole-episode state reads, ``LeafReader.read_columns`` and
  ``LeafReader.read_episode``, against bare pyarrow reading the same columns into numpy, best
  of ``--repeat`` passes, all passes interleaved, with the ratio to the *fastest* bare path
  (target: LeafReader >= 0.5x). Bare paths: v2.1 (one file per episode) ``read_table`` and
  ``ParquetFile(memory_map=True).read`` per file; v3.0 (one file, one row group per episode)
  the file opened once with ``ParquetFile(memory_map=True)`` and ``read_row_group`` of the
  episode's row groups (found once from the footer, as LeafReader finds them at open), and
  for reference ``read_table(..., filters=[("episode_index", "==", i)])``, which reopens and
  scans the file per episode;
* when ``import lerobot`` works (run it in a lerobot venv): the same episodes through
  lerobot's own table, the ``LeRobotDataset.hf_dataset`` slice of each episode's rows over the
  state column (the fastest of its ``numpy`` and ``arrow`` formats), and, for reference, the
  per-frame ``dataset[i]`` a training loop would call;
* a 1,000-episode leaf (``--memory-episodes``), iterated with ``for ep in LeafReader(...)``
  while tracemalloc, pyarrow's memory pool and RSS are sampled every 100 episodes.

The load average (``os.getloadavg``) is printed before and after; ``--clock cpu`` times the rates
by the process's CPU time instead of wall time, which other jobs on a shared machine disturb
less. Run as ``python tools/bench_io.py`` (the script puts its own checkout first on
``sys.path``, so that checkout's ``openh_kin`` is measured; ``--quick`` for a smaller smoke run).
"""

from __future__ import annotations

import argparse
import gc
import os
import resource
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

# Measure this checkout's package, not whichever openh_kin the environment has installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from openh_kin.episode import ARMS, ArmStates, Episode, Intervals
from openh_kin.io.lerobot import LeafReader, LeafWriter
from openh_kin.quaternion import from_rotvec

STATE = "observation.state"
EPISODE_COLUMNS = [STATE, "timestamp", "frame_index", "episode_index", "task_index"]
EPISODE_COLUMNS += ["observation.meta.tool.psm1", "observation.meta.tool.psm2"]
"""What ``read_episode`` reads from a JHU leaf whose episode table gives the tasks."""


def synthetic_episode(n: int, seed: int, fps: float = 30.0) -> Episode:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fps
    arms = {}
    for a in ARMS:
        pos = 0.05 * np.sin(t[:, None] * rng.uniform(0.5, 2.0, 3) + rng.uniform(0, 6, 3))
        quat = from_rotvec(rng.normal(size=3) + 0.2 * np.sin(t[:, None] + rng.uniform(0, 6, 3)))
        jaw = 0.5 + 0.5 * np.sin(t * rng.uniform(0.5, 2))
        arms[a] = ArmStates(pos, quat, jaw, np.ones(n, bool))
    fi = np.arange(n, dtype=np.int64)
    return Episode(
        key=f"bench/episode_{seed:06d}",
        leaf="bench",
        episode_index=seed,
        fps=fps,
        timestamp_s=t,
        frame_index=fi,
        arms=arms,
        intervals=Intervals.single(n),
        task="cholecystectomy",
        tools={"psm1": "Large Needle Driver", "psm2": "Debakey Forceps"},
    )


def write_leaf(path: Path, n_episodes: int, n_frames: int, version: str) -> float:
    t0 = time.perf_counter()
    with LeafWriter(path, version=version) as w:
        for i in range(n_episodes):
            w.add_episode(synthetic_episode(n_frames, i))
    return time.perf_counter() - t0


def to_numpy(table: pa.Table) -> dict[str, np.ndarray]:
    out = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(col.type):
            out[name] = col.flatten().to_numpy().reshape(len(col), col.type.list_size)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


def best_rate(fn: Callable[[int], Any], n: int, repeat: int) -> float:
    """Episodes per second of ``fn(i)`` for i in range(n), best of ``repeat`` passes."""
    return best_rates([fn], n, repeat)[0]


CLOCK: Callable[[], float] = time.perf_counter
"""The timer of the rate measurements: wall time, or this process's CPU time (``--clock cpu``:
all its threads, not counting time other jobs hold the cores; for shared, loaded machines)."""


def best_rates(fns: list[Callable[[int], Any]], n: int, repeat: int) -> list[float]:
    """Like :func:`best_rate` for several functions, passes interleaved (same machine load)."""
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for k, fn in enumerate(fns):
            t0 = CLOCK()
            for i in range(n):
                fn(i)
            best[k] = min(best[k], CLOCK() - t0)
    return [n / b for b in best]


def bare_readers(leaf: Path, version: str, columns: list[str]) -> dict[str, Callable[[int], Any]]:
    """The bare pyarrow ways to read one episode's ``columns`` into numpy, by name."""
    if version == "v2.1":

        def path(i: int) -> Path:
            return leaf / f"data/chunk-000/episode_{i:06d}.parquet"

        def read_table(i: int) -> Any:
            return to_numpy(pq.read_table(path(i), columns=columns))

        def parquet_file(i: int) -> Any:
            return to_numpy(pq.ParquetFile(path(i), memory_map=True).read(columns=columns))

        return {"read_table": read_table, "ParquetFile(memory_map).read": parquet_file}
    data = leaf / "data/chunk-000/file-000.parquet"
    pf = pq.ParquetFile(data, memory_map=True)  # opened once, like LeafReader's file cache
    groups = episode_row_groups(pf)

    def row_groups(i: int) -> Any:
        g = groups[i]
        tbl = pf.read_row_group(g[0], columns=columns) if len(g) == 1 else None
        if tbl is None:
            tbl = pf.read_row_groups(g, columns=columns)
        return to_numpy(tbl)

    def filtered(i: int) -> Any:
        return to_numpy(pq.read_table(data, columns=columns, filters=[("episode_index", "==", i)]))

    return {"open once, read_row_group": row_groups, "read_table + filter (reference)": filtered}


def episode_row_groups(pf: pq.ParquetFile) -> dict[int, list[int]]:
    """``episode_index -> row groups`` from the footer's ``episode_index`` statistics."""
    md = pf.metadata
    col = md.schema.to_arrow_schema().names.index("episode_index")
    out: dict[int, list[int]] = {}
    for g in range(md.num_row_groups):
        st = md.row_group(g).column(col).statistics
        for e in range(int(st.min), int(st.max) + 1):
            out.setdefault(e, []).append(g)
    return out


def bench_versions(tmp: Path, n_eps: int, n_frames: int, repeat: int) -> dict[str, Path]:
    leaves = {}
    print(
        f"\n== whole-episode state reads: {n_eps} episodes x {n_frames} frames, states only, "
        f"best of {repeat}; ratio against the fastest bare path =="
    )
    header = (
        f"{'version':8}{'access':28}{'LeafReader ep/s':>16}{'fastest bare ep/s':>19}"
        f"{'ratio':>8}  target   fastest bare path (all bare paths, ep/s)"
    )
    print(header)
    for version in ("v2.1", "v3.0"):
        leaf = tmp / f"bench_{version}"
        dt = write_leaf(leaf, n_eps, n_frames, version)
        leaves[version] = leaf
        r = LeafReader(leaf)
        # sanity: every path gives the same numbers
        ours = r.read_columns(3, [STATE])[STATE]
        for name, fn in bare_readers(leaf, version, [STATE]).items():
            if not np.array_equal(ours, fn(3)[STATE]):
                raise SystemExit(f"{version}: LeafReader and {name} disagree on episode 3")
        rows = [
            (
                "read_columns([state])",
                lambda i, r=r: r.read_columns(i, [STATE]),
                bare_readers(leaf, version, [STATE]),
            ),
            (
                "read_episode (-> Episode)",
                lambda i, r=r: r.read_episode(i),
                bare_readers(leaf, version, EPISODE_COLUMNS),
            ),
        ]
        for name, ours_fn, bare in rows:
            rates = best_rates([ours_fn, *bare.values()], n_eps, repeat)
            a, bare_rates = rates[0], dict(zip(bare, rates[1:], strict=True))
            best = max(bare_rates, key=bare_rates.__getitem__)
            b = bare_rates[best]
            others = ", ".join(f"{k} {v:.0f}" for k, v in bare_rates.items())
            print(f"{version:8}{name:28}{a:16.0f}{b:19.0f}{a / b:8.2f}  >= 0.5   {best} ({others})")
        print(f"{'':8}(leaf written by LeafWriter in {dt:.2f} s, {n_eps / dt:.0f} episodes/s)")
    return leaves


def bench_lerobot(leaves: dict[str, Path], n_eps: int, repeat: int) -> None:
    print("\n== LeafReader vs lerobot's own table (same episodes, state column) ==")
    import logging

    # the leaves hold no video: torchcodec's loading report is noise here
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    try:
        import lerobot
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except Exception as exc:  # lerobot absent or broken in this environment
        print(f"lerobot not importable here ({type(exc).__name__}: {exc}); not measured")
        return
    version = getattr(lerobot, "__version__", "?")
    fmt = "v2.1" if version.startswith("0.3") else "v3.0"
    leaf = leaves[fmt]
    t0 = time.perf_counter()
    ds = LeRobotDataset(repo_id=f"bench/{fmt}", root=leaf)
    t_ds = time.perf_counter() - t0
    t0 = time.perf_counter()
    r = LeafReader(leaf)
    t_r = time.perf_counter() - t0
    starts = np.cumsum([0] + [m.length for m in r.episodes])  # rows of each episode, found once
    as_numpy = ds.hf_dataset.with_format("numpy", columns=[STATE])
    as_arrow = ds.hf_dataset.with_format("arrow", columns=[STATE])

    def hf_numpy(i: int) -> np.ndarray:
        return np.asarray(as_numpy[int(starts[i]) : int(starts[i + 1])][STATE])

    def hf_arrow(i: int) -> np.ndarray:
        return to_numpy(as_arrow[int(starts[i]) : int(starts[i + 1])])[STATE]

    def per_frame(i: int) -> np.ndarray:
        return np.stack([ds[int(k)][STATE].numpy() for k in range(starts[i], starts[i + 1])])

    ours = r.read_columns(1, [STATE])[STATE]
    for name, fn in (("numpy", hf_numpy), ("arrow", hf_arrow), ("per frame", per_frame)):
        if not np.array_equal(fn(1), ours):
            raise SystemExit(f"lerobot ({name}) and LeafReader disagree on episode 1")
    n = min(n_eps, 200)
    a, b_np, b_ar = best_rates(
        [lambda i: r.read_columns(i, [STATE]), hf_numpy, hf_arrow], n, repeat
    )
    n_frame = min(n_eps, 10)
    c = best_rate(per_frame, n_frame, 1)
    b = max(b_np, b_ar)
    print(f"lerobot {version} reading {fmt}: {n} episodes ({n_frame} per frame)")
    print(f"{'access':52}{'episodes/s':>12}")
    print(f"{'LeafReader.read_columns([observation.state])':52}{a:12.1f}")
    print(f"{'hf_dataset[start:stop] (numpy format)':52}{b_np:12.1f}")
    print(f"{'hf_dataset[start:stop] (arrow format, to numpy)':52}{b_ar:12.1f}")
    print(f"{'LeRobotDataset[i] for every frame (reference)':52}{c:12.1f}")
    print(f"ratio LeafReader / fastest hf_dataset slice: {a / b:.2f}x")
    print(
        f"opening the leaf: LeRobotDataset {t_ds:.2f} s (its first load builds the datasets "
        f"Arrow cache), LeafReader {t_r:.3f} s"
    )


def rss_mib() -> tuple[float, float, float]:
    """``(VmRSS, RssAnon, RssFile)`` in MiB: RssFile holds the memory-mapped parquet pages."""
    vals = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            key = line.split(":", 1)[0]
            if key in ("VmRSS", "RssAnon", "RssFile"):
                vals[key] = int(line.split()[1]) / 1024
    return vals.get("VmRSS", np.nan), vals.get("RssAnon", np.nan), vals.get("RssFile", np.nan)


def bench_memory(tmp: Path, n_eps: int, n_frames: int) -> None:
    print(f"\n== memory while iterating {n_eps} episodes x {n_frames} frames (for ep in reader) ==")
    for version in ("v2.1", "v3.0"):
        leaf = tmp / f"mem_{version}"
        write_leaf(leaf, n_eps, n_frames, version)
        gc.collect()
        reader = LeafReader(leaf)
        tracemalloc.start()
        tracemalloc.reset_peak()
        print(
            f"{version}: {'episodes':>9}{'tracemalloc MiB':>17}{'tm peak MiB':>13}"
            f"{'arrow pool MiB':>16}{'RSS MiB':>9}{'anon MiB':>10}{'file MiB':>10}"
        )
        samples = []
        t0 = time.perf_counter()
        for k, _ep in enumerate(reader, 1):
            if k % 100 == 0:
                cur, peak = tracemalloc.get_traced_memory()
                rss, anon, filed = rss_mib()
                row = (k, cur / 2**20, peak / 2**20, pa.total_allocated_bytes() / 2**20, rss, anon)
                samples.append(row)
                print(
                    f"{'':6}{k:9d}{row[1]:17.2f}{row[2]:13.2f}{row[3]:16.2f}{rss:9.1f}"
                    f"{anon:10.1f}{filed:10.1f}"
                )
                tracemalloc.reset_peak()
        dt = time.perf_counter() - t0
        tracemalloc.stop()
        cur = [s[1] for s in samples]
        anon_mib = [s[5] for s in samples]
        print(
            f"{'':6}growth from episode 100 to {samples[-1][0]}: tracemalloc "
            f"{cur[-1] - cur[0]:+.2f} MiB, anonymous RSS {anon_mib[-1] - anon_mib[0]:+.1f} MiB; "
            f"{n_eps / dt:.0f} episodes/s under tracemalloc"
        )
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"process peak RSS (ru_maxrss): {maxrss:.1f} MiB")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--memory-episodes", type=int, default=1000)
    p.add_argument("--memory-frames", type=int, default=240)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="40 episodes, 200 for memory")
    p.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="time the rates by wall time or by this process's CPU time (shared machines)",
    )
    args = p.parse_args(argv)
    global CLOCK
    CLOCK = time.process_time if args.clock == "cpu" else time.perf_counter
    if args.quick:
        args.episodes, args.memory_episodes, args.repeat = 40, 200, 1
    import openh_kin

    print(f"python {sys.version.split()[0]}, pyarrow {pa.__version__}, numpy {np.__version__}")
    print(f"openh_kin from {Path(openh_kin.__file__).parent}")
    print("load average (1, 5, 15 min) at start: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    print(f"rates timed by {'CPU' if args.clock == 'cpu' else 'wall'} time, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory(prefix="bench_io_") as d:
        tmp = Path(d)
        # lerobot's datasets cache goes to the temporary folder too: the run leaves nothing
        os.environ.setdefault("HF_DATASETS_CACHE", str(tmp / "hf_datasets_cache"))
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        leaves = bench_versions(tmp, args.episodes, args.frames, args.repeat)
        bench_lerobot(leaves, args.episodes, args.repeat)
        bench_memory(tmp, args.memory_episodes, args.memory_frames)
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
