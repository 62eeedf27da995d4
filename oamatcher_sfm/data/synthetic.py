"""Procedural synthetic scenes of textured planar quads, rendered with exact depth.

A `Scene` is a tuple of `Quad`s (ground, walls, box faces) with procedural textures
(`textures.py`) and a smooth sky behind them; `render` (from `raster.py`) draws a
view of it with its depth. This module builds scenes and cameras:
`random_scene(seed)`, `orbit_cameras(n, ...)` (the embedded sample), and
`random_pair(seed)` (two views with depth and poses, for training).

Conventions (DESIGN.md): K is OpenCV style (the centre of the top-left pixel is
(0, 0)); poses are world-to-camera 4x4 `T_w2c`; depth is the camera z coordinate,
0 where no surface is seen (sky). The world has z up and the ground at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .raster import NEAR, Quad, Scene, camera_response, make_quad, render
from .textures import procedural_texture

__all__ = [
    "Quad",
    "Scene",
    "SyntheticPair",
    "camera_response",
    "covisibility",
    "intrinsics",
    "look_at",
    "make_quad",
    "orbit_cameras",
    "random_pair",
    "random_scene",
    "render",
]


def look_at(center, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera 4x4 of a camera at `center` looking at `target` (x right, y
    down, z forward), with `up` pointing up in the image."""
    center, target = np.asarray(center, float), np.asarray(target, float)
    f = target - center
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, float))
    r /= np.linalg.norm(r)
    R = np.stack([r, np.cross(f, r), f])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ center
    return T


def intrinsics(size: tuple[int, int], hfov_deg: float = 62.0) -> np.ndarray:
    """Pinhole K (OpenCV style) with a principal point at the image centre."""
    w, h = size
    f = 0.5 * w / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


# --- scenes and cameras ---------------------------------------------------------


def _texture_for(rng, u, v, texels_per_m: float) -> np.ndarray:
    w = int(np.clip(np.ceil(np.linalg.norm(u) * texels_per_m), 16, 2048))
    h = int(np.clip(np.ceil(np.linalg.norm(v) * texels_per_m), 16, 2048))
    return procedural_texture(h, w, rng)


class _Box(NamedTuple):
    center: tuple[float, float]  # on the ground
    half: np.ndarray  # half sizes along its axes, (3,)
    yaw: float  # radians


def _box_faces(rng, box: _Box, light, texels_per_m: float) -> list[Quad]:
    """The four sides and the top of a box standing on the ground."""
    center, half, yaw = box
    ex = np.array([np.cos(yaw), np.sin(yaw), 0.0]) * half[0]
    ey = np.array([-np.sin(yaw), np.cos(yaw), 0.0]) * half[1]
    top = np.array([center[0], center[1], 2 * half[2]])
    down = np.array([0.0, 0.0, -2 * half[2]])
    ring = [top - ex - ey, top + ex - ey, top + ex + ey, top - ex + ey]
    faces = []
    for p, q in zip(ring, ring[1:] + ring[:1], strict=True):
        tex = _texture_for(rng, q - p, down, texels_per_m)
        faces.append(make_quad(p, q - p, down, tex, light))
    u, v = 2 * ex, 2 * ey
    faces.append(make_quad(ring[0], u, v, _texture_for(rng, u, v, texels_per_m), light))
    return faces


def random_scene(seed: int, texels_per_m: float = 100.0) -> Scene:
    """A random room-like scene: textured ground, three walls 5.5-7 m from the
    centre (the origin), 4-7 boxes of various sizes and 1-2 tilted panels, all
    within 5 m of the centre. The open side is at y < 0 (that is where
    `orbit_cameras` puts the cameras by default). `texels_per_m` sets texture
    resolution (and the cost: ~1 s at 100, ~2 s at 180)."""
    rng = np.random.default_rng(seed)
    light = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1, 2)])
    light /= np.linalg.norm(light)
    L, H, F = rng.uniform(5.5, 7.0), rng.uniform(3.5, 5.0), 3.0  # F: ground in front
    dn = np.array([0.0, 0.0, -H])

    def plane(o, u, v, density=1.0):
        o, u, v = (np.asarray(x, float) for x in (o, u, v))
        tex = _texture_for(rng, u, v, density * texels_per_m)
        return make_quad(o, u, v, tex, light)

    quads = [
        plane((-L, -L - F, 0), (2 * L, 0, 0), (0, 2 * L + F, 0)),  # ground
        # Walls are seen from afar: fewer texels per metre suffice.
        plane((-L, L, H), (2 * L, 0, 0), dn, 0.6),  # back wall
        plane((-L, -L - F, H), (0, 2 * L + F, 0), dn, 0.6),  # left wall
        plane((L, L, H), (0, -2 * L - F, 0), dn, 0.6),  # right wall
    ]
    for _ in range(int(rng.integers(4, 8))):
        r, phi = 3.0 * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        center = (r * np.cos(phi), r * np.sin(phi))
        half = rng.uniform((0.25, 0.25, 0.2), (1.0, 1.0, 1.1))
        box = _Box(center, half, rng.uniform(0, np.pi))
        quads += _box_faces(rng, box, light, texels_per_m)
    for _ in range(int(rng.integers(1, 3))):  # tilted panels leaning on the ground
        yaw, tilt = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.1)
        wdt, hgt = rng.uniform(1.0, 2.5), rng.uniform(1.0, 2.0)
        r, phi = 2.5 * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        foot = (r * np.cos(phi), r * np.sin(phi))  # all of it within 4.9 m
        u = wdt * np.array([np.cos(yaw), np.sin(yaw), 0.0])
        up = hgt * np.array(
            [-np.sin(yaw) * np.cos(tilt), np.cos(yaw) * np.cos(tilt), np.sin(tilt)]
        )
        o = np.array([foot[0], foot[1], 0.0]) + up - u / 2
        quads.append(plane(o, u, -up))
    return Scene(tuple(quads), interior=(-L, L, -L - F, L, H))


@dataclass(frozen=True)
class Orbit:
    """Cameras on an arc of `arc_deg` degrees around the -y axis at `radius` from
    the look-at point's vertical and `height` above the ground, all looking at
    `look_at_point`; `jitter` (metres, drawn from `seed`) perturbs centres and
    targets; images of `size` (w, h) with a horizontal field of view `hfov_deg`."""

    radius: float = 5.5
    height: float = 2.2
    look_at_point: tuple[float, float, float] = (0.0, 0.0, 0.6)
    arc_deg: float = 70.0
    jitter: float = 0.0
    seed: int = 0
    size: tuple[int, int] = (640, 480)
    hfov_deg: float = 62.0


def orbit_cameras(
    n: int, orbit: Orbit = Orbit()
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`n` cameras (K, T_w2c) on the `orbit`, evenly spaced along its arc."""
    rng = np.random.default_rng(orbit.seed)
    K = intrinsics(orbit.size, orbit.hfov_deg)
    target = np.asarray(orbit.look_at_point, float)
    radius, half_arc = orbit.radius, orbit.arc_deg / 2
    cams = []
    for az in np.radians(-90.0 + np.linspace(-half_arc, half_arc, n)):
        c = np.array([target[0] + radius * np.cos(az), target[1] + radius * np.sin(az)])
        center = np.array([c[0], c[1], orbit.height])
        center = center + orbit.jitter * rng.normal(size=3)
        tgt = target + orbit.jitter * rng.normal(size=3)
        cams.append((K.copy(), look_at(center, tgt)))
    return cams


class DepthView(NamedTuple):
    """A depth map (H, W) (0 = sky) of a camera K, T_w2c."""

    depth: np.ndarray
    K: np.ndarray
    T: np.ndarray


class SyntheticPair(NamedTuple):
    """Two views of one scene with exact depth (0 = sky) and poses (T_w2c)."""

    image0: np.ndarray
    image1: np.ndarray
    depth0: np.ndarray
    depth1: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    T0: np.ndarray
    T1: np.ndarray


def covisibility(view0: DepthView, view1: DepthView, rel_tol: float = 0.01) -> float:
    """Fraction of view 0's surface pixels seen in view 1: reprojected inside it,
    in front of it, and at the depth view 1 has there (within `rel_tol`)."""
    (depth0, K0, T0), (depth1, K1, T1) = view0, view1
    ys, xs = np.nonzero(depth0 > 0)
    if xs.size == 0:
        return 0.0
    z = depth0[ys, xs].astype(np.float64)
    pts = np.linalg.inv(K0) @ np.stack([xs * z, ys * z, z])
    T = T1 @ np.linalg.inv(T0)
    cam1 = T[:3, :3] @ pts + T[:3, 3:]
    uv = (K1 @ cam1)[:2] / np.maximum(cam1[2], 1e-9)
    x1, y1 = np.rint(uv).astype(int)
    h1, w1 = depth1.shape
    inside = (cam1[2] > NEAR) & (x1 >= 0) & (x1 < w1) & (y1 >= 0) & (y1 < h1)
    d1 = depth1[y1[inside], x1[inside]]
    ok = np.abs(d1 - cam1[2][inside]) < rel_tol * cam1[2][inside]
    return float(ok.sum()) / xs.size


def _covered(scene: Scene, center: np.ndarray) -> bool:
    """Whether a quad lies straight above `center` (inside a box, under a panel)."""
    for q in scene.quads:
        A = np.stack([q.u, q.v, -np.array([0.0, 0.0, 1.0])], 1)
        if abs(np.linalg.det(A)) < 1e-9:
            continue  # vertical
        a, b, s = np.linalg.solve(A, center - q.origin)
        if s > 0 and 0 <= a <= 1 and 0 <= b <= 1:
            return True
    return False


def _free(scene: Scene, center: np.ndarray, margin: float = 0.3) -> bool:
    if scene.interior is not None:
        x0, x1, y0, y1, z1 = scene.interior
        lo, hi = np.array([x0, y0, 0]) + margin, np.array([x1, y1, z1]) - margin
        if np.any(center < lo) or np.any(center > hi):
            return False
    return not _covered(scene, center)


def _roll(T: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    Rz = np.eye(4)
    Rz[:2, :2] = [[c, -s], [s, c]]
    return Rz @ T


def random_pair(
    seed: int,
    scene: Scene | None = None,
    size: tuple[int, int] = (640, 480),
    min_overlap: float = 0.3,
    max_angle_deg: float = 40.0,
) -> SyntheticPair:
    """A random training pair: `scene` (default `random_scene(seed)`, about 1 s to
    build, so pass one scene for many seeds) seen by two cameras that look at the
    same region from up to `max_angle_deg` apart in azimuth, with a scale change up
    to 1.4, rolls up to 15 degrees and focal lengths 0.8-1.2 x the nominal. Retries
    camera draws until at least `min_overlap` of view 0 is co-visible in view 1."""
    rng = np.random.default_rng([seed, 1])
    scene = scene if scene is not None else random_scene(seed)
    for _ in range(100):
        target = np.array([*(3.0 * rng.uniform(-1, 1, 2)), rng.uniform(0.2, 1.5)])
        az0, dist0 = rng.uniform(0, 2 * np.pi), rng.uniform(2.5, 6.0)
        az1 = az0 + np.radians(rng.uniform(-max_angle_deg, max_angle_deg))
        dist1 = dist0 * np.exp(rng.uniform(-0.35, 0.35))
        hgt = rng.uniform(0.8, 3.0, 2)
        views = []
        for az, dist, h in ((az0, dist0, hgt[0]), (az1, dist1, hgt[1])):
            c = np.array([np.cos(az) * dist, np.sin(az) * dist, 0]) + target
            c[2] = h
            if not _free(scene, c):
                break
            tgt = target + rng.normal(0, 0.3, 3)
            T = _roll(look_at(c, tgt), np.radians(rng.uniform(-15, 15)))
            K = intrinsics(size, 62.0)
            K[0, 0] = K[1, 1] = K[0, 0] * rng.uniform(0.8, 1.2)
            views.append((K, T))
        if len(views) < 2:
            continue
        (K0, T0), (K1, T1) = views
        img0, d0 = render(scene, K0, T0, size)
        if (d0 > 0).mean() < 0.5 or np.median(d0[d0 > 0]) < 1.0:
            continue
        img1, d1 = render(scene, K1, T1, size)
        if covisibility(DepthView(d0, K0, T0), DepthView(d1, K1, T1)) >= min_overlap:
            return SyntheticPair(img0, img1, d0, d1, K0, K1, T0, T1)
    raise RuntimeError(f"no co-visible camera pair found for seed {seed}")
