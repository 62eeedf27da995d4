"""Matches Proposal Block (MPB): G_oa > rho and mutual nearest neighbours."""

from __future__ import annotations

import torch
from torch import nn

from .config import MatchingConfig
from .overlap import (
    dual_softmax,
    dual_softmax_mutual,
    maxima,
    mutual_matches,
)


class MatchesProposal(nn.Module):
    """MPB on the OATM features of the selected (co-visible) cells."""

    def __init__(self, conf: MatchingConfig):
        super().__init__()
        self.conf = conf

    def forward(  # noqa: PLR0913 (oamatcher.py passes six by position)
        self,
        f0: torch.Tensor,
        f1: torch.Tensor,
        valid0: torch.Tensor,
        valid1: torch.Tensor,
        materialize: bool,
        threshold: float | None = None,
    ) -> dict[str, torch.Tensor]:
        """``f0`` (B, K0, C), ``f1`` (B, K1, C); ``valid*`` (B, K*) bool.

        ``materialize``: build G_oa (training / ``return_conf_matrix``), else
        stream it in chunks. ``threshold`` overrides rho. Returns ``b``, ``i``,
        ``j`` (M,) long (i, j into K0, K1), ``confidence`` (M,) and, when
        materialised, ``conf_matrix_oa`` (B, K0, K1).
        """
        rho = self.conf.threshold if threshold is None else threshold
        out = {}
        if bool(valid0.all()) and bool(valid1.all()):
            valid0 = valid1 = None  # no padding: skip the masking passes
            ok0 = torch.ones(f0.shape[:2], dtype=torch.bool, device=f0.device)
        else:
            ok0 = valid0
        if materialize:
            g = dual_softmax(f0, f1, valid0, valid1, self.conf.temperature)
            max0, arg0, _, arg1 = maxima(g)
            out["conf_matrix_oa"] = g
            b, i, j, conf = mutual_matches(max0, arg0, arg1, ok0, rho)
        else:
            b, i, j, conf = dual_softmax_mutual(
                f0,
                f1,
                valid0,
                valid1,
                self.conf.temperature,
                self.conf.chunk_size,
                rho,
            )
        out.update(b=b, i=i, j=j, confidence=conf)
        return out
