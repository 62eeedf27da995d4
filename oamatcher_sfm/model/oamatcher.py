"""OAMatcher: backbone -> EITM -> OAPM -> OATM -> MPB -> MRB (the paper's Fig. 2).

The output contract is DESIGN.md's "Model contract"; :meth:`OAMatcher.forward`
lists every key. Training mode (``model.train()``) materialises the dual-softmax
matrices G and G_oa for the losses; eval mode streams them in chunks.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .backbone import ResNetFPN
from .coarse import MatchesProposal
from .config import OAMatcherConfig, paper
from .overlap import (
    OverlapAreaPrediction,
    dual_softmax,
    dual_softmax_maxima,
    maxima,
    selection_positions,
)
from .refinement import MatchRefinement
from .transformer import InterleavedTransformer

_REFINE_CHUNK = 256  # matches refined at once at inference: windows stay in cache


@dataclass(frozen=True)
class MatchOptions:
    """Inference settings of :meth:`OAMatcher.match_features`.

    threshold: overrides rho (None: the config's);
    refine: False skips MRB at inference (offset 0, fine confidence 1: the coarse
    matches are final, for callers that refine them in the photos);
    max_matches: at inference, the most confident coarse matches kept per pair
    before MRB (None: all);
    return_conf_matrix: also return G and G_oa (always in training).
    """

    threshold: float | None = None
    refine: bool = True
    max_matches: int | None = None
    return_conf_matrix: bool = False


def cell_centers(index: torch.Tensor, w8: int) -> torch.Tensor:
    """Input-frame centres (x, y) of the 1/8 cells ``index`` (M,) -> (M, 2) float32."""
    row = torch.div(index, w8, rounding_mode="floor")
    col = index % w8
    return torch.stack([8.0 * col + 3.5, 8.0 * row + 3.5], dim=-1).float()


def top_matches_per_pair(
    b: torch.Tensor, i: torch.Tensor, j: torch.Tensor, conf: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``k`` most confident of the matches ``(b, i, j, conf)`` (M,) of each
    batch element ``b``, in their original order."""
    if b.numel() == 0:
        return b, i, j, conf
    order = torch.argsort(conf, descending=True, stable=True)
    order = order[torch.argsort(b[order], stable=True)]  # by pair, then confidence
    counts = torch.bincount(b[order])
    first = torch.cumsum(counts, 0) - counts
    rank = torch.arange(order.numel(), device=b.device) - first[b[order]]
    keep = order[rank < k].sort().values
    return b[keep], i[keep], j[keep], conf[keep]


class OAMatcher(nn.Module):
    """The network; ``conf`` defaults to the ``paper`` preset."""

    def __init__(self, conf: OAMatcherConfig | None = None):
        super().__init__()
        self.conf = conf if conf is not None else paper()
        c, t = self.conf, self.conf.transformer
        self.backbone = ResNetFPN(c.backbone)
        self.eitm = InterleavedTransformer(
            c.coarse_dim, t.nhead, t.eitm_rounds, t.gamma, t.depthwise_conv
        )
        self.oapm = OverlapAreaPrediction(c.overlap)
        # OATM tokens are a set, not a grid: no depth-wise conv (paper).
        self.oatm = InterleavedTransformer(
            c.coarse_dim, t.nhead, t.oatm_rounds, t.gamma, False
        )
        self.mpb = MatchesProposal(c.matching)
        self.mrb = None
        if c.matching.refine:
            self.mrb = MatchRefinement(c.fine_dim, t, c.matching.window)

    def extract(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """Backbone features of ``image`` (B, 1, H, W), H, W multiples of 8.

        Returns ``coarse`` (B, H/8, W/8, C) channels-last 1/8 features and
        ``fine`` (B, C_f, H/2, W/2). Computed once per image, reusable in
        :meth:`match_features` against many partners.
        """
        h, w = image.shape[-2:]
        if h % 8 or w % 8:
            raise ValueError(f"image size {h}x{w} is not a multiple of 8")
        dtype = self.backbone.conv1.weight.dtype
        coarse, fine = self.backbone(image.to(dtype))
        return {"coarse": coarse.permute(0, 2, 3, 1), "fine": fine}

    def extract_pair(
        self, image0: torch.Tensor, image1: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """:meth:`extract` of both images, as one backbone batch when same-sized."""
        if image0.shape != image1.shape:
            return self.extract(image0), self.extract(image1)
        both = self.extract(torch.cat([image0, image1]))
        b = image0.shape[0]
        return {k: v[:b] for k, v in both.items()}, {k: v[b:] for k, v in both.items()}

    def forward(
        self,
        data: dict[str, torch.Tensor],
        options: MatchOptions | None = None,
    ) -> dict[str, torch.Tensor]:
        """Match ``data["image0"]`` against ``data["image1"]``; ``data`` is not mutated.

        Input: ``image0``, ``image1`` (B, 1, H, W) float in [0, 1], H and W
        multiples of 8; optional ``mask0``, ``mask1`` (B, H/8, W/8) bool (valid
        cells); in training optional ``gt_b_ids``, ``gt_i_ids``, ``gt_j_ids``
        (M_gt,) long, ground-truth coarse matches added to the refined set.
        See :class:`MatchOptions` for ``options`` and :meth:`match_features`
        for the output keys.
        """
        f0, f1 = self.extract_pair(data["image0"], data["image1"])
        for k, f in ((0, f0), (1, f1)):
            if data.get(f"mask{k}") is not None:
                f["mask"] = data[f"mask{k}"]
        gt = None
        if self.training and "gt_b_ids" in data:
            gt = (data["gt_b_ids"], data["gt_i_ids"], data["gt_j_ids"])
        return self.match_features(f0, f1, options, gt)

    def match_features(
        self,
        feats0: dict[str, torch.Tensor],
        feats1: dict[str, torch.Tensor],
        options: MatchOptions | None = None,
        gt: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Everything after the backbone, on :meth:`extract` outputs (``coarse``,
        ``fine`` and optionally ``mask`` (B, h, w) bool, True = valid cell);
        ``gt`` (training): ground-truth coarse matches (b, i, j) to refine too.
        Output (N0 = h0*w0 cells of the 1/8 grid):

        - ``conf_matrix`` (B, N0, N1) G, and ``conf_matrix_oa`` (B, K0, K1)
          G_oa (zero where padded): training or ``return_conf_matrix`` only.
        - ``prob_map0`` (B, h0, w0), ``prob_map1`` (B, h1, w1): PM_A, PM_B.
        - ``overlap_mask0`` (B, h0, w0), ``overlap_mask1`` bool: CM_A, CM_B.
        - ``oa_index0`` (B, K0) long, ``oa_valid0`` (B, K0) bool (and ``1``).
        - ``b_ids``, ``i_ids``, ``j_ids`` (M,) long (i into N0, j into N1).
        - ``coarse_confidence`` (M,): G_oa at the match (0 for an injected
          ground-truth match outside the selected cells).
        - ``keypoints0_coarse``, ``keypoints1_coarse`` (M, 2): cell centres.
        - ``offset`` (M, 2) theta in input pixels; ``fine_confidence`` (M,).
        - ``keypoints0`` (M, 2) = coarse0; ``keypoints1`` = coarse1 + offset.
        - ``confidence`` (M,) = coarse * fine confidence; ``batch_indexes`` (M,).
        - ``is_gt_match`` (M,) bool (training): entries that came from ``gt``.
        """
        opt = options or MatchOptions()
        materialize = self.training or opt.return_conf_matrix
        out, x0, x1, valid0, valid1 = self._coarse(
            feats0["coarse"],
            feats1["coarse"],
            feats0.get("mask"),
            feats1.get("mask"),
            materialize,
        )
        out.update(self.oapm(out["prob_map0"], out["prob_map1"], valid0, valid1))
        matches = self._overlap(out, x0, x1, materialize, opt.threshold)
        if self.training:
            matches = self._cap(*matches)
        elif opt.max_matches is not None:
            matches = top_matches_per_pair(*matches, opt.max_matches)
        is_gt = torch.zeros_like(matches[0], dtype=torch.bool)
        if self.training and gt is not None:
            n0, n1 = valid0[0].numel(), valid1[0].numel()
            *matches, is_gt = self._inject(out, matches, gt, (n0, n1))
        out.update(self._fine(feats0, feats1, matches, opt.refine))
        if self.training:
            out["is_gt_match"] = is_gt
        return out

    def _coarse(self, c0, c1, mask0, mask1, materialize: bool):
        """EITM on the 1/8 features and the dual-softmax G (materialised, or only
        its maxima): `({prob_map0, prob_map1[, conf_matrix]}, x0, x1, valid0,
        valid1)` with the transformed features (B, N, C) and valid cells."""
        b, h0, w0, dim = c0.shape
        _, h1, w1, _ = c1.shape
        valid0 = self._valid(mask0, b, h0, w0, c0.device)
        valid1 = self._valid(mask1, b, h1, w1, c1.device)
        v0, v1 = valid0.view(b, -1), valid1.view(b, -1)
        # all-valid masks are dropped: masking costs passes over the N x N scores
        m0 = None if mask0 is None or bool(v0.all()) else v0
        m1 = None if mask1 is None or bool(v1.all()) else v1
        x0, x1 = self.eitm(
            c0.reshape(b, -1, dim),
            c1.reshape(b, -1, dim),
            masks=(m0, m1),
            grids=((h0, w0), (h1, w1)),
        )
        out = {}
        temp = self.conf.matching.temperature
        if materialize:
            g = dual_softmax(x0, x1, m0, m1, temp)
            max0, _, max1, _ = maxima(g)
            out["conf_matrix"] = g
        else:
            max0, max1 = dual_softmax_maxima(
                x0, x1, m0, m1, temp, self.conf.matching.chunk_size
            )
        out["prob_map0"] = max0.view(b, h0, w0)
        out["prob_map1"] = max1.view(b, h1, w1)
        return out, x0, x1, valid0, valid1

    def _overlap(self, out, x0, x1, materialize: bool, threshold: float | None):
        """OATM on the co-visible cells OAPM selected (`out["oa_index*"]`) and the
        MPB matches: `(b, i, j, confidence)`, i into N0 and j into N1; G_oa goes
        into `out` when materialised."""
        dim = x0.shape[-1]
        idx0, idx1 = out["oa_index0"], out["oa_index1"]
        ok0, ok1 = out["oa_valid0"], out["oa_valid1"]
        y0 = x0.gather(1, idx0[..., None].expand(-1, -1, dim))
        y1 = x1.gather(1, idx1[..., None].expand(-1, -1, dim))
        y0, y1 = self.oatm(y0, y1, masks=(ok0, ok1))
        prop = self.mpb(y0, y1, ok0, ok1, materialize, threshold)
        if materialize:
            out["conf_matrix_oa"] = prop["conf_matrix_oa"]
        mb, mi, mj = prop["b"], prop["i"], prop["j"]
        return mb, idx0[mb, mi], idx1[mb, mj], prop["confidence"]

    def _fine(self, feats0, feats1, matches, refine: bool) -> dict[str, torch.Tensor]:
        """MRB on the matched cells (skipped with `refine=False` at inference):
        the output keys from `b_ids` to `batch_indexes`."""
        mb, i_ids, j_ids, mconf = matches
        w0, w1 = feats0["coarse"].shape[2], feats1["coarse"].shape[2]
        kp0 = cell_centers(i_ids, w0)
        kp1 = cell_centers(j_ids, w1)
        if self.mrb is not None and (refine or self.training):
            offset, fine_conf = self.mrb(
                feats0["fine"],
                feats1["fine"],
                (mb, i_ids, j_ids),
                (w0, w1),
                chunk=None if self.training else _REFINE_CHUNK,
            )
        else:
            offset = kp1.new_zeros(kp1.shape)
            fine_conf = kp1.new_ones(kp1.shape[0])
        return {
            "b_ids": mb,
            "i_ids": i_ids,
            "j_ids": j_ids,
            "coarse_confidence": mconf.float(),
            "keypoints0_coarse": kp0,
            "keypoints1_coarse": kp1,
            "offset": offset,
            "fine_confidence": fine_conf,
            "keypoints0": kp0,
            "keypoints1": kp1 + offset,
            "confidence": mconf.float() * fine_conf,
            "batch_indexes": mb,
        }

    @staticmethod
    def _valid(mask, b, h, w, device) -> torch.Tensor:
        if mask is None:
            return torch.ones(b, h, w, dtype=torch.bool, device=device)
        if mask.shape != (b, h, w):
            raise ValueError(f"mask of shape {tuple(mask.shape)}, expected {(b, h, w)}")
        return mask.bool()

    def _cap(self, b, i, j, conf):
        """Keep the ``max_matches_train`` most confident predicted matches."""
        cap = self.conf.matching.max_matches_train
        if b.shape[0] <= cap:
            return b, i, j, conf
        keep = conf.topk(cap).indices.sort().values
        return b[keep], i[keep], j[keep], conf[keep]

    def _inject(self, out, matches, gt, n):
        """Append the ground-truth matches (evenly subsampled to the cap) to the
        predicted `matches` (b, i, j, conf); `n` = (N0, N1) cells."""
        (b, i, j, conf), (n0, n1) = matches, n
        gb, gi, gj = (t.to(b.device).long() for t in gt)
        cap = self.conf.matching.max_matches_train
        if gb.shape[0] > cap:
            pick = torch.linspace(0, gb.shape[0] - 1, cap, device=b.device).long()
            gb, gi, gj = gb[pick], gi[pick], gj[pick]
        pos0 = selection_positions(out["oa_index0"], out["oa_valid0"], n0)
        pos1 = selection_positions(out["oa_index1"], out["oa_valid1"], n1)
        p0, p1 = pos0[gb, gi], pos1[gb, gj]
        inside = (p0 >= 0) & (p1 >= 0)
        g_oa = out["conf_matrix_oa"][gb, p0.clamp(min=0), p1.clamp(min=0)]
        gconf = torch.where(inside, g_oa, torch.zeros_like(g_oa))
        flag = torch.cat(
            [
                torch.zeros_like(b, dtype=torch.bool),
                torch.ones_like(gb, dtype=torch.bool),
            ]
        )
        return (
            torch.cat([b, gb]),
            torch.cat([i, gi]),
            torch.cat([j, gj]),
            torch.cat([conf, gconf.to(conf.dtype)]),
            flag,
        )
