"""Each loss on a tiny case, against hand computations."""

from __future__ import annotations

import math

import torch

from oamatcher_sfm.train.config import LossConfig
from oamatcher_sfm.train.groundtruth import CoarseGT
from oamatcher_sfm.train.losses import (
    confidence_loss,
    entire_image_loss,
    fine_targets,
    offset_loss,
    overlap_area_loss,
    total_loss,
    weighted_match_loss,
)
from oamatcher_sfm.train.mlws import LabelWeights


def _lw(entries: list[tuple[int, int, int, float]], n0: int, n1: int) -> LabelWeights:
    entries = sorted(entries, key=lambda e: (e[0] * n0 + e[1]) * n1 + e[2])
    t = torch.tensor([e[:3] for e in entries], dtype=torch.long).reshape(-1, 3)
    v = torch.tensor([e[3] for e in entries], dtype=torch.float32)
    return LabelWeights(t[:, 0], t[:, 1], t[:, 2], v, n0, n1)


def _gt(pairs: list[tuple[int, int]], n0: int, n1: int) -> CoarseGT:
    i = torch.tensor([p[0] for p in pairs])
    j = torch.tensor([p[1] for p in pairs])
    z = torch.zeros(1, n0, 2)
    return CoarseGT(
        torch.zeros_like(i),
        i,
        j,
        z,
        z[..., 0] > 0,
        z,
        z[..., 0] > 0,
        (1, n0),
        (1, n1),
        (8, 8 * n0),
        (8, 8 * n1),
    )


def test_weighted_match_loss_by_hand():
    G = torch.tensor([[[0.6, 0.3, 0.1], [0.2, 0.5, 0.3]]])
    ones_r = torch.ones(1, 2, dtype=torch.bool)
    ones_c = torch.ones(1, 3, dtype=torch.bool)
    w = torch.tensor([0.8, 0.6])
    pos = (torch.tensor([0, 0]), torch.tensor([0, 1]), torch.tensor([0, 1]), w)
    lc = (torch.tensor([0]), torch.tensor([0]), torch.tensor([1]), torch.tensor([0.2]))
    loss = weighted_match_loss(G, (ones_r, ones_c), pos, lc)
    pos_term = (0.8 * math.log(0.6) + 0.6 * math.log(0.5)) / 2
    negs = [(0.3, 0.2), (0.1, 0.0), (0.2, 0.0), (0.3, 0.0)]  # (G, G_lc)
    neg_term = sum((1 - g_lc) * math.log(1 - g) for g, g_lc in negs) / 4
    assert math.isclose(loss.item(), -(pos_term + neg_term), rel_tol=1e-5)


def test_entire_image_loss_respects_masks():
    G = torch.tensor([[[0.6, 0.3, 0.1], [0.2, 0.5, 0.3]]])
    gt = _gt([(0, 0)], 2, 3)
    lw = _lw([(0, 0, 0, 0.9), (0, 1, 1, 0.5)], 2, 3)
    mask1 = torch.tensor([[[True, True, False]]])
    loss = entire_image_loss(G, gt, lw, (None, mask1))
    pos_term = 0.9 * math.log(0.6)
    neg_term = (math.log(0.7) + math.log(0.8) + 0.5 * math.log(0.5)) / 3
    assert math.isclose(loss.item(), -(pos_term + neg_term), rel_tol=1e-5)


def test_overlap_area_loss_maps_indices():
    # N0 = 4, N1 = 4; selected cells 0: [2, 3], 1: [1, 0, pad]
    G_oa = torch.tensor([[[0.7, 0.2, 0.0], [0.1, 0.4, 0.0]]])
    idx0, val0 = torch.tensor([[2, 3]]), torch.tensor([[True, True]])
    idx1, val1 = torch.tensor([[1, 0, 0]]), torch.tensor([[True, True, False]])
    gt = _gt([(2, 1), (0, 0)], 4, 4)  # (0, 0) is outside the selection: dropped
    lw = _lw([(0, 2, 1, 0.8), (0, 3, 0, 0.3), (0, 0, 0, 1.0)], 4, 4)
    out = {"conf_matrix_oa": G_oa, "oa_index0": idx0, "oa_valid0": val0}
    out.update(oa_index1=idx1, oa_valid1=val1)
    loss = overlap_area_loss(out, gt, lw)
    pos_term = 0.8 * math.log(0.7)  # (2,1) -> (k=0, l=0)
    neg = [(0.2, 0.0), (0.1, 0.0), (0.4, 0.3)]  # (k,l) = (0,1), (1,0), (1,1)=(3,0)
    neg_term = sum((1 - c) * math.log(1 - g) for g, c in neg) / 3
    assert math.isclose(loss.item(), -(pos_term + neg_term), rel_tol=1e-5)


def test_fine_targets_offset_and_confidence_losses():
    H = torch.tensor([[1.0, 0, 3], [0, 1, -2], [0, 0, 1]])
    batch = {
        "image0": torch.zeros(1, 1, 32, 32),
        "image1": torch.zeros(1, 1, 32, 32),
        "H_0to1": H[None],
        "H_1to0": torch.linalg.inv(H)[None],
    }
    kp0 = torch.tensor([[3.5, 3.5], [11.5, 3.5], [27.5, 27.5]])
    kp1c = torch.tensor([[3.5, 3.5], [27.5, 19.5], [27.5, 27.5]])
    out = {"keypoints0": kp0, "keypoints1_coarse": kp1c, "b_ids": torch.zeros(3).long()}
    theta_gt, pos = fine_targets(batch, out, eta=8.0)
    # warps: (6.5, 1.5), (14.5, 1.5), (30.5, 25.5) -> theta_gt (3,-2), (-13,-18), (3,-2)
    assert torch.allclose(theta_gt, torch.tensor([[3.0, -2], [-13, -18], [3, -2]]))
    assert pos.tolist() == [True, False, True]
    offset = torch.tensor([[1.0, -2], [0, 0], [3, 1]])
    assert math.isclose(offset_loss(offset, theta_gt, pos).item(), (4 + 9) / 2)
    c = torch.tensor([0.9, 0.4, 0.2])
    expect = -(math.log(0.9) + math.log(0.6) + math.log(0.2)) / 3
    assert math.isclose(confidence_loss(c, pos).item(), expect, rel_tol=1e-5)


def test_total_loss_weights_and_backward():
    H = torch.eye(3)
    batch = {
        "image0": torch.zeros(1, 1, 8, 16),
        "image1": torch.zeros(1, 1, 8, 16),
        "H_0to1": H[None],
        "H_1to0": H[None],
    }
    logits = torch.zeros(1, 2, 2, requires_grad=True)
    G = torch.softmax(logits, 1) * torch.softmax(logits, 2)
    out = {
        "conf_matrix": G,
        "conf_matrix_oa": G,
        "oa_index0": torch.tensor([[0, 1]]),
        "oa_valid0": torch.ones(1, 2, dtype=torch.bool),
        "oa_index1": torch.tensor([[0, 1]]),
        "oa_valid1": torch.ones(1, 2, dtype=torch.bool),
        "keypoints0": torch.tensor([[3.5, 3.5]]),
        "keypoints1_coarse": torch.tensor([[3.5, 3.5]]),
        "b_ids": torch.tensor([0]),
        "offset": torch.tensor([[1.0, 0.0]], requires_grad=True),
        "fine_confidence": torch.tensor([0.5], requires_grad=True),
    }
    gt = _gt([(0, 0), (1, 1)], 2, 2)
    lw = _lw([(0, 0, 0, 1.0), (0, 1, 1, 1.0)], 2, 2)
    terms = total_loss(batch, out, gt, lw, LossConfig())
    l_e = -(2 * math.log(0.25) / 2 + 2 * math.log(0.75) / 2)
    assert math.isclose(terms["loss_e"].item(), l_e, rel_tol=1e-5)
    assert math.isclose(terms["loss_o"].item(), 1.0)
    assert math.isclose(terms["loss_c"].item(), math.log(2), rel_tol=1e-5)
    expect = 2 * l_e + 0.2 * 1.0 + 0.2 * math.log(2)
    assert math.isclose(terms["loss"].item(), expect, rel_tol=1e-5)
    terms["loss"].backward()
    assert out["offset"].grad is not None and logits.grad is not None
