"""OAPM pieces against hand-computed cases."""

from __future__ import annotations

import torch

from oamatcher_sfm.model.config import OverlapConfig
from oamatcher_sfm.model.overlap import (
    OverlapAreaPrediction,
    adaptive_threshold,
    dual_softmax,
    dual_softmax_maxima,
    dual_softmax_mutual,
    largest_filled_region,
    maxima,
    morphological_close,
    mutual_matches,
    score_matrix,
    select_indices,
)


def test_adaptive_threshold_known_sequence():
    # sorted 0.1 0.2 0.3 0.4 at x = 0, .25, .5, .75:
    # trapezoids .25 * (.15 + .25 + .35) = 0.1875
    values = torch.tensor([[0.4, 0.1, 0.3, 0.2], [0.9, 0.5, 0.0, 0.7]])
    valid = torch.tensor([[True] * 4, [True, True, False, False]])
    lam = adaptive_threshold(values, valid)
    # second row: valid 0.5, 0.9 at x = 0, 0.5 -> 0.5 * 0.7 = 0.35
    torch.testing.assert_close(lam, torch.tensor([0.1875, 0.35]))


def test_adaptive_threshold_degenerate():
    values = torch.tensor([[0.3, 0.0], [0.3, 0.0]])
    valid = torch.tensor([[True, False], [False, False]])
    torch.testing.assert_close(adaptive_threshold(values, valid), torch.zeros(2))


def _grid(rows: list[str]) -> torch.Tensor:
    return torch.tensor([[c == "#" for c in r] for r in rows])[None]


def test_close_bridges_gap_and_keeps_cells():
    m = _grid(["#.#....", "......."])
    closed = morphological_close(m, 2)
    assert closed[0, 0, :3].tolist() == [True, True, True]  # gap of 1 bridged
    assert not closed[0, 0, 3:].any() and not closed[0, 1].any()
    # even kernel: a lone cell is neither removed nor shifted
    single = torch.zeros(1, 12, 12, dtype=torch.bool)
    single[0, 5, 6] = True
    assert torch.equal(morphological_close(single, 10), single)


def test_close_with_k10_fills_gap_of_9():
    m = torch.zeros(1, 3, 20, dtype=torch.bool)
    m[0, 1, 2] = m[0, 1, 12] = True  # 9 empty cells between
    closed = morphological_close(m, 10)
    assert closed[0, 1, 2:13].all() and closed.sum() == 11
    m[0, 1, 12] = False
    m[0, 1, 13] = True  # 10 empty cells: not bridged
    assert morphological_close(m, 10).sum() == 2


def test_fill_hole_and_drop_noise_blob():
    m = _grid(
        [
            "........",
            ".####...",
            ".#..#..#",
            ".####...",
            "........",
        ]
    )
    valid = torch.ones_like(m)
    out = largest_filled_region(m, valid)
    expected = _grid(
        [
            "........",
            ".####...",
            ".####...",
            ".####...",
            "........",
        ]
    )
    assert torch.equal(out, expected)


def test_region_ties_empty_full_and_padding():
    valid = torch.ones(1, 4, 6, dtype=torch.bool)
    two = _grid(["##....", "##....", "....##", "....##"])
    out = largest_filled_region(two, valid)
    assert torch.equal(out, _grid(["......", "......", "....##", "....##"]))
    empty = torch.zeros_like(two)
    assert not largest_filled_region(empty, valid).any()
    assert largest_filled_region(valid.clone(), valid).all()
    # a "hole" open to the padded cells is not a hole
    ring = _grid(["###...", "#.#...", "###...", "......"])
    pad = valid.clone()
    pad[:, :, 3:] = False
    assert largest_filled_region(ring, pad).sum() == 9
    ring_open = _grid(["###...", "#.....", "###...", "......"])
    pad2 = valid.clone()
    pad2[:, 1, 2:] = False
    assert largest_filled_region(ring_open, pad2).sum() == 7


def test_oapm_batch_with_different_k():
    conf = OverlapConfig(close_kernel=1, min_keypoints=2)
    oapm = OverlapAreaPrediction(conf)
    prob = torch.zeros(2, 4, 4)
    prob[0, :2, :2] = 0.9  # 4 cells
    prob[1, :3, :3] = 0.9  # 9 cells
    valid = torch.ones(2, 4, 4, dtype=torch.bool)
    out = oapm(prob, prob, valid, valid)
    assert out["oa_index0"].shape == (2, 9)
    assert out["oa_valid0"].sum(1).tolist() == [4, 9]
    assert out["oa_index0"][0, :4].tolist() == [0, 1, 4, 5]
    assert torch.equal(out["overlap_mask0"], prob > 0.5)
    # an all-zero map selects nothing -> falls back to every valid cell
    valid[1, 3] = False
    out = oapm(torch.zeros(2, 4, 4), prob, valid, valid)
    assert out["oa_valid0"].sum(1).tolist() == [16, 12]
    assert torch.equal(out["overlap_mask0"], valid)


def test_select_indices_padding():
    mask = torch.tensor([[False, True, True], [False, False, False]])
    index, ok = select_indices(mask)
    assert index.tolist() == [[1, 2], [0, 0]] and ok.tolist() == [
        [True, True],
        [False, False],
    ]


def _full_mutual(f0, f1, m0, m1, threshold):
    max0, arg0, _, arg1 = maxima(dual_softmax(f0, f1, m0, m1, 0.1))
    valid = m0 if m0 is not None else torch.ones(f0.shape[:2], dtype=torch.bool)
    return mutual_matches(max0, arg0, arg1, valid, threshold)


def _assert_same_matches(streamed, full):
    for a, b in zip(streamed[:3], full[:3], strict=True):
        assert torch.equal(a, b)
    torch.testing.assert_close(streamed[3], full[3], rtol=2e-3, atol=1e-7)


def test_chunked_dual_softmax_equals_full():
    g = torch.Generator().manual_seed(0)
    f0 = torch.randn(2, 37, 16, generator=g)
    f1 = torch.randn(2, 29, 16, generator=g)
    f1[:, :20] += 1.5 * f0[:, 5:25]  # some clear matches
    m0 = torch.rand(2, 37, generator=g) > 0.2
    m1 = torch.rand(2, 29, generator=g) > 0.2
    full = maxima(dual_softmax(f0, f1, m0, m1, 0.1))
    mutual = _full_mutual(f0, f1, m0, m1, 0.05)
    assert mutual[0].numel() >= 10 and set(mutual[0].tolist()) == {0, 1}
    # whole (E kept), and S computed again in every pass
    for cache in (1 << 25, 0):
        chunked = dual_softmax_maxima(f0, f1, m0, m1, 0.1, 8, cache_elements=cache)
        torch.testing.assert_close(chunked[0], full[0], rtol=2e-3, atol=1e-7)
        torch.testing.assert_close(chunked[1], full[2], rtol=2e-3, atol=1e-7)
        streamed = dual_softmax_mutual(f0, f1, m0, m1, 0.1, 8, 0.05, cache)
        _assert_same_matches(streamed, mutual)
    assert (full[0][~m0] == 0).all()


def test_streamed_mutual_neighbours_of_a_large_pair():
    # 2 x 1700 x 1500 entries: chunks of both pairs, E read from its float16 copy
    g = torch.Generator().manual_seed(3)
    f0 = torch.randn(2, 1700, 32, generator=g)
    f1 = torch.randn(2, 1500, 32, generator=g)
    f1[:, :1000] += 2 * f0[:, 300:1300]
    m1 = torch.rand(2, 1500, generator=g) > 0.1
    full = _full_mutual(f0, f1, None, m1, 0.2)
    assert (full[0] == 0).sum() > 500 and (full[0] == 1).sum() > 500
    assert (full[2] - full[1] == -300).float().mean() > 0.99  # the planted matches
    _assert_same_matches(dual_softmax_mutual(f0, f1, None, m1, 0.1, 64, 0.2), full)
    none = dual_softmax_mutual(f0, f1, None, m1, 0.1, 64, 1.01)  # G <= 1
    assert all(t.numel() == 0 for t in none)


def test_ties_go_to_the_lowest_index():
    # rows 0 and 1 identical, columns 0 and 1 identical: four equal entries
    f = torch.tensor([[[3.0, 0.0], [3.0, 0.0], [0.0, 3.0]]])
    b, i, j, conf = dual_softmax_mutual(f, f, None, None, 0.1, 8, 0.0)
    assert i.tolist() == [0, 2] and j.tolist() == [0, 2] and b.tolist() == [0, 0]
    assert (conf > 0).all()


def test_score_matrix_paths_agree(monkeypatch):
    # one CPU pair without autograd takes oneDNN's product; a graph takes bmm
    from oamatcher_sfm.model import assignment

    assert assignment.onednn_product()  # torch's CPU wheels have oneDNN
    calls = []
    real = torch.ops.mkldnn._linear_pointwise
    monkeypatch.setattr(
        assignment.torch.ops.mkldnn,
        "_linear_pointwise",
        lambda *a: calls.append(1) or real(*a),
    )
    g = torch.Generator().manual_seed(4)
    f0 = torch.randn(1, 50, 16, generator=g, requires_grad=True)
    f1 = torch.randn(1, 40, 16, generator=g).bfloat16()
    with torch.no_grad():
        fast = score_matrix(f0, f1, 0.1)
    s = score_matrix(f0, f1, 0.1)
    expected = torch.bmm(f0.detach(), f1.float().transpose(1, 2)) / (16 * 0.1)
    torch.testing.assert_close(fast, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(s.detach(), expected, rtol=1e-5, atol=1e-5)
    assert calls == [1]  # the graph took bmm
    s.sum().backward()
    torch.testing.assert_close(f0.grad[0, 0], f1[0].float().sum(0) / 1.6)


def test_no_match_on_an_image_whose_cells_are_all_padded():
    # pair 1's image 1 is all padding: the streamed paths gave every row's
    # lowest column, G = 1 / (N0 N1), above a threshold of 0
    g = torch.Generator().manual_seed(5)
    f0 = torch.randn(2, 12, 8, generator=g)
    f1 = f0[:, :10] + 0.1 * torch.randn(2, 10, 8, generator=g)
    m1 = torch.ones(2, 10, dtype=torch.bool)
    m1[1] = False
    full = _full_mutual(f0, f1, None, m1, 0.0)
    assert full[0].numel() >= 8 and set(full[0].tolist()) == {0}
    for cache in (1 << 25, 0):  # E kept, E computed again
        streamed = dual_softmax_mutual(f0, f1, None, m1, 0.1, 4, 0.0, cache)
        _assert_same_matches(streamed, full)
    # rows spread by more than 80: the exact log-sum-exp path
    big = 40 * f0
    exact = dual_softmax_mutual(big, 40 * f1, None, m1, 0.1, 4, 0.0)
    assert exact[0].numel() >= 8 and set(exact[0].tolist()) == {0}
