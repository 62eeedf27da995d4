"""The rasteriser behind `synthetic.py`: textured planar quads drawn by plane
homographies with a z-buffer, trilinear mip-mapping and supersampling.

`render` draws one view: a per-pixel z-buffer on the analytic plane depth picks the
nearest quad at each pixel centre of a `supersample` times larger image; its texture
is sampled by cv2.remap from a mip atlas at the level of the pixel's footprint; the
image is then area-downsampled. Depth is evaluated exactly at the output pixel
centres. Conventions (DESIGN.md): K is OpenCV style (the centre of the top-left
pixel is (0, 0)); poses are world-to-camera 4x4 `T_w2c`; depth is the camera z
coordinate, 0 where no surface is seen (sky).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

NEAR = 0.05  # metres: surfaces closer than this are clipped


@dataclass(frozen=True, eq=False)
class Quad:
    """A textured parallelogram: the points origin + a * u + b * v, a, b in [0, 1].

    Texture texel (i, j) (row, column) has its centre at a = (j + 0.5) / W,
    b = (i + 0.5) / H, so the texture exactly covers the quad. `levels` is the
    mip pyramid (levels[0] is the texture), packed with a replicated border into
    one `atlas` image where level l's texels start at (rects[l, 0], rects[l, 1])
    and span rects[l, 2] x rects[l, 3]; `shade` is a constant Lambert factor.
    Build it with `make_quad`.
    """

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    levels: tuple[np.ndarray, ...]
    atlas: np.ndarray
    rects: np.ndarray
    shade: float = 1.0

    @property
    def texture(self) -> np.ndarray:
        return self.levels[0]


@dataclass(frozen=True, eq=False)
class Scene:
    """Quads, the sky colours (RGB) at the horizon and at the zenith, and the box
    (x0, x1, y0, y1, z1) inside which cameras may be placed (None: anywhere)."""

    quads: tuple[Quad, ...]
    sky_horizon: tuple[float, float, float] = (200.0, 215.0, 230.0)
    sky_zenith: tuple[float, float, float] = (90.0, 130.0, 200.0)
    interior: tuple[float, float, float, float, float] | None = None


_PAD = 2  # texels of replicated border around each level in the atlas


def _pack_atlas(levels: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Level 0 on the left, the smaller levels stacked in a column on its right."""
    h0, w0 = levels[0].shape[:2]
    rects = [(_PAD, _PAD, w0, h0)]
    x, y = w0 + 3 * _PAD, _PAD
    for lvl in levels[1:]:
        h, w = lvl.shape[:2]
        rects.append((x, y, w, h))
        y += h + 2 * _PAD
    width = x + (levels[1].shape[1] + _PAD if len(levels) > 1 else 0)
    atlas = np.zeros((max(h0 + _PAD, y - _PAD) + _PAD, width + _PAD, 3), np.uint8)
    for (ox, oy, w, h), lvl in zip(rects, levels, strict=True):
        p = _PAD
        atlas[oy - p : oy + h + p, ox - p : ox + w + p] = cv2.copyMakeBorder(
            lvl, p, p, p, p, cv2.BORDER_REPLICATE
        )
    return atlas, np.array(rects, np.float32)


def make_quad(
    origin, u, v, texture: np.ndarray, light: np.ndarray | None = None
) -> Quad:
    """A `Quad` with its mip pyramid; `light` (a unit direction) sets its shade."""
    origin, u, v = (np.asarray(x, np.float64) for x in (origin, u, v))
    levels = [np.ascontiguousarray(texture, np.uint8)]
    while min(levels[-1].shape[:2]) >= 8:
        h, w = levels[-1].shape[:2]
        levels.append(
            cv2.resize(levels[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        )
    atlas, rects = _pack_atlas(levels)
    for arr in (*levels, atlas, rects):
        arr.setflags(write=False)
    shade = 1.0
    if light is not None:
        n = np.cross(u, v)
        n /= np.linalg.norm(n)
        shade = 0.6 + 0.4 * abs(float(n @ light))  # two-sided, ambient 0.6
    return Quad(origin, u, v, tuple(levels), atlas, rects, shade)


def _pixel_to_plane(quad: Quad, K: np.ndarray, T: np.ndarray) -> np.ndarray | None:
    """G (3x3) with G @ (x, y, 1) = (a, b, 1) / depth for the quad's plane."""
    R, t = T[:3, :3], T[:3, 3]
    M = np.stack([R @ quad.u, R @ quad.v, R @ quad.origin + t], 1)
    if abs(np.linalg.det(M)) < 1e-9 * np.linalg.norm(M) ** 3:
        return None  # seen edge-on
    return np.linalg.inv(M) @ np.linalg.inv(K)


def _bbox(quad: Quad, K: np.ndarray, T: np.ndarray, size: tuple[int, int]):
    """Pixel bounds (x0, y0, x1, y1), exclusive ends, of the quad clipped to z>NEAR."""
    corners = [quad.origin + a * quad.u + b * quad.v for a, b in ((0, 0), (1, 0))]
    corners += [quad.origin + a * quad.u + b * quad.v for a, b in ((1, 1), (0, 1))]
    cam = [T[:3, :3] @ c + T[:3, 3] for c in corners]
    poly = []  # Sutherland-Hodgman against the near plane
    for p, q in zip(cam, cam[1:] + cam[:1], strict=True):
        if p[2] >= NEAR:
            poly.append(p)
        if (p[2] >= NEAR) != (q[2] >= NEAR):
            s = (NEAR - p[2]) / (q[2] - p[2])
            poly.append(p + s * (q - p))
    if not poly:
        return None
    uv = np.array([K @ (p / p[2]) for p in poly])[:, :2]
    w, h = size
    x0, y0 = np.maximum(np.floor(uv.min(0)) - 1, 0).astype(int)
    x1, y1 = np.minimum(np.ceil(uv.max(0)) + 2, (w, h)).astype(int)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def _lod_field(quad: Quad, G: np.ndarray, box, cell: int = 8) -> np.ndarray:
    """Mip level (bh, bw) float32 over the pixel box, >= 0: log2 of the longer
    column of d(texel)/d(pixel), evaluated every `cell` pixels and interpolated
    (it is smooth: a plane's footprint varies slowly across the image).

    With (a, b, 1) / depth = G (x, y, 1): d(a, b)/dx = depth (G[:2, 0] - (a, b)
    G[2, 0]), and likewise for y; texels are a * W, b * H.
    """
    x0, y0, x1, y1 = box
    cw, ch = -(-(x1 - x0) // cell), -(-(y1 - y0) // cell)
    xs = x0 + cell * np.arange(cw)[None, :] + (cell - 1) / 2
    ys = y0 + cell * np.arange(ch)[:, None] + (cell - 1) / 2
    th, tw = quad.texture.shape[:2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        depth = 1.0 / (G[2, 0] * xs + G[2, 1] * ys + G[2, 2])
        a = (G[0, 0] * xs + G[0, 1] * ys + G[0, 2]) * depth
        b = (G[1, 0] * xs + G[1, 1] * ys + G[1, 2]) * depth
        jx = ((G[0, 0] - a * G[2, 0]) * tw) ** 2 + ((G[1, 0] - b * G[2, 0]) * th) ** 2
        jy = ((G[0, 1] - a * G[2, 1]) * tw) ** 2 + ((G[1, 1] - b * G[2, 1]) * th) ** 2
        lod = 0.5 * np.log2(np.maximum(jx, jy) * depth**2)
    top = len(quad.levels) - 1
    lod = np.clip(np.nan_to_num(lod, nan=top, posinf=top, neginf=0), 0, top)
    fine = cv2.resize(
        lod.astype(np.float32), (cw * cell, ch * cell), interpolation=cv2.INTER_LINEAR
    )
    return fine[: y1 - y0, : x1 - x0]


def _zbuffer(scene: Scene, K: np.ndarray, T: np.ndarray, size, dtype=np.float64):
    """The nearest surface at each pixel centre: depth (inf = none), quad index
    (int16, -1 = none), that quad's plane coordinates a, b and mip level there."""
    w, h = size
    zbuf = np.full((h, w), np.inf, dtype)
    ids = np.full((h, w), -1, np.int16)  # int16: numpy sorts it by radix
    abuf, bbuf = np.zeros((h, w), dtype), np.zeros((h, w), dtype)
    lodbuf = np.zeros((h, w), np.float32)
    for k, quad in enumerate(scene.quads):
        G = _pixel_to_plane(quad, K, T)
        box = _bbox(quad, K, T, size) if G is not None else None
        if box is None:
            continue
        x0, y0, x1, y1 = box
        Gd = G.astype(dtype)
        xs = np.arange(x0, x1, dtype=dtype)[None, :]
        ys = np.arange(y0, y1, dtype=dtype)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = 1.0 / (Gd[2, 0] * xs + Gd[2, 1] * ys + Gd[2, 2])
            a = (Gd[0, 0] * xs + Gd[0, 1] * ys + Gd[0, 2]) * depth
            b = (Gd[1, 0] * xs + Gd[1, 1] * ys + Gd[1, 2]) * depth
        zs = zbuf[y0:y1, x0:x1]
        win = (depth > NEAR) & (depth < zs) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        np.copyto(zs, depth, where=win)
        np.copyto(ids[y0:y1, x0:x1], k, where=win)
        np.copyto(abuf[y0:y1, x0:x1], a, where=win)
        np.copyto(bbuf[y0:y1, x0:x1], b, where=win)
        np.copyto(lodbuf[y0:y1, x0:x1], _lod_field(quad, G, box), where=win)
    return zbuf, ids, abuf, bbuf, lodbuf


def _sample(quad: Quad, level: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Bilinear colours (N, 3) float32 of mip `level` (N,) at plane coords (a, b)."""
    n, cols = a.size, 4096  # cv2.remap wants both map sides below 32767
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    r = quad.rects[level]  # (N, 4): x, y, width, height of each pixel's level
    mx[:n] = r[:, 0] + a * r[:, 2] - 0.5  # texel centres at (j + 0.5) / W
    my[:n] = r[:, 1] + b * r[:, 3] - 0.5
    out = cv2.remap(
        quad.atlas,
        mx.reshape(rows, cols),
        my.reshape(rows, cols),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(-1, 3)[:n].astype(np.float32)


def _shade_quad(quad: Quad, a, b, lod) -> np.ndarray:
    """Colours (N, 3) float32 of the quad at plane coordinates (a, b), trilinear
    mip-mapped at level `lod` (N,)."""
    top = len(quad.levels) - 1
    lo = lod.astype(np.int16)  # floor, as lod >= 0
    out = _sample(quad, lo, a, b)
    frac = lod - lo
    if frac.max() > 1e-3:  # some pixels are minified: blend with the next level
        nxt = _sample(quad, np.minimum(lo + 1, top), a, b)
        out += frac[:, None] * (nxt - out)
    return out * np.float32(quad.shade)


def _sky(scene: Scene, K: np.ndarray, T: np.ndarray, xs: np.ndarray, ys: np.ndarray):
    """Smooth sky colours (N, 3): a function of the ray's elevation only."""
    rays = np.linalg.inv(K) @ np.stack([xs, ys, np.ones_like(xs)])
    d = T[:3, :3].T @ rays
    elev = np.clip(d[2] / np.linalg.norm(d, axis=0), -1, 1)[:, None]
    hor, zen = np.asarray(scene.sky_horizon), np.asarray(scene.sky_zenith)
    up = np.clip(elev, 0, 1) ** 0.6
    col = hor + up * (zen - hor)
    return np.where(elev < 0, 0.7 * hor, col).astype(np.float32)


def _scale_K(K: np.ndarray, s: int) -> np.ndarray:
    """K of the image upsampled by s (x_s = s * (x + 0.5) - 0.5)."""
    S = np.array([[s, 0, 0.5 * (s - 1)], [0, s, 0.5 * (s - 1)], [0, 0, 1.0]])
    return S @ K


def render(
    scene: Scene,
    K: np.ndarray,
    T_w2c: np.ndarray,
    size: tuple[int, int],
    supersample: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one view.

    Args:
        scene: the quads and sky.
        K: (3, 3) intrinsics, OpenCV style (pixel centres at integers).
        T_w2c: (4, 4) world-to-camera pose.
        size: (width, height) of the image.
        supersample: colour is rendered at this factor and area-downsampled.
    Returns:
        image (H, W, 3) uint8 RGB and depth (H, W) float32, the camera z of the
        surface at each pixel centre (exact, not averaged), 0 where there is sky.
    """
    K, T = np.asarray(K, float), np.asarray(T_w2c, float)
    w, h = size
    s = int(supersample)
    Ks, sizes = _scale_K(K, s), (w * s, h * s)
    _, ids, abuf, bbuf, lodbuf = _zbuffer(scene, Ks, T, sizes, np.float32)
    img = np.empty((h * s, w * s, 3), np.float32)
    flat, img_flat = ids.ravel(), img.reshape(-1, 3)
    order = np.argsort(flat, kind="stable")  # pixels grouped by the quad they see
    sorted_ids = flat[order]
    starts = np.flatnonzero(np.r_[True, sorted_ids[1:] != sorted_ids[:-1]])
    keys = sorted_ids[starts]
    for k, pix in zip(keys, np.split(order, starts[1:]), strict=True):
        if k < 0:
            ys, xs = np.divmod(pix, w * s)
            img_flat[pix] = _sky(scene, Ks, T, xs.astype(float), ys.astype(float))
        else:
            a, b, lod = (buf.ravel()[pix] for buf in (abuf, bbuf, lodbuf))
            img_flat[pix] = _shade_quad(scene.quads[k], a, b, lod)
    if s > 1:
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    zbuf = _zbuffer(scene, K, T, size)[0]
    depth = np.where(np.isfinite(zbuf), zbuf, 0).astype(np.float32)
    return image, depth


def camera_response(
    image: np.ndarray,
    rng: np.random.Generator,
    gain_jitter: float = 0.08,
    noise_sigma: float = 2.0,
) -> np.ndarray:
    """What a real camera adds to a render: an exposure gain in 1 +- gain_jitter, a
    white balance within +- gain_jitter / 3 per channel and Gaussian sensor noise
    of `noise_sigma` grey levels. Returns a new uint8 image."""
    gain = 1.0 + rng.uniform(-gain_jitter, gain_jitter)
    gain *= 1.0 + rng.uniform(-gain_jitter / 3, gain_jitter / 3, 3)
    out = image.astype(np.float32) * gain.astype(np.float32)
    out += rng.normal(0.0, noise_sigma, image.shape).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
