"""Transformer Encoder Layer (TEL) and its interleaved stacks (EITM, OATM, MRB).

TEL(U, R) = FFN(U, LAL(U, R)) with the linear attention layer
LAL: M = phi(Q) (phi(K)^T V), phi = elu + 1 (multi-head, LoFTR's normaliser),
and the paper's FFN:
U + MLP_{1/gamma}(GELU(Img2Seq(DW(Seq2Img(MLP_{gamma/2}([U || M])))))).

Two LayerNorms are added as in LoFTR's encoder layer (on the merged message M
and on the FFN branch before the residual); the paper's equation omits
normalisation, and without it a stack of 8 layers starts with exploding
activations.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

_EPS = 1e-6  # of the linear attention's normaliser
_SLAB_TOKENS = 4096  # tokens of the FFN's widest tensors processed at once
_MIN_SLAB_ROWS = 4  # fewer rows per slab: the halo rows would cost more than it saves


def _phi(x: torch.Tensor) -> torch.Tensor:
    return F.elu(x) + 1.0


def _heads_first(x: torch.Tensor) -> torch.Tensor:
    """(B, L, H, D) -> a contiguous float32 (B, H, L, D), in one copy."""
    x = x.transpose(1, 2)
    if x.dtype == torch.float32:
        return x.contiguous()  # `to` would return the transposed view itself
    return x.to(torch.float32, memory_format=torch.contiguous_format)


def linear_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    q_mask: torch.Tensor | None = None,
    kv_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Multi-head linear attention, computed in float32.

    ``q`` (B, L, H, D), ``k`` and ``v`` (B, S, H, D); masks (B, L) / (B, S) bool
    (True = valid). Padded keys contribute nothing, padded queries give zeros.
    Returns (B, L, H, D) in float32 (the sums over S are kept in float32).

    Layout: the heads are moved first by explicit contiguous copies, and every
    element-wise operation (and so its gradient) sees operands of one layout. An
    operation between a transposed view and a contiguous tensor takes PyTorch's
    strided, unvectorised loop: ELU's backward ran 14x slower that way. The
    normaliser sum_s phi(K_s) comes out of the same product as the messages: V
    gets a column of ones, whose row of (K^T [V 1])^T is that sum.
    """
    b, _, h, d = q.shape
    with torch.autocast(q.device.type, enabled=False):
        q, k = _phi(_heads_first(q)), _phi(_heads_first(k))  # (B, H, L|S, D)
        ones = v.new_ones(b, h, v.shape[1], 1, dtype=torch.float32)
        v = torch.cat([v.transpose(1, 2).float(), ones], dim=3)  # (B, H, S, D + 1)
        if q_mask is not None:
            q = q * q_mask[:, None, :, None]
        if kv_mask is not None:
            k = k * kv_mask[:, None, :, None]
            v = v * kv_mask[:, None, :, None]
        # (K^T [V 1])^T rather than K^T [V 1]: K's gradient then comes out of its
        # product in K's own layout.
        vk = v.transpose(2, 3) @ k  # (B, H, D + 1, D)
        out = (q @ vk.transpose(2, 3)).transpose(1, 2).contiguous()  # (B, L, H, D+1)
        return out[..., :d] / (out[..., d:] + _EPS)


class TransformerEncoderLayer(nn.Module):
    """TEL(U, R) = FFN(U, LAL(U, R)); ``depthwise_conv=False`` drops the DW conv.

    The DW conv needs the tokens on a grid: pass ``hw`` = (h, w) with h*w = L.
    """

    def __init__(
        self, dim: int, nhead: int, gamma: int = 4, depthwise_conv: bool = True
    ):
        super().__init__()
        if dim % nhead:
            raise ValueError(f"dim {dim} is not divisible by nhead {nhead}")
        if (2 * dim * gamma) % 2:
            raise ValueError(f"gamma {gamma} does not give an integer FFN width")
        self.nhead = nhead
        self.q_proj = nn.Linear(dim, dim, bias=False)
        self.k_proj = nn.Linear(dim, dim, bias=False)
        self.v_proj = nn.Linear(dim, dim, bias=False)
        self.merge = nn.Linear(dim, dim, bias=False)
        hidden = dim * gamma  # [U||M] has 2*dim channels, expanded by gamma/2
        self.mlp_expand = nn.Linear(2 * dim, hidden, bias=False)  # MLP_{gamma/2}
        self.dwconv = (
            nn.Conv2d(hidden, hidden, 3, padding=1, groups=hidden, bias=False)
            if depthwise_conv
            else None
        )
        self.mlp_reduce = nn.Linear(hidden, dim, bias=False)  # MLP_{1/gamma}
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(
        self,
        x: torch.Tensor,
        source: torch.Tensor,
        x_mask: torch.Tensor | None = None,
        source_mask: torch.Tensor | None = None,
        hw: tuple[int, int] | None = None,
    ) -> torch.Tensor:
        """``x`` (B, L, C) = U, ``source`` (B, S, C) = R; masks (B, L), (B, S) bool.

        Returns the updated U, (B, L, C).
        """
        b, length, c = x.shape
        h = self.nhead
        q = self.q_proj(x).view(b, length, h, c // h)
        k = self.k_proj(source).view(b, source.shape[1], h, c // h)
        v = self.v_proj(source).view(b, source.shape[1], h, c // h)
        msg = linear_attention(q, k, v, x_mask, source_mask).to(x.dtype)
        msg = self.norm1(self.merge(msg.reshape(b, length, c)))
        y = self.mlp_expand(torch.cat([x, msg], dim=-1))
        if self.dwconv is not None:
            if hw is None or hw[0] * hw[1] != length:
                raise ValueError(f"depth-wise conv needs hw with h*w = {length}")
            if x_mask is not None:
                y = y * x_mask[..., None].to(y.dtype)  # padded cells stay zero
        return x + self._ffn_rest(y, hw)

    def _ffn_rest(self, y: torch.Tensor, hw: tuple[int, int] | None) -> torch.Tensor:
        """norm2(MLP_{1/gamma}(GELU(DW(y)))) of the expanded ``y`` (B, L, hidden).

        At inference it runs on slabs of rows (one halo row each side for the DW
        conv) so that the widest tensors stay in the CPU caches; the result is
        the same as in one piece.
        """
        rows, width = hw if self.dwconv is not None else (y.shape[1], 1)
        step = _SLAB_TOKENS // (y.shape[0] * width)
        if torch.is_grad_enabled() or step >= rows or step < _MIN_SLAB_ROWS:
            return self._ffn_slab(y, (rows, width))
        halo = 0 if self.dwconv is None else 1
        parts = []
        for r0 in range(0, rows, step):
            r1 = min(rows, r0 + step)
            a, z = max(0, r0 - halo), min(rows, r1 + halo)
            part = self._ffn_slab(y[:, a * width : z * width], (z - a, width))
            parts.append(part[:, (r0 - a) * width : (r1 - a) * width])
        return torch.cat(parts, dim=1)

    def _ffn_slab(self, y: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        b, length, hidden = y.shape
        if self.dwconv is not None:
            # Seq2Img / Img2Seq as channels-last views: no copies around the DW conv
            y = y.view(b, hw[0], hw[1], hidden).permute(0, 3, 1, 2)
            y = self.dwconv(y).permute(0, 2, 3, 1).reshape(b, length, hidden)
        return self.norm2(self.mlp_reduce(F.gelu(y)))


class InterleavedTransformer(nn.Module):
    """``rounds`` of self then cross TEL, weights shared between the two images.

    Used as EITM (grid tokens, DW conv), OATM (selected tokens, no DW conv) and
    inside the MRB windows. Update order of the paper's EITM equation: A self,
    B self, A cross (reads B), B cross (reads the already-updated A).
    """

    def __init__(
        self, dim: int, nhead: int, rounds: int, gamma: int, depthwise_conv: bool
    ):
        super().__init__()
        self.self_layers = nn.ModuleList(
            TransformerEncoderLayer(dim, nhead, gamma, depthwise_conv)
            for _ in range(rounds)
        )
        self.cross_layers = nn.ModuleList(
            TransformerEncoderLayer(dim, nhead, gamma, depthwise_conv)
            for _ in range(rounds)
        )

    def forward(
        self,
        f0: torch.Tensor,
        f1: torch.Tensor,
        masks: tuple[torch.Tensor | None, torch.Tensor | None] = (None, None),
        grids: tuple[tuple[int, int] | None, tuple[int, int] | None] = (None, None),
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``f0`` (B, L0, C), ``f1`` (B, L1, C); ``masks`` (B, L0), (B, L1) bool;
        ``grids`` the (h, w) of each image's tokens (for the DW conv).

        Returns the enhanced ``(f0, f1)`` with the same shapes.
        """
        (mask0, mask1), (hw0, hw1) = masks, grids
        # Same-shaped images run their self layers as one batch (fewer, larger ops).
        joint = (
            f0.shape == f1.shape and hw0 == hw1 and (mask0 is None) == (mask1 is None)
        )
        mask01 = torch.cat([mask0, mask1]) if joint and mask0 is not None else None
        b = f0.shape[0]
        for self_layer, cross_layer in zip(
            self.self_layers, self.cross_layers, strict=True
        ):
            if joint:
                f01 = torch.cat([f0, f1])
                f01 = self_layer(f01, f01, mask01, mask01, hw0)
                f0, f1 = f01[:b], f01[b:]
            else:
                f0 = self_layer(f0, f0, mask0, mask0, hw0)
                f1 = self_layer(f1, f1, mask1, mask1, hw1)
            f0 = cross_layer(f0, f1, mask0, mask1, hw0)
            f1 = cross_layer(f1, f0, mask1, mask0, hw1)
        return f0, f1
