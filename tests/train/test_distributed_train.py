"""Two-process DDP training under torchrun (gloo, CPU): identical parameters on both ranks."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from train_fixtures import make_inputs

HERE = Path(__file__).parent


@pytest.mark.slow
def test_two_ranks_end_with_identical_parameters(tmp_path: Path) -> None:
    inputs = make_inputs(tmp_path / "data")
    out = tmp_path / "out"
    out.mkdir()
    tests_dir = str(HERE.parent)
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([os.getcwd(), tests_dir]),
        "XDG_CACHE_HOME": str(tmp_path / "cache"),
    }
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--standalone",
        str(HERE / "_torchrun_train.py"),
        str(inputs["root"]),
        str(inputs["landmarks"]),
        str(inputs["visual"]),
        str(out),
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    r0, r1 = (torch.load(out / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    assert set(r0["shard"]).isdisjoint(r1["shard"])  # each rank saw its own episodes
    assert r0["init"]["input_proj.weight"].ne(r1["init"]["input_proj.weight"]).any()
    changed = 0
    for name, v in r0["state"].items():
        torch.testing.assert_close(v, r1["state"][name], rtol=0, atol=0, msg=name)
        changed += int(not torch.equal(v, r0["init"][name]))
    assert changed > 0  # it trained


@pytest.mark.slow
def test_train_command_under_torchrun_writes_one_run(tmp_path: Path) -> None:
    import json

    from train_fixtures import TINY

    inputs = make_inputs(tmp_path / "data")
    run = tmp_path / "run"
    sets = [a for k, v in TINY.items() for a in ("--set", f"{k}={json.dumps(v)}")]
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.getcwd(),
        "XDG_CACHE_HOME": str(tmp_path / "cache"),
    }
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--standalone",
        "-m",
        "openh_kin.cli.main",
        "train",
        "--root",
        str(inputs["root"]),
        "--cohort",
        "main",
        "--fold",
        "1",
        "--landmarks",
        str(inputs["landmarks"]),
        "--visual",
        str(inputs["visual"]),
        "--stages",
        "2",
        "3",
        "--max-steps",
        "3",
        "--batch-size",
        "2",
        "--no-progress",
        "--out",
        str(run),
        *sets,
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    assert "world size 2" in res.stdout
    ck = torch.load(run / "stage3.pt", weights_only=False)
    assert ck["stage"] == 3 and set(ck["selected_steps"]) == {"2", "3"}
    lines = (run / "train.log.jsonl").read_text().splitlines()
    assert lines and all(json.loads(line)["stage"] in (2, 3) for line in lines)  # rank 0 only
    steps = [json.loads(x) for x in lines if '"losses"' in x]
    assert len({(r["stage"], r["chain"], r["step"]) for r in steps}) == len(steps)
