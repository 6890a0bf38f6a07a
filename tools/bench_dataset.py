"""Benchmark OpenHKinematics through a DataLoader against bare pyarrow + h5py (and lerobot).

Writes (or reuses, ``--data DIR``) a synthetic main cohort of ``--episodes`` (default 930)
episodes over the three main leaves with LeafWriter: smooth two-arm kinematics, a recording gap
in 40 % of the porcine and cautery episodes (the cholecystectomy leaf stays gap-free, because
lerobot 0.3.3 refuses a leaf with timestamp gaps), lengths drawn around the paper's mean (134
frames), a tiny
(16x16) H.264 camera per episode so the cohort's camera check passes, a landmark store with every
episode (LandmarkStoreWriter; values are synthetic, shapes and dtypes are the real ones) and the
splits file. Then, in one run:

1. **ours**: ``OpenHKinematics(split="all", stores=[landmarks])`` (normalised, store fields and
   features) through ``DataLoader(batch_size=8, num_workers=2, collate_fn=ds.collate)``: every
   sample of one epoch, best of ``--repeat``, worker start-up included;
2. **bare**: the same arrays with no library: per episode ``pyarrow.parquet.read_table`` of the
   state, timestamp and frame-index columns converted to numpy, and ``h5py`` reads of the four
   store arrays the sample uses, in one process (the target's baseline) and split over two
   processes (``multiprocessing``, for a like-for-like core count);
3. **ours, one process**: the same samples with ``ds[i]`` in a plain loop;
4. **lerobot** (when ``import lerobot`` works, in a lerobot venv): its fastest whole-episode
   state path, a slice ``hf_dataset.select_columns([state, timestamp])[a:b]`` per episode of one
   leaf (not per-frame ``ds[i]``), against ours on the same leaf and episodes in one process.

Peak RSS of this process and of its children (DataLoader workers) is printed at the end.

Run: ``python tools/bench_dataset.py`` (``--quick``: 120 episodes, one pass).
"""

from __future__ import annotations

import argparse
import gc
import json
import multiprocessing as mp
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import DataLoader

# Measure this checkout's package, not whichever openh_kin the environment has installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from openh_kin.cohorts import get_cohort, parse_episode_key
from openh_kin.dataset import OpenHKinematics
from openh_kin.episode import ARMS, ArmStates, Episode, Intervals
from openh_kin.io.lerobot import LeafReader, LeafWriter
from openh_kin.io.stores import LandmarkStoreWriter
from openh_kin.quaternion import from_rotvec
from openh_kin.splits import make_splits

CAM = "observation.images.endoscope.left"
BARE_COLUMNS = ["observation.state", "timestamp", "frame_index"]
STORE_ARRAYS = ("landmarks", "available", "mask_desc", "depth_desc")
SHARES = (620, 200, 110)  # cholecystectomy, porcine, cautery: roughly the paper's main mix


def episode(n: int, seed: int, gap: bool, fps: float = 30.0) -> Episode:
    """Smooth two-arm kinematics; with ``gap`` a recording gap of 5 frames mid-episode."""
    rng = np.random.default_rng(seed)
    steps = np.ones(n - 1, dtype=np.int64)
    if gap:
        steps[n // 2] = 6
    fi = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
    t = fi / fps
    arms = {}
    for a in ARMS:
        pos = 0.05 * np.sin(t[:, None] * rng.uniform(0.5, 2.0, 3) + rng.uniform(0, 6, 3))
        quat = from_rotvec(rng.normal(size=3) + 0.2 * np.sin(t[:, None] + rng.uniform(0, 6, 3)))
        jaw = 0.5 + 0.5 * np.sin(t * rng.uniform(0.5, 2))
        arms[a] = ArmStates(pos + np.array([0, 0, 0.1]), quat, jaw, np.ones(n, bool))
    return Episode(
        key="k",
        leaf="l",
        episode_index=0,
        fps=fps,
        timestamp_s=t,
        frame_index=fi,
        arms=arms,
        intervals=Intervals.from_timestamps(t, fps, frame_index=fi),
        task="cholecystectomy",
        tools={"psm1": "Large Needle Driver", "psm2": "Maryland Bipolar Forceps"},
    )


def store_arrays(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    lm = rng.uniform(0.1, 0.9, (n, 2, 6, 2)).astype(np.float32)
    av = rng.random((n, 2, 6)) > 0.1
    lm[~av] = np.nan
    mask = rng.normal(size=(n, 2, 46)).astype(np.float32)
    mask[rng.random(n) < 0.05] = np.nan
    return {
        "landmarks": lm,
        "available": av,
        "mask_desc": mask,
        "depth_desc": rng.normal(size=(n, 2, 41)).astype(np.float32),
        "score": rng.random((n, 2)).astype(np.float32),
        "n_instances": np.full(n, 2, np.uint8),
    }


def write_cohort(root: Path, n_episodes: int, version: str, seed: int = 0) -> None:
    cohort = get_cohort("main")
    rng = np.random.default_rng(seed)
    total = sum(SHARES)
    counts = [max(1, round(n_episodes * s / total)) for s in SHARES]
    counts[0] += n_episodes - sum(counts)
    t0 = time.perf_counter()
    frame = np.zeros((16, 16, 3), np.uint8)
    k = 0
    for li, (spec, n_leaf) in enumerate(zip(cohort.leaves, counts, strict=True)):
        gap_share = 0.0 if li == 0 else 0.4
        with LeafWriter(
            root / spec.path, version=version, cameras={CAM: (16, 16)}, codec="libx264"
        ) as w:
            for _ in range(n_leaf):
                n = int(np.clip(rng.normal(134, 35), 40, 300))
                gap = bool(rng.random() < gap_share)
                w.add_episode(episode(n, k, gap=gap), frames={CAM: [frame] * n})
                k += 1
    splits = make_splits(root, "main")
    splits.save(root / "splits" / "main.json", force=True)
    with LandmarkStoreWriter(
        root / "landmarks" / "main.h5", parameters={"bench": True}, inputs={}, segmenter="bench"
    ) as sw:
        for key, a in splits.episodes.items():
            sw.add_episode(key, store_arrays(a.n_frames, rng))
    print(
        f"wrote {k} episodes ({sum(a.n_frames for a in splits.episodes.values())} frames), "
        f"splits and landmark store in {time.perf_counter() - t0:.1f} s"
    )


def to_numpy(table: pa.Table) -> dict[str, np.ndarray]:
    out = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
            out[name] = col.flatten().to_numpy().reshape(len(col), -1)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


def bare_items(root: Path, keys: Sequence[str]) -> list[tuple[str, str, int, int]]:
    """``(key, data file, row start, row stop)`` per episode, resolved before timing."""
    items = []
    readers: dict[str, LeafReader] = {}
    for key in keys:
        leaf, idx = parse_episode_key(key)
        r = readers.setdefault(leaf, LeafReader(root / leaf, root=root))
        m = r.meta(idx)
        items.append((key, str(m.data_file), int(m.row_range[0]), int(m.row_range[1])))
    return items


def bare_pass(items: Sequence[tuple[str, str, int, int]], store: str, v3: bool) -> int:
    """Read every episode's state columns (pyarrow) and store arrays (h5py); returns frames."""
    frames = 0
    with h5py.File(store, "r") as f:
        for key, path, _a, _b in items:
            if v3:
                idx = parse_episode_key(key)[1]
                tbl = pq.read_table(
                    path, columns=BARE_COLUMNS, filters=[("episode_index", "==", idx)]
                )
            else:
                tbl = pq.read_table(path, columns=BARE_COLUMNS)
            cols = to_numpy(tbl)
            g = f[key]
            arrs = [np.asarray(g[name][()]) for name in STORE_ARRAYS]
            if arrs[0].shape[0] != cols["timestamp"].shape[0]:
                raise SystemExit(f"{key}: store and parquet frame counts differ")
            frames += arrs[0].shape[0]
    return frames


def _bare_worker(args: tuple[list[tuple[str, str, int, int]], str, bool]) -> int:
    return bare_pass(*args)


def _cpu_s() -> float:
    """CPU seconds of this process and of its children that have exited."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def timed_cpu(fn: Callable[[], Any]) -> tuple[float, float]:
    """``(wall s, CPU s)`` of one call (children must have exited when it returns)."""
    gc.collect()  # outside the timed region
    c0, t0 = _cpu_s(), time.perf_counter()
    fn()  # joins its worker processes before returning
    return time.perf_counter() - t0, _cpu_s() - c0


def timed(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def loader_pass(ds: OpenHKinematics, workers: int) -> int:
    loader = DataLoader(
        ds,
        batch_size=8,
        sampler=ds.sampler(shuffle=False),
        collate_fn=ds.collate,
        num_workers=workers,
        multiprocessing_context=mp.get_context("fork") if workers else None,
    )
    n = 0
    it = iter(loader)
    for batch in it:
        n += len(batch["key"])
    it._shutdown_workers()  # join the workers now, so their CPU time is counted
    return n


def fresh(
    root: Path,
    stats: Any,
    stores: Sequence[Path],
    cache: bool | str,
    cache_dir: Path | None = None,
) -> OpenHKinematics:
    """A new dataset with the statistics given (nothing read yet: a cold first epoch)."""
    return OpenHKinematics(
        root,
        "main",
        1,
        "all",
        stores=list(stores),
        stats=stats,
        cache=cache,
        cache_dir=cache_dir,
        progress=False,
    )


def leaf_positions(root: Path, ds: OpenHKinematics, leaf: str) -> list[int]:
    """Sample positions of ``leaf``'s episodes in ``ds``, in the leaf's order."""
    reader = LeafReader(root / leaf, root=root)
    pos = {k: i for i, k in enumerate(ds.keys)}
    return [pos[reader.episode_key(m.episode_index)] for m in reader.episodes]


def disk_child(root: Path, cache_dir: Path, stats_dir: Path, stores: Sequence[Path]) -> None:
    """In a new process: open a dataset over a built disk cache and run its first epoch."""
    torch.set_num_threads(1)
    leaf = get_cohort("main").leaves[0].path
    c0, t0 = time.process_time(), time.perf_counter()
    ds = OpenHKinematics(
        root,
        "main",
        1,
        "all",
        stores=list(stores),
        stats_cache=stats_dir,
        cache="disk",
        cache_dir=cache_dir,
        progress=False,
    )
    c1, t1 = time.process_time(), time.perf_counter()
    mine = leaf_positions(root, ds, leaf) if not stores else list(range(len(ds)))
    c2, t2 = time.process_time(), time.perf_counter()
    one_pass(ds, mine)
    c3, t3 = time.process_time(), time.perf_counter()
    one_pass(ds, mine)
    c4, t4 = time.process_time(), time.perf_counter()
    print(
        json.dumps(
            {
                "built": ds.disk_cache_built,
                "n": len(mine),
                "open_s": t1 - t0,
                "open_cpu_s": c1 - c0,
                "first_s": t3 - t2,
                "first_cpu_s": c3 - c2,
                "second_s": t4 - t3,
                "second_cpu_s": c4 - c3,
            }
        )
    )


def run_disk_child(
    root: Path, cache_dir: Path, stats_dir: Path, stores: Sequence[Path]
) -> dict[str, Any]:
    """``disk_child`` in a new interpreter (imports outside its timings); its figures."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--disk-child", str(root)]
    cmd += [str(cache_dir), str(stats_dir), *map(str, stores)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    res: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    if res["built"]:
        raise SystemExit("the new process rebuilt the disk cache: its inputs differ")
    return res


def one_pass(ds: OpenHKinematics, items: Sequence[int] | None = None) -> int:
    """Every sample (or ``items``) once with ``ds[i]`` in this process; returns frames."""
    idx = range(len(ds)) if items is None else items
    return sum(int(ds[i]["timestamp_s"].shape[0]) for i in idx)


def bench_ours_vs_bare(root: Path, repeat: int, version: str) -> None:
    store = root / "landmarks" / "main.h5"
    t0 = time.perf_counter()
    ds0 = OpenHKinematics(
        root, "main", 1, "all", stores=[store], stats_cache=False, cache=False, progress=False
    )
    build = time.perf_counter() - t0
    n = len(ds0)
    stats = ds0.stats
    warm = fresh(root, stats, [store], "preload")
    print(
        f"\nOpenHKinematics(split='all', stores=[landmarks]): {n} episodes, "
        f"{int(ds0.lengths.sum())} frames, {len(ds0.feature_names)} features; built (statistics "
        f"fitted on {stats.n_episodes if stats else 0} training episodes) in {build:.2f} s; "
        f"cache: estimate {warm.cache_estimate_bytes / 2**20:.1f} MiB, preloaded "
        f"{warm.cache_bytes / 2**20:.1f} MiB"
    )
    items = bare_items(root, ds0.keys)
    v3 = version == "v3.0"
    s = ds0[0]
    ref = to_numpy(pq.read_table(items[0][1], columns=["observation.state"]))
    if v3:
        ref = {"observation.state": ref["observation.state"][items[0][2] : items[0][3]]}
    if not np.array_equal(s["position_m"][0].numpy(), ref["observation.state"][:, :3]):
        raise SystemExit("OpenHKinematics and pyarrow disagree on the first episode")
    disk_dir = Path(tempfile.mkdtemp(prefix="bench_dataset_disk_"))
    t0 = time.perf_counter()
    built = fresh(root, stats, [store], "disk", disk_dir)
    print(
        f"disk cache (cache='disk') built in {time.perf_counter() - t0:.2f} s: "
        f"{built.disk_cache_bytes / 2**20:.1f} MiB in {built.disk_cache_path}"
    )
    del built
    halves = [items[0::2], items[1::2]]
    ctx = mp.get_context("fork")

    def bare2() -> int:
        with ctx.Pool(2) as pool:  # a fresh pool per pass: start-up counted, as for the loader
            return sum(pool.map(_bare_worker, [(h, str(store), v3) for h in halves]))

    methods = {
        "loader_cold": (
            "DataLoader b8 w2, cold (new dataset, 1st epoch)",
            lambda: loader_pass(fresh(root, stats, [store], True), 2),
        ),
        "loader_warm": ("DataLoader b8 w2, warm (preloaded cache)", lambda: loader_pass(warm, 2)),
        "loader_disk": (
            "DataLoader b8 w2, new dataset over the disk cache",
            lambda: loader_pass(fresh(root, stats, [store], "disk", disk_dir), 2),
        ),
        "bare": ("bare pyarrow + h5py loop, 1 process", lambda: bare_pass(items, str(store), v3)),
        "bare2": ("bare pyarrow + h5py loop, 2 processes", bare2),
        "ours1_off": (
            "ds[i] 1 process, cache=False",
            lambda: one_pass(fresh(root, stats, [store], False)),
        ),
        "ours1_cold": (
            "ds[i] 1 process, cold (new dataset, 1st epoch)",
            lambda: one_pass(fresh(root, stats, [store], True)),
        ),
        "ours1_warm": ("ds[i] 1 process, warm (cache filled)", lambda: one_pass(warm)),
        "ours1_disk": (
            "ds[i] 1 process, new dataset over the disk cache",
            lambda: one_pass(fresh(root, stats, [store], "disk", disk_dir)),
        ),
    }
    wall = dict.fromkeys(methods, float("inf"))
    cpu = dict.fromkeys(methods, float("inf"))
    for _ in range(repeat):  # interleaved: every method sees the same machine load
        for name, (_, fn) in methods.items():
            dt, dc = timed_cpu(fn)
            wall[name] = min(wall[name], dt)
            cpu[name] = min(cpu[name], dc)
    head = f"access ({n} episodes, best of {repeat})"
    print(f"{head:52}{'episodes/s':>12}{'CPU ms/episode':>16}")
    for name, (label, _) in methods.items():
        print(f"{label:52}{n / wall[name]:12.1f}{1e3 * cpu[name] / n:16.2f}")
    for kind in ("cold", "warm", "disk"):
        lo = f"loader_{kind}"
        print(
            f"ratio DataLoader {kind} / bare 1-process: {wall['bare'] / wall[lo]:.2f}x wall, "
            f"{cpu['bare'] / cpu[lo]:.2f}x CPU per episode (target >= 0.5x); / bare 2-process: "
            f"{wall['bare2'] / wall[lo]:.2f}x wall"
        )
    print(
        "CPU ms/episode counts this process and its children (DataLoader workers, pool "
        "processes), so it moves less with the load; episodes/s is wall clock. Cold rows "
        "include building the dataset (statistics given, so no fitting pass)."
    )
    import shutil

    shutil.rmtree(disk_dir, ignore_errors=True)


def bench_lerobot(root: Path, repeat: int, version: str) -> None:
    print("\n== whole-episode states: OpenHKinematics vs lerobot hf_dataset slices ==")
    try:
        import lerobot
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except Exception as exc:  # lerobot absent or broken here
        print(f"lerobot not importable here ({type(exc).__name__}: {exc}); skipped")
        return
    lv = getattr(lerobot, "__version__", "?")
    reads = "v2.1" if str(lv).startswith("0.3") else "v3.0"
    if reads != version:
        print(f"lerobot {lv} reads {reads}; the data are {version}: rerun with --version {reads}")
        return
    leaf = get_cohort("main").leaves[0].path
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    c0, t0 = time.process_time(), time.perf_counter()
    lr = LeRobotDataset(f"bench/{leaf.rsplit('/', 1)[-1]}", root=root / leaf, video_backend="pyav")
    hf = lr.hf_dataset.select_columns(["observation.state", "timestamp"])
    t_open, c_open = time.perf_counter() - t0, time.process_time() - c0
    reader = LeafReader(root / leaf, root=root)
    bounds = []
    start = 0
    for m in reader.episodes:
        bounds.append((start, start + m.length))
        start += m.length
    work = Path(tempfile.mkdtemp(prefix="bench_dataset_disk_"))
    ds0 = OpenHKinematics(
        root, "main", 1, "all", stats_cache=work / "stats", cache=False, progress=False
    )
    stats = ds0.stats
    mine = leaf_positions(root, ds0, leaf)
    n = len(mine)

    def theirs() -> int:
        rows = 0
        for a, b in bounds:
            sl = hf[a:b]
            st = sl["observation.state"]
            st = torch.stack(st) if isinstance(st, list) else st
            rows += int(st.shape[0])
        return rows

    a0, b0 = bounds[0]
    lst = hf[a0:b0]["observation.state"]
    lst = torch.stack(lst) if isinstance(lst, list) else lst
    if not np.array_equal(lst[:, :3].numpy(), ds0[mine[0]]["position_m"][0].numpy()):
        raise SystemExit("lerobot and OpenHKinematics disagree on the first episode")
    t0 = time.perf_counter()
    warm = fresh(root, stats, [], True)
    t_build = time.perf_counter() - t0
    one_pass(warm, mine)  # fills the cache: later passes are warm
    t0 = time.perf_counter()
    built = fresh(root, stats, [], "disk", work / "cache")
    t_disk = time.perf_counter() - t0
    n_all, mb = len(built), built.disk_cache_bytes / 2**20
    del built
    children = [run_disk_child(root, work / "cache", work / "stats", []) for _ in range(repeat)]
    holder: dict[str, OpenHKinematics] = {}

    def cold() -> int:  # a new dataset (built outside the timing), its first pass
        return one_pass(holder.pop("ds"), mine)

    methods: dict[str, tuple[str, Callable[[], int], Callable[[], None] | None]] = {
        "off": ("OpenHKinematics ds[i], cache=False", lambda: one_pass(ds0, mine), None),
        "cold": (
            "OpenHKinematics ds[i], cold (1st epoch)",
            cold,
            lambda: holder.__setitem__("ds", fresh(root, stats, [], True)),
        ),
        "warm": ("OpenHKinematics ds[i], warm (cached)", lambda: one_pass(warm, mine), None),
        "theirs": ("LeRobotDataset.hf_dataset[a:b] (state, timestamp)", theirs, None),
    }
    wall = dict.fromkeys(methods, float("inf"))
    cpu = dict.fromkeys(methods, float("inf"))
    for _ in range(repeat):  # interleaved
        for name, (_, fn, setup) in methods.items():
            if setup is not None:
                setup()
            gc.collect()
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            wall[name] = min(wall[name], time.perf_counter() - t0)
            cpu[name] = min(cpu[name], time.process_time() - c0)
    print(
        f"lerobot {lv}, {version}, leaf {leaf}: {n} episodes, one process, best of {repeat}; "
        f"opening: LeRobotDataset {t_open:.2f} s, OpenHKinematics (statistics given) "
        f"{t_build:.2f} s"
    )
    print(f"{'':52}{'episodes/s':>12}{'CPU us/episode':>16}{'ratio wall':>12}{'ratio CPU':>11}")
    for name, (label, _, _) in methods.items():
        print(
            f"{label:52}{n / wall[name]:12.1f}{1e6 * cpu[name] / n:16.1f}"
            f"{wall['theirs'] / wall[name]:11.1f}x{cpu['theirs'] / cpu[name]:10.1f}x"
        )
    rows = {
        "disk cold": ("new process, disk cache built: 1st epoch", "first"),
        "disk second": ("new process, disk cache built: 2nd epoch", "second"),
    }
    for label, what in rows.values():
        w = min(c[f"{what}_s"] for c in children)
        c = min(c[f"{what}_cpu_s"] for c in children)
        print(
            f"{'OpenHKinematics ' + label:52}{n / w:12.1f}{1e6 * c / n:16.1f}"
            f"{wall['theirs'] / w:11.1f}x{cpu['theirs'] / c:10.1f}x"
        )
    ow = min(c["open_s"] + c["first_s"] for c in children)
    oc = min(c["open_cpu_s"] + c["first_cpu_s"] for c in children)
    tw, tc = t_open + wall["theirs"], c_open + cpu["theirs"]
    print(
        f"opening + 1st epoch, new process over the disk cache: ours {ow:.3f} s ({oc:.3f} s CPU), "
        f"LeRobotDataset opening + slices {tw:.3f} s ({tc:.3f} s CPU): {tw / ow:.1f}x wall, "
        f"{tc / oc:.1f}x CPU"
    )
    print(
        f"disk cache build (cache='disk', no cache yet, statistics given): {t_disk:.2f} s for "
        f"the split's {n_all} episodes ({mb:.1f} MiB); a new process opening it: "
        f"{min(c['open_s'] for c in children):.3f} s; LeRobotDataset opening {t_open:.2f} s "
        f"for the leaf's {n} episodes"
    )
    print(
        "ratio = lerobot's time / ours (target >= 10x). Cold: a new dataset's first pass "
        "(reads, checks, pairing, alignment, normalisation); warm: later passes (cache); "
        "new process: a fresh interpreter over the disk cache built above (best of "
        f"{repeat} processes), timed after its imports."
    )
    import shutil

    shutil.rmtree(work, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=930)
    p.add_argument("--version", choices=("v2.1", "v3.0"), default="v2.1")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--data", type=Path, default=None, help="write or reuse the cohort here")
    p.add_argument("--quick", action="store_true", help="120 episodes, one pass")
    p.add_argument(
        "--only",
        choices=("all", "loader", "lerobot"),
        default="all",
        help="run only the DataLoader-vs-bare part or only the lerobot part",
    )
    p.add_argument("--disk-child", nargs="+", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.disk_child:
        root, cache_dir, stats_dir, *stores = args.disk_child
        disk_child(root, cache_dir, stats_dir, stores)
        return 0
    if args.quick:
        args.episodes, args.repeat = 120, 1
    torch.set_num_threads(1)
    print(
        f"python {sys.version.split()[0]}, torch {torch.__version__}, pyarrow {pa.__version__}, "
        f"h5py {h5py.__version__}, numpy {np.__version__}, {os.cpu_count()} cores, "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    with tempfile.TemporaryDirectory(prefix="bench_dataset_") as d:
        root = args.data or Path(d) / f"main_{args.version}_{args.episodes}"
        if not (root / "splits" / "main.json").is_file():
            write_cohort(root, args.episodes, args.version)
        else:
            print(f"reusing the cohort in {root}")
        if args.only in ("all", "loader"):
            bench_ours_vs_bare(root, args.repeat, args.version)
        if args.only in ("all", "lerobot"):
            bench_lerobot(root, args.repeat, args.version)
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(
        f"\npeak RSS: this process {own:.1f} MiB, largest child (DataLoader worker or pool) "
        f"{kids:.1f} MiB; load average {os.getloadavg()[0]:.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
