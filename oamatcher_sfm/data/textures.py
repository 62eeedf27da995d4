"""Seeded procedural textures: multi-scale colour noise, shapes, strokes and text.

Everything is drawn with numpy and cv2 from a `numpy.random.Generator`, so the same
seed gives the same texels. Nothing repeats: every shape has its own random position,
size, colour and orientation, and sizes are log-uniform so that every scale (from a
few texels to a quarter of the texture) carries structure, which both SIFT and a
matcher trained on natural photos can hold on to.
"""

from __future__ import annotations

import cv2
import numpy as np

_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_SCRIPT_SIMPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)
_CHARS = "ABCDEFGHKMNPRSTUVWXYZabdefghkmnpqrstuvwxyz0123456789#&%@?"


def fractal_noise(
    shape: tuple[int, ...],
    rng: np.random.Generator,
    smallest: float = 3.0,
    beta: float = 0.7,
) -> np.ndarray:
    """Multi-octave value noise of `shape` (H, W) or (H, W, C), float32, zero mean,
    unit std.

    Octaves span feature sizes from `smallest` px up to the texture size; an octave's
    amplitude grows as size**beta (a pink spectrum, as in natural images). Built
    coarse to fine, upsampling the running sum by 2 per octave, so the cost is about
    one full-size resize.
    """
    h, w = shape[:2]
    channels = shape[2] if len(shape) == 3 else 1
    gh, gw = int(np.ceil(h / smallest)) + 3, int(np.ceil(w / smallest)) + 3
    shapes = [(gh, gw)]
    while min(shapes[-1]) > 4:
        shapes.append(((shapes[-1][0] + 1) // 2, (shapes[-1][1] + 1) // 2))
    acc = None
    for sh, sw in reversed(shapes):
        octave = rng.uniform(-1.0, 1.0, (sh, sw, channels)).astype(np.float32)
        if acc is None:
            acc = octave
        else:
            acc = cv2.resize(acc, (sw, sh), interpolation=cv2.INTER_CUBIC)
            acc = acc.reshape(sh, sw, channels) * (2.0**beta) + octave
    big = cv2.resize(
        acc, (int(gw * smallest), int(gh * smallest)), interpolation=cv2.INTER_CUBIC
    ).reshape(int(gh * smallest), int(gw * smallest), channels)
    oy, ox = rng.integers(0, int(smallest) + 1, 2)
    out = big[oy : oy + h, ox : ox + w]
    probe = out[::4, ::4]  # statistics on a subsample: 16x cheaper, same numbers
    out = (out - probe.mean((0, 1))) / np.maximum(probe.std((0, 1)), 1e-6)
    return out if len(shape) == 3 else out[..., 0]


def _colour(rng: np.random.Generator, palette: np.ndarray) -> tuple[int, int, int]:
    """A palette colour with jitter (mostly) or any colour (sometimes)."""
    if rng.random() < 0.25:
        c = rng.integers(0, 256, 3)
    else:
        c = palette[rng.integers(0, len(palette))] + rng.normal(0, 25, 3)
    return tuple(min(255, max(0, int(v))) for v in c)


def _sizes(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """`n` sizes with density ~ s**-1.5 on [lo, hi]: many small shapes, few big."""
    e = -0.5  # 1 - exponent
    u = rng.random(n)
    return (lo**e - u * (lo**e - hi**e)) ** (1.0 / e)


def _draw_shape(
    img: np.ndarray, rng: np.random.Generator, size: float, palette: np.ndarray
) -> None:
    h, w = img.shape[:2]
    cx, cy = float(rng.uniform(0, w)), float(rng.uniform(0, h))
    col = _colour(rng, palette)
    kind = rng.integers(0, 6)
    aa = cv2.LINE_AA
    if kind == 0:  # ellipse, filled or outlined
        axes = (max(1, int(size)), max(1, int(size * rng.uniform(0.2, 1.0))))
        thick = -1 if rng.random() < 0.7 else int(rng.integers(1, 4))
        ang = float(rng.uniform(0, 180))
        cv2.ellipse(img, (int(cx), int(cy)), axes, ang, 0, 360, col, thick, aa)
    elif kind == 1:  # random star-shaped polygon
        n = int(rng.integers(3, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = size * rng.uniform(0.3, 1.0, n)
        pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1)
        cv2.fillPoly(img, [np.round(pts).astype(np.int32)], col, aa)
    elif kind == 2:  # polyline stroke
        n = int(rng.integers(2, 6))
        steps = rng.normal(0, size, (n, 2))
        pts = np.cumsum(steps, 0) + (cx, cy)
        thick = int(max(1, rng.uniform(1, max(2.0, size / 6))))
        cv2.polylines(img, [np.round(pts).astype(np.int32)], False, col, thick, aa)
    elif kind == 3:  # text-like strokes
        txt = "".join(rng.choice(list(_CHARS), int(rng.integers(1, 6))))
        scale = max(0.3, size / 15.0)
        thick = int(max(1, rng.uniform(1, 1 + scale * 1.5)))
        font = int(rng.choice(_FONTS))
        cv2.putText(img, txt, (int(cx), int(cy)), font, scale, col, thick, aa)
    elif kind == 4:  # rotated rectangle
        box = cv2.boxPoints(
            ((cx, cy), (size, size * rng.uniform(0.2, 1.0)), rng.uniform(0, 180))
        )
        cv2.fillPoly(img, [np.round(box).astype(np.int32)], col, aa)
    else:  # ring
        r = max(2, int(size))
        cv2.circle(img, (int(cx), int(cy)), r, col, int(max(1, r // 4)), aa)


def procedural_texture(
    h: int, w: int, rng: np.random.Generator, density: float = 1.0
) -> np.ndarray:
    """One random, non-repeating texture (H, W, 3) uint8 RGB.

    Layers: coloured fractal noise, camouflage-like blotches, `density` shapes per
    1600 texels (ellipses, polygons, strokes, text, rectangles, rings at log-uniform
    sizes), then a multiplicative low-frequency shading so no region is flat.
    """
    palette = rng.uniform(0, 255, (int(rng.integers(3, 7)), 3))
    mix = rng.normal(0, 1, (3, 3)).astype(np.float32)
    base = fractal_noise((h, w, 3), rng) @ mix.T
    mean = rng.uniform(60, 200, 3).astype(np.float32)
    img = mean + float(rng.uniform(25, 50)) * base / np.sqrt((mix**2).sum(1))
    for _ in range(int(rng.integers(1, 4))):  # blotches
        field = fractal_noise((h, w), rng, smallest=6.0)
        mask = field > rng.uniform(0.3, 1.2)
        img[mask] = 0.3 * img[mask] + 0.7 * np.asarray(
            _colour(rng, palette), np.float32
        )
    img = np.clip(img, 0, 255).astype(np.uint8)
    n = int(density * h * w / 1600) + 4
    sizes = _sizes(rng, n, 2.0, max(4.0, min(h, w) / 4.0))
    for size in np.sort(sizes)[::-1]:  # big first, so small ones stay visible
        _draw_shape(img, rng, float(size), palette)
    shade = 1.0 + 0.25 * np.clip(fractal_noise((h, w), rng, smallest=16.0), -2, 2)
    out = img.astype(np.float32) * shade[..., None]
    out = cv2.GaussianBlur(out, (0, 0), 0.6)  # no single-texel detail to alias
    return np.clip(out, 0, 255).astype(np.uint8)
