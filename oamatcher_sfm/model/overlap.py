"""Dual-softmax and the Overlapping Areas Prediction Module (OAPM).

OAPM turns the row/column maxima of the dual-softmax G into probability maps
PM_A, PM_B, binarises them with the adaptive threshold (area under the sorted
value curve over the proportions k/N), closes the masks with a k x k square on
the 1/8 grid, keeps the largest connected region with its holes filled, and
returns the selected cell indices. Everything is batched and respects padded
(invalid) cells; it runs under ``torch.no_grad`` semantics (no parameters).

G and its streamed row/column maxima are computed in ``assignment.py``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .assignment import (  # noqa: F401  (re-exported: OAPM's G lives there)
    dual_softmax,
    dual_softmax_maxima,
    dual_softmax_mutual,
    maxima,
    mutual_matches,
    score_matrix,
)
from .config import OverlapConfig


def selection_positions(
    index: torch.Tensor, valid: torch.Tensor, n: int
) -> torch.Tensor:
    """(B, n) long: the position k of each of the n cells in the selection
    ``index`` (B, K) (valid where ``valid``), -1 for a cell not selected."""
    b, k = index.shape
    pos = torch.full((b, n), -1, dtype=torch.long, device=index.device)
    rows = torch.arange(b, device=index.device)[:, None].expand(b, k)
    ks = torch.arange(k, device=index.device)[None].expand(b, k)
    pos[rows[valid], index[valid]] = ks[valid]
    return pos


def adaptive_threshold(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """lambda: trapezoidal area under (k/n, v_(k)), k = 0..n-1, over the valid values.

    ``values``, ``valid`` (B, N); v_(k) are the n valid values sorted ascending.
    Equals (sum v - (v_(0) + v_(n-1)) / 2) / n; 0 where n <= 1. Returns (B,).
    """
    n = valid.sum(dim=1)
    v = values.float().masked_fill(~valid, float("inf")).sort(dim=1).values
    in_range = torch.arange(v.shape[1], device=v.device)[None] < n[:, None]
    total = torch.where(in_range, v, 0.0).sum(dim=1)
    first = torch.where(n > 0, v[:, 0], 0.0)
    last = torch.where(n > 0, v.gather(1, (n - 1).clamp(min=0)[:, None])[:, 0], 0.0)
    return torch.where(n > 1, (total - 0.5 * (first + last)) / n.clamp(min=1), 0.0)


def morphological_close(
    mask: torch.Tensor, kernel: int, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Dilate then erode ``mask`` (B, h, w) bool with a ``kernel`` x ``kernel`` square.

    An even kernel has no centre: the dilation covers the offsets
    [-k/2, k/2 - 1] and the erosion the reflected window [-(k/2 - 1), k/2], so
    the close never removes a set cell and does not shift the mask (OpenCV's
    same-anchor close shifts it by one cell). Cells outside the image and
    invalid cells are background for both steps (the image is closed on a
    zero canvas k cells wider), so nothing grows along the image border.
    """
    if valid is not None:
        mask = mask & valid
    if kernel <= 1:
        return mask
    lo, hi = (kernel - 1) // 2, kernel // 2
    x = F.pad(mask.float()[:, None], (kernel,) * 4)
    x = F.max_pool2d(F.pad(x, (hi, lo, hi, lo)), kernel, stride=1)
    inv = F.pad(1.0 - x, (lo, hi, lo, hi), value=1.0)
    x = 1.0 - F.max_pool2d(inv, kernel, stride=1)
    out = x[:, 0, kernel:-kernel, kernel:-kernel] > 0.5
    return out if valid is None else out & valid


def connected_components(fg: torch.Tensor) -> torch.Tensor:
    """8-connected labels of ``fg`` (B, h, w) bool: 1 + the largest flat index in
    the component, 0 on background. Max-propagation with pointer jumping.
    """
    b, h, w = fg.shape
    n = h * w
    if n >= 1 << 24:
        raise ValueError(f"grid of {n} cells is too large for float labels")
    index = torch.arange(1, n + 1, device=fg.device, dtype=torch.float32)
    lab = torch.where(fg, index.view(1, h, w), 0.0)
    for _ in range(n + 1):
        new = F.max_pool2d(lab[:, None], 3, stride=1, padding=1)[:, 0]
        flat = torch.where(fg, new, 0.0).view(b, n)
        jump = flat.gather(1, (flat.long() - 1).clamp(min=0))
        new = torch.where(fg, torch.maximum(flat, jump).view(b, h, w), 0.0)
        if torch.equal(new, lab):
            break
        lab = new
    return lab.long()


def largest_filled_region(mask: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The largest connected region of ``mask`` (B, h, w) with its holes filled.

    Holes are background components that touch neither the image border nor an
    invalid cell. Regions are compared by filled area (the area of their outer
    contour); equal areas go to the region whose last cell in raster order
    comes latest, so the result is deterministic. An empty mask stays empty.
    """
    b, h, w = mask.shape
    n = h * w
    mask = mask & valid
    bg = ~mask
    bg_lab = connected_components(bg).view(b, n)
    border = torch.zeros(h, w, dtype=torch.bool, device=mask.device)
    border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
    border = (border[None] | ~valid).view(b, n) & bg.view(b, n)
    touches = torch.zeros(b, n + 1, dtype=torch.bool, device=mask.device)
    touches.scatter_(1, torch.where(border, bg_lab, 0), True)
    holes = bg.view(b, n) & ~touches.gather(1, bg_lab)
    filled = (mask.view(b, n) | holes) & valid.view(b, n)
    lab = connected_components(filled.view(b, h, w)).view(b, n)
    area = torch.zeros(b, n + 1, dtype=torch.long, device=mask.device)
    area.scatter_add_(1, lab, torch.ones_like(lab))
    area[:, 0] = 0
    key = area * (n + 1) + torch.arange(n + 1, device=mask.device)
    key[:, 0] = -1
    best = key.argmax(dim=1)
    keep = (lab == best[:, None]) & filled & (area.gather(1, best[:, None]) > 0)
    return keep.view(b, h, w)


def select_indices(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the set cells of ``mask`` (B, N) in ascending order, padded.

    Returns ``index`` (B, K) long (0 where padded) and ``valid`` (B, K) bool,
    K = the largest count in the batch (at least 1).
    """
    b, n = mask.shape
    count = mask.sum(dim=1)
    k = max(int(count.max()) if b else 0, 1)
    order = torch.arange(n, device=mask.device)
    key = torch.where(mask, order, order + n)
    index = key.argsort(dim=1)[:, :k] % max(n, 1)
    valid = torch.arange(k, device=mask.device)[None] < count[:, None]
    return torch.where(valid, index, 0), valid


class OverlapAreaPrediction(nn.Module):
    """OAPM: probability maps -> co-visible masks CM_A, CM_B -> selected cells."""

    def __init__(self, conf: OverlapConfig):
        super().__init__()
        self.conf = conf

    def mask_from_probability(
        self, prob: torch.Tensor, valid: torch.Tensor
    ) -> torch.Tensor:
        """CM from PM: ``prob`` (B, h, w) float, ``valid`` (B, h, w) bool -> bool."""
        b, h, w = prob.shape
        flat_valid = valid.view(b, -1)
        lam = adaptive_threshold(prob.reshape(b, -1), flat_valid)
        om = (prob.float() > lam[:, None, None]) & valid
        om = morphological_close(om, self.conf.close_kernel, valid)
        cm = largest_filled_region(om, valid)
        few = cm.view(b, -1).sum(dim=1) < self.conf.min_keypoints
        return torch.where(few[:, None, None], valid, cm)

    def forward(
        self,
        prob0: torch.Tensor,
        prob1: torch.Tensor,
        valid0: torch.Tensor,
        valid1: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """``prob*`` (B, h, w) PM maps, ``valid*`` (B, h, w) bool (unpadded cells).

        Returns ``overlap_mask0/1`` (B, h, w) bool (all valid cells when OAPM is
        disabled or fewer than ``min_keypoints`` cells survive), and
        ``oa_index0/1`` (B, K) long, ``oa_valid0/1`` (B, K) bool.
        """
        out = {}
        for name, prob, valid in (("0", prob0, valid0), ("1", prob1, valid1)):
            if self.conf.enabled:
                cm = self.mask_from_probability(prob, valid)
            else:
                cm = valid.clone()
            index, ok = select_indices(cm.view(cm.shape[0], -1))
            out["overlap_mask" + name] = cm
            out["oa_index" + name] = index
            out["oa_valid" + name] = ok
        return out
