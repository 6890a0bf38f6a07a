"""Run under ``torchrun --nproc_per_node=2`` by tests/dataset/test_distributed.py (gloo, CPU).

Each rank builds the dataset, iterates its DataLoader (sampler sharded by torch.distributed,
two fork workers) and writes the keys it saw, its frame count and its sampler length to
``<out>/rank<r>.json``; rank 0 also checks with an all_gather that the ranks agree on the
dataset and the number of steps.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch.distributed as dist
from torch.utils.data import DataLoader

from openh_kin.dataset import OpenHKinematics


def main(root: str, out: str, split: str) -> None:
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    ds = OpenHKinematics(root, "main", 1, split, stats_cache=False, progress=False)
    sampler = ds.sampler(shuffle=True, seed=7, pad=False)
    sampler.set_epoch(1)
    loader = DataLoader(ds, batch_size=2, sampler=sampler, collate_fn=ds.collate, num_workers=2)
    keys: list[str] = []
    frames = 0
    for batch in loader:
        keys += batch["key"]
        frames += int(batch["pad_mask"].sum())
    padded = len(ds.sampler(seed=7))  # with padding (the default) every rank has as many
    info = {"rank": rank, "world": world, "keys": keys, "frames": frames, "padded_len": padded}
    gathered: list[object] = [None] * world
    dist.all_gather_object(gathered, [len(ds), padded])
    info["agree"] = all(g == gathered[0] for g in gathered)
    Path(out, f"rank{rank}.json").write_text(json.dumps(info))
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:4])
