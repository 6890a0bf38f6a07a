"""Benchmark ``openh_kin.convert`` (v2.1 -> v3.0) against lerobot's own converter.

Writes one clean synthetic v2.1 leaf (``make_cohort(..., "cao")``: no quirks, no gaps, one
AV1 camera, ``--episodes`` episodes of ``--frames`` frames at ``--resolution``) into a temporary
folder, then times, on copies of that same leaf:

* ``openh_kin.convert.convert_leaf(..., to="v3.0")`` with ``--jobs`` 1 and 2 (reading through
  LeafReader, image statistics of every frame, stream-copy join), best of ``--repeat``;
* lerobot's ``lerobot.scripts.convert_dataset_v21_to_v30.convert_dataset(repo_id, root=...,
  push_to_hub=False, force_conversion=True)`` when lerobot (>= 0.4) is importable (it converts in
  place: each pass gets a fresh copy, and the copy is not timed); otherwise it says
  "not measured".

Prints episodes/s and frames/s of each. Run from the repository root: ``python
tools/bench_convert.py`` (``--quick`` for a smoke run); run it with the lerobot venv's python to
get both figures from one process on one machine.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from openh_kin.convert import convert_leaf
from openh_kin.io.lerobot import LeafReader
from openh_kin.synth import make_cohort

LEAF = "Surgical/jhu/imerse/cao_cautery_combined"


def _resolution(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def bench_ours(src: Path, work: Path, jobs: int, repeat: int) -> float:
    best = float("inf")
    for k in range(repeat):
        out = work / f"ours-j{jobs}-{k}"
        t0 = time.perf_counter()
        convert_leaf(src, out, to="v3.0", jobs=jobs)
        best = min(best, time.perf_counter() - t0)
        shutil.rmtree(out)
    return best


def bench_lerobot(src: Path, work: Path, repeat: int) -> tuple[float | None, str]:
    try:
        mod = importlib.import_module("lerobot.scripts.convert_dataset_v21_to_v30")
        from importlib.metadata import version

        ver = version("lerobot")
    except Exception as exc:  # any import failure means: not measured
        return None, f"not measured (lerobot's converter is not importable here: {exc})"
    logging.getLogger().setLevel(logging.WARNING)
    best = float("inf")
    for k in range(repeat):
        copy = work / f"lerobot-{k}" / "leaf"
        shutil.copytree(src, copy)
        t0 = time.perf_counter()
        mod.convert_dataset("local/bench", root=copy, push_to_hub=False, force_conversion=True)
        best = min(best, time.perf_counter() - t0)
        shutil.rmtree(copy.parent)
    return best, f"lerobot {ver}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--frames", type=int, default=90, help="frames per episode")
    ap.add_argument("--resolution", type=_resolution, default=(320, 180))
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="4 episodes of 30 frames, 1 pass")
    args = ap.parse_args(argv)
    if args.quick:
        args.episodes, args.frames, args.repeat = 4, 30, 1
    with tempfile.TemporaryDirectory(prefix="bench-convert-") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        make_cohort(
            work / "src",
            "cao",
            episodes=args.episodes,
            resolution=args.resolution,
            episode_frames=(args.frames, args.frames),
            gap_share=0.0,
            seed=0,
        )
        src = work / "src" / LEAF
        n_eps = len(LeafReader(src))
        n_frames = n_eps * args.frames
        w, h = args.resolution
        print(
            f"clean v2.1 leaf: {n_eps} episodes x {args.frames} frames, {w}x{h} AV1, one camera "
            f"(written in {time.perf_counter() - t0:.1f} s)"
        )
        rows = []
        for jobs in (1, 2):
            s = bench_ours(src, work, jobs, args.repeat)
            rows.append((f"openh-kin convert --jobs {jobs}", s))
        s_lr, what = bench_lerobot(src, work, args.repeat)
        if s_lr is not None:
            rows.append((f"{what} convert_dataset_v21_to_v30", s_lr))
        else:
            print(f"lerobot: {what}")
        for name, s in rows:
            print(
                f"  {name:<48} {s:7.2f} s  {n_eps / s:8.1f} episodes/s  {n_frames / s:9.0f} frames/s"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
