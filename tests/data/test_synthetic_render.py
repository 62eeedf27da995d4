"""The renderer against hand-computed geometry: homography, depth, pixel centres,
occlusion, two-view consistency and determinism."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from oamatcher_sfm.data import synthetic as S
from oamatcher_sfm.data.textures import fractal_noise, procedural_texture

SIZE = (160, 120)
K = S.intrinsics(SIZE, 60.0)


def _smooth_texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Low-frequency colour noise: bilinear vs. mip-mapped sampling agree on it."""
    rng = np.random.default_rng(seed)
    noise = fractal_noise((h, w, 3), rng, smallest=16.0)
    return np.clip(128 + 50 * noise, 0, 255).astype(np.uint8)


def _plane_scene(texture, origin, u, v) -> S.Scene:
    return S.Scene((S.make_quad(origin, u, v, texture),))


def _tex_to_image(quad: S.Quad, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """H with image ~ H @ (texel x, texel y, 1), texel centres at integers."""
    R, t = T[:3, :3], T[:3, 3]
    M = np.stack([R @ quad.u, R @ quad.v, R @ quad.origin + t], 1)
    th, tw = quad.texture.shape[:2]
    A = np.array([[tw, 0, -0.5], [0, th, -0.5], [0, 0, 1.0]])  # (a, b) -> texel
    return K @ M @ np.linalg.inv(A)


def test_fronto_parallel_plane_is_the_homography_warp_and_depth_is_its_distance():
    tex = _smooth_texture(200, 260)
    # 2.6 x 2.0 m plane at z = 4 in front of the identity camera, off-centre.
    scene = _plane_scene(tex, (-1.5, -1.1, 4.0), (2.6, 0, 0), (0, 2.0, 0))
    T = np.eye(4)
    img, depth = S.render(scene, K, T, SIZE)
    H = _tex_to_image(scene.quads[0], K, T)
    ref = cv2.warpPerspective(tex, H, SIZE, flags=cv2.INTER_LINEAR)
    cover = cv2.warpPerspective(np.ones(tex.shape[:2], np.uint8), H, SIZE)
    inner = cv2.erode(cover, np.ones((5, 5), np.uint8)).astype(bool)
    assert inner.sum() > 0.25 * inner.size
    diff = np.abs(img.astype(float) - ref.astype(float))[inner]
    assert diff.mean() < 1.0 and diff.max() <= 6
    assert np.all(depth[inner] == np.float32(4.0))
    outside = cv2.dilate(cover, np.ones((3, 3), np.uint8)) == 0
    assert outside.sum() > 1000 and np.all(depth[outside] == 0)


def test_tilted_plane_depth_and_colour_follow_the_plane():
    tex = _smooth_texture(300, 300, seed=1)
    # A ground-like plane z = 0 seen from 1.5 m up, looking down at 30 degrees.
    scene = _plane_scene(tex, (-3, 0, 0), (6, 0, 0), (0, 8, 0))
    T = S.look_at((0, -1.0, 1.5), (0, 2.0, 0.0))
    img, depth = S.render(scene, K, T, SIZE)
    ys, xs = np.nonzero(depth > 0)
    # Back-project each pixel with its depth: it must lie on z = 0.
    pts = np.linalg.inv(K) @ np.stack([xs, ys, np.ones_like(xs)]) * depth[ys, xs]
    world = T[:3, :3].T @ (pts - T[:3, 3:])
    assert np.abs(world[2]).max() < 1e-5
    H = _tex_to_image(scene.quads[0], K, T)
    ref = cv2.warpPerspective(tex, H, SIZE, flags=cv2.INTER_LINEAR)
    near = cv2.erode((depth > 0).astype(np.uint8), np.ones((5, 5))).astype(bool)
    near[: SIZE[1] // 2] = False  # the far half is minified: mip-mapping blurs it
    diff = np.abs(img.astype(float) - ref.astype(float))[near]
    assert near.sum() > 3000 and diff.mean() < 1.5


def test_a_texel_lands_where_the_projection_says():
    # One Gaussian dot (sigma 4 texels) at texel (row 130, col 150), else black, on
    # a slightly tilted plane that fills the view. Getting texel or pixel centres
    # wrong by half a unit moves the dot by 0.3 px or 0.5 px.
    h, w, (r, c) = 256, 320, (130, 150)
    yy, xx = np.mgrid[:h, :w]
    dot = 255 * np.exp(-((yy - r) ** 2 + (xx - c) ** 2) / (2 * 4.0**2))
    tex = np.repeat(dot[..., None], 3, -1).astype(np.uint8)
    scene = _plane_scene(tex, (-1.6, -1.28, 1.5), (3.2, 0, 0.6), (0, 2.56, 0))
    T = S.look_at((0.2, 0.1, -0.5), (0.0, 0.0, 3.0), up=(0, -1, 0))
    q = scene.quads[0]
    X = q.origin + (c + 0.5) / w * q.u + (r + 0.5) / h * q.v
    x = K @ (T[:3, :3] @ X + T[:3, 3])
    expected = x[:2] / x[2]
    ys, xs = np.mgrid[: SIZE[1], : SIZE[0]]
    for supersample in (1, 2, 3):
        img, depth = S.render(scene, K, T, SIZE, supersample=supersample)
        assert np.all(depth > 0)
        g = img[..., 0].astype(float)
        centroid = np.array([(g * xs).sum(), (g * ys).sum()]) / g.sum()
        # 0.02 px of it is perspective: the blob's centroid is not its centre's image
        assert np.linalg.norm(centroid - expected) < 0.05


def test_near_quad_occludes_far_quad_in_any_order():
    red = np.zeros((32, 32, 3), np.uint8)
    red[..., 0] = 200
    blue = np.zeros((32, 32, 3), np.uint8)
    blue[..., 2] = 200
    far = S.make_quad((-5, -5, 6.0), (10, 0, 0), (0, 10, 0), blue)
    near = S.make_quad((-0.5, -0.5, 3.0), (1, 0, 0), (0, 1, 0), red)
    T = np.eye(4)
    for quads in ((far, near), (near, far)):
        img, depth = S.render(S.Scene(quads), K, T, SIZE)
        cx, cy = int(K[0, 2]), int(K[1, 2])
        assert depth[cy, cx] == np.float32(3.0)
        assert tuple(img[cy, cx]) == (200, 0, 0)
        assert depth[5, 5] == np.float32(6.0)
        assert tuple(img[5, 5]) == (0, 0, 200)
        # The near square is 1 m at 3 m: f / 3 pixels wide.
        assert (depth == np.float32(3.0)).sum() == pytest.approx(
            (K[0, 0] / 3) ** 2, rel=0.05
        )


def test_two_views_agree_through_depth_and_poses():
    pair = S.random_pair(0, scene=S.random_scene(0, texels_per_m=60), size=SIZE)
    view0 = S.DepthView(pair.depth0, pair.K0, pair.T0)
    cov = S.covisibility(view0, S.DepthView(pair.depth1, pair.K1, pair.T1))
    assert cov >= 0.3
    # Same check by hand on one pixel at the centre of a flat region: its colour too.
    d0 = pair.depth0
    ys, xs = np.nonzero(d0 > 0)
    pts = np.linalg.inv(pair.K0) @ np.stack([xs, ys, np.ones_like(xs)]) * d0[ys, xs]
    T = pair.T1 @ np.linalg.inv(pair.T0)
    cam1 = T[:3, :3] @ pts + T[:3, 3:]
    uv = (pair.K1 @ cam1)[:2] / cam1[2]
    x1, y1 = np.rint(uv).astype(int)
    ok = (x1 >= 0) & (x1 < SIZE[0]) & (y1 >= 0) & (y1 < SIZE[1]) & (cam1[2] > 0)
    z1 = pair.depth1[y1[ok], x1[ok]]
    vis = np.abs(z1 - cam1[2][ok]) < 0.01 * z1
    # Co-visible pixels have similar colours (same texture, Lambertian shading).
    c0 = pair.image0[ys[ok][vis], xs[ok][vis]].astype(float)
    c1 = pair.image1[y1[ok][vis], x1[ok][vis]].astype(float)
    assert np.median(np.abs(c0 - c1)) < 20


def test_rendering_and_scenes_are_deterministic():
    a = S.random_scene(5, texels_per_m=40)
    b = S.random_scene(5, texels_per_m=40)
    c = S.random_scene(6, texels_per_m=40)
    assert len(a.quads) == len(b.quads)
    pairs = zip(a.quads, b.quads, strict=True)
    assert all(np.array_equal(p.texture, q.texture) for p, q in pairs)
    assert not np.array_equal(a.quads[0].texture, c.quads[0].texture)
    (Ka, Ta), (Kb, Tb) = S.orbit_cameras(2, S.Orbit(jitter=0.1, seed=3, size=SIZE))
    assert not np.allclose(Ta, Tb)
    im1, d1 = S.render(a, Ka, Ta, SIZE)
    im2, d2 = S.render(b, Ka, Ta, SIZE)
    assert np.array_equal(im1, im2) and np.array_equal(d1, d2)


def test_orbit_cameras_look_at_the_target_with_moderate_baselines():
    orbit = S.Orbit(radius=5.5, height=2.2, look_at_point=(0, 0, 0.6))
    cams = S.orbit_cameras(10, orbit)
    target = np.array([0, 0, 0.6, 1.0])
    centres = []
    for Kc, T in cams:
        x = Kc @ (T @ target)[:3]
        assert np.allclose(x[:2] / x[2], Kc[:2, 2], atol=1e-9)  # on the optical axis
        R = T[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
        assert (R @ [0, 0, 1.0])[1] < 0  # world up points up in the image
        centres.append(-R.T @ T[:3, 3])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert np.allclose(steps, 2 * 5.5 * np.sin(np.radians(70 / 9) / 2))


def test_textures_have_contrast_at_every_scale():
    tex = procedural_texture(256, 256, np.random.default_rng(0)).astype(float)
    gray = tex.mean(-1)
    assert gray.std() > 25
    for scale in (1, 2, 4, 8):  # band-pass energy at each octave
        small = cv2.resize(gray, None, fx=1 / scale, fy=1 / scale, interpolation=3)
        band = small - cv2.GaussianBlur(small, (0, 0), 2.0)
        assert band.std() > 4, scale
