"""DDP on CPU: torchrun, gloo, 2 processes; the ranks stay in sync."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from oamatcher_sfm.model.oamatcher import OAMatcher
from oamatcher_sfm.train.config import TrainConfig
from oamatcher_sfm.train.run import build_model_config

WORKER = Path(__file__).with_name("ddp_worker.py")


@pytest.mark.slow
def test_ddp_gloo_two_processes(shared_data, tmp_path):
    torchrun = shutil.which("torchrun") or str(
        Path(sys.executable).with_name("torchrun")
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        torchrun,
        "--nproc_per_node=2",
        "--master_port=29517",
        str(WORKER),
        str(shared_data / "train_photos"),
        str(tmp_path),
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=False)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=False)
    assert r0["world"] == r1["world"] == 2
    # each rank takes its own slice of every step: samples (step*2 + rank)
    assert r0["seen"] == [0, 2] and r1["seen"] == [1, 3]
    params = [k for k in r0["state"] if "running" not in k and "num_batches" not in k]
    assert all(torch.equal(r0["state"][k], r1["state"][k]) for k in params)
    torch.manual_seed(0)
    init = OAMatcher(build_model_config(TrainConfig(max_matches_train=32))).state_dict()
    assert not torch.equal(
        init["backbone.conv1.weight"], r0["state"]["backbone.conv1.weight"]
    )
    assert (tmp_path / "last.pt").exists() and (tmp_path / "losses.jsonl").exists()
