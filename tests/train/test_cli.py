"""`oamatcher-sfm train`: options reach the config; a tiny run writes a loadable
checkpoint and resumes; a bad data folder is one clear sentence."""

from __future__ import annotations

import json

import pytest

from oamatcher_sfm.cli import build_parser, main
from oamatcher_sfm.model.checkpoint import load_checkpoint
from oamatcher_sfm.train.arguments import config_from_args
from oamatcher_sfm.train.datasets.colmap import ColmapDataConfig


def test_train_options_map_to_config():
    args = build_parser().parse_args(
        ["train", "--size", "64x96", "--lr", "0.002", "--until", "08:00",
         "--model-preset", "paper", "--precision", "fp32"]
    )  # fmt: skip
    cfg = config_from_args(args)
    assert (cfg.data.height, cfg.data.width) == (64, 96)
    assert cfg.optim.lr == 0.002 and cfg.trainer.until == "08:00"
    assert cfg.model_preset == "paper" and cfg.trainer.precision == "fp32"
    assert cfg.optim.weight_decay == 0.1 and cfg.optim.grad_clip == 0.5  # preset
    md = config_from_args(build_parser().parse_args(["train", "--preset", "megadepth"]))
    assert md.data.kind == "megadepth" and md.data.max_side == 840
    # COLMAP pair selection: the defaults are ColmapDataConfig's
    colmap = ["train", "--preset", "colmap", "--min-shared", "12", "--min-overlap"]
    small = config_from_args(build_parser().parse_args([*colmap, "0.05"]))
    assert (small.data.min_shared, small.data.min_overlap) == (12, 0.05)
    default = ColmapDataConfig()
    assert (md.data.min_shared, md.data.min_overlap) == (50, 0.1)
    assert (default.min_shared, default.min_overlap) == (50, 0.1)


@pytest.mark.parametrize(
    ("flag", "value", "says"),
    [
        ("--size", "60x60", "'60' is not a positive multiple of 8"),
        ("--size", "240", "'240' is not HxW"),
        ("--max-side", "100", "'100' is not a positive multiple of 8"),
        ("--until", "25:00", "'25:00' is not HH:MM"),
        ("--precision", "fp16", "'fp16' is not one of"),
        ("--model-preset", "huge", "'huge' is not paper or small"),
        ("--log-every", "0", "must be 1 or more, got 0"),
        ("--batch-size", "0", "must be 1 or more, got 0"),
        # these trained: --steps -1 wrote the starting weights as a model.pt
        ("--steps", "-1", "must be 1 or more, got -1"),
        ("--steps", "0", "must be 1 or more, got 0"),
        ("--decay-every", "0", "must be 1 or more, got 0"),
        ("--seed", "-1", "must be 0 or more, got -1"),
        ("--workers", "-1", "must be 0 or more, got -1"),
        ("--val-pairs", "-2", "must be 0 or more, got -2"),
        ("--threads", "0", "must be 1 or more, got 0"),
        ("--lr", "-0.001", "must be 0 or more, got -0.001"),
        ("--grad-clip", "0", "must be a number above 0, got 0"),
        ("--max-minutes", "nan", "must be 0 or more, got nan"),
        ("--zoom", "0.5", "must be 1 or more, got 0.5"),
        ("--lr", "fast", "'fast' is not a number"),
        ("--min-shared", "0", "must be 1 or more, got 0"),
        ("--min-overlap", "1", "must be a number from 0 up to (not including) 1"),
    ],
)
def test_malformed_options_are_one_line_before_training(flag, value, says, capsys):
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(["train", flag, value])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}: {says}" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("value", "says"),
    [
        ("cuda", "cuda: no CUDA device on this machine; use --device cpu (or auto)"),
        ("cuda:0", "'cuda:0' is not auto, cpu or cuda"),
    ],
)
def test_a_device_the_machine_lacks_is_one_line(value, says, capsys, monkeypatch):
    # --device cuda without CUDA was a traceback from torch.cuda.set_device
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(["train", "--device", value])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"argument --device: {says}" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("flag", "value", "says"),
    [
        ("--until", "25:99", "'25:99' is not HH:MM"),
        ("--model-preset", "huge", "'huge' is not paper or small"),
        ("--threads", "0", "must be 1 or more, got 0"),
        ("--steps", "0", "must be 1 or more, got 0"),
        ("--max-minutes", "-5", "must be 0 or more, got -5"),
        ("--validate-every", "-1", "must be 0 or more, got -1"),
    ],
)
def test_train_default_malformed_options_are_one_line(flag, value, says, capsys):
    # pipelines/train_default.py took these unchecked: a traceback (ValueError
    # from datetime, from the preset table, RuntimeError from torch) at start.
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "pipelines" / "train_default.py"
    spec = importlib.util.spec_from_file_location("train_default", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with pytest.raises(SystemExit) as exit_:
        module.main([flag, value])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}: {says}" in err and "Traceback" not in err


def test_train_cli_tiny_run_and_resume(shared_data, tmp_path, retain_requests):
    argv = ["train", "--data", str(shared_data / "train_photos"), "--out",
            str(tmp_path), "--size", "64x96", "--steps", "1", "--validate-every", "0",
            "--max-matches", "32", "--val-pairs", "1", "--log-every", "1",
            "--precision", "fp32", "--threads", "1"]  # fmt: skip
    assert main([*argv, "--memory", "retain"]) == 0
    assert retain_requests == [1]
    model, meta = load_checkpoint(tmp_path / "model.pt")
    assert meta["extra"]["step"] == 1
    assert json.loads(meta["extra"]["train_config"])["data"]["height"] == 64
    argv[argv.index("--steps") + 1] = "2"
    assert main(argv) == 0  # resumes from last.pt: one more step
    assert retain_requests == [1]  # by default freed memory is released
    lines = (tmp_path / "losses.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2]


def test_train_cli_missing_data_is_one_sentence(tmp_path, capsys):
    code = main(["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert "photo folder" in err and "nope" in err and "Traceback" not in err


def test_train_from_the_shipped_checkpoint(shared_data, tmp_path):
    from oamatcher_sfm.matcher import DEFAULT_WEIGHTS

    shipped, _ = load_checkpoint(DEFAULT_WEIGHTS)
    argv = ["train", "--data", str(shared_data / "train_photos"), "--out",
            str(tmp_path), "--size", "64x96", "--steps", "1", "--validate-every", "0",
            "--max-matches", "32", "--val-pairs", "1", "--model-preset", "small",
            "--precision", "fp32", "--threads", "1", "--lr", "0",
            "--init", str(DEFAULT_WEIGHTS)]  # fmt: skip
    assert main(argv) == 0
    model, _ = load_checkpoint(tmp_path / "model.pt")
    name = "backbone.conv1.weight"
    ref = shipped.state_dict()
    same = [k for k, v in model.state_dict().items() if v.equal(ref[k])]
    assert name in ref and len(same) > 0.5 * len(ref)  # started from its weights


def _train_in_background(shared_data, out, size="64x96"):
    """A small training run with a data worker, in its own process group, once it
    has logged two steps; and its argv."""
    import subprocess
    import sys
    import time

    argv = [sys.executable, "-m", "oamatcher_sfm.cli", "train", "--data",
            str(shared_data / "train_photos"), "--out", str(out), "--size",
            size, "--steps", "100000", "--validate-every", "0", "--max-matches",
            "32", "--val-pairs", "1", "--log-every", "1", "--precision", "fp32",
            "--threads", "1", "--workers", "1"]  # fmt: skip
    proc = subprocess.Popen(
        argv, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    losses = out / "losses.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if losses.is_file() and len(losses.read_text().splitlines()) >= 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.stderr.read()
    return proc, argv


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])  # Ctrl-C, a job scheduler
def test_ctrl_c_saves_after_the_step_and_the_rerun_resumes(shared_data, tmp_path, sig):
    # Ctrl-C in a terminal and SLURM's scancel signal the whole process group,
    # the data worker too (which PyTorch lets die of a SIGTERM)
    import os
    import signal

    proc, argv = _train_in_background(shared_data, tmp_path)
    losses = tmp_path / "losses.jsonl"
    os.killpg(proc.pid, getattr(signal, sig))
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "rerun the same command to resume" in err and "Traceback" not in err
    steps = [json.loads(x)["step"] for x in losses.read_text().splitlines()]
    _, meta = load_checkpoint(tmp_path / "model.pt")
    assert meta["extra"]["step"] == steps[-1] >= 2  # the step in progress finished
    argv = argv[3:]
    argv[argv.index("--steps") + 1] = str(steps[-1] + 1)
    assert main(argv) == 0  # resumes from last.pt: one more step
    after = [json.loads(x)["step"] for x in losses.read_text().splitlines()]
    assert after == [*steps, steps[-1] + 1]


def test_a_second_signal_aborts_at_once_and_leaves_no_process(shared_data, tmp_path):
    import os
    import signal
    import time

    # 1-second steps, so that the second signal comes while a step runs
    proc, _ = _train_in_background(shared_data, tmp_path, size="240x320")
    os.killpg(proc.pid, signal.SIGTERM)
    time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGTERM)  # the second: no waiting for the step
    _, err = proc.communicate(timeout=60)  # no data worker left to wait for
    assert proc.returncode == 130, err
    assert "rerun the same command to resume" in err
    time.sleep(1.0)
    with pytest.raises(ProcessLookupError):  # the whole group is gone
        os.killpg(proc.pid, 0)


def test_an_error_in_a_step_ends_the_run_with_its_data_worker(shared_data, tmp_path):
    # Uncaught, the error keeps the loader alive until Python's exit handler,
    # which would wait forever for a worker that ignores its SIGTERM.
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from oamatcher_sfm.cli import main\n"
        "from oamatcher_sfm.train.trainer import Trainer\n"
        "step = Trainer.train_step\n"
        "def failing(self, batch):\n"
        "    if self.step == 2:\n"
        "        raise RuntimeError('a failing step')\n"
        "    return step(self, batch)\n"
        "Trainer.train_step = failing\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    argv = [sys.executable, "-c", code, "train", "--data",
            str(shared_data / "train_photos"), "--out", str(tmp_path), "--size",
            "64x96", "--validate-every", "0", "--max-matches", "32",
            "--val-pairs", "1", "--precision", "fp32", "--threads", "1",
            "--workers", "1"]  # fmt: skip
    run = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert run.returncode == 1 and "RuntimeError: a failing step" in run.stderr


@pytest.mark.parametrize(
    ("layout", "says"),
    [
        ({}, "no image files found in {d}; pass a folder of photos as --data."),
        (
            {"a.jpg": 1, "val/": None},
            "{d}/val holds no photo to validate on; put held-out photos",
        ),
        ({"val/a.jpg": 1}, "{d} holds photos only in val/, which is held out for"),
        ({"a.jpg": 1, "data": "a.jpg"}, "--data {d}/a.jpg is a file; pass the folder"),
        ({"a.jpg": 1, "init": "gone.pt"}, "--init {d}/gone.pt is not a file; give a"),
    ],
)
def test_a_photo_folder_it_cannot_train_on_is_one_sentence(
    shared_data, tmp_path, layout, says, capsys
):
    # these read "no image files found in D (exclude='', only='val')", "photo
    # folder D/a.jpg does not exist" and, for --init, "(or weights='random' for
    # an untrained model)", an option of another command
    photo = (shared_data / "train_photos" / "train" / "100075.jpg").read_bytes()
    folder = tmp_path / "photos"
    folder.mkdir()
    layout = dict(layout)
    data, init = layout.pop("data", ""), layout.pop("init", "")
    for name in layout:
        if name.endswith("/"):
            (folder / name).mkdir()
        else:
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            (folder / name).write_bytes(photo)
    argv = ["train", "--data", str(folder / data), "--out", str(tmp_path / "run")]
    argv += ["--init", str(folder / init)] if init else []
    assert main([*argv, "--size", "64x64", "--steps", "1"]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("error: " + says.format(d=folder)) and len(err.split("\n")) == 2
    )
