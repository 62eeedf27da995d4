"""Homography fitting and image warping (`io/geometry.py`) on hand-made cases."""

import numpy as np

from oamatcher_sfm.eval.metrics import warp_points
from oamatcher_sfm.io.geometry import fit_homography, warp_image

# a perspective map with a visible horizon: w = 1 - 0.002 x changes sign at x = 500
H = np.array([[1.2, 0.1, 5.0], [-0.05, 0.9, 3.0], [-0.002, 0.0, 1.0]])


def test_fit_homography_recovers_the_map_through_outliers():
    rng = np.random.default_rng(0)
    k0 = rng.uniform(0, 300, (200, 2))
    k1 = warp_points(k0, H)
    k1[:80] = rng.uniform(0, 300, (80, 2))  # 40 % outliers
    fit = fit_homography(k0, k1, 1.0, 12)
    assert fit is not None
    probe = rng.uniform(0, 300, (50, 2))
    assert np.abs(warp_points(probe, fit) - warp_points(probe, H)).max() < 1e-3
    # too few inliers: none
    assert fit_homography(k0[:10], k1[:10], 1.0, 12) is None
    assert fit_homography(k0, rng.uniform(0, 300, (200, 2)), 1.0, 40) is None


def test_warp_image_samples_the_source_and_masks_what_it_cannot_show():
    src = np.arange(40 * 60, dtype=np.float32).reshape(40, 60)
    shift = np.array([[1.0, 0, 10], [0, 1, 5], [0, 0, 1]])  # frame x shows src x + t
    out, outside = warp_image(src, shift, (30, 20))
    assert out.shape == (20, 30) and not outside.any()
    assert out[0, 0] == src[5, 10] and out[19, 29] == src[24, 39]
    wide, outside = warp_image(src, shift, (70, 50))
    # columns 50+ and rows 35+ map outside the 60 x 40 source
    assert (
        outside[:, 50:].all() and outside[35:, :].all() and not outside[:35, :50].any()
    )
    assert (wide[outside] == 0).all()
    hidden = np.zeros((40, 60), bool)
    hidden[:, :20] = True  # source columns 0-19: frame columns up to 9
    _, outside = warp_image(src, shift, (30, 20), hidden)
    assert outside[:, :10].all() and not outside[:, 10:].any()


def test_warp_image_masks_the_points_behind_the_projection_centre():
    # w = 1 - 0.002 x turns negative past frame column 500; there the map sends
    # the frame's pixels to positive coordinates inside the source all the same,
    # so only the sign of w tells that they show nothing of it
    M = np.array([[-0.01, 0, 0], [0, -0.01, 0], [-0.002, 0, 1.0]])
    src = np.ones((600, 600), np.float32)
    out, outside = warp_image(src, M, (600, 100))
    ys, xs = np.mgrid[0:100, 506:600]
    pts = warp_points(np.c_[xs.ravel(), ys.ravel()], M)
    assert ((pts >= 0) & (pts <= 599)).all()  # inside the source...
    assert outside[:, 501:].all() and (out[:, 501:] == 0).all()  # ...yet masked
    assert not outside[0, 0]  # in front, mapped onto the source's pixel (0, 0)
