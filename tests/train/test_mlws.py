"""MLWS on a hand-computed case."""

from __future__ import annotations

import math

import torch

from oamatcher_sfm.train.groundtruth import CoarseGT
from oamatcher_sfm.train.mlws import label_weights


def _softmax2(a: float, b: float) -> tuple[float, float]:
    ea, eb = math.exp(a), math.exp(b)
    return ea / (ea + eb), eb / (ea + eb)


def test_mlws_hand_computed():
    h, w = 30, 40  # 240 x 320 input, longer side 320
    i, j = 5 * w + 7, 1 * w + 2
    w_pt0 = torch.zeros(1, h * w, 2)
    w_pt1 = torch.zeros(1, h * w, 2)
    # i's warp: 2 px right, 1 px below grid point (x=2, y=1) of image 1.
    w_pt0[0, i] = torch.tensor([8 * 2 + 3.5 + 2, 8 * 1 + 3.5 + 1])
    # j's warp: 4 px below the centre of cell i (half-way to the cell below).
    w_pt1[0, j] = torch.tensor([8 * 7 + 3.5, 8 * 5 + 3.5 + 4])
    ones = torch.ones(1, h * w, dtype=torch.bool)
    gt = CoarseGT(
        torch.tensor([0]),
        torch.tensor([i]),
        torch.tensor([j]),
        w_pt0,
        ones,
        w_pt1,
        ones,
        (h, w),
        (h, w),
        (240, 320),
        (240, 320),
    )
    lw = label_weights(gt, kappa=0.01)
    # Hand: distances to the four grid points, in units of 320 px.
    d = [math.sqrt(5), math.sqrt(37), math.sqrt(53), math.sqrt(85)]
    dm = max(d)
    p1, p2 = _softmax2((dm - d[0]) / 320 / 0.01, (dm - d[1]) / 320 / 0.01)
    assert 0.75 < p1 < 0.78  # soft, as the units are meant to give
    dense = lw.dense(1)[0]
    assert math.isclose(dense[i, j].item(), p1 / 2 + 0.25, rel_tol=1e-5)
    assert math.isclose(dense[i, j + 1].item(), p2 / 2, rel_tol=1e-5)
    assert math.isclose(dense[i + w, j].item(), 0.25, rel_tol=1e-5)
    assert torch.count_nonzero(dense).item() == 3
    assert math.isclose(dense.sum().item(), 1.0, rel_tol=1e-5)
    q = lw.lookup(torch.tensor([0, 0]), torch.tensor([i, 0]), torch.tensor([j, 0]))
    assert math.isclose(q[0].item(), p1 / 2 + 0.25, rel_tol=1e-5) and q[1] == 0


def test_mlws_drops_grid_points_outside():
    h, w = 30, 40
    pt = torch.zeros(1, h * w, 2)
    pt[0, 0] = torch.tensor([1.0, 1.0])  # left of and above the first grid point
    ones = torch.ones(1, h * w, dtype=torch.bool)
    gt = CoarseGT(
        torch.tensor([0]),
        torch.tensor([0]),
        torch.tensor([0]),
        pt,
        ones,
        pt,
        ones,
        (h, w),
        (h, w),
        (240, 320),
        (240, 320),
    )
    lw = label_weights(gt)
    # the two nearest grid points are (0, 0) and (0, -1) / (-1, 0), outside the grid
    assert lw.key.numel() == 1 and lw.i.item() == 0 and lw.j.item() == 0
    assert 0.5 < lw.value.item() < 1.0
