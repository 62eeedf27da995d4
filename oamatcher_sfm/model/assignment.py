"""Dual-softmax soft assignment G = softmax_row(S) * softmax_col(S) (paper eq. 6).

Training materialises G (:func:`dual_softmax`). Inference needs less: OAPM the
row and column maxima of G (:func:`dual_softmax_maxima`), MPB its mutual
nearest neighbours above a threshold (:func:`dual_softmax_mutual`). Both stream S
in row chunks so memory is O(chunk * N1), never N0 x N1 (a 1600 x 1200 pair has
N = 30000 cells: one float32 N x N matrix is 3.6 GB).

The streamed path shares one exponential between both softmaxes. With
E_ij = exp(S_ij - r_i) (r_i the row maximum), w_i = exp(r_i - M) (M the
largest r_i), row sums R_i = sum_j E_ij and column sums C_j = sum_i E_ij w_i:

    G_ij = g_ij^2,  g_ij = E_ij sqrt(a_i) sqrt(b_j),  a_i = w_i / R_i,  b_j = 1 / C_j,

so the maxima of G are those of g. It needs two passes over S (C_j is global).
The second pass reads E back from a float16 copy written by the first (when it
fits ``cache_elements``) instead of computing S again: 2 bytes an entry instead
of a GEMM of 2C flops an entry. E is in (0, 1], float16 keeps it to 5e-4
relative, and every match above a threshold t has E_ij >= t (G_ij <= E_ij / R_i,
R_i >= 1), far above float16's underflow. The second pass takes values only
(``amax``): a reduction that also returns its index costs about five times as
much on a CPU, so a mutual neighbour is found as an entry equal to its row's
maximum (compared while the chunk is at hand) and then to its column's. When
row maxima spread by more than 80 (w would underflow in float32) it falls back
to the exact log-sum-exp path.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

_MASKED = -1e9  # finite fill for padded scores: an all-padded row stays NaN-free
_SPREAD = 80.0  # exp(-80) ~ 1.8e-35: still a normal float32
_CHUNK_ELEMENTS = 1 << 21  # entries of S held at once by the streamed path (8 MB)
_STORE_ELEMENTS = 1 << 27  # E kept in float16 between the passes up to this (256 MB)


def _fp32(x: torch.Tensor):
    return torch.autocast(x.device.type, enabled=False)


@functools.cache
def onednn_product() -> bool:
    """Whether oneDNN's inner product (``torch.ops.mkldnn._linear_pointwise``)
    is in this torch build and gives a @ b^T: for S it runs at about 1.4x the
    default GEMM's rate on the CPUs measured (C = 128). It has no autograd
    formula, so only inference takes it."""
    if not torch.backends.mkldnn.is_available():
        return False
    a, b = torch.arange(6.0).view(2, 3), torch.arange(12.0).view(4, 3)
    try:
        out = torch.ops.mkldnn._linear_pointwise(a, b, None, "none", [], "")
    except (AttributeError, RuntimeError, TypeError):
        return False
    return torch.equal(out, a @ b.T)


def score_matrix(
    f0: torch.Tensor, f1: torch.Tensor, temperature: float
) -> torch.Tensor:
    """S = <f0, f1> / (C * temperature) in float32.

    ``f0`` (B, N0, C), ``f1`` (B, N1, C) -> (B, N0, N1). The 1/C is LoFTR's
    scaling of both descriptors by 1/sqrt(C); it is folded into ``f0``.
    """
    with _fp32(f0):
        scaled = f0.float() * (1.0 / (f0.shape[-1] * temperature))
        f1 = f1.float()
        graph = torch.is_grad_enabled() and (scaled.requires_grad or f1.requires_grad)
        one_cpu_pair = f0.device.type == "cpu" and f0.shape[0] == 1
        if one_cpu_pair and not graph and onednn_product():
            return torch.ops.mkldnn._linear_pointwise(
                scaled[0], f1[0].contiguous(), None, "none", [], ""
            )[None]
        return torch.bmm(scaled, f1.transpose(1, 2))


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

    def scales(self) -> tuple[torch.Tensor, torch.Tensor]:
        """sqrt(a) (B, N0) and sqrt(b) (B, N1) of the module doc; 0 on padded rows."""
        w = torch.where(self.valid_rows, torch.exp(self.rmax - self.top), 0.0)
        return (w / self.rsum).sqrt(), self.csum.clamp_min(1e-30).rsqrt()

    def roots(self, rows: _Rows, start: int, scales) -> torch.Tensor:
        """g = sqrt(G) of the chunk at ``start``, a new tensor; ``scales`` from
        :meth:`scales`."""
        sqrt_a, sqrt_b = scales
        chunk = slice(start, start + rows.chunk)
        e = self.exps(rows, start)
        g = e * sqrt_b[:, None, :] if e is self.kept else e.mul_(sqrt_b[:, None, :])
        return g.mul_(sqrt_a[:, chunk, None])


def _first_pass(  # noqa: PLR0913 (both public functions pass theirs through)
    f0: torch.Tensor,
    f1: torch.Tensor,
    mask0: torch.Tensor | None,
    mask1: torch.Tensor | None,
    temperature: float,
    chunk_size: int,
    cache_elements: int,
) -> tuple[_Rows, _Sums | None]:
    """The chunking and the first pass; no sums when the exact path is needed
    (the rows then come in chunks of the exact path's size)."""
    b, n0, _ = f0.shape
    entries = b * n0 * f1.shape[1]
    cache = entries <= min(cache_elements, _CHUNK_ELEMENTS)
    # rows small enough that a chunk of S stays in the CPU caches between passes
    fit = min(int(chunk_size), _CHUNK_ELEMENTS // max(1, b * f1.shape[1]))
    chunk = max(1, fit)
    f1 = f1.float()  # once, not in every chunk's product
    rows = _Rows(f0, f1, mask0, mask1, temperature, n0 if cache else chunk)
    store = not cache and entries <= cache_elements
    sums = _row_and_column_sums(rows, cache, store)
    spread = torch.where(sums.valid_rows, sums.top - sums.rmax, 0.0)
    if bool((spread > _SPREAD).any()):
        return replace(rows, chunk=chunk), None
    return rows, sums


def dual_softmax_maxima(  # noqa: PLR0913 (oamatcher.py passes six by position)
    f0: torch.Tensor,
    f1: torch.Tensor,
    mask0: torch.Tensor | None,
    mask1: torch.Tensor | None,
    temperature: float,
    chunk_size: int,
    cache_elements: int = _STORE_ELEMENTS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The row and column maxima of :func:`dual_softmax`, without holding G.

    At most ``chunk_size`` rows of S are held at once (fewer when a chunk would
    not fit the CPU caches). When the B * N0 * N1 entries fit ``cache_elements``
    S is computed once: E is kept whole in float32 when that fits the caches,
    else stored in float16 between the passes.
    Returns max0 (B, N0) and max1 (B, N1); padded entries 0.
    """
    rows, sums = _first_pass(
        f0, f1, mask0, mask1, temperature, chunk_size, cache_elements
    )
    if sums is None:
        max0, _, max1, _ = _exact_maxima(rows)
        return max0, max1
    root0, root1, _ = _root_maxima(rows, sums, sums.scales())
    max0, _, max1, _ = _zero_padded(rows, root0.square(), None, root1.square(), None)
    return max0, max1


def dual_softmax_mutual(  # noqa: PLR0913 (coarse.py passes seven by position)
    f0: torch.Tensor,
    f1: torch.Tensor,
    mask0: torch.Tensor | None,
    mask1: torch.Tensor | None,
    temperature: float,
    chunk_size: int,
    threshold: float,
    cache_elements: int = _STORE_ELEMENTS,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """What :func:`mutual_matches` gives on :func:`maxima` of :func:`dual_softmax`
    (ties to the lowest index), without holding G; chunking as in
    :func:`dual_softmax_maxima`. Returns ``b``, ``i``, ``j`` (M,) long and G(i, j)
    (M,), ordered by (b, i).
    """
    rows, sums = _first_pass(
        f0, f1, mask0, mask1, temperature, chunk_size, cache_elements
    )
    valid0 = rows.mask0
    if valid0 is None:
        valid0 = torch.ones(f0.shape[:2], dtype=torch.bool, device=f0.device)
    if sums is None:
        max0, arg0, _, arg1 = _exact_maxima(rows)
        found = mutual_matches(max0, arg0, arg1, valid0, threshold)
        return _on_valid_columns(found, rows.mask1)
    root0, root1, (b, i, j) = _root_maxima(rows, sums, sums.scales(), threshold)
    mutual = root0[b, i] == root1[b, j]  # the row's maximum is its column's too
    b, i, j = _first_of_ties(b[mutual], i[mutual], j[mutual], f1.shape[1])
    return _on_valid_columns((b, i, j, root0[b, i].square()), rows.mask1)


def _on_valid_columns(
    found: tuple[torch.Tensor, ...], mask1: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The matches ``found`` (b, i, j, G) whose column is valid. A row's maximum
    lies on a padded column only when all its columns are padded (E is 0 there
    otherwise); then every entry ties at 1 / (N0 N1) and would pass a threshold
    of 0, where :func:`dual_softmax` gives 0."""
    if mask1 is None:
        return found
    b, i, j, conf = found
    keep = mask1[b, j]
    return b[keep], i[keep], j[keep], conf[keep]


def _first_of_ties(
    b: torch.Tensor, i: torch.Tensor, j: torch.Tensor, n1: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One entry per (b, i) and per (b, j), the lowest index of each tie, from
    entries ordered by (b, i, j)."""
    first_j = torch.ones_like(i, dtype=torch.bool)
    first_j[1:] = (b[1:] != b[:-1]) | (i[1:] != i[:-1])
    b, i, j = b[first_j], i[first_j], j[first_j]
    key = b * n1 + j  # lowest i of each (b, j): i ascends within b
    order = torch.argsort(key, stable=True)
    first_i = torch.ones_like(order, dtype=torch.bool)
    first_i[1:] = key[order][1:] != key[order][:-1]
    keep = order[first_i].sort().values
    return b[keep], i[keep], j[keep]


def mutual_matches(
    max0: torch.Tensor,
    arg0: torch.Tensor,
    arg1: torch.Tensor,
    valid0: torch.Tensor,
    threshold: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pairs (i, arg0[i]) with arg1[arg0[i]] == i and G(i, arg0[i]) > threshold.

    ``max0``, ``arg0``, ``valid0`` (B, K0): row maxima / argmax of G; ``arg1``
    (B, K1) the column argmax. Returns ``b``, ``i``, ``j`` (M,) long (indices
    into K0 / K1) and the confidence G(i, j) (M,).
    """
    k0 = arg0.shape[1]
    rows = torch.arange(k0, device=arg0.device)[None]
    mutual = arg1.gather(1, arg0) == rows
    keep = mutual & (max0 > threshold) & valid0
    b, i = keep.nonzero(as_tuple=True)
    return b, i, arg0[b, i], max0[b, i]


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


def _root_maxima(
    rows: _Rows,
    sums: _Sums,
    scales: tuple[torch.Tensor, torch.Tensor],
    threshold: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, ...] | None]:
    """The second pass, values only: max_j g_ij (B, N0), max_i g_ij (B, N1) and,
    with a ``threshold``, the entries (b, i, j) equal to their row's maximum in
    the valid rows whose G exceeds it, ordered by (b, i, j) (else None)."""
    b, n0, n1 = rows.f0.shape[0], rows.f0.shape[1], rows.f1.shape[1]
    dev = rows.f0.device
    root0 = torch.empty(b, n0, device=dev)
    root1 = torch.zeros(b, n1, device=dev)
    found = []
    for start in rows.starts:
        chunk = slice(start, start + rows.chunk)
        g = sums.roots(rows, start, scales)
        top = root0[:, chunk] = g.amax(dim=2)
        root1 = torch.maximum(root1, g.amax(dim=1))
        if threshold is not None:
            sure = sums.valid_rows[:, chunk] & (top.square() > threshold)
            at_top = g == torch.where(sure, top, -1.0)[:, :, None]  # g >= 0
            bi, ii, jj = at_top.nonzero(as_tuple=True)
            found.append((bi, ii + start, jj))
    if threshold is None:
        return root0, root1, None
    b, i, j = (torch.cat(t) for t in zip(*found, strict=True))
    order = torch.argsort(b * n0 + i, stable=True)  # chunks hold every b
    return root0, root1, (b[order], i[order], j[order])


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
    arg0: torch.Tensor | None,
    max1: torch.Tensor,
    arg1: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor | None]:
    """The maxima with the padded rows and columns set to 0."""
    if rows.mask0 is not None:
        max0 = max0 * rows.mask0
    if rows.mask1 is not None:
        max1 = max1 * rows.mask1
    return max0, arg0, max1, arg1
