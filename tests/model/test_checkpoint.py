"""Checkpoint round trip and the files that must be refused."""

from __future__ import annotations

import pytest
import torch

from oamatcher_sfm.errors import CheckpointError, DiskFullError
from oamatcher_sfm.model.checkpoint import load_checkpoint, save_checkpoint
from oamatcher_sfm.model.config import (
    BackboneConfig,
    OAMatcherConfig,
    TransformerConfig,
)
from oamatcher_sfm.model.oamatcher import OAMatcher


def tiny() -> OAMatcherConfig:
    return OAMatcherConfig(
        backbone=BackboneConfig(initial_dim=16, block_dims=(16, 24, 32)),
        transformer=TransformerConfig(nhead=2),
    )


@pytest.fixture(scope="module")
def model() -> OAMatcher:
    torch.manual_seed(0)
    return OAMatcher(tiny())


def test_round_trip(tmp_path, model):
    path = save_checkpoint(tmp_path / "a.pt", model, extra={"step": 7})
    loaded, meta = load_checkpoint(path, "cpu", expected=tiny())
    assert meta["config"] == tiny() and meta["extra"] == {"step": 7}
    assert meta["version"] == 1 and len(meta["sha256"]) == 64
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    assert not loaded.training


def test_half_precision_file_loads_as_float32(tmp_path, model):
    path = save_checkpoint(tmp_path / "h.pt", model, half=True)
    full = save_checkpoint(tmp_path / "f.pt", model)
    assert path.stat().st_size < 0.6 * full.stat().st_size
    loaded, _ = load_checkpoint(path)
    w = loaded.backbone.conv1.weight
    assert w.dtype == torch.float32
    torch.testing.assert_close(w, model.backbone.conv1.weight.half().float())


def test_tampered_file_is_refused(tmp_path, model):
    path = save_checkpoint(tmp_path / "t.pt", model)
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["backbone.conv1.weight"][0, 0, 0, 0] += 1.0
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"t\.pt fails its sha256 check"):
        load_checkpoint(path)


def test_truncated_and_missing_files_are_refused(tmp_path, model):
    path = save_checkpoint(tmp_path / "x.pt", model)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"x\.pt is truncated"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    # a run folder for its model.pt was "does not exist", of a path that exists
    with pytest.raises(CheckpointError, match=f"{tmp_path} is a folder.*model.pt"):
        load_checkpoint(tmp_path)


def test_mismatched_config_names_the_key(tmp_path, model):
    path = save_checkpoint(tmp_path / "m.pt", model)
    with pytest.raises(CheckpointError, match=r"backbone\.block_dims"):
        load_checkpoint(path, expected=OAMatcherConfig())
    payload = torch.load(path, weights_only=True)
    payload["config"]["backbone"]["block_dims"] = (16, 24, 40)
    torch.save(payload, path)
    with pytest.raises(
        CheckpointError, match="weight 'backbone.layer2_outconv.weight'"
    ):
        load_checkpoint(path)
    payload["config"]["matching"]["bogus"] = 1
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="matching.bogus"):
        load_checkpoint(path)


@pytest.mark.parametrize(
    "config", ["paper", None, {"backbone": 64}], ids=["str", "none", "section"]
)
def test_a_config_that_is_no_dict_is_refused(tmp_path, model, config):
    # The sha256 covers the tensors only, so an edited config reaches from_dict,
    # which raised AttributeError ('str' object has no attribute 'items').
    path = save_checkpoint(tmp_path / "m.pt", model)
    payload = torch.load(path, weights_only=True)
    payload["config"] = config
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="m.pt has a config this code does not"):
        load_checkpoint(path)


def test_pickled_code_is_not_executed(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    path = tmp_path / "evil.pt"
    torch.save({"format": "oamatcher", "payload": Evil()}, path)
    with pytest.raises(CheckpointError, match="evil.pt"):
        load_checkpoint(path)


def test_bare_weights_and_pickled_models_are_named_with_what_to_do(tmp_path, model):
    # A state_dict (as given or under "state_dict", as trainers save it) and another
    # network's were "not an OAMatcher checkpoint (no format tag); save it with
    # save_checkpoint"; torch.save(model) was "truncated, corrupt or not a torch file".
    files = {
        "sd.pt": model.state_dict(),
        "trainer.pt": {"state_dict": model.state_dict(), "epoch": 3},
        "linear.pt": torch.nn.Linear(2, 2).state_dict(),
        "whole.pt": model,
    }
    for name, saved in files.items():
        torch.save(saved, tmp_path / name)
    bare = "holds OAMatcher weights without their architecture .*load_state_dict"
    for name, named in [
        ("sd.pt", bare),
        ("trainer.pt", bare),
        (
            "linear.pt",
            "holds the weights of another network \\(tensors such as 'weight'\\)",
        ),
        ("whole.pt", "holds pickled Python objects .*save_checkpoint$"),
    ]:
        with pytest.raises(CheckpointError, match=f"{name} {named}"):
            load_checkpoint(tmp_path / name)
    # as advised: into the OAMatcher they are of, then saved with its architecture
    again = OAMatcher(tiny())
    again.load_state_dict(torch.load(tmp_path / "sd.pt", weights_only=True))
    loaded, _ = load_checkpoint(save_checkpoint(tmp_path / "model.pt", again))
    got = loaded.state_dict()
    assert all(torch.equal(got[k], t) for k, t in model.state_dict().items())


def test_a_full_disk_keeps_the_checkpoint_and_names_it(tmp_path, model, disk_with_room):
    # torch.save(obj, name) said "RuntimeError: ... unexpected pos 704 vs 598" and
    # left the partial model.pt.tmp
    from oamatcher_sfm.model import checkpoint

    path = save_checkpoint(tmp_path / "model.pt", model, extra={"step": 1})
    disk_with_room(checkpoint, 4096)
    with pytest.raises(DiskFullError, match=f"^the disk is full: {path} could not"):
        save_checkpoint(path, model, extra={"step": 2})
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]
    assert load_checkpoint(path)[1]["extra"] == {"step": 1}
