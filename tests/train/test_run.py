"""`train.run`: the datasets a training config builds; one run per folder."""

from __future__ import annotations

import json
import os
import socket

import pytest
import torch

from oamatcher_sfm.errors import CheckpointError, DataError
from oamatcher_sfm.train.config import preset
from oamatcher_sfm.train.run import build_datasets, train


def test_a_photo_folder_of_one_photo_trains_on_it(shared_data, tmp_path, caplog):
    photo = shared_data / "train_photos" / "train" / "100075.jpg"
    (tmp_path / "only.jpg").write_bytes(photo.read_bytes())
    cfg = preset("homography").replace(
        data__root=str(tmp_path), data__height=64, data__width=64, data__val_pairs=1
    )
    train, val = build_datasets(cfg)
    assert [p.name for p in train.photos] == ["only.jpg"]
    assert train[0]["image0"].shape == (1, 64, 64) and len(val) == 1
    # its validation pairs are of the photo trained on: said, not left to guess
    assert f"{tmp_path} holds one photo: the validation pairs are made of" in (
        caplog.text
    )


def _one_step(shared_data, **changes):
    """A one-step homography run on 64 x 64 crops of the training photos."""
    settings = {
        "data__root": str(shared_data / "train_photos"),
        "data__height": 64,
        "data__width": 64,
        "data__val_pairs": 1,
        "trainer__max_steps": 1,
        "trainer__validate_every": 0,
    }
    return preset("homography").replace(**{**settings, **changes})


def test_a_run_folder_another_live_run_holds_is_refused(shared_data, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    lock = out / ".oamatcher-sfm.lock"
    other = {"pid": os.getppid(), "host": socket.gethostname(), "command": "train"}
    lock.write_text(json.dumps(other))
    cfg = _one_step(shared_data)
    with pytest.raises(
        DataError, match=f"in use by another run \\(pid {os.getppid()}"
    ) as e:
        train(cfg, out, device="cpu")
    assert str(e.value).startswith("--out ") and "another --out (if" in str(e.value)
    assert sorted(p.name for p in out.iterdir()) == [lock.name]  # nothing written


def test_a_model_without_its_training_checkpoint_is_not_replaced(shared_data, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "model.pt").write_bytes(b"weights of an earlier run")
    cfg = _one_step(shared_data)
    with pytest.raises(DataError, match="holds a model.pt but no last.pt"):
        train(cfg, out, device="cpu")
    assert (out / "model.pt").read_bytes() == b"weights of an earlier run"


def test_a_run_folder_of_another_kind_or_in_the_data_is_refused(shared_data, tmp_path):
    # all three were trained into without a word: last.pt, model.pt and
    # losses.jsonl among a reconstruction's files, or among the photos
    photos = tmp_path / "photos"
    photos.mkdir()
    for photo in sorted((shared_data / "train_photos" / "val").iterdir())[:3]:
        (photos / photo.name).write_bytes(photo.read_bytes())
    recon = tmp_path / "recon"
    recon.mkdir()
    (recon / "reconstruct.log").write_text("[12:00:00 INFO] stage pairs\n")
    cfg = _one_step(shared_data, data__root=str(photos))
    before = sorted(tmp_path.rglob("*"))
    refused = {
        recon: f"--out {recon} is the output folder of an oamatcher-sfm "
        "reconstruction: the training run's checkpoints and logs would be mixed "
        "into it; choose another --out",
        photos: f"--out {photos} is --data {photos}: the training run's "
        "checkpoints and logs would be mixed into the data it trains on; choose "
        f"an --out outside {photos}",
        photos / "run": f"--out {photos / 'run'} lies inside --data {photos}: the "
        "training run's checkpoints and logs would be mixed into the data it "
        f"trains on; choose an --out outside {photos}",
    }
    for out, said in refused.items():
        with pytest.raises(DataError) as err:
            train(cfg, out, device="cpu")
        assert str(err.value) == said
    assert sorted(tmp_path.rglob("*")) == before  # nothing written
    # a training run's own lock, left by a run that was killed, is no other run
    run = tmp_path / "run"
    run.mkdir()
    (run / ".oamatcher-sfm.lock").write_text('{"pid": 1, "host": "elsewhere"}')
    synthetic = _one_step(shared_data, data__kind="synthetic", data__root=str(run))
    with pytest.raises(DataError, match="in use by another run \\(pid 1 on else"):
        train(synthetic, run, device="cpu")  # the synthetic kind reads no --data


def test_no_validation_pairs_write_no_validation_metrics(shared_data, tmp_path, caplog):
    cfg = _one_step(
        shared_data,
        data__val_pairs=0,
        max_matches_train=32,
        trainer__validate_every=1,
        trainer__precision="fp32",
    )
    assert train(cfg, tmp_path / "run", device="cpu").is_file()
    assert not (tmp_path / "run" / "val.jsonl").exists()
    assert "no validation pairs" in caplog.text


def test_a_resumed_run_drops_the_log_lines_past_its_checkpoint(shared_data, tmp_path):
    # killed (kill -9) after its last checkpoint, a run had logged steps that
    # the resumed run logged again: losses.jsonl read steps 1, 2, 3, 2
    out = tmp_path / "run"
    cfg = _one_step(shared_data, max_matches_train=32, trainer__precision="fp32")
    cfg = cfg.replace(trainer__log_every=1)
    train(cfg, out, device="cpu")
    losses, val = out / "losses.jsonl", out / "val.jsonl"
    first = losses.read_text()
    with open(losses, "a") as f:  # what the killed run wrote after last.pt
        f.write('{"loss": 9.0, "step": 2}\n{"loss": 9.0, "step": 3}\n{"loss": 9.')
    val.write_text('{"auc": 0.5, "step": 1}\n{"auc": 0.25, "step": 2}\n')
    train(cfg.replace(trainer__max_steps=2), out, device="cpu")
    lines = losses.read_text().splitlines(keepends=True)
    assert lines[0] == first and [json.loads(x)["step"] for x in lines] == [1, 2]
    assert json.loads(lines[1])["loss"] != 9.0  # the step trained again
    assert val.read_text() == '{"auc": 0.5, "step": 1}\n'
    assert not list(out.glob("*.tmp"))
    # a rerun of the finished run validates its last step once, not again
    validated = cfg.replace(trainer__max_steps=2, trainer__validate_every=1)
    train(validated, out, device="cpu")
    train(validated, out, device="cpu")
    assert [json.loads(x)["step"] for x in val.read_text().splitlines()] == [1, 2]


def test_init_from_a_runs_last_pt_starts_a_new_run_from_its_weights(
    shared_data, tmp_path, caplog
):
    # --init RUN/last.pt was refused: "not an OAMatcher checkpoint (no format
    # tag); save it with oamatcher_sfm.model.checkpoint.save_checkpoint"
    import logging

    from oamatcher_sfm.errors import CheckpointError
    from oamatcher_sfm.model.checkpoint import load_checkpoint

    first, second = tmp_path / "first", tmp_path / "second"
    cfg = _one_step(shared_data, max_matches_train=32, trainer__precision="fp32")
    train(cfg, first, device="cpu")
    caplog.set_level(logging.INFO)
    train(cfg.replace(optim__lr=0.0), second, init=first / "last.pt", device="cpu")
    assert f"weights of {first / 'last.pt'} at step 1 (a new run" in caplog.text
    a, _ = load_checkpoint(first / "model.pt")
    b, meta = load_checkpoint(second / "model.pt")
    assert meta["extra"]["step"] == 1  # its own step 1, not the first run's 2
    name = "backbone.conv1.weight"
    assert torch.equal(a.state_dict()[name], b.state_dict()[name])
    with pytest.raises(CheckpointError, match="resume state of a training run") as e:
        load_checkpoint(first / "last.pt")  # e.g. reconstruct --weights RUN/last.pt
    assert f"pass {first / 'model.pt'}" in str(e.value)


def test_a_run_resumed_with_other_settings_says_so_and_uses_them(
    shared_data, tmp_path, caplog
):
    # resumed with another --data / --size / --lr, a run went on without a word,
    # and with the learning rate of its checkpoint, not the one asked for
    from oamatcher_sfm.train.optim import lr_factor
    from oamatcher_sfm.train.run import config_changes

    out = tmp_path / "run"
    cfg = _one_step(shared_data, max_matches_train=32, trainer__precision="fp32")
    cfg = cfg.replace(trainer__log_every=1)
    train(cfg, out, device="cpu")
    again = cfg.replace(trainer__max_steps=2, trainer__max_minutes=5.0)
    assert config_changes(cfg.to_dict(), again.to_dict()) == []  # how long: free
    other = again.replace(data__width=96, optim__lr=0.002)
    train(other, out, device="cpu")
    assert (
        f"{out / 'last.pt'} was trained to step 1 with data.width=64, optim.lr=0.008;"
        " it continues with data.width=96, optim.lr=0.002"
    ) in caplog.text
    last = json.loads((out / "losses.jsonl").read_text().splitlines()[-1])
    assert last["step"] == 2
    assert last["lr"] == pytest.approx(0.002 * lr_factor(2, other.optim))


def test_a_run_resumed_with_another_network_names_the_one_it_was_trained_as(
    shared_data, tmp_path
):
    # the sentence told a command-line user to "build the model with the
    # checkpoint's config"
    out = tmp_path / "run"
    cfg = _one_step(shared_data, max_matches_train=32, trainer__precision="fp32")
    train(cfg, out, device="cpu")
    paper = cfg.replace(model_preset="paper", trainer__max_steps=2)
    with pytest.raises(CheckpointError) as err:
        train(paper, out, device="cpu")
    assert str(err.value) == (
        f"{out / 'last.pt'} was trained with --model-preset small, another network "
        "than this run's; rerun with --model-preset small to resume it, or choose "
        "another --out for a new run."
    )
    assert torch.load(out / "last.pt", weights_only=False)["step"] == 1
    for init in (out / "model.pt", out / "last.pt"):  # "pick the matching one"
        with pytest.raises(CheckpointError) as err:
            train(paper, tmp_path / "new", init=init, device="cpu")
        assert str(err.value) == (
            f"{init} holds the --model-preset small network, not this run's; give "
            "--model-preset small to start from it, or leave --init out to start "
            "from random weights."
        )


def test_a_rerun_at_or_past_its_steps_says_there_is_nothing_to_train(
    shared_data, tmp_path, caplog
):
    # a rerun with --steps 1 of a run at step 2 printed its model.pt, of step 2,
    # without a word
    out = tmp_path / "run"
    cfg = _one_step(shared_data, max_matches_train=32, trainer__precision="fp32")
    train(cfg.replace(trainer__max_steps=2), out, device="cpu")
    with caplog.at_level("WARNING"):
        train(cfg, out, device="cpu")
    assert (
        f"{out / 'last.pt'} is at step 2 and --steps is 1: nothing to train"
    ) in caplog.text
    assert torch.load(out / "last.pt", weights_only=False)["step"] == 2


def test_a_run_resumed_on_another_number_of_processes_says_so(
    shared_data, tmp_path, caplog
):
    # a torchrun run resumed as one process went on with a step of fewer pairs
    # (and other samples) without a word
    out = tmp_path / "run"
    cfg = _one_step(shared_data, max_matches_train=32, trainer__precision="fp32")
    train(cfg, out, device="cpu")
    state = torch.load(out / "last.pt", weights_only=False)
    assert state["world"] == 1
    state["world"] = 4  # as torchrun --nproc_per_node 4 saves it
    torch.save(state, out / "last.pt")
    with caplog.at_level("WARNING"):
        train(cfg.replace(trainer__max_steps=2), out, device="cpu")
    assert (
        f"{out / 'last.pt'} was trained on 4 process(es) and continues on 1: a step "
        "takes 1 pair(s) instead of 4, at the same learning rate"
    ) in caplog.text


def test_photos_too_small_to_show_anything_are_left_out(shared_data, tmp_path, caplog):
    # a folder of 1x1 icons trained for as long as asked, on flat grey pairs
    import cv2

    photo = cv2.imread(str(shared_data / "train_photos" / "train" / "100075.jpg"))
    for name, (w, h) in {"a.png": (1, 1), "b.png": (8, 6), "d.png": (90, 60)}.items():
        cv2.imwrite(str(tmp_path / name), cv2.resize(photo, (w, h)))
    cv2.imwrite(str(tmp_path / "c.png"), photo)
    cfg = preset("homography").replace(
        data__root=str(tmp_path), data__height=64, data__width=96, data__val_pairs=1
    )
    train_ds, val = build_datasets(cfg)  # held out: a.png, the first of ten
    assert val == [] and "none of the 1 held-out photos (first: " in caplog.text
    shapes = [train_ds._photo(k).shape for k in range(3)]
    assert shapes == [(321, 481), (321, 481), (60, 90)]  # b.png: the next one
    assert "b.png is 8x6 pixels, under 16 a side: training goes on" in caplog.text
    assert "d.png (90x60) is smaller than the 96x64 network input" in caplog.text
    for name in ("c.png", "d.png"):
        (tmp_path / name).unlink()
    with pytest.raises(DataError, match="no photo of the 1 from .* is readable and 16"):
        build_datasets(cfg)
