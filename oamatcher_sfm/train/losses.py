"""The four losses of OAMatcher and their total (paper, section Loss).

- ``L_e``: the entire-image match loss on the dual-softmax G (B, N0, N1), weighted
  by the label confidences G_lc (MLWS); positives and negatives are averaged
  separately (the paper's equation, with ``I`` / ``I~`` the GT 1 / 0 entries).
- ``L_a``: the same on G_oa (B, K0, K1), with G_gt and G_lc restricted to the
  selected co-visible cells ``oa_index0`` / ``oa_index1``.
- ``L_o``: mean squared L2 error of the offset theta (input-frame pixels) over the
  refined matches whose GT offset is at most eta.
- ``L_c``: binary cross-entropy of the fine confidence c; c_gt = 1 where the GT
  offset is at most eta, 0 otherwise (also where the match has no valid GT warp).

All terms are computed without materialising dense GT: the negative sum is "all valid
entries" minus the few entries that are positives or carry a label weight.
"""

from __future__ import annotations

import torch

from ..model.overlap import selection_positions
from .config import LossConfig
from .groundtruth import CoarseGT, warp
from .mlws import LabelWeights


def _zero(like: torch.Tensor) -> torch.Tensor:
    """A 0 that keeps ``like`` in the graph (so backward always works)."""
    return like.sum() * 0.0


Entries = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def weighted_match_loss(
    conf: torch.Tensor,
    valid: tuple[torch.Tensor, torch.Tensor],
    pos: Entries,
    lc: Entries,
    eps: float = 1e-6,
) -> torch.Tensor:
    """The paper's weighted loss on one assignment matrix.

    Args:
        conf: (B, R, C) probabilities G.
        valid: (B, R), (B, C) bool: entries outside are ignored.
        pos: (b, r, c, weight) each (P,): the GT entries I (all valid) and G_lc
            at them.
        lc: (b, r, c, value) each (L,): the non-zero G_lc entries that are not in I.
    Returns: scalar ``-(mean_I G_lc log G + mean_I~ (1 - G_lc) log(1 - G))``.
    """
    conf = conf.float().clamp(eps, 1.0 - eps)
    log_neg = torch.log1p(-conf)
    # The valid entries as row x column sums, no (B, R, C) mask: at 3600 x 3600
    # (480x480 images) G's dual-softmax and this loss, forward and backward, took
    # 1.22 s instead of 1.41 s (one thread).
    valid_r, valid_c = (v.to(conf.dtype) for v in valid)
    n_valid = (valid_r.sum(1) * valid_c.sum(1)).sum()
    pb, pr, pc, pos_weight = pos
    n_pos = pb.numel()
    loss = _zero(conf)
    if n_pos > 0:
        loss = loss - (pos_weight * torch.log(conf[pb, pr, pc])).mean()
    n_neg = n_valid - n_pos
    if n_neg > 0:
        s_all = torch.einsum("brc,br,bc->", log_neg, valid_r, valid_c)
        s_pos = log_neg[pb, pr, pc].sum() if n_pos else 0.0
        lb, lr, lcol, lv = lc
        s_lc = (lv * log_neg[lb, lr, lcol]).sum() if lb.numel() else 0.0
        loss = loss - (s_all - s_pos - s_lc) / n_neg
    return loss


def _split_lc(
    lw: LabelWeights, pos_key: torch.Tensor, keep: torch.Tensor | None = None
) -> tuple[torch.Tensor, ...]:
    """G_lc entries (b, i, j, v) that are not positives (and pass ``keep``)."""
    not_pos = ~torch.isin(lw.key, pos_key)
    if keep is not None:
        not_pos = not_pos & keep
    return lw.b[not_pos], lw.i[not_pos], lw.j[not_pos], lw.value[not_pos]


def entire_image_loss(
    conf_matrix: torch.Tensor,
    gt: CoarseGT,
    lw: LabelWeights,
    masks: tuple[torch.Tensor | None, torch.Tensor | None] = (None, None),
    eps: float = 1e-6,
) -> torch.Tensor:
    """L_e on G (B, N0, N1); ``masks`` (B, h, w) bool: the valid cells of each
    image (None: all)."""
    mask0, mask1 = masks
    B, n0, n1 = conf_matrix.shape
    dev = conf_matrix.device
    v0 = mask0.reshape(B, n0) if mask0 is not None else torch.ones(B, n0, device=dev)
    v1 = mask1.reshape(B, n1) if mask1 is not None else torch.ones(B, n1, device=dev)
    pos = (gt.b_ids, gt.i_ids, gt.j_ids)
    pos_key = (gt.b_ids * n0 + gt.i_ids) * n1 + gt.j_ids
    b, i, j, v = _split_lc(lw, pos_key)
    keep = v0.bool()[b, i] & v1.bool()[b, j]
    lc = (b[keep], i[keep], j[keep], v[keep])
    pos = (*pos, lw.lookup(*pos))
    return weighted_match_loss(conf_matrix, (v0.bool(), v1.bool()), pos, lc, eps)


def overlap_area_loss(
    out: dict, gt: CoarseGT, lw: LabelWeights, eps: float = 1e-6
) -> torch.Tensor:
    """L_a on G_oa (B, K0, K1), ``out["conf_matrix_oa"]``: G_gt_oa and G_lc_oa are
    G_gt and G_lc at (oa_index0[k], oa_index1[l]) of the model's output ``out``;
    GT matches of unselected cells drop out."""
    oa_valid0, oa_valid1 = out["oa_valid0"], out["oa_valid1"]
    inv0 = selection_positions(out["oa_index0"], oa_valid0, lw.n0)
    inv1 = selection_positions(out["oa_index1"], oa_valid1, lw.n1)
    b, k, m = gt.b_ids, inv0[gt.b_ids, gt.i_ids], inv1[gt.b_ids, gt.j_ids]
    sel = (k >= 0) & (m >= 0)
    pos_key = (gt.b_ids * lw.n0 + gt.i_ids) * lw.n1 + gt.j_ids
    w = lw.lookup(gt.b_ids, gt.i_ids, gt.j_ids)[sel]
    lb, li, lj, lv = _split_lc(lw, pos_key)
    lk, lm = inv0[lb, li], inv1[lb, lj]
    keep = (lk >= 0) & (lm >= 0)
    lc = (lb[keep], lk[keep], lm[keep], lv[keep])
    pos = (b[sel], k[sel], m[sel], w)
    valid = (oa_valid0, oa_valid1)
    return weighted_match_loss(out["conf_matrix_oa"], valid, pos, lc, eps)


@torch.no_grad()
def fine_targets(
    batch: dict, out: dict, eta: float = 8.0, depth_rel_thr: float = 0.2
) -> tuple[torch.Tensor, torch.Tensor]:
    """GT offsets of the refined matches and their positive labels.

    keypoints0 is warped into image 1 (depth or homography), theta_gt = warp -
    keypoints1_coarse. Returns ``(theta_gt (M, 2), positive (M,) bool)`` where
    positive = valid warp and |theta_gt|_2 <= eta.
    """
    kw = {} if "H_0to1" in batch else {"rel_thr": depth_rel_thr}
    w_pts, valid = warp(batch, out["keypoints0"], out["b_ids"], True, **kw)
    theta_gt = w_pts - out["keypoints1_coarse"].float()
    positive = valid & (theta_gt.norm(dim=1) <= eta)
    return theta_gt, positive


def offset_loss(
    offset: torch.Tensor, theta_gt: torch.Tensor, positive: torch.Tensor
) -> torch.Tensor:
    """L_o = mean over positives of |theta_gt - theta|^2 (pixels^2)."""
    if not bool(positive.any()):
        return _zero(offset)
    diff = theta_gt[positive] - offset.float()[positive]
    return (diff * diff).sum(1).mean()


def confidence_loss(
    confidence: torch.Tensor, positive: torch.Tensor, eps: float = 1e-6
) -> torch.Tensor:
    """L_c = BCE(c, c_gt) averaged over all refined matches."""
    if confidence.numel() == 0:
        return _zero(confidence)
    c = confidence.float().clamp(eps, 1.0 - eps)
    return torch.nn.functional.binary_cross_entropy(c, positive.to(c.dtype))


def total_loss(
    batch: dict, out: dict, gt: CoarseGT, lw: LabelWeights, cfg: LossConfig
) -> dict[str, torch.Tensor]:
    """L_t = a1 L_e + a2 L_a + a3 L_o + a4 L_c and its parts (detached), plus
    ``n_gt`` and ``fine_pos`` (fraction of refined matches within eta)."""
    masks = batch.get("mask0"), batch.get("mask1")
    l_e = entire_image_loss(out["conf_matrix"], gt, lw, masks, cfg.eps)
    l_a = overlap_area_loss(out, gt, lw, cfg.eps)
    theta_gt, positive = fine_targets(batch, out, cfg.eta, cfg.depth_rel_thr)
    l_o = offset_loss(out["offset"], theta_gt, positive)
    l_c = confidence_loss(out["fine_confidence"], positive, cfg.eps)
    a = cfg.alpha
    total = a[0] * l_e + a[1] * l_a + a[2] * l_o + a[3] * l_c
    frac = positive.float().mean() if positive.numel() else torch.tensor(0.0)
    return {
        "loss": total,
        "loss_e": l_e.detach(),
        "loss_a": l_a.detach(),
        "loss_o": l_o.detach(),
        "loss_c": l_c.detach(),
        "n_gt": torch.tensor(float(gt.b_ids.numel())),
        "fine_pos": frac,
    }
