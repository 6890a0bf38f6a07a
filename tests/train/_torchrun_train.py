"""Run under ``torchrun --nproc_per_node=2`` by tests/train/test_distributed_train.py (gloo, CPU).

Each rank builds the training split, trains stage 2 of a tiny reference network for a few DDP
steps with :func:`openh_kin.train.staged.fit_stage` (the dataset's sampler shards the episodes)
and writes its final parameters, its initial parameters and the episodes of its shard to
``<out>/rank<r>.pt``.
"""

from __future__ import annotations

import sys

import torch
import torch.distributed as dist
from train_fixtures import TINY

from openh_kin.dataset import OpenHKinematics
from openh_kin.models.reference import ReferenceStats
from openh_kin.models.registry import build_model
from openh_kin.temporal_input import with_temporal_input
from openh_kin.train.staged import StageSchedule, fit_stage, init_distributed


def main(root: str, landmarks: str, visual: str, out: str) -> None:
    rank, world = init_distributed("cpu")
    assert world == 2 and dist.is_initialized()
    ds = with_temporal_input(
        OpenHKinematics(
            root, "main", 1, "train", stores=[landmarks, visual], stats_cache=False, progress=False
        )
    )
    torch.manual_seed(100 + rank)  # different on purpose: DDP must make them agree
    model = build_model("proposed", ReferenceStats.from_norm_stats(ds.stats), dict(TINY))
    init = {k: v.detach().clone() for k, v in model.state_dict().items()}
    fit_stage(model, 2, ds, StageSchedule(max_steps=3), batch_size=2, seed=0)
    sampler = ds.batch_sampler(2, seed=2000)
    shard = sorted({str(ds[i]["key"]) for batch in sampler for i in batch})
    torch.save(
        {"state": model.state_dict(), "init": init, "shard": shard, "rank": rank},
        f"{out}/rank{rank}.pt",
    )
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:5])
