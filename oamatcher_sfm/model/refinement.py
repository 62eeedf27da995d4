"""Matches Refinement Block (MRB): offset theta and confidence c per coarse match.

For each coarse match a w x w window is cropped from the 1/2 fine features of
both images, L3 rounds of self/cross TEL run inside the windows (the window is
a grid, so the 3x3 depth-wise conv is kept unless the config drops it), and
the head of the paper's equation predicts theta and c:
F_mid = C1(C1(MP(C1(C1([F_A^w || F_B^w]))))), theta = C1(F_mid),
c = Sig(C1(F_mid)). C1 are 1x1 convs (ReLU between them), MP is a max-pool
over the whole window.

Window placement: the 1/8 cell (r, q) has its centre at input pixel
(8q + 3.5, 8r + 3.5), which falls between fine pixels 4q + 1 and 4q + 2; the
window is centred on fine pixel (4r + 2, 4q + 2) (input pixel 8q + 4.5), half
a fine pixel off, a constant the offset regression absorbs. Windows are
gathered only at the matched cells (no unfold of the whole map), zero outside
the image.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import TransformerConfig
from .transformer import InterleavedTransformer


def crop_windows(
    fine: torch.Tensor,
    b_ids: torch.Tensor,
    cell_ids: torch.Tensor,
    w8: int,
    window: int,
) -> torch.Tensor:
    """Windows of ``fine`` (B, C, H/2, W/2) around the 1/8 cells ``cell_ids`` (M,).

    ``w8`` is the width of the 1/8 grid. Returns (M, window*window, C), rows in
    raster order of the window, zeros outside the image.
    """
    _, c, h2, w2 = fine.shape
    r = window // 2
    offs = torch.arange(-r, r + 1, device=fine.device)
    cy = 4 * torch.div(cell_ids, w8, rounding_mode="floor") + 2
    cx = 4 * (cell_ids % w8) + 2
    y = (cy[:, None, None] + offs[None, :, None]).expand(-1, window, window)
    x = (cx[:, None, None] + offs[None, None, :]).expand(-1, window, window)
    inside = ((y >= 0) & (y < h2) & (x >= 0) & (x < w2)).reshape(-1, window * window)
    lin = (y.clamp(0, h2 - 1) * w2 + x.clamp(0, w2 - 1)).reshape(-1, window * window)
    out = fine.flatten(2)[b_ids[:, None], :, lin]  # (M, w*w, C)
    return out * inside[..., None].to(out.dtype)


class MatchRefinement(nn.Module):
    """MRB: windows -> L3 TEL rounds -> six 1x1 convs + max-pool -> (theta, c)."""

    def __init__(self, dim: int, conf: TransformerConfig, window: int):
        """``dim`` channels of the fine features; ``conf``: the TEL settings
        (``fine_rounds`` of them); ``window`` w."""
        super().__init__()
        self.window = window
        self.transformer = InterleavedTransformer(
            dim, conf.nhead, conf.fine_rounds, conf.gamma, conf.depthwise_conv
        )
        hd = dim
        self.conv1 = nn.Conv2d(2 * dim, hd, 1)
        self.conv2 = nn.Conv2d(hd, hd, 1)
        self.conv3 = nn.Conv2d(hd, hd, 1)
        self.conv4 = nn.Conv2d(hd, hd, 1)
        self.offset_conv = nn.Conv2d(hd, 2, 1)
        self.confidence_conv = nn.Conv2d(hd, 1, 1)
        self.act = nn.ReLU(inplace=True)

    def forward(
        self,
        fine0: torch.Tensor,
        fine1: torch.Tensor,
        matches: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
        widths: tuple[int, int],
        chunk: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``fine*`` (B, C, H/2, W/2); ``matches`` = (b_ids, i_ids, j_ids) (M,)
        coarse matches, i into the 1/8 grid of image 0 and j of image 1, whose
        widths are ``widths``.

        ``chunk`` bounds the matches processed at once (inference memory).
        Returns ``offset`` (M, 2), input-frame pixels (x, y), and ``confidence``
        (M,) in (0, 1), both float32.
        """
        b_ids, i_ids, j_ids = matches
        m = b_ids.shape[0]
        if m == 0:
            z = fine0.new_zeros(0, dtype=torch.float32)
            return z.view(0, 2), z
        if torch.is_grad_enabled():  # inference: mutual nearest neighbours, distinct
            # The same (b, i, j) twice (in training, a predicted match that is also
            # a ground-truth one: about a fifth of the windows) is refined once; its
            # gradient is the sum of both uses, as if refined twice.
            n0 = (fine0.shape[2] // 4) * widths[0]  # cells of the 1/8 grids
            n1 = (fine1.shape[2] // 4) * widths[1]
            keys, inverse = ((b_ids * n0 + i_ids) * n1 + j_ids).unique(
                return_inverse=True
            )
            if keys.shape[0] < m:
                ij = keys % (n0 * n1)
                distinct = (keys // (n0 * n1), ij // n1, ij % n1)
                offset, conf = self.forward(fine0, fine1, distinct, widths, chunk)
                return offset[inverse], conf[inverse]
        step = chunk or m
        offsets, confs = [], []
        for s in range(0, m, step):
            sl = slice(s, s + step)
            o, c = self._refine(
                crop_windows(fine0, b_ids[sl], i_ids[sl], widths[0], self.window),
                crop_windows(fine1, b_ids[sl], j_ids[sl], widths[1], self.window),
            )
            offsets.append(o)
            confs.append(c)
        return torch.cat(offsets), torch.cat(confs)

    def _refine(self, win0: torch.Tensor, win1: torch.Tensor):
        w = self.window
        win0, win1 = self.transformer(win0, win1, grids=((w, w), (w, w)))
        x = torch.cat([win0, win1], dim=-1)  # (M, w*w, 2C)
        x = x.transpose(1, 2).reshape(x.shape[0], -1, w, w)
        x = self.act(self.conv2(self.act(self.conv1(x))))
        x = torch.amax(x, dim=(2, 3), keepdim=True)  # MP over the window
        x = self.act(self.conv4(self.act(self.conv3(x))))
        offset = self.offset_conv(x).flatten(1).float()
        confidence = torch.sigmoid(self.confidence_conv(x).flatten().float())
        return offset, confidence
