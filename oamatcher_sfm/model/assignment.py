"""Dual-softmax soft assignment G = softmax_row(S) * softmax_col(S) (paper eq. 6).

Training materialises G (:func:`dual_softmax`). Inference only needs the row
and column maxima of G (the OAPM probability maps and the MPB mutual nearest
neighbours); :func:`dual_softmax_maxima` streams S in row chunks so memory is
O(chunk * N1), never N0 x N1 (a 1600 x 1200 pair has N = 30000 cells: one
float32 N x N matrix is 3.6 GB).

The streamed path shares one exponential between both softmaxes. With
E_ij = exp(S_ij - r_i) (r_i the row maximum), w_i = exp(r_i - M) (M the
largest r_i), row sums R_i = sum_j E_ij and column sums C_j = sum_i E_ij w_i:

    G_ij = E_ij^2 * a_i * b_j,   a_i = w_i / R_i,   b_j = 1 / C_j,

so max_j G_ij = a_i (max_j E_ij sqrt(b_j))^2, and the same for columns. It
needs two passes over S (C_j is global) and about 9 memory passes instead of
the ~15 of two log-sum-exps. The second pass reads E back from a float16 copy
written by the first (when it fits ``cache_elements``) instead of computing S
again: 2 bytes an entry instead of a GEMM of 2C flops an entry. E is in (0, 1],
float16 keeps it to 5e-4 relative, and every match above a threshold t has
E_ij >= t (G_ij <= E_ij / R_i, R_i >= 1), far above float16's underflow.
When row maxima spread by more than 80 (w would underflow in float32) it falls
back to the exact log-sum-exp path.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

_MASKED = -1e9  # finite fill for padded scores: an all-padded row stays NaN-free
_SPREAD = 80.0  # exp(-80) ~ 1.8e-35: still a normal float32
_CHUNK_ELEMENTS = 1 << 21  # entries of S held at once by the streamed path (8 MB)
_STORE_ELEMENTS = 1 << 27  # E kept in float16 between the passes up to this (256 MB)


def _fp32(x: torch.Tensor):
    return torch.autocast(x.device.type, enabled=False)


def score_matrix(
    f0: torch.Tensor, f1: torch.Tensor, temperature: float
) -> torch.Tensor:
    """S = <f0, f1> / (C * temperature) in float32.

    ``f0`` (B, N0, C), ``f1`` (B, N1, C) -> (B, N0, N1). The 1/C is LoFTR's
    scaling of both descriptors by 1/sqrt(C); it is folded into ``f0``.
    """
    with _fp32(f0):
        scaled = f0.float() * (1.0 / (f0.shape[-1] * temperature))
        return torch.bmm(scaled, f1.float().transpose(1, 2))


def _masked_scores(s, mask0, mask1):
    if mask0 is None and mask1 is None:
        return s
    b, n0, n1 = s.shape
    m0 = mask0 if mask0 is not None else s.new_ones(b, n0, dtype=torch.bool)
    m1 = mask1 if mask1 is not None else s.new_ones(b, n1, dtype=torch.bool)
    return s.masked_fill_(~(m0[:, :, None] & m1[:, None, :]), _MASKED)


def dual_softmax(
    f0: torch.Tensor,
    f1: torch.Tensor,
    mask0: torch.Tensor | None,
    mask1: torch.Tensor | None,
    temperature: float,
) -> torch.Tensor:
    """G (B, N0, N1) float32 from ``f0`` (B, N0, C), ``f1`` (B, N1, C), zero where
    padded (masks (B, N0), (B, N1) bool, True = valid)."""
    s = _masked_scores(score_matrix(f0, f1, temperature), mask0, mask1)
    g = F.softmax(s, dim=1) * F.softmax(s, dim=2)
    if mask0 is not None:
        g = g * mask0[:, :, None]
    if mask1 is not None:
        g = g * mask1[:, None, :]
    return g


def maxima(
    g: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Row and column maxima of G (B, N0, N1).

    Returns (max0, arg0) (B, N0) and (max1, arg1) (B, N1).
    """
    max0, arg0 = g.max(dim=2)
    max1, arg1 = g.max(dim=1)
    return max0, arg0, max1, arg1


@dataclass(frozen=True, eq=False)
class _Rows:
    """S in chunks of `chunk` rows, masked: what both streamed paths read."""

    f0: torch.Tensor
    f1: torch.Tensor
    mask0: torch.Tensor | None
    mask1: torch.Tensor | None
    temperature: float
    chunk: int

    @property
    def starts(self) -> range:
        return range(0, self.f0.shape[1], self.chunk)

    def scores(self, start: int) -> torch.Tensor:
        rows = slice(start, start + self.chunk)
        m0 = self.mask0[:, rows] if self.mask0 is not None else None
        s = score_matrix(self.f0[:, rows], self.f1, self.temperature)
        return _masked_scores(s, m0, self.mask1)

    def exps(self, start: int) -> tuple[torch.Tensor, torch.Tensor]:
        """E = exp(S - r) of the chunk and its row maxima r."""
        s = self.scores(start)
        r = s.amax(dim=2)
        return s.sub_(r[:, :, None]).exp_(), r


@dataclass(eq=False)
class _Sums:
    """The first streamed pass: row maxima r and sums R, the running maximum M of
    the valid rows' r, column sums C, and E when it is kept (one chunk)."""

    rmax: torch.Tensor
    rsum: torch.Tensor
    top: torch.Tensor
    csum: torch.Tensor
    valid_rows: torch.Tensor
    kept: torch.Tensor | None = None
    stored: torch.Tensor | None = None  # (B, N0, N1) float16 copy of E

    def exps(self, rows: _Rows, start: int) -> torch.Tensor:
        """E of the chunk at ``start`` again: kept, stored or computed."""
        if self.kept is not None:
            return self.kept
        if self.stored is not None:
            return self.stored[:, start : start + rows.chunk].float()
        return rows.exps(start)[0]


def dual_softmax_maxima(  # noqa: PLR0913 (oamatcher.py passes six by position)
    f0: torch.Tensor,
    f1: torch.Tensor,
    mask0: torch.Tensor | None,
    mask1: torch.Tensor | None,
    temperature: float,
    chunk_size: int,
    cache_elements: int = _STORE_ELEMENTS,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """What :func:`maxima` gives on :func:`dual_softmax`, without holding G.

    At most ``chunk_size`` rows of S are held at once (fewer when a chunk would
    not fit the CPU caches). When the B * N0 * N1 entries fit ``cache_elements``
    S is computed once: E is kept whole in float32 when that fits the caches,
    else stored in float16 between the passes.
    Returns (max0, arg0) (B, N0) and (max1, arg1) (B, N1); padded entries 0.
    """
    b, n0, _ = f0.shape
    entries = b * n0 * f1.shape[1]
    cache = entries <= min(cache_elements, _CHUNK_ELEMENTS)
    # rows small enough that a chunk of S stays in the CPU caches between passes
    fit = min(int(chunk_size), _CHUNK_ELEMENTS // max(1, b * f1.shape[1]))
    chunk = max(1, fit)
    rows = _Rows(f0, f1, mask0, mask1, temperature, n0 if cache else chunk)
    store = not cache and entries <= cache_elements
    sums = _row_and_column_sums(rows, cache, store)
    spread = torch.where(sums.valid_rows, sums.top - sums.rmax, 0.0)
    if bool((spread > _SPREAD).any()):
        return _exact_maxima(replace(rows, chunk=chunk))
    return _streamed_maxima(rows, sums)


def _row_and_column_sums(rows: _Rows, cache: bool, store: bool = False) -> _Sums:
    """r, R and C of the module doc in one pass over S (E kept when `cache`,
    a float16 copy of it when `store`)."""
    f0, f1 = rows.f0, rows.f1
    b, n0, n1, dev = f0.shape[0], f0.shape[1], f1.shape[1], f0.device
    ones = torch.ones(b, n0, dtype=torch.bool)
    valid_rows = rows.mask0 if rows.mask0 is not None else ones
    sums = _Sums(
        rmax=torch.empty(b, n0, device=dev),
        rsum=torch.empty(b, n0, device=dev),
        top=torch.full((b, 1), float("-inf"), device=dev),  # running M
        csum=torch.zeros(b, n1, device=dev),
        valid_rows=valid_rows.to(dev),
    )
    if store:
        sums.stored = torch.empty(b, n0, n1, dtype=torch.float16, device=dev)
    for start in rows.starts:
        chunk = slice(start, start + rows.chunk)
        e, r = rows.exps(start)
        sums.rmax[:, chunk], sums.rsum[:, chunk] = r, e.sum(dim=2)
        r = torch.where(sums.valid_rows[:, chunk], r, float("-inf"))
        new_top = torch.maximum(sums.top, r.amax(dim=1, keepdim=True))
        scale = torch.exp(sums.top - new_top).nan_to_num(0.0)  # -inf - -inf -> 0
        w = torch.exp(r - new_top).nan_to_num(0.0)
        sums.csum = sums.csum * scale + torch.bmm(w[:, None, :], e)[:, 0]
        sums.top = new_top
        sums.kept = e if cache else None
        if store:
            sums.stored[:, chunk] = e
    return sums


def _streamed_maxima(
    rows: _Rows, sums: _Sums
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The second pass: max_j G_ij = a_i (max_j E_ij sqrt(b_j))^2, and columns."""
    f0, f1 = rows.f0, rows.f1
    b, n0, n1, dev = f0.shape[0], f0.shape[1], f1.shape[1], f0.device
    w = torch.where(sums.valid_rows, torch.exp(sums.rmax - sums.top), 0.0)
    sqrt_a = (w / sums.rsum).sqrt()
    sqrt_b = sums.csum.clamp_min(1e-30).rsqrt()
    max0 = torch.empty(b, n0, device=dev)
    arg0 = torch.empty(b, n0, dtype=torch.long, device=dev)
    max1 = torch.full((b, n1), -1.0, device=dev)
    arg1 = torch.zeros(b, n1, dtype=torch.long, device=dev)
    for start in rows.starts:
        chunk = slice(start, start + rows.chunk)
        e = sums.exps(rows, start)
        m, arg0[:, chunk] = (e * sqrt_b[:, None, :]).max(dim=2)
        max0[:, chunk] = m
        cm, ca = (e * sqrt_a[:, chunk, None]).max(dim=1)
        better = cm > max1
        max1 = torch.where(better, cm, max1)
        arg1 = torch.where(better, ca + start, arg1)
    max0 = max0.square() * sqrt_a.square()
    max1 = max1.square() * sqrt_b.square()
    return _zero_padded(rows, max0, arg0, max1, arg1)


def _exact_maxima(
    rows: _Rows,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two-pass log-sum-exp version: log G = (2 S - lse_row) - lse_col."""
    f0, f1 = rows.f0, rows.f1
    b, n0, n1, dev = f0.shape[0], f0.shape[1], f1.shape[1], f0.device
    lse_row = torch.empty(b, n0, device=dev)
    lse_col = torch.full((b, n1), float("-inf"), device=dev)
    max1 = torch.full((b, n1), float("-inf"), device=dev)
    arg1 = torch.zeros(b, n1, dtype=torch.long, device=dev)
    for start in rows.starts:
        s = rows.scores(start)
        lse = torch.logsumexp(s, dim=2)
        lse_row[:, start : start + rows.chunk] = lse
        lse_col = torch.logaddexp(lse_col, torch.logsumexp(s, dim=1))
        cmax, carg = (2.0 * s - lse[:, :, None]).max(dim=1)
        better = cmax > max1
        max1 = torch.where(better, cmax, max1)
        arg1 = torch.where(better, carg + start, arg1)
    max0 = torch.empty(b, n0, device=dev)
    arg0 = torch.empty(b, n0, dtype=torch.long, device=dev)
    for start in rows.starts:
        chunk = slice(start, start + rows.chunk)
        log_g = 2.0 * rows.scores(start) - lse_col[:, None]
        max0[:, chunk], arg0[:, chunk] = log_g.max(2)
    max0 = (max0 - lse_row).exp()
    max1 = (max1 - lse_col).exp()
    return _zero_padded(rows, max0, arg0, max1, arg1)


def _zero_padded(
    rows: _Rows,
    max0: torch.Tensor,
    arg0: torch.Tensor,
    max1: torch.Tensor,
    arg1: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The maxima with the padded rows and columns set to 0."""
    if rows.mask0 is not None:
        max0 = max0 * rows.mask0
    if rows.mask1 is not None:
        max1 = max1 * rows.mask1
    return max0, arg0, max1, arg1
