"""Ground-truth correspondences from depth + intrinsics + poses or from a homography.

Pixel convention of DESIGN.md: the centre of the top-left pixel is (0, 0) and the
centre of the 1/8 cell (i, j) is ``(8 j + 3.5, 8 i + 3.5)``. A point (x, y) lies in
the cell ``(floor((y + 0.5) / 8), floor((x + 0.5) / 8))``, which is also the cell
whose centre is nearest, so "containing cell" and "nearest grid point" agree.

A batch carries the geometry in one of two forms (all tensors batched, first dim B):

- depth: ``depth0`` / ``depth1`` (B, H, W) metres, 0 = unknown; ``K0`` / ``K1``
  (B, 3, 3) for the network input frame; ``T_0to1`` / ``T_1to0`` (B, 4, 4).
- homography: ``H_0to1`` / ``H_1to0`` (B, 3, 3) in the network input frame, optional
  ``valid0`` / ``valid1`` (B, H, W) bool (pixels that show the scene: not padding,
  not an occluder pasted in by augmentation).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

CELL = 8  # coarse stride of the network


@dataclass(frozen=True)
class CoarseGT:
    """Coarse ground truth of a batch (LoFTR's ``spv_*``).

    ``b_ids``, ``i_ids``, ``j_ids`` (M,) long: mutual-nearest GT matches, i into N0
    = h0*w0, j into N1. ``w_pt0`` (B, N0, 2): cell centres of image 0 warped into
    image 1 (input-frame pixels), ``w_valid0`` (B, N0) bool where that warp is valid;
    ``w_pt1``, ``w_valid1`` the same from image 1 into image 0. ``grid0`` = (h0, w0),
    ``grid1`` = (h1, w1), ``size0`` = (H0, W0), ``size1`` = (H1, W1).
    """

    b_ids: torch.Tensor
    i_ids: torch.Tensor
    j_ids: torch.Tensor
    w_pt0: torch.Tensor
    w_valid0: torch.Tensor
    w_pt1: torch.Tensor
    w_valid1: torch.Tensor
    grid0: tuple[int, int]
    grid1: tuple[int, int]
    size0: tuple[int, int]
    size1: tuple[int, int]


def cell_centres(h: int, w: int, device: torch.device | None = None) -> torch.Tensor:
    """(h*w, 2) float centres (x, y) of the 1/8 cells, row-major (index i*w + j)."""
    ys, xs = torch.meshgrid(
        torch.arange(h, device=device, dtype=torch.float32),
        torch.arange(w, device=device, dtype=torch.float32),
        indexing="ij",
    )
    return torch.stack([xs * CELL + 3.5, ys * CELL + 3.5], -1).reshape(-1, 2)


def _pixel(pts: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, ...]:
    """Nearest pixel (yi, xi) long, clamped, and whether ``pts`` is inside (h, w)."""
    xi = torch.floor(pts[:, 0] + 0.5).long()
    yi = torch.floor(pts[:, 1] + 0.5).long()
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    return yi.clamp(0, h - 1), xi.clamp(0, w - 1), inside


@dataclass(frozen=True)
class DepthWarp:
    """The depth geometry from image 0 to image 1 of a batch: depths (B, H, W)
    (0 = unknown), intrinsics K (B, 3, 3) and T_0to1 (B, 4, 4)."""

    depth0: torch.Tensor
    depth1: torch.Tensor
    K0: torch.Tensor
    K1: torch.Tensor
    T_0to1: torch.Tensor


@dataclass(frozen=True)
class HomographyWarp:
    """A homography ``H`` (B, 3, 3) mapping source to destination pixels, the
    destination ``size1`` = (H, W), and the pixel masks (B, H, W) bool of the
    source and the destination (None: every pixel shows the scene)."""

    H: torch.Tensor
    size1: tuple[int, int]
    valid0: torch.Tensor | None = None
    valid1: torch.Tensor | None = None


def warp_depth(
    pts: torch.Tensor, b: torch.Tensor, geo: DepthWarp, rel_thr: float = 0.2
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp points of image 0 into image 1 with image 0's depth (LoFTR's warp_kpts).

    Args: ``pts`` (M, 2) pixels of image 0, ``b`` (M,) their batch index.
    Returns ``(w_pts (M, 2), valid (M,) bool)``: valid where image 0 has depth at the
    point, the warp lands in front of camera 1 and inside image 1, and image 1's
    depth there agrees within ``rel_thr`` (relative), i.e. the point is not occluded.
    """
    depth0, depth1 = geo.depth0, geo.depth1
    h0, w0 = depth0.shape[-2:]
    h1, w1 = depth1.shape[-2:]
    pts = pts.float()
    yi, xi, inside0 = _pixel(pts, h0, w0)
    z0 = depth0[b, yi, xi].float()
    ones = torch.ones_like(pts[:, :1])
    rays = torch.linalg.solve(geo.K0[b].float(), torch.cat([pts, ones], 1)[..., None])
    X0 = rays[..., 0] * z0[:, None]
    T = geo.T_0to1[b].float()
    X1 = (T[:, :3, :3] @ X0[..., None])[..., 0] + T[:, :3, 3]
    p1 = (geo.K1[b].float() @ X1[..., None])[..., 0]
    z_comp = X1[:, 2]
    w_pts = p1[:, :2] / p1[:, 2:].clamp(min=1e-6)
    yj, xj, inside1 = _pixel(w_pts, h1, w1)
    z1 = depth1[b, yj, xj].float()
    consistent = (z1 - z_comp).abs() < rel_thr * z1
    valid = inside0 & (z0 > 0) & (z_comp > 0) & inside1 & (z1 > 0) & consistent
    return w_pts, valid


def warp_homography(
    pts: torch.Tensor, b: torch.Tensor, geo: HomographyWarp
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp points by a homography: exact, visible where both pixel masks allow.

    Args: ``pts`` (M, 2) source pixels, ``b`` (M,) their batch index.
    Returns ``(w_pts (M, 2), valid (M,) bool)``.
    """
    pts = pts.float()
    hom = torch.cat([pts, torch.ones_like(pts[:, :1])], 1)
    p = (geo.H[b].float() @ hom[..., None])[..., 0]
    w_pts = p[:, :2] / p[:, 2:].clamp(min=1e-9)
    yj, xj, valid = _pixel(w_pts, *geo.size1)
    valid = valid & (p[:, 2] > 0)
    if geo.valid1 is not None:
        valid = valid & geo.valid1[b, yj, xj]
    if geo.valid0 is not None:
        ys, xs, inside = _pixel(pts, *geo.valid0.shape[-2:])
        valid = valid & inside & geo.valid0[b, ys, xs]
    return w_pts, valid


def warp(
    batch: dict, pts: torch.Tensor, b: torch.Tensor, forward: bool = True, **kw
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp (M, 2) points of image 0 into image 1 (``forward``) or back, by the
    geometry the batch carries; returns ``(w_pts (M, 2), valid (M,))``."""
    s, d = ("0", "1") if forward else ("1", "0")
    if "H_0to1" in batch:
        size = tuple(batch[f"image{d}"].shape[-2:])
        masks = batch.get(f"valid{s}"), batch.get(f"valid{d}")
        return warp_homography(
            pts, b, HomographyWarp(batch[f"H_{s}to{d}"], size, *masks)
        )
    if "depth0" in batch:
        depths = batch[f"depth{s}"], batch[f"depth{d}"]
        Ks = batch[f"K{s}"], batch[f"K{d}"]
        geo = DepthWarp(*depths, *Ks, batch[f"T_{s}to{d}"])
        return warp_depth(pts, b, geo, **kw)
    raise KeyError("batch carries no geometry: need H_0to1 or depth0/K0/T_0to1")


def _nearest_cell(pts: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, ...]:
    """Flat index of the cell containing ``pts`` (..., 2) and whether it exists."""
    jx = torch.floor((pts[..., 0] + 0.5) / CELL).long()
    iy = torch.floor((pts[..., 1] + 0.5) / CELL).long()
    inside = (jx >= 0) & (jx < w) & (iy >= 0) & (iy < h)
    return iy.clamp(0, h - 1) * w + jx.clamp(0, w - 1), inside


@torch.no_grad()
def coarse_gt(batch: dict, depth_rel_thr: float = 0.2) -> CoarseGT:
    """Coarse GT of a batch as LoFTR builds it, in DESIGN.md's pixel convention.

    Cell centres of image 0 are warped into image 1 (and those of 1 into 0); a warp
    that is invalid (no depth, outside, occluded / masked) or lands in an invalid
    cell (``mask0`` / ``mask1``, padding) is dropped; a pair (i, j) is a GT match
    when i lands in cell j and j lands back in cell i (mutual nearest neighbours).
    """
    B = batch["image0"].shape[0]
    size0 = tuple(batch["image0"].shape[-2:])
    size1 = tuple(batch["image1"].shape[-2:])
    grid0 = (size0[0] // CELL, size0[1] // CELL)
    grid1 = (size1[0] // CELL, size1[1] // CELL)
    dev = batch["image0"].device
    kw = {"rel_thr": depth_rel_thr} if "H_0to1" not in batch else {}

    def one_way(grid_s, grid_d, forward, mask_d):
        c = cell_centres(*grid_s, dev)
        n = c.shape[0]
        b = torch.arange(B, device=dev).repeat_interleave(n)
        w_pts, valid = warp(batch, c.repeat(B, 1), b, forward, **kw)
        nn, inside = _nearest_cell(w_pts, *grid_d)
        valid = valid & inside
        if mask_d is not None:
            valid = valid & mask_d.reshape(B, -1)[b, nn]
        return w_pts.view(B, n, 2), valid.view(B, n), nn.view(B, n)

    w_pt0, v0, nn01 = one_way(grid0, grid1, True, batch.get("mask1"))
    w_pt1, v1, nn10 = one_way(grid1, grid0, False, batch.get("mask0"))
    if batch.get("mask0") is not None:
        v0 = v0 & batch["mask0"].reshape(B, -1)
    if batch.get("mask1") is not None:
        v1 = v1 & batch["mask1"].reshape(B, -1)
    loop = torch.gather(nn10, 1, nn01)  # (B, N0): cell of 0 reached back
    back_valid = torch.gather(v1, 1, nn01)
    n0 = nn01.shape[1]
    mutual = v0 & back_valid & (loop == torch.arange(n0, device=dev)[None])
    b_ids, i_ids = torch.nonzero(mutual, as_tuple=True)
    j_ids = nn01[b_ids, i_ids]
    return CoarseGT(
        b_ids, i_ids, j_ids, w_pt0, v0, w_pt1, v1, grid0, grid1, size0, size1
    )


def gt_dense(gt: CoarseGT) -> torch.Tensor:
    """(B, N0, N1) bool G_gt, for tests and small images (dense is N0*N1)."""
    B = gt.w_pt0.shape[0]
    out = torch.zeros(B, gt.w_pt0.shape[1], gt.w_pt1.shape[1], dtype=torch.bool)
    out[gt.b_ids, gt.i_ids, gt.j_ids] = True
    return out
