"""Coarse GT from depth + pose and from a homography, against hand computations."""

from __future__ import annotations

import math

import numpy as np
import torch

from oamatcher_sfm.train.groundtruth import (
    DepthWarp,
    cell_centres,
    coarse_gt,
    warp_depth,
)


def _depth_batch(depth1: torch.Tensor, tx: float = 0.1) -> dict:
    """32x48 pair, fx = fy = 100, plane at 2 m, camera 1 translated by tx."""
    K = torch.tensor([[100.0, 0, 23.5], [0, 100.0, 15.5], [0, 0, 1]])
    T = torch.eye(4)
    T[0, 3] = tx
    return {
        "image0": torch.zeros(1, 1, 32, 48),
        "image1": torch.zeros(1, 1, 32, 48),
        "depth0": torch.full((1, 32, 48), 2.0),
        "depth1": depth1[None],
        "K0": K[None],
        "K1": K[None],
        "T_0to1": T[None],
        "T_1to0": torch.linalg.inv(T)[None],
    }


def test_cell_centres_follow_design_convention():
    c = cell_centres(2, 3)
    assert c.shape == (6, 2)
    assert c[0].tolist() == [3.5, 3.5]
    assert c[5].tolist() == [8 * 2 + 3.5, 8 * 1 + 3.5]


def test_depth_gt_translation_shifts_one_cell():
    # tx = 0.1 m at 2 m depth, f = 100: every point moves +5 px in x.
    # Cell (i, j): x = 8j + 3.5 -> 8j + 8.5, cell j + 1; back: 8j - 1.5 -> j - 1.
    gt = coarse_gt(_depth_batch(torch.full((32, 48), 2.0)))
    expect = {(i * 6 + j, i * 6 + j + 1) for i in range(4) for j in range(5)}
    got = set(zip(gt.i_ids.tolist(), gt.j_ids.tolist(), strict=True))
    assert got == expect
    assert torch.allclose(gt.w_pt0[0, 0], torch.tensor([8.5, 3.5]))


def test_depth_gt_rejects_occluded_cells():
    depth1 = torch.full((32, 48), 2.0)
    depth1[8:16, 24:32] = 1.0  # an occluder over cell (1, 3) of image 1
    gt = coarse_gt(_depth_batch(depth1))
    got = set(zip(gt.i_ids.tolist(), gt.j_ids.tolist(), strict=True))
    # A's cell (1, 2) lands at x = 24.5 on the occluder: |1 - 2| > 0.2 * 1: dropped.
    assert (1 * 6 + 2, 1 * 6 + 3) not in got
    assert len(got) == 19


def test_depth_gt_rejects_missing_depth():
    batch = _depth_batch(torch.full((32, 48), 2.0))
    batch["depth0"][0, :8, :] = 0.0  # no depth for the first row of cells
    gt = coarse_gt(batch)
    assert gt.i_ids.min().item() >= 6
    assert gt.i_ids.numel() == 15


def test_warp_depth_general_pose_by_hand():
    ang = math.radians(10)
    R = np.array(
        [
            [math.cos(ang), 0, math.sin(ang)],
            [0, 1, 0],
            [-math.sin(ang), 0, math.cos(ang)],
        ]
    )
    t = np.array([0.3, -0.1, 0.2])
    K = np.array([[500.0, 0, 320], [0, 480, 240], [0, 0, 1]])
    x, y, z = 100.0, 50.0, 4.0
    # hand: back-project, move, project
    X = np.array([(x - 320) / 500 * z, (y - 240) / 480 * z, z])
    X1 = R @ X + t
    u = 500 * X1[0] / X1[2] + 320
    v = 480 * X1[1] / X1[2] + 240
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    depth1 = torch.zeros(1, 480, 640)
    depth1[0, int(round(v)), int(round(u))] = float(X1[2])
    Kt = torch.tensor(K, dtype=torch.float32)[None]
    T_0to1 = torch.tensor(T, dtype=torch.float32)[None]
    geo = DepthWarp(torch.full((1, 480, 640), z), depth1, Kt, Kt, T_0to1)
    w, valid = warp_depth(torch.tensor([[x, y]]), torch.tensor([0]), geo)
    assert valid.item()
    assert abs(w[0, 0].item() - u) < 1e-3 and abs(w[0, 1].item() - v) < 1e-3


def test_homography_gt_translation_and_mask():
    H = torch.tensor([[1.0, 0, 8], [0, 1, 16], [0, 0, 1]])
    valid1 = torch.ones(1, 32, 48, dtype=torch.bool)
    valid1[0, :, 40:] = False  # last column of cells of image 1 is not the scene
    batch = {
        "image0": torch.zeros(1, 1, 32, 48),
        "image1": torch.zeros(1, 1, 32, 48),
        "H_0to1": H[None],
        "H_1to0": torch.linalg.inv(H)[None],
        "valid1": valid1,
    }
    gt = coarse_gt(batch)
    got = set(zip(gt.i_ids.tolist(), gt.j_ids.tolist(), strict=True))
    # (i, j) -> (i + 2, j + 1), needs i + 2 < 4 and j + 1 < 5 (masked column 5).
    expect = {(i * 6 + j, (i + 2) * 6 + j + 1) for i in range(2) for j in range(4)}
    assert got == expect


def test_batched_gt_keeps_batch_index():
    b1 = _depth_batch(torch.full((32, 48), 2.0))
    b2 = _depth_batch(torch.full((32, 48), 2.0), tx=0.0)
    batch = {k: torch.cat([b1[k], b2[k]]) for k in b1}
    gt = coarse_gt(batch)
    assert (gt.b_ids == 0).sum().item() == 20
    sel = gt.b_ids == 1
    assert sel.sum().item() == 24 and torch.equal(gt.i_ids[sel], gt.j_ids[sel])
