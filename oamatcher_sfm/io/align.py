"""Sub-pixel refinement of dense matches in the stored photos by patch alignment.

The network matches at a reduced resolution, so its keypoints are off by a pixel or
more in the photos. Here every match is re-aligned at full resolution:

- the keypoint of image 0 is a cell centre of the coarse grid, a definite point, and
  stays; only the keypoint of image 1 moves;
- the patch around it in image 0 is warped into image 1 by the local affine map
  fitted to the neighbouring matches (robust least squares), so rotated, scaled and
  slanted views compare like with like;
- the translation is found by inverse-compositional Lucas-Kanade on zero-mean,
  unit-variance patches (gain and bias invariant), coarse to fine on an image
  pyramid, all matches of a pair at once.

Convergence rule: a match is refined when the last update at the finest level is
below `tolerance` pixels within `max_iterations`, the patches correlate (NCC) at
least `min_ncc`, the template has texture in both directions (`min_eig_ratio`), the
patch lies inside image 1 and the keypoint moved at most `max_shift` matching
pixels. Any other match keeps its unrefined position and its confidence. The same
alignment refines the pairs of the SfM commands (`sfm/refine.py`) and of the
benchmarks (`eval/export.py`), the matches of `Matcher.match` (`photo_refine`),
adjusts the observations of a track to its reference (`sfm/tracks.py`) and moves
a query's points onto the model keypoints they see (`sfm/localize.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .geometry import ImagePoints
from .images import read_stored_gray

SAMPLE_WIDTH = 4096  # cv2.remap maps are laid out in rows of this many samples


@dataclass(frozen=True)
class RefineConfig:
    """Patch alignment in the stored photos (see the module docstring).

    enabled: refine the pairs before merging; patch_radius: half size of the square
    patch in pixels of each pyramid level; levels: pyramid levels, coarse to fine;
    max_iterations: Lucas-Kanade steps per level; tolerance: step (px) counted as
    converged; min_ncc: correlation of the aligned patches; min_eig_ratio: smaller
    over larger eigenvalue of the template's gradient matrix; max_shift: largest
    move in pixels of the matching resolution; neighbours: matches the local affine
    is fitted to; blur_sigma: Gaussian smoothing of the photos; cache_size: photos
    kept in memory; keep_unrefined: keep the matches whose alignment was not
    accepted (at their unrefined positions) or drop them; min_refined: a pair with
    fewer refined matches than this keeps all its matches unrefined (logged), so
    that dropping never loses a whole pair.
    """

    enabled: bool = True
    patch_radius: int = 6
    levels: int = 2
    max_iterations: int = 8
    tolerance: float = 0.05
    min_ncc: float = 0.5
    min_eig_ratio: float = 0.0
    max_shift: float = 4.0
    neighbours: int = 12
    blur_sigma: float = 1.0
    cache_size: int = 8
    keep_unrefined: bool = False
    min_refined: int = 30


@dataclass(frozen=True)
class Alignment:
    """Result of `align_patches`: points (M, 2) (moved where accepted, otherwise as
    given), ncc (M,) at the final position, accepted (M,) bool."""

    points: np.ndarray
    ncc: np.ndarray
    accepted: np.ndarray


class Pyramid:
    """Gray photo (float32, [0, 1]) blurred, at `levels` levels (finest first)."""

    def __init__(self, gray: np.ndarray, levels: int, sigma: float):
        img = gray.astype(np.float32) / (255.0 if gray.dtype == np.uint8 else 1.0)
        if sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), sigma)
        self.levels = [img]
        for _ in range(1, levels):
            self.levels.append(cv2.pyrDown(self.levels[-1]))

    @property
    def size(self) -> tuple[int, int]:
        """(w, h) of the finest level."""
        h, w = self.levels[0].shape
        return w, h


def read_gray(path: Path) -> np.ndarray:
    """The stored pixels as COLMAP reads them, gray uint8 (H, W), 16-bit files
    scaled by the bits their samples use (`io.images.read_stored_gray`).

    Raises:
        ImageError: the file cannot be decoded.
    """
    return read_stored_gray(path)


def sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of `image` at points (..., 2) (x, y), border replicated."""
    shape = points.shape[:-1]
    n = int(np.prod(shape))
    rows = max(1, -(-n // SAMPLE_WIDTH))
    flat = np.zeros((rows * SAMPLE_WIDTH, 2), np.float32)
    flat[:n] = points.reshape(-1, 2)
    flat = flat.reshape(rows, SAMPLE_WIDTH, 2)
    out = cv2.remap(
        image, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR, None, cv2.BORDER_REPLICATE
    )
    return out.reshape(-1)[:n].reshape(shape)


def patch_offsets(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer offsets (P, 2) of a square patch and their Gaussian weights (P,)."""
    r = np.arange(-radius, radius + 1, dtype=np.float32)
    xx, yy = np.meshgrid(r, r)
    offs = np.stack([xx.ravel(), yy.ravel()], 1)
    w = np.exp(-0.5 * (offs**2).sum(1) / (0.6 * radius + 0.5) ** 2)
    return offs, (w / w.sum()).astype(np.float32)


def _normalise(values: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero weighted mean, unit weighted variance per row; returns (values, std)."""
    centred = values - (values @ w)[:, None]
    std = np.sqrt(np.maximum((centred**2) @ w, 1e-12))
    return centred / std[:, None], std


def to_level(points: np.ndarray, level: int) -> np.ndarray:
    """Points of the finest level in pyramid `level` (cv2.pyrDown keeps the even
    pixels' centres: pixel i of a level sits on pixel 2 i of the one below)."""
    return points / 2.0**level


def align_patches(
    reference: ImagePoints,
    target: ImagePoints,
    affine: np.ndarray,
    conf: RefineConfig,
    max_shift: float | np.ndarray,
) -> Alignment:
    """Move the target points (M, 2) so that the patch of the target pyramid around
    each, warped by `affine` (M, 2, 2: reference offsets -> target offsets), matches
    the patch of the reference pyramid around its reference point.

    `max_shift` is in pixels of the finest level (scalar or (M,)).
    """
    ref, tgt = reference.image, target.image
    x_ref = np.asarray(reference.points, np.float32).reshape(-1, 2)
    start = np.asarray(target.points, np.float64).reshape(-1, 2)
    affine = np.asarray(affine, np.float32).reshape(-1, 2, 2)
    offs, w = patch_offsets(conf.patch_radius)
    woffs = np.matmul(offs[None], affine.transpose(0, 2, 1))  # (M, P, 2)
    x = start.astype(np.float32)
    converged = np.ones(len(x), bool)
    for level in reversed(range(len(ref.levels))):
        tmpl = _Template(ref.levels[level], to_level(x_ref, level), conf, w, affine)
        xt = to_level(x, level)
        moving = np.ones(len(x), bool)
        for _ in range(conf.max_iterations):
            idx = np.flatnonzero(moving)
            if len(idx) == 0:
                break
            values = sample(tgt.levels[level], xt[idx, None, :] + woffs[idx])
            resid = _normalise(values, w)[0] - tmpl.values[idx]
            step = np.matmul(tmpl.jac[idx], resid[..., None])[..., 0]
            step = np.where(np.isfinite(step), step, 0.0)
            xt[idx] -= step
            moving[idx] = np.linalg.norm(step, axis=1) >= conf.tolerance
        converged = ~moving
        x = xt * 2.0**level
    textured = tmpl.textured(conf.min_eig_ratio)
    warped = x[:, None, :] + woffs
    ncc = (_normalise(sample(tgt.levels[0], warped), w)[0] * tmpl.values) @ w
    tw, th = tgt.size
    inside = (warped >= 0).all((1, 2)) & (warped[..., 0] <= tw - 1).all(1)
    inside &= (warped[..., 1] <= th - 1).all(1)
    shift = np.linalg.norm(x - start, axis=1)
    accepted = converged & textured & inside & (ncc >= conf.min_ncc)
    accepted &= (shift <= max_shift) & np.isfinite(x).all(1)
    points = np.where(accepted[:, None], x.astype(np.float64), start)
    return Alignment(points, ncc.astype(np.float32), accepted)


class _Template:
    """Normalised patches of the reference (values (M, P)), the Gauss-Newton
    matrix of their gradients (hess (M, 2, 2)), and `jac` (M, 2, P): the map of a
    residual to the inverse-compositional update in target pixels."""

    def __init__(self, img, x_ref, conf: RefineConfig, w, affine):
        r = conf.patch_radius
        # One patch a pixel wider on each side gives the central differences.
        wide, _ = patch_offsets(r + 1)
        n = 2 * r + 3
        vals = sample(img, x_ref[:, None, :] + wide[None]).reshape(-1, n, n)
        gx = 0.5 * (vals[:, 1:-1, 2:] - vals[:, 1:-1, :-2]).reshape(len(vals), -1)
        gy = 0.5 * (vals[:, 2:, 1:-1] - vals[:, :-2, 1:-1]).reshape(len(vals), -1)
        self.values, self.std = _normalise(
            vals[:, 1:-1, 1:-1].reshape(len(vals), -1), w
        )
        grad = np.stack([gx, gy], 1) / self.std[:, None, None]  # (M, 2, P)
        gw = grad * w
        self.hess = np.matmul(gw, grad.transpose(0, 2, 1)).astype(np.float64)
        hinv = np.linalg.inv(self.hess + 1e-9 * np.eye(2)).astype(np.float32)
        self.jac = np.matmul(np.matmul(affine, hinv), gw)

    def textured(self, min_eig_ratio: float) -> np.ndarray:
        """Texture in both directions (no flat patch, no straight edge)."""
        eig = np.linalg.eigvalsh(self.hess)
        ratio = eig[:, 0] / np.maximum(eig[:, 1], 1e-12)
        return (self.std > 2e-3) & (ratio >= min_eig_ratio)


def cell_candidates(points: np.ndarray, cell: float, cap: int) -> np.ndarray:
    """For each of `points` (M, 2), the indices (M, 9 cap) of the points in the 3x3
    square cells of side `cell` around it (at most `cap` a cell; -1 pads)."""
    m = len(points)
    ij = np.floor((points - points.min(0)) / cell).astype(np.int64)
    ncol = int(ij[:, 1].max()) + 3
    keys = (ij[:, 0] + 1) * ncol + ij[:, 1] + 1
    order = np.argsort(keys, kind="stable")
    uniq, first, count = np.unique(keys[order], return_index=True, return_counts=True)
    slots = np.arange(min(cap, int(count.max())))
    cand = []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            q = keys + dx * ncol + dy
            pos = np.clip(np.searchsorted(uniq, q), 0, len(uniq) - 1)
            n = np.where(uniq[pos] == q, count[pos], 0)
            idx = np.minimum(first[pos, None] + slots, m - 1)
            cand.append(np.where(slots < n[:, None], order[idx], -1))
    return np.concatenate(cand, 1)


def knn(points: np.ndarray, k: int, max_per_cell: int = 12) -> np.ndarray:
    """Indices (M, k) of (about) the k nearest of `points` (M, 2) to each, itself
    first; -1 where fewer than k lie in the 3x3 cells around a point.

    Points are hashed into square cells holding about k / 4 points on average;
    the candidates are the points of the 3x3 cells around each (at most
    `max_per_cell` per cell).
    """
    m = len(points)
    k = min(k, m)
    span = np.ptp(points, axis=0).clip(1.0)
    cell = float(np.sqrt(span.prod() * k / 4 / m)) + 1e-6
    cand = cell_candidates(points, cell, max_per_cell)
    d = ((points[np.maximum(cand, 0)] - points[:, None]) ** 2).sum(-1)
    d = np.where(cand >= 0, d, np.inf)
    d[cand == np.arange(m)[:, None]] = -1.0  # itself first
    part = np.argpartition(d, k - 1, axis=1)[:, :k]
    sel = np.take_along_axis(d, part, 1)
    part = np.take_along_axis(part, np.argsort(sel, axis=1, kind="stable"), 1)
    out = np.take_along_axis(cand, part, 1)
    return np.where(np.isfinite(np.take_along_axis(d, part, 1)), out, -1)


def pairs_within(points: np.ndarray, radius: float, cap: int = 8) -> np.ndarray:
    """Index pairs (E, 2), i < j, of the points closer than `radius`."""
    if len(points) < 2:
        return np.zeros((0, 2), np.int64)
    cand = cell_candidates(points, radius, cap)
    src = np.broadcast_to(np.arange(len(points))[:, None], cand.shape)
    keep = cand > src
    src, dst = src[keep], cand[keep]
    near = ((points[src] - points[dst]) ** 2).sum(1) < radius**2
    return np.stack([src[near], dst[near]], 1)


def nearest_within(
    points: np.ndarray, reference: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """For each of `points` (M, 2), the index of the nearest of `reference` (N, 2)
    no farther than `radius` (-1 if none; ties: the lower index) and its distance
    (inf if none). The reference points are hashed into square cells of side
    `radius`, so only the 3x3 cells around a point are searched: M x (points in
    a cell) work instead of M x N."""
    m = len(points)
    arg, best = np.full(m, -1, np.int64), np.full(m, np.inf)
    if m == 0 or len(reference) == 0:
        return arg, best
    cell = max(float(radius), 1e-6)
    origin = np.minimum(points.min(0), reference.min(0))
    rij = np.floor((reference - origin) / cell).astype(np.int64)
    qij = np.floor((points - origin) / cell).astype(np.int64)
    ncol = int(max(rij[:, 1].max(), qij[:, 1].max())) + 3
    order = np.argsort((rij[:, 0] + 1) * ncol + rij[:, 1] + 1, kind="stable")
    keys = ((rij[:, 0] + 1) * ncol + rij[:, 1] + 1)[order]
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            q = (qij[:, 0] + 1 + dx) * ncol + qij[:, 1] + 1 + dy
            lo = np.searchsorted(keys, q, "left")
            count = np.searchsorted(keys, q, "right") - lo
            for slot in range(int(count.max())):
                rows = np.flatnonzero(count > slot)
                cand = order[lo[rows] + slot]
                d = np.sqrt(((reference[cand] - points[rows]) ** 2).sum(1))
                better = (d < best[rows]) | ((d == best[rows]) & (cand < arg[rows]))
                arg[rows[better]], best[rows[better]] = cand[better], d[better]
    outside = best > radius
    arg[outside], best[outside] = -1, np.inf
    return arg, best


def local_affines(
    k0: np.ndarray, k1: np.ndarray, neighbours: int, scale: float = 1.0
) -> np.ndarray:
    """Local affine maps (M, 2, 2) of image-0 offsets into image 1 at each match.

    Fitted by iteratively reweighted least squares (Cauchy weights, residual scale
    `scale` pixels) to the k nearest matches in image 0; where the neighbourhood is
    degenerate or the fit flips or squashes the patch, the pair's global affine map
    (RANSAC) stands in.
    """
    m = len(k0)
    fallback = _global_affine(k0, k1)
    if m < 4:
        return np.broadcast_to(fallback, (m, 2, 2)).copy()
    nn = knn(k0, neighbours)
    valid = nn >= 0
    nn = np.maximum(nn, 0)
    d0 = k0[nn] - k0[:, None]
    d1 = k1[nn] - k1[:, None]
    design = np.concatenate([d0, np.ones(d0.shape[:-1] + (1,))], -1)  # (M, k, 3)
    wts = valid.astype(np.float64)
    wts[:, 0] = 0.5
    beta = np.zeros((m, 3, 2))
    for _ in range(3):
        xtw = design.transpose(0, 2, 1) * wts[:, None, :]
        normal = xtw @ design + 1e-6 * np.eye(3)
        beta = np.linalg.solve(normal, xtw @ d1)
        resid = np.linalg.norm(design @ beta - d1, axis=-1)
        wts = valid / (1.0 + (resid / scale) ** 2)
    affine = beta[:, :2, :].transpose(0, 2, 1)
    sv = np.linalg.svd(affine, compute_uv=False)
    det = np.linalg.det(affine)
    bad = (det <= 0) | (sv[:, 1] < 0.2 * sv[:, 0]) | ~np.isfinite(sv).all(1)
    bad |= np.linalg.cond(normal) > 1e8
    affine[bad] = fallback
    return affine


def _global_affine(k0: np.ndarray, k1: np.ndarray) -> np.ndarray:
    """The pair's affine map (2, 2) by RANSAC; the identity with too few matches."""
    if len(k0) >= 3:
        a, _ = cv2.estimateAffine2D(
            k0.astype(np.float32), k1.astype(np.float32), ransacReprojThreshold=8.0
        )
        if a is not None and np.linalg.det(a[:, :2]) > 0:
            return a[:, :2].astype(np.float64)
    return np.eye(2)


def refine_pair(
    view0: ImagePoints,
    view1: ImagePoints,
    conf: RefineConfig,
    scale: float = 1.0,
) -> tuple[Alignment, np.ndarray]:
    """Refine the image-1 keypoints of one pair (k0 <-> k1, in their pyramids);
    returns the alignment and the local affine maps (M, 2, 2) used (image 0 ->
    image 1)."""
    k0 = np.asarray(view0.points, np.float64).reshape(-1, 2)
    k1 = np.asarray(view1.points, np.float64).reshape(-1, 2)
    if len(k0) == 0:  # a pair without matches: nothing to align
        nothing = Alignment(k1.copy(), np.zeros(0), np.zeros(0, bool))
        return nothing, np.zeros((0, 2, 2))
    affine = local_affines(k0, k1, conf.neighbours, 2.0 * scale)
    reference, target = ImagePoints(view0.image, k0), ImagePoints(view1.image, k1)
    align = align_patches(reference, target, affine, conf, conf.max_shift * scale)
    return align, affine


def kept_matches(
    align: Alignment, k1: np.ndarray, conf: RefineConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The rule every user of the alignment applies (reconstruction, eval-pose):
    `(keep, points)`, the matches kept (M,) bool and the image-1 positions to take
    them at. All, moved where accepted, with `keep_unrefined`; all at their given
    positions `k1` (the same array) when fewer than `min_refined` were accepted, so
    that dropping never loses a whole pair; otherwise the accepted ones, moved."""
    ok = align.accepted
    if conf.keep_unrefined:
        return np.ones_like(ok), align.points
    if ok.sum() < min(conf.min_refined, len(ok)):
        return np.ones_like(ok), k1
    return ok, align.points


def refine_images(
    photo0: ImagePoints,
    photo1: ImagePoints,
    conf: RefineConfig = RefineConfig(),
    scale: float = 1.0,
) -> Alignment:
    """Refine the matches k0 <-> k1 of two gray photos (H, W) in their pixels;
    `scale`: photo pixels per matching pixel."""
    views = (
        ImagePoints(Pyramid(photo.image, conf.levels, conf.blur_sigma), photo.points)
        for photo in (photo0, photo1)
    )
    return refine_pair(*views, conf, scale)[0]
