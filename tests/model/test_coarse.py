"""Dual-softmax + mutual nearest neighbours on a constructed score matrix."""

from __future__ import annotations

import math

import torch

from oamatcher_sfm.model.coarse import mutual_matches
from oamatcher_sfm.model.overlap import dual_softmax, maxima


def test_dual_softmax_and_mnn_hand_case():
    # descriptors chosen so that S / (C * T) = [[2, 0], [0, 2], [1, 1]]
    # C = 2, T = 0.5 -> S = <f0, f1>, f1 = identity.
    f0 = torch.tensor([[[2.0, 0.0], [0.0, 2.0], [1.0, 1.0]]])
    f1 = torch.eye(2)[None]
    g = dual_softmax(f0, f1, None, None, temperature=0.5)
    e2 = math.exp(2.0)
    e1 = math.exp(1.0)
    row0 = e2 / (e2 + 1)  # softmax over the row [2, 0]
    col0 = e2 / (e2 + 1 + e1)  # softmax over the column [2, 0, 1]
    assert math.isclose(g[0, 0, 0].item(), row0 * col0, rel_tol=1e-5)
    assert math.isclose(g[0, 2, 0].item(), 0.5 * e1 / (e2 + 1 + e1), rel_tol=1e-5)
    max0, arg0, _, arg1 = maxima(g)
    valid = torch.ones(1, 3, dtype=torch.bool)
    b, i, j, conf = mutual_matches(max0, arg0, arg1, valid, threshold=0.2)
    # row 2 points to column 0 whose best row is 0: not mutual
    assert i.tolist() == [0, 1] and j.tolist() == [0, 1] and b.tolist() == [0, 0]
    assert math.isclose(conf[0].item(), row0 * col0, rel_tol=1e-5)  # 0.6006...
    b, i, j, conf = mutual_matches(max0, arg0, arg1, valid, threshold=0.7)
    assert i.numel() == 0
