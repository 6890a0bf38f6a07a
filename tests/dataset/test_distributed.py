"""Two processes under torchrun (gloo on CPU): ranks see disjoint episodes whose union is the split."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from openh_kin.dataset import OpenHKinematics

HERE = Path(__file__).parent


@pytest.mark.slow
@pytest.mark.parametrize("split", ["train", "all"])
def test_torchrun_two_ranks_shard_the_split(synth_main: Path, tmp_path: Path, split: str):
    out = tmp_path / "out"
    out.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.getcwd()}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--standalone",
        str(HERE / "_torchrun_shards.py"),
        str(synth_main),
        str(out),
        split,
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in range(2)]
    ds = OpenHKinematics(synth_main, "main", 1, split, stats_cache=False, progress=False)
    a, b = (set(r["keys"]) for r in ranks)
    assert len(ranks[0]["keys"]) == len(a) and len(ranks[1]["keys"]) == len(b)
    assert not a & b  # disjoint
    assert a | b == set(ds.keys)  # union is the split
    assert abs(len(a) - len(b)) <= 1
    assert abs(ranks[0]["frames"] - ranks[1]["frames"]) <= int(ds.lengths.max())
    assert ranks[0]["padded_len"] == ranks[1]["padded_len"] == (len(ds) + 1) // 2
    assert all(r["agree"] and r["world"] == 2 for r in ranks)
