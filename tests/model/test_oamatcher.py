"""The full network: output contract, batches, gradients, ablations."""

from __future__ import annotations

import pytest
import torch

from oamatcher_sfm.model.config import (
    BackboneConfig,
    OAMatcherConfig,
    TransformerConfig,
)
from oamatcher_sfm.model.oamatcher import MatchOptions, OAMatcher, cell_centers

H, W = 64, 96


def tiny(**overrides) -> OAMatcherConfig:
    conf = OAMatcherConfig(
        backbone=BackboneConfig(initial_dim=16, block_dims=(16, 24, 32)),
        transformer=TransformerConfig(nhead=2),
    )
    return conf.replace(**overrides)


def _data(b: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    im = torch.rand(b, 1, H, W, generator=g)
    return {"image0": im, "image1": im.roll(8, dims=-1)}


@pytest.mark.parametrize("b", [1, 2])
def test_inference_contract(b):
    torch.manual_seed(0)
    net = OAMatcher(tiny()).eval()
    data = _data(b)
    before = {k: v.clone() for k, v in data.items()}
    with torch.inference_mode():
        out = net(data, MatchOptions(return_conf_matrix=False))
    assert set(before) == set(data)
    assert all(torch.equal(before[k], data[k]) for k in data)
    assert "conf_matrix" not in out and "is_gt_match" not in out
    h, w, n = H // 8, W // 8, (H // 8) * (W // 8)
    assert out["prob_map0"].shape == (b, h, w)
    assert out["overlap_mask1"].shape == (b, h, w)
    assert out["overlap_mask0"].dtype == torch.bool
    k0 = out["oa_index0"].shape[1]
    assert out["oa_valid0"].shape == (b, k0) and k0 <= n
    m = out["b_ids"].shape[0]
    for key in ("i_ids", "j_ids", "coarse_confidence", "fine_confidence"):
        assert out[key].shape == (m,), key
    for key in ("keypoints0", "keypoints1", "offset", "keypoints1_coarse"):
        assert out[key].shape == (m, 2), key
    torch.testing.assert_close(
        out["keypoints1"], out["keypoints1_coarse"] + out["offset"]
    )
    torch.testing.assert_close(
        out["confidence"], out["coarse_confidence"] * out["fine_confidence"]
    )
    assert torch.equal(out["keypoints0"], cell_centers(out["i_ids"], w))
    # the eval path streams G: its maxima equal the materialised G's
    with torch.inference_mode():
        full = net(data, MatchOptions(return_conf_matrix=True))
    torch.testing.assert_close(
        full["conf_matrix"].amax(2).view(b, h, w), out["prob_map0"]
    )
    assert torch.equal(full["i_ids"], out["i_ids"])


def test_cell_centers_convention():
    kp = cell_centers(torch.tensor([0, 13]), 12)
    assert kp.tolist() == [[3.5, 3.5], [11.5, 11.5]]


def test_training_forward_gradients_reach_every_parameter():
    torch.manual_seed(0)
    net = OAMatcher(tiny()).train()
    data = _data(2)
    data.update(
        gt_b_ids=torch.tensor([0, 1, 1]),
        gt_i_ids=torch.tensor([5, 17, 40]),
        gt_j_ids=torch.tensor([6, 18, 41]),
    )
    out = net(data)
    n = (H // 8) * (W // 8)
    assert out["conf_matrix"].shape == (2, n, n)
    k0, k1 = out["oa_index0"].shape[1], out["oa_index1"].shape[1]
    assert out["conf_matrix_oa"].shape == (2, k0, k1)
    gt = out["is_gt_match"]
    assert gt.sum() == 3 and out["i_ids"][gt].tolist() == [5, 17, 40]
    assert out["b_ids"][gt].tolist() == [0, 1, 1]
    loss = (
        out["conf_matrix"].clamp(min=1e-6).log().mean()
        + out["conf_matrix_oa"].clamp(min=1e-6).log().mean()
        + out["offset"].square().mean()
        + out["fine_confidence"].mean()
    )
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None]
    assert not missing, missing
    zero = [n for n, p in net.named_parameters() if not p.grad.abs().sum() > 0]
    assert not zero, zero


def test_padded_cells_are_never_selected_or_matched():
    torch.manual_seed(0)
    net = OAMatcher(tiny()).eval()
    data = _data(2)
    mask = torch.ones(2, H // 8, W // 8, dtype=torch.bool)
    mask[1, :, 8:] = False  # second pair: right third is padding
    data.update(mask0=mask, mask1=mask)
    with torch.inference_mode():
        out = net(data)
    assert not out["overlap_mask0"][1, :, 8:].any()
    k = out["oa_valid0"].sum(1)
    assert k[1] <= 64 < k[0]  # pairs select different K, padded to the max
    sel = out["oa_index0"][1][out["oa_valid0"][1]]
    assert ((sel % (W // 8)) < 8).all()
    in_b1 = out["b_ids"] == 1
    assert ((out["i_ids"][in_b1] % (W // 8)) < 8).all()


@pytest.mark.parametrize(
    "overrides",
    [
        {"overlap__enabled": False},
        {"transformer__depthwise_conv": False},
        {"matching__refine": False},
    ],
)
def test_ablations_run(overrides):
    torch.manual_seed(0)
    net = OAMatcher(tiny(**overrides)).eval()
    with torch.inference_mode():
        out = net(_data(1))
    if overrides.get("matching__refine") is False:
        assert net.mrb is None and (out["offset"] == 0).all()
    if overrides.get("overlap__enabled") is False:
        assert out["overlap_mask0"].all()
    if overrides.get("transformer__depthwise_conv") is False:
        assert not any(
            isinstance(m, torch.nn.Conv2d) and m.groups > 1 for m in net.modules()
        )


# Sums of the outputs of a seeded tiny network, recorded before `match_features`
# was split into its coarse / overlap / fine steps: (matches, sum i, sum j,
# sum confidence, sum keypoints1).
REFERENCE = {
    "eval": (97, 4296, 4439, 10.6411374, 7685.63078),
    "coarse": (97, 4296, 4439, 23.4093684, 7679.0),
    "train": (87, 4404, 4491, 38.0184081, 7503.43880),
}


def test_match_features_steps_give_the_reference_outputs():
    torch.manual_seed(0)
    net = OAMatcher(tiny()).eval()
    data = _data(2)
    with torch.inference_mode():
        f0, f1 = net.extract_pair(data["image0"], data["image1"])
        runs = {
            "eval": net.match_features(f0, f1, MatchOptions(threshold=0.0)),
            "coarse": net.match_features(
                f0, f1, MatchOptions(threshold=0.0, refine=False)
            ),
        }
    net.train()
    gt = {"gt_b_ids": [0, 1, 1], "gt_i_ids": [5, 17, 40], "gt_j_ids": [6, 18, 41]}
    torch.manual_seed(1)
    runs["train"] = net({**data, **{k: torch.tensor(v) for k, v in gt.items()}})
    for name, out in runs.items():
        m, i, j, conf, kp1 = REFERENCE[name]
        assert out["i_ids"].shape == (m,), name
        assert (int(out["i_ids"].sum()), int(out["j_ids"].sum())) == (i, j), name
        got = float(out["confidence"].detach().double().sum())
        assert got == pytest.approx(conf, rel=1e-5), name
        got = float(out["keypoints1"].detach().double().sum())
        assert got == pytest.approx(kp1, rel=1e-6), name
