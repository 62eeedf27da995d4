"""TEL and the interleaved stacks: shapes, masking, update order, DW switch; the
MRB refines a repeated match once."""

from __future__ import annotations

import torch

from oamatcher_sfm.model.config import TransformerConfig
from oamatcher_sfm.model.refinement import MatchRefinement
from oamatcher_sfm.model.transformer import (
    InterleavedTransformer,
    TransformerEncoderLayer,
    linear_attention,
)


def test_linear_attention_matches_explicit_formula():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(1, n, 1, 4, generator=g) for n in (3, 5, 5))
    out = linear_attention(q, k, v)
    phi_q = torch.nn.functional.elu(q[0, :, 0]) + 1
    phi_k = torch.nn.functional.elu(k[0, :, 0]) + 1
    num = phi_q @ (phi_k.T @ v[0, :, 0])
    den = phi_q @ phi_k.sum(0)
    torch.testing.assert_close(out[0, :, 0], num / den[:, None], rtol=1e-4, atol=1e-5)


def _reference_attention(q, k, v, q_mask, kv_mask):
    """Per batch element and head, in float64: phi(Q) phi(K)^T V / phi(Q) sum phi(K)."""
    out = torch.zeros(q.shape, dtype=torch.float64)
    for b in range(q.shape[0]):
        for h in range(q.shape[2]):
            pq = torch.nn.functional.elu(q[b, :, h].double()) + 1
            pk = torch.nn.functional.elu(k[b, :, h].double()) + 1
            pk = pk * kv_mask[b, :, None]
            num = pq @ (pk.T @ v[b, :, h].double())
            den = pq @ pk.sum(0)
            out[b, :, h] = num / (den[:, None] + 1e-6) * q_mask[b, :, None]
    return out


def test_linear_attention_heads_masks_and_gradients():
    """Several heads and batch elements with padding: values and the gradients of
    q, k and v equal the per-head formula's (the layout copies change nothing)."""
    g = torch.Generator().manual_seed(1)
    q, k, v = (torch.randn(2, n, 3, 4, generator=g) for n in (6, 7, 7))
    q_mask = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])
    kv_mask = torch.tensor([[True] * 5 + [False] * 2, [True] * 7])
    weights = torch.randn(2, 6, 3, 4, generator=g)
    grads = []
    for fn in (linear_attention, _reference_attention):
        leaves = [t.clone().requires_grad_() for t in (q, k, v)]
        out = fn(*leaves, q_mask, kv_mask)
        (out * weights).sum().backward()
        grads.append((out.detach(), [t.grad for t in leaves]))
    (out, dq), (ref, dref) = grads
    assert out.dtype == torch.float32 and out.is_contiguous()
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-6)
    for got, want in zip(dq, dref, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    assert float(dq[1][0, 5:].abs().max()) == 0.0  # padded keys get no gradient
    # bfloat16 inputs (autocast's Linear outputs): float32 sums, the same values
    low = linear_attention(q.bfloat16(), k.bfloat16(), v.bfloat16(), q_mask, kv_mask)
    ref_low = _reference_attention(
        q.bfloat16().float(), k.bfloat16().float(), v.bfloat16().float(),
        q_mask, kv_mask,
    )  # fmt: skip
    assert low.dtype == torch.float32
    torch.testing.assert_close(low.double(), ref_low, rtol=1e-5, atol=1e-6)


def test_tel_shapes_and_padded_keys_are_ignored():
    torch.manual_seed(0)
    tel = TransformerEncoderLayer(16, 4, gamma=4, depthwise_conv=False)
    x = torch.randn(2, 6, 16)
    src = torch.randn(2, 5, 16)
    assert tel(x, src).shape == (2, 6, 16)
    mask = torch.tensor([[True] * 3 + [False] * 2] * 2)
    padded = tel(x, src, source_mask=mask)
    trimmed = tel(x, src[:, :3])
    torch.testing.assert_close(padded, trimmed, rtol=1e-5, atol=1e-5)


def test_dw_switch_and_grid_requirement():
    with_dw = TransformerEncoderLayer(8, 2, depthwise_conv=True)
    without = TransformerEncoderLayer(8, 2, depthwise_conv=False)
    n = sum(p.numel() for p in with_dw.parameters())
    assert n - sum(p.numel() for p in without.parameters()) == 32 * 9
    x = torch.randn(1, 6, 8)
    assert with_dw(x, x, hw=(2, 3)).shape == (1, 6, 8)
    try:
        with_dw(x, x)
    except ValueError:
        pass
    else:
        raise AssertionError("a DW conv without a grid must fail")


def test_update_order_b_reads_updated_a():
    torch.manual_seed(0)
    net = InterleavedTransformer(8, 2, rounds=1, gamma=4, depthwise_conv=False)
    a, b = torch.randn(1, 4, 8), torch.randn(1, 5, 8)
    out_a, out_b = net(a, b)
    sa, sb = net.self_layers[0](a, a), net.self_layers[0](b, b)
    ca = net.cross_layers[0](sa, sb)
    cb = net.cross_layers[0](sb, ca)
    torch.testing.assert_close(out_a, ca)
    torch.testing.assert_close(out_b, cb)
    stale = net.cross_layers[0](sb, sa)
    assert not torch.allclose(out_b, stale)


def test_joint_self_layers_equal_separate_ones():
    torch.manual_seed(0)
    net = InterleavedTransformer(8, 2, rounds=2, gamma=4, depthwise_conv=True)
    a, b = torch.randn(2, 6, 8), torch.randn(2, 6, 8)
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[1, 4:] = False
    out_a, out_b = net(a, b, (mask, mask), ((2, 3), (2, 3)))
    sa, sb = a, b
    for s_layer, c_layer in zip(net.self_layers, net.cross_layers, strict=True):
        sa = s_layer(sa, sa, mask, mask, (2, 3))
        sb = s_layer(sb, sb, mask, mask, (2, 3))
        sa = c_layer(sa, sb, mask, mask, (2, 3))
        sb = c_layer(sb, sa, mask, mask, (2, 3))
    torch.testing.assert_close(out_a, sa, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out_b, sb, rtol=1e-5, atol=1e-5)


def test_inference_slabs_equal_one_piece():
    """At inference the FFN runs on slabs of rows (halo rows for the DW conv); the
    output must equal the one-piece FFN that training runs, rows at the slab
    borders included."""
    from oamatcher_sfm.model import transformer

    torch.manual_seed(0)
    for dw, hw in ((True, (37, 16)), (False, None)):
        tel = TransformerEncoderLayer(8, 2, depthwise_conv=dw).eval()
        x = torch.randn(1, 37 * 16, 8)
        with torch.enable_grad():
            whole = tel(x, x, hw=hw).detach()
        old = transformer._SLAB_TOKENS
        transformer._SLAB_TOKENS = 5 * 16  # slabs of 5 rows: 8 slabs, 7 borders
        try:
            with torch.no_grad():
                slabs = tel(x, x, hw=hw)
        finally:
            transformer._SLAB_TOKENS = old
        torch.testing.assert_close(slabs, whole, rtol=1e-5, atol=1e-6)


def test_refinement_of_a_repeated_match_equals_refining_it_twice():
    """MRB refines each (b, i, j) once: outputs and gradients are those of
    refining every entry, duplicates included, one by one."""
    torch.manual_seed(0)
    conf = TransformerConfig(nhead=4, gamma=4, fine_rounds=1)
    mrb = MatchRefinement(16, conf, window=5)
    fine0 = torch.randn(2, 16, 12, 16, requires_grad=True)
    fine1 = torch.randn(2, 16, 12, 16, requires_grad=True)
    b = torch.tensor([0, 1, 0, 1, 0, 0])
    i = torch.tensor([3, 5, 3, 5, 7, 3])
    j = torch.tensor([4, 2, 4, 9, 1, 4])  # entries 0, 2 and 5 are one match
    refined = []
    refine = mrb._refine
    mrb._refine = lambda w0, w1: refined.append(w0.shape[0]) or refine(w0, w1)
    offset, conf_ = mrb(fine0, fine1, (b, i, j), (4, 4))
    assert refined == [4]  # four distinct matches
    (offset.sum() + conf_.sum()).backward()
    grads = fine0.grad.clone(), fine1.grad.clone()
    fine0.grad = fine1.grad = None
    ref = [mrb(fine0, fine1, (b[k : k + 1], i[k : k + 1], j[k : k + 1]), (4, 4))
           for k in range(6)]  # fmt: skip
    ref_offset = torch.cat([o for o, _ in ref])
    ref_conf = torch.cat([c for _, c in ref])
    (ref_offset.sum() + ref_conf.sum()).backward()
    torch.testing.assert_close(offset, ref_offset)
    torch.testing.assert_close(conf_, ref_conf)
    assert torch.equal(offset[0], offset[5]) and not torch.equal(offset[1], offset[3])
    torch.testing.assert_close(grads[0], fine0.grad)
    torch.testing.assert_close(grads[1], fine1.grad)
