"""Trainer: schedule, precision modes, checkpoints that resume to the same state."""

from __future__ import annotations

import json
import math
from datetime import datetime, timezone

import pytest
import torch

from oamatcher_sfm.errors import CheckpointError, DataError, DiskFullError, ImageError
from oamatcher_sfm.model.checkpoint import load_checkpoint
from oamatcher_sfm.model.oamatcher import OAMatcher
from oamatcher_sfm.train.config import OptimConfig, TrainConfig
from oamatcher_sfm.train.datasets.homography import (
    HomographyConfig,
    HomographyPairs,
    list_photos,
)
from oamatcher_sfm.train.optim import channels_last, lr_factor
from oamatcher_sfm.train.run import build_model_config
from oamatcher_sfm.train.trainer import TrainData, Trainer, deadline_from


def test_lr_schedule_warmup_then_halving():
    cfg = OptimConfig(warmup_steps=10, warmup_start=0.1, decay_every=5)
    assert lr_factor(0, cfg) == pytest.approx(0.1)
    assert lr_factor(5, cfg) == pytest.approx(0.55)
    assert lr_factor(10, cfg) == 1.0 and lr_factor(14, cfg) == 1.0
    assert lr_factor(15, cfg) == 0.5 and lr_factor(24, cfg) == 0.25


def test_deadline_until_and_max_minutes():
    now = datetime(2026, 1, 1, 7, 0, tzinfo=timezone.utc).timestamp()
    assert deadline_from("08:00", 0, now) == now + 3600
    assert deadline_from("08:00", 30, now) == now + 1800
    assert deadline_from("06:00", 0, now) == now + 23 * 3600  # tomorrow
    assert math.isinf(deadline_from("", 0, now))


def test_channels_last_with_bf16_only_unless_set(tmp_path):
    """The layout follows the precision (NHWC slows fp32 steps on AVX2 CPUs) unless
    the config names one; the network's 3x3 convolutions show which it got."""
    assert channels_last(None, "fp32") is False
    assert channels_last(None, "bf16-autocast") and channels_last(None, "bf16-weights")
    assert channels_last(True, "fp32") and not channels_last(False, "bf16-autocast")
    cases = [(None, "fp32", 0), (None, "bf16-autocast", 1), (True, "fp32", 1)]
    for setting, precision, nhwc in cases:
        cfg = TrainConfig().replace(
            trainer__channels_last=setting, trainer__precision=precision
        )
        net = Trainer(
            OAMatcher(build_model_config(cfg)), cfg, tmp_path, TrainData([])
        ).pm.compute
        convs = [p for p in net.parameters() if p.dim() == 4 and p.shape[1] > 1]
        convs = [p for p in convs if p.shape[2] > 1]
        assert len(convs) > 10
        assert all(p.is_contiguous() != bool(nhwc) for p in convs), (setting, precision)


def _tiny(shared_data, precision="fp32"):
    cfg = TrainConfig(max_matches_train=32).replace(
        trainer__precision=precision,
        trainer__validate_every=0,
        trainer__log_every=1,
        optim__warmup_steps=2,
        optim__lr=1e-3,
    )
    photos = list_photos(shared_data / "train_photos", only="val")[:8]
    ds = HomographyPairs(photos, HomographyConfig(height=64, width=96), seed=1)
    return cfg, ds


def _new(cfg, ds, out):
    torch.manual_seed(0)
    return Trainer(OAMatcher(build_model_config(cfg)), cfg, out, TrainData(ds))


def test_resume_gives_the_same_state(shared_data, tmp_path):
    cfg, ds = _tiny(shared_data)
    straight = _new(cfg, ds, tmp_path / "a")
    straight.fit(max_steps=4)
    first = _new(cfg, ds, tmp_path / "b")
    first.fit(max_steps=2)
    resumed = _new(cfg, ds, tmp_path / "b")
    resumed.load(tmp_path / "b" / "last.pt")
    assert resumed.step == 2
    resumed.fit(max_steps=4)
    sa = straight.pm.master.state_dict()
    sb = resumed.pm.master.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert resumed.sched.last_epoch == straight.sched.last_epoch == 4
    ea = straight.opt.state_dict()["state"]
    eb = resumed.opt.state_dict()["state"]
    assert all(torch.equal(ea[k]["exp_avg"], eb[k]["exp_avg"]) for k in ea)
    la = (tmp_path / "a" / "losses.jsonl").read_text().splitlines()
    lb = (tmp_path / "b" / "losses.jsonl").read_text().splitlines()
    assert [json.loads(x)["loss"] for x in la] == [json.loads(x)["loss"] for x in lb]
    model, meta = load_checkpoint(tmp_path / "b" / "model.pt")
    assert meta["extra"]["step"] == 4
    assert torch.equal(
        model.state_dict()["backbone.conv1.weight"], sa["backbone.conv1.weight"]
    )


@pytest.mark.parametrize("content", [b"not a checkpoint\n", b"PK\x03\x04"])
def test_an_unreadable_last_checkpoint_is_one_sentence(shared_data, tmp_path, content):
    cfg, ds = _tiny(shared_data)
    (tmp_path / "last.pt").write_bytes(content)
    with pytest.raises(CheckpointError, match="last.pt.*delete it to start afresh"):
        _new(cfg, ds, tmp_path).load(tmp_path / "last.pt")


def test_an_unreadable_last_checkpoint_beside_its_model_names_the_way_on(
    shared_data, tmp_path
):
    # deleting last.pt alone would leave a model.pt that a new run refuses to
    # replace: the sentence says how to start from that model instead
    cfg, ds = _tiny(shared_data)
    run = _new(cfg, ds, tmp_path)
    run.fit(max_steps=1)
    last = tmp_path / "last.pt"
    last.write_bytes(last.read_bytes()[:100_000])  # a copy cut short
    with pytest.raises(CheckpointError) as err:
        _new(cfg, ds, tmp_path).load(last)
    text = str(err.value)
    assert "delete" not in text and "another --out" in text
    assert f"--init {tmp_path / 'model.pt'}" in text
    assert "(RuntimeError)" in text and "miniz" not in text


class _FailsFrom:
    """``dataset`` whose items from ``first_bad`` on cannot be read."""

    def __init__(self, dataset, first_bad: int):
        self.dataset, self.first_bad = dataset, first_bad

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, n: int) -> dict:
        if n >= self.first_bad:
            raise DataError(f"cannot read item {n}")
        return self.dataset[n]


class _UnreadableFrom(_FailsFrom):
    """``dataset`` whose photo of item ``first_bad`` on is unreadable: an error
    PyTorch cannot rebuild in the training process (it takes two arguments)."""

    def __getitem__(self, n: int) -> dict:
        if n >= self.first_bad:
            raise ImageError(f"photo{n}.jpg", "truncated")
        return self.dataset[n]


def test_a_data_error_ends_the_run_with_its_steps_saved(shared_data, tmp_path):
    cfg, ds = _tiny(shared_data)
    assert cfg.data.num_workers == 1  # the error comes from a data-loader worker
    failing = _new(cfg, _FailsFrom(ds, 3), tmp_path)
    with pytest.raises(DataError) as err:
        failing.fit(max_steps=6)
    assert str(err.value) == (  # one sentence, not the worker's traceback
        f"cannot read item 3; {tmp_path / 'last.pt'} holds step 3: mend the data "
        "and rerun the same command to resume"
    )
    unreadable = _new(cfg, _UnreadableFrom(ds, 1), tmp_path / "b")
    with pytest.raises(DataError, match=r"^cannot read image photo1.jpg: truncated; "):
        unreadable.fit(max_steps=3)
    resumed = _new(cfg, ds, tmp_path)
    resumed.load(tmp_path / "last.pt")
    assert resumed.step == 3  # the three steps before the error are kept
    sa, sb = failing.pm.master.state_dict(), resumed.pm.master.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_bf16_weights_keeps_fp32_master(shared_data, tmp_path):
    cfg, ds = _tiny(shared_data, "bf16-weights")
    tr = _new(cfg, ds, tmp_path)
    before = tr.pm.master.backbone.conv1.weight.detach().clone()
    logs = tr.fit(max_steps=2)
    assert logs == 2
    w_master = tr.pm.master.backbone.conv1.weight
    w_compute = tr.pm.compute.backbone.conv1.weight
    assert w_master.dtype == torch.float32 and w_compute.dtype == torch.bfloat16
    assert torch.equal(w_compute, w_master.to(torch.bfloat16))
    # AdamW moved the fp32 master by less than bf16 resolution in places: the
    # master keeps those updates that the bf16 copy cannot represent
    assert not torch.equal(w_master, before)
    assert not torch.equal(w_master, w_compute.float())


def _strict_json(line: str) -> dict:
    """A JSON line as readers other than Python's read it: no NaN, no Infinity."""

    def refuse(name: str):
        raise ValueError(f"{name} is not JSON")

    return json.loads(line, parse_constant=refuse)


def test_logs_are_valid_json_when_a_value_is_not_finite(shared_data, tmp_path):
    # val.jsonl held "corner_err_median": Infinity where no pair gave a
    # homography, and losses.jsonl NaN for a skipped step
    from oamatcher_sfm.train.trainer import _append_jsonl
    from oamatcher_sfm.train.validation import validate_homography

    class NoMatches(torch.nn.Module):
        def forward(self, data: dict) -> dict:
            return {"keypoints0": torch.zeros(0, 2), "keypoints1": torch.zeros(0, 2)}

    photos = list_photos(shared_data / "train_photos", only="val")[:2]
    pairs = HomographyPairs(photos, HomographyConfig(height=64, width=64))
    res = validate_homography(NoMatches(), [pairs[0], pairs[1]], "cpu", torch.float32)
    assert res["corner_err_median"] is None and res["pairs_with_homography"] == 0
    assert res["ccm@3"] == 0.0 and res["matches"] == 0.0
    log = tmp_path / "losses.jsonl"
    _append_jsonl(log, {"loss": math.nan, "grad_norm": math.inf, "step": 3})
    _append_jsonl(log, {**res, "step": 4})
    first, second = (_strict_json(x) for x in log.read_text().splitlines())
    assert first == {
        "loss": None,
        "grad_norm": None,
        "step": 3,
        "not_finite": {"loss": "nan", "grad_norm": "inf"},
    }
    assert second["corner_err_median"] is None and "not_finite" not in second


def test_a_full_disk_at_the_losses_log_keeps_it_whole_and_the_checkpoint(
    shared_data, tmp_path, disk_with_room
):
    # OSError's "the disk is full: a file could not be written", and a last
    # line of losses.jsonl cut short
    from oamatcher_sfm.io import lists
    from oamatcher_sfm.train import trainer

    cfg, ds = _tiny(shared_data)
    _new(cfg, ds, tmp_path).fit(max_steps=1)
    log, last = tmp_path / "losses.jsonl", tmp_path / "last.pt"
    before = log.read_text()
    for module in (trainer, lists):  # where the log is opened, before and now
        disk_with_room(module, 100)
    full = _new(cfg, ds, tmp_path)
    full.load(last)
    with pytest.raises(DiskFullError, match=f"^the disk is full: {log} could not"):
        full.fit(max_steps=3)
    assert log.read_text() == before and json.loads(before)["step"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "last.pt",
        "losses.jsonl",
        "model.pt",
    ]
    resumed = _new(cfg, ds, tmp_path)
    resumed.load(last)
    assert resumed.step == 1


def test_a_full_disk_when_the_logs_are_trimmed_keeps_them(tmp_path, monkeypatch):
    # Path.write_text of losses.jsonl.tmp: OSError naming no file, an empty
    # .tmp left beside the log
    import errno
    from pathlib import Path

    from oamatcher_sfm.train.trainer import trim_logs

    log = tmp_path / "losses.jsonl"
    log.write_text("".join(f'{{"step": {k}}}\n' for k in (1, 2, 3)))

    def full(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", full)
    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(DiskFullError, match=f"^the disk is full: {log} could not"):
        trim_logs(tmp_path, 1)
    assert log.read_text().count("step") == 3
    assert [p.name for p in tmp_path.iterdir()] == ["losses.jsonl"]


def test_a_full_disk_at_a_save_keeps_the_checkpoint_before(
    shared_data, tmp_path, disk_with_room
):
    # torch.save's "RuntimeError: ... unexpected pos", and a partial last.pt.tmp
    from oamatcher_sfm.model import checkpoint

    cfg, ds = _tiny(shared_data)
    _new(cfg, ds, tmp_path).fit(max_steps=1)
    disk_with_room(checkpoint, 4096)
    full = _new(cfg, ds, tmp_path)
    full.load(tmp_path / "last.pt")
    last = tmp_path / "last.pt"
    with pytest.raises(DiskFullError, match=f"^the disk is full: {last} could not"):
        full.fit(max_steps=2)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["last.pt", "losses.jsonl", "model.pt"]  # no .tmp left
    resumed = _new(cfg, ds, tmp_path)
    resumed.load(last)
    assert (
        resumed.step == 1
        and load_checkpoint(tmp_path / "model.pt")[1]["extra"]["step"] == 1
    )
