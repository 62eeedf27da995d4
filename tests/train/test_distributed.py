"""DDP on CPU: torchrun, gloo, 2 processes; the ranks stay in sync."""

from __future__ import annotations

import json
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


@pytest.mark.slow
def test_under_torchrun_only_rank_0_reports(shared_data, tmp_path):
    # rank 1 printed "model checkpoint: ..." too, and when rank 0 refused a
    # locked folder it trained on until torchrun's SIGTERM and printed
    # "interrupted; rerun the same command to resume"
    import socket

    out = tmp_path / "run"
    options = _tiny_options(shared_data, out)
    done = _torchrun([*options, "--steps", "1"], 29518)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("model checkpoint:") == 1
    assert done.stderr.count("training small (homography)") == 1
    holder = {"pid": os.getpid(), "host": socket.gethostname(), "command": "train"}
    (out / ".oamatcher-sfm.lock").write_text(json.dumps(holder))
    refused = _torchrun([*options, "--steps", "2"], 29519)
    assert refused.returncode != 0
    lines = refused.stderr.splitlines()
    ours = [x for x in lines if x.startswith("error") or " oamatcher_sfm." in x]
    assert len(ours) == 1, refused.stderr[-3000:]
    assert ours[0].startswith("error: --out ") and "in use by another run" in ours[0]
    assert "interrupted" not in refused.stderr
    assert "model checkpoint" not in refused.stdout
    assert "exitcode  : 130" not in refused.stderr  # rank 1 stopped, not killed


def _tiny_options(shared_data: Path, out: Path) -> list[str]:
    """`train` options of a run of seconds on the shared photos, into `out`."""
    return (
        f"--data {shared_data / 'train_photos'} --out {out} --size 64x96 "
        "--validate-every 0 --max-matches 32 --val-pairs 1 --precision fp32 "
        "--threads 1 --device cpu --workers 0"
    ).split()


def _torchrun(
    train_options: list[str],
    port: int,
    program: tuple[str, ...] = ("-m", "oamatcher_sfm.cli"),
    env: dict[str, str] | None = None,
) -> subprocess.CompletedProcess:
    """``torchrun`` of ``oamatcher-sfm train`` (or of ``program``, a script that
    runs it) on two CPU processes, with ``env`` added to the environment."""
    torchrun = shutil.which("torchrun") or str(
        Path(sys.executable).with_name("torchrun")
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    cmd = [torchrun, "--nproc_per_node=2", f"--master_port={port}"]
    cmd += [*program, "train", *train_options]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_a_data_error_on_rank_1_saves_and_stops_both_ranks(shared_data, tmp_path):
    # rank 0 went on into the step's collectives, and ended in gloo's "Connection
    # closed by peer" traceback (NCCL: waiting until torchrun ended it), the
    # steps since the start lost: no last.pt
    out = tmp_path / "run"
    options = [*_tiny_options(shared_data, out), "--steps", "10"]
    script = Path(__file__).with_name("ddp_failing_data.py")
    failed = _torchrun(options, 29520, (str(script),))
    assert failed.returncode != 0
    assert "error: cannot read image photo5.jpg: truncated" in failed.stderr
    assert "[rank0]: Traceback" not in failed.stderr, failed.stderr[-3000:]
    assert torch.load(out / "last.pt", weights_only=False)["step"] == 2


@pytest.mark.slow
@pytest.mark.parametrize(
    ("full_at", "named", "port"),
    [("last.pt.tmp", "last.pt", 29521), ("losses.jsonl", "losses.jsonl", 29522)],
)
def test_a_full_disk_on_rank_0_stops_both_ranks_with_its_sentence(
    shared_data, tmp_path, full_at, named, port
):
    # rank 1 went on into the next step's broadcast: gloo's "Connection closed
    # by peer" traceback, rank 1 ended by torchrun's SIGTERM (NCCL: waiting
    # until its timeout)
    out = tmp_path / "run"
    options = [*_tiny_options(shared_data, out), "--steps", "10"]
    options += ["--checkpoint-every", "0", "--log-every", "1"]
    script = Path(__file__).with_name("ddp_full_disk.py")
    failed = _torchrun(options, port, (str(script),), {"FULL_AT": full_at})
    said = f"error: the disk is full: {out / named} could not be written"
    assert failed.stderr.count(said) == 1, failed.stderr[-3000:]
    assert failed.returncode != 0 and "[rank1]: Traceback" not in failed.stderr
    assert "interrupted" not in failed.stderr
    assert torch.load(out / "last.pt", weights_only=False)["step"] == 2
    steps = [json.loads(x)["step"] for x in (out / "losses.jsonl").open()]
    assert steps == ([1, 2] if full_at == "losses.jsonl" else [1, 2, 3])
