"""The inference cap on coarse matches: the k most confident of each pair."""

from __future__ import annotations

import torch

from oamatcher_sfm.model.oamatcher import top_matches_per_pair


def test_keeps_the_most_confident_of_each_pair_in_order():
    b = torch.tensor([0, 0, 0, 1, 1, 0, 1])
    i = torch.arange(7)
    j = torch.arange(7) + 10
    conf = torch.tensor([0.1, 0.9, 0.5, 0.3, 0.2, 0.7, 0.8])
    kb, ki, kj, kc = top_matches_per_pair(b, i, j, conf, 2)
    # pair 0: 0.9 (i=1) and 0.7 (i=5); pair 1: 0.8 (i=6) and 0.3 (i=3)
    assert ki.tolist() == [1, 3, 5, 6]
    assert kb.tolist() == [0, 1, 0, 1]
    assert kj.tolist() == [11, 13, 15, 16]
    assert torch.allclose(kc, torch.tensor([0.9, 0.3, 0.7, 0.8]))


def test_fewer_matches_than_the_cap_and_none_at_all():
    b = torch.tensor([1, 1])
    out = top_matches_per_pair(b, b, b, torch.tensor([0.2, 0.4]), 5)
    assert out[0].tolist() == [1, 1]
    empty = torch.zeros(0, dtype=torch.long)
    assert top_matches_per_pair(empty, empty, empty, empty.float(), 3)[0].numel() == 0
