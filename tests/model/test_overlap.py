"""OAPM pieces against hand-computed cases."""

from __future__ import annotations

import torch

from oamatcher_sfm.model.config import OverlapConfig
from oamatcher_sfm.model.overlap import (
    OverlapAreaPrediction,
    adaptive_threshold,
    dual_softmax,
    dual_softmax_maxima,
    largest_filled_region,
    maxima,
    morphological_close,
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


def test_chunked_dual_softmax_equals_full():
    g = torch.Generator().manual_seed(0)
    f0 = torch.randn(2, 37, 16, generator=g)
    f1 = torch.randn(2, 29, 16, generator=g)
    m0 = torch.rand(2, 37, generator=g) > 0.2
    m1 = torch.rand(2, 29, generator=g) > 0.2
    full = maxima(dual_softmax(f0, f1, m0, m1, 0.1))
    for cache in (0, 1 << 25):
        chunked = dual_softmax_maxima(f0, f1, m0, m1, 0.1, 8, cache_elements=cache)
        torch.testing.assert_close(chunked[0], full[0], rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(chunked[2], full[2], rtol=1e-5, atol=1e-7)
        assert torch.equal(chunked[1][m0], full[1][m0])
        assert torch.equal(chunked[3][m1], full[3][m1])
    assert (full[0][~m0] == 0).all()


def test_streamed_maxima_exact_fallback_on_extreme_scores():
    # row maxima spread by more than 80 (w underflows): the exact path is used
    f0 = torch.tensor([[[30.0, 0.0], [0.0, 0.1], [0.1, 0.0]]])
    f1 = torch.tensor([[[30.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.5, 0.0]]])
    full = maxima(dual_softmax(f0, f1, None, None, 0.1))
    streamed = dual_softmax_maxima(f0, f1, None, None, 0.1, 2, cache_elements=0)
    torch.testing.assert_close(streamed[0], full[0])
    torch.testing.assert_close(streamed[2], full[2])
    assert torch.equal(streamed[1], full[1])
    # columns whose G underflows to 0 everywhere have no meaningful argmax
    live = full[2] > 0
    assert torch.equal(streamed[3][live], full[3][live]) and live.sum() == 3


def test_dual_softmax_maxima_from_the_float16_copy_of_e(monkeypatch):
    # 1700 x 1500 entries exceed one cached chunk: the second pass reads E back
    # from its float16 copy instead of computing S again
    from oamatcher_sfm.model import assignment

    stores = []
    real = assignment._row_and_column_sums

    def spy(rows, cache, store=False):
        stores.append(store)
        return real(rows, cache, store)

    monkeypatch.setattr(assignment, "_row_and_column_sums", spy)
    g = torch.Generator().manual_seed(1)
    f0 = torch.randn(1, 1700, 32, generator=g)
    f1 = torch.randn(1, 1500, 32, generator=g)
    f1[:, :1000] += 2 * f0[:, :1000]  # a thousand clear matches among noise
    m0 = torch.rand(1, 1700, generator=g) > 0.1
    full = maxima(dual_softmax(f0, f1, m0, None, 0.1))
    stored = dual_softmax_maxima(f0, f1, m0, None, 0.1, 64)
    recomputed = dual_softmax_maxima(f0, f1, m0, None, 0.1, 64, cache_elements=0)
    assert stores == [True, False]
    for out in (stored, recomputed):  # float16 blurs only G far below any threshold
        torch.testing.assert_close(out[0], full[0], rtol=2e-3, atol=1e-6)
        torch.testing.assert_close(out[2], full[2], rtol=2e-3, atol=1e-6)
    # the float16 copy changes no confident row's choice
    sure = full[0] > 0.2
    assert sure.sum() > 500
    assert torch.equal(stored[1][sure], full[1][sure])
    assert not torch.equal(stored[0], recomputed[0])  # it did read the copy
