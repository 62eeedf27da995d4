"""Match Labels Weight Strategy (MLWS): the label confidences G_lc of the paper.

For every GT match (i, j) the cell centre of i, warped into image 1, lies in a square
of four grid points (cell centres). With d_1..d_4 its distances to them and d_m their
maximum, the two nearest grid points get ``softmax((d_m - d_1) / kappa,
(d_m - d_2) / kappa)`` in row i of G_lc_A; the same from image 1 gives G_lc_B, and
``G_lc = (G_lc_A + G_lc_B) / 2``. The nearest grid point is always the GT cell j.

Units. Distances are measured in *normalised image coordinates*: pixels divided by
the longer side of the network input of the image they are measured in. The paper
gives kappa = 0.01 without units, and only this choice makes it meaningful: in pixels
or in cells, d_m - d_1 and d_m - d_2 differ by tens to hundreds of kappas, the softmax
is one-hot and MLWS reduces to LoFTR's 0/1 labels. In units of the longer side one
cell is 8/840 ~ 0.0095 at the paper's MegaDepth size (8/640 ~ 0.0125 for ScanNet),
i.e. kappa is about one cell: a projection half-way between two grid points gets
(0.5, 0.5), one on a grid point (0.72, 0.28) at 840 px, (0.78, 0.22) at 640 px, the
soft weighting the paper's figure shows (at 320 px it is (0.92, 0.08): the labels
harden as a cell grows relative to the image).

Grid points outside the grid (a projection in the outer half-cell) keep their share
of the softmax but are not stored: no cell exists to carry that label.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .groundtruth import CELL, CoarseGT


@dataclass(frozen=True)
class LabelWeights:
    """Sparse G_lc: ``b``, ``i``, ``j`` (L,) long and ``value`` (L,) float, unique
    (b, i, j) sorted by ``key = (b * N0 + i) * N1 + j``; absent entries are 0."""

    b: torch.Tensor
    i: torch.Tensor
    j: torch.Tensor
    value: torch.Tensor
    n0: int
    n1: int

    @property
    def key(self) -> torch.Tensor:
        return (self.b * self.n0 + self.i) * self.n1 + self.j

    def lookup(self, b: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """G_lc at the entries (b, i, j) (each (M,)): (M,) float, 0 where absent."""
        keys = self.key
        q = (b * self.n0 + i) * self.n1 + j
        if keys.numel() == 0:
            return torch.zeros(q.shape, dtype=self.value.dtype, device=q.device)
        pos = torch.searchsorted(keys, q).clamp(max=keys.numel() - 1)
        hit = keys[pos] == q
        return torch.where(hit, self.value[pos], torch.zeros_like(self.value[pos]))

    def dense(self, batch_size: int) -> torch.Tensor:
        """(B, N0, N1) float, for tests and small images."""
        out = torch.zeros(batch_size, self.n0, self.n1, dtype=self.value.dtype)
        out[self.b, self.i, self.j] = self.value
        return out


def two_nearest_corners(
    pts: torch.Tensor, grid: tuple[int, int], norm: float, kappa: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The paper's scoring of one projection against its four grid points.

    Args: ``pts`` (M, 2) input-frame pixels of the projection, ``grid`` = (h, w) of
    the grid it falls on, ``norm`` the pixel length of one unit (the longer side),
    ``kappa`` the temperature. Returns ``(index (M, 2) long, prob (M, 2) float,
    inside (M, 2) bool)``: flat cell index of the nearest and second-nearest grid
    point, their softmax probabilities P_1, P_2 and whether that grid point exists.
    """
    h, w = grid
    g = (pts - 3.5) / CELL  # grid coordinates: grid point (x0, y0) at integers
    x0, y0 = torch.floor(g[:, 0]), torch.floor(g[:, 1])
    cx = torch.stack([x0, x0 + 1, x0, x0 + 1], 1)  # (M, 4)
    cy = torch.stack([y0, y0, y0 + 1, y0 + 1], 1)
    dx = (cx * CELL + 3.5 - pts[:, :1]) / norm
    dy = (cy * CELL + 3.5 - pts[:, 1:]) / norm
    d = torch.sqrt(dx * dx + dy * dy)  # (M, 4) normalised distances d_1..d_4
    d_m = d.max(1, keepdim=True).values
    d2, order = torch.topk(d, 2, dim=1, largest=False)
    prob = torch.softmax((d_m - d2) / kappa, dim=1)
    sx = torch.gather(cx, 1, order).long()
    sy = torch.gather(cy, 1, order).long()
    inside = (sx >= 0) & (sx < w) & (sy >= 0) & (sy < h)
    index = sy.clamp(0, h - 1) * w + sx.clamp(0, w - 1)
    return index, prob, inside


@torch.no_grad()
def label_weights(gt: CoarseGT, kappa: float = 0.01) -> LabelWeights:
    """G_lc = (G_lc_A + G_lc_B) / 2 for the GT matches of ``gt`` (sparse)."""
    n0 = gt.grid0[0] * gt.grid0[1]
    n1 = gt.grid1[0] * gt.grid1[1]
    b, i, j = gt.b_ids, gt.i_ids, gt.j_ids
    # G_lc_A: row i, columns = the two grid points of image 1 nearest to i's warp.
    idx_a, p_a, in_a = two_nearest_corners(
        gt.w_pt0[b, i], gt.grid1, float(max(gt.size1)), kappa
    )
    # G_lc_B: column j, rows = the two grid points of image 0 nearest to j's warp.
    idx_b, p_b, in_b = two_nearest_corners(
        gt.w_pt1[b, j], gt.grid0, float(max(gt.size0)), kappa
    )
    bb = b[:, None].expand(-1, 2)
    rows = torch.cat([i[:, None].expand(-1, 2)[in_a], idx_b[in_b]])
    cols = torch.cat([idx_a[in_a], j[:, None].expand(-1, 2)[in_b]])
    bs = torch.cat([bb[in_a], bb[in_b]])
    vals = torch.cat([p_a[in_a], p_b[in_b]]) / 2
    key = (bs * n0 + rows) * n1 + cols
    uniq, inv = torch.unique(key, sorted=True, return_inverse=True)
    summed = torch.zeros(uniq.shape, dtype=vals.dtype, device=vals.device)
    summed.index_add_(0, inv, vals)
    bi, rest = uniq // (n0 * n1), uniq % (n0 * n1)
    return LabelWeights(bi, rest // n1, rest % n1, summed, n0, n1)
