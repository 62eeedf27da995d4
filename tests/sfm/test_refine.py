"""Pair refinement on real photos warped by known maps (true correspondences)."""

import warnings

import cv2
import numpy as np
import pytest

from oamatcher_sfm.io.align import (
    Pyramid,
    RefineConfig,
    align_patches,
    knn,
    local_affines,
    read_gray,
    refine_pair,
)
from oamatcher_sfm.io.geometry import ImagePoints
from oamatcher_sfm.sfm.refine import refine_pairs

PHOTO = "strecha/fountain-P11/images/0003.jpg"


def _warped_pair(shared_data, angle=25.0, scale=0.8, size=(520, 400)):
    """A crop of a real photo and its rotated, scaled copy; the true 2x3 map."""
    gray = read_gray(shared_data / PHOTO)[300 : 300 + size[1], 500 : 500 + size[0]]
    w, h = size
    affine = cv2.getRotationMatrix2D((w / 2, h / 2), angle, scale)
    affine[:, 2] += [7.3, -4.6]
    return gray, cv2.warpAffine(gray, affine, (w, h), flags=cv2.INTER_CUBIC), affine


def _grid_matches(affine, size, step=12.0, noise=1.5, seed=0):
    w, h = size
    xs, ys = np.meshgrid(np.arange(30, w - 30, step), np.arange(30, h - 30, step))
    k0 = np.stack([xs.ravel(), ys.ravel()], 1)
    truth = k0 @ affine[:, :2].T + affine[:, 2]
    inside = ((truth > 30) & (truth < np.array(size) - 30)).all(1)
    k0, truth = k0[inside], truth[inside]
    noisy = truth + np.random.default_rng(seed).normal(0, noise, truth.shape)
    return k0, truth, noisy


def test_refinement_recovers_a_rotated_scaled_view(shared_data):
    img0, img1, affine = _warped_pair(shared_data)
    k0, truth, k1 = _grid_matches(affine, (520, 400))
    conf = RefineConfig()
    pyr0, pyr1 = (Pyramid(i, conf.levels, conf.blur_sigma) for i in (img0, img1))
    align, maps = refine_pair(ImagePoints(pyr0, k0), ImagePoints(pyr1, k1), conf)
    before = np.linalg.norm(k1 - truth, axis=1)
    after = np.linalg.norm(align.points - truth, axis=1)
    assert np.median(before) > 1.5
    # local affine maps fitted to noisy neighbours, yet close to the true one
    assert np.median(np.abs(maps - affine[:, :2]).max((1, 2))) < 0.08
    assert align.accepted.mean() > 0.8
    assert np.median(after[align.accepted]) < 0.2
    # the matches not accepted keep their positions exactly
    np.testing.assert_array_equal(align.points[~align.accepted], k1[~align.accepted])


def test_refinement_with_the_true_affine_is_sharper(shared_data):
    img0, img1, affine = _warped_pair(shared_data, angle=-40.0, scale=1.25)
    k0, truth, k1 = _grid_matches(affine, (520, 400), step=20.0, noise=1.0, seed=2)
    conf = RefineConfig()
    pyr0, pyr1 = (Pyramid(i, conf.levels, conf.blur_sigma) for i in (img0, img1))
    maps = np.broadcast_to(affine[:, :2], (len(k0), 2, 2))
    align = align_patches(ImagePoints(pyr0, k0), ImagePoints(pyr1, k1), maps, conf, 8.0)
    after = np.linalg.norm(align.points - truth, axis=1)
    assert align.accepted.mean() > 0.8
    assert np.median(after[align.accepted]) < 0.1


def test_refinement_on_a_homography_pair(shared_data):
    root = shared_data / "homography/graf"
    img0, img1 = read_gray(root / "img1.png"), read_gray(root / "img2.png")
    hom = np.loadtxt(root / "H_img1_img2.txt")
    xs, ys = np.meshgrid(np.arange(40, 760, 14.0), np.arange(40, 600, 14.0))
    k0 = np.stack([xs.ravel(), ys.ravel()], 1)
    t = np.c_[k0, np.ones(len(k0))] @ hom.T
    truth = t[:, :2] / t[:, 2:]
    ok = ((truth > 40) & (truth < [760, 600])).all(1)
    k0, truth = k0[ok], truth[ok]
    k1 = truth + np.random.default_rng(1).normal(0, 1.5, truth.shape)
    conf = RefineConfig()
    pyr0, pyr1 = (Pyramid(i, conf.levels, conf.blur_sigma) for i in (img0, img1))
    align, _ = refine_pair(ImagePoints(pyr0, k0), ImagePoints(pyr1, k1), conf)
    before = np.linalg.norm(k1 - truth, axis=1)
    after = np.linalg.norm(align.points - truth, axis=1)
    # The published homography is itself good to a few tenths of a pixel.
    assert np.median(before) > 1.5
    assert np.median(after) < 0.6 * np.median(before)
    assert np.median(after[align.accepted]) < 0.6


def test_flat_patches_are_left_unrefined():
    flat = np.full((120, 160), 128, np.uint8)
    conf = RefineConfig()
    pyr = Pyramid(flat, conf.levels, conf.blur_sigma)
    k = np.array([[60.0, 60.0], [80.5, 40.2]])
    align, _ = refine_pair(ImagePoints(pyr, k), ImagePoints(pyr, k + 0.7), conf)
    assert not align.accepted.any()
    np.testing.assert_array_equal(align.points, k + 0.7)


def test_unreadable_photo_passes_the_pair_unrefined(tmp_path, caplog):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not a jpeg")
    k = np.array([[10.0, 10.0], [20.0, 20.0]])
    out = list(refine_pairs([("a", "b", k, k + 1, np.ones(2))], {"a": bad, "b": bad}))
    assert len(out) == 1
    np.testing.assert_array_equal(out[0][3], k + 1)
    assert "unrefined" in caplog.text


def test_a_pair_without_matches_passes_through(shared_data, caplog):
    # A benchmark pair where a matcher found nothing (eval-pose, eval-homography)
    # or an empty raw pair: no error, no "failed" warning, nothing out.
    from oamatcher_sfm.eval.export import ResizeConfig, refined

    graf = shared_data / "homography" / "graf"
    paths = (graf / "img1.png", graf / "img2.png")
    none = np.zeros((0, 2))
    matches = {"keypoints0": none, "keypoints1": none, "scores": np.zeros(0)}
    out = refined({**matches, "time_s": 0.0}, paths, ResizeConfig(), RefineConfig())
    assert out["keypoints0"].shape == out["keypoints1"].shape == (0, 2)
    raw = [("a", "b", none, none, np.zeros(0, np.float32))]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no mean of an empty slice either
        got = list(refine_pairs(raw, {"a": paths[0], "b": paths[1]}))
    assert len(got) == 1 and got[0][3].shape == (0, 2) and got[0][5].shape == (0, 2, 2)
    assert "failed" not in caplog.text


def test_knn_finds_the_nearest_points():
    pts = np.random.default_rng(3).uniform(0, 500, (3000, 2))
    nn = knn(pts, 8)
    dist = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1))
    exact = np.sort(dist, axis=1)[:, :8]
    found = np.take_along_axis(dist, np.maximum(nn, 0), 1)
    assert (nn[:, 0] == np.arange(len(pts))).all()
    # a neighbour found is as near as the exact k-th nearest, nearly always
    assert np.mean(np.isclose(found, exact)) > 0.95
    assert np.mean(found <= exact[:, -1:] + 1e-9) > 0.97


@pytest.mark.parametrize("angle", [0.0, 90.0])
def test_local_affines_of_an_exact_map(angle):
    a = cv2.getRotationMatrix2D((0, 0), angle, 0.5)
    xs, ys = np.meshgrid(np.arange(0, 200, 8.0), np.arange(0, 160, 8.0))
    k0 = np.stack([xs.ravel(), ys.ravel()], 1)
    maps = local_affines(k0, k0 @ a[:, :2].T + a[:, 2], 9)
    np.testing.assert_allclose(maps, np.broadcast_to(a[:, :2], maps.shape), atol=1e-6)


def test_unrefined_matches_kept_or_dropped_by_the_stated_rule(shared_data, tmp_path):
    img0, img1, affine = _warped_pair(shared_data)
    img1[:, 260:] = 128  # the right half flat: nothing to align there
    paths = {"a": tmp_path / "a.png", "b": tmp_path / "b.png"}
    cv2.imwrite(str(paths["a"]), img0)
    cv2.imwrite(str(paths["b"]), img1)
    k0, truth, k1 = _grid_matches(affine, (520, 400), seed=4)
    raw = [("a", "b", k0, k1, np.linspace(0.1, 1, len(k0)).astype(np.float32))]
    kept = list(refine_pairs(raw, paths, RefineConfig(keep_unrefined=True)))[0]
    dropped = list(refine_pairs(raw, paths, RefineConfig()))[0]
    flat = truth[:, 0] > 270
    assert len(kept[2]) == len(k0) and flat.sum() > 100
    # Only the textured half survives the dropping rule, with its scores carried.
    assert len(dropped[2]) < (~flat).sum() + 10
    assert len(dropped[2]) > 0.8 * (~flat).sum()
    np.testing.assert_array_equal(np.isin(dropped[4], raw[0][4]), True)
    assert (dropped[3][:, 0] < 275).all()
    # A pair with too few refined matches keeps them all, unrefined.
    few = RefineConfig(min_refined=len(k0))
    whole = list(refine_pairs(raw, paths, few))[0]
    np.testing.assert_array_equal(whole[3], k1)


@pytest.mark.parametrize("min_refined", [30, 10_000])
def test_benchmarks_keep_and_drop_as_the_reconstruction_does(
    shared_data, tmp_path, min_refined
):
    # eval-pose once dropped every match not refined, even where the rule keeps
    # the whole pair unrefined: a textureless pair lost all but a few matches.
    # (eval-pose and eval-homography refine through the same function.)
    from oamatcher_sfm.eval.export import ResizeConfig, refined

    img0, img1, affine = _warped_pair(shared_data)
    img1[:, 260:] = 128
    paths = [tmp_path / "a.png", tmp_path / "b.png"]
    for path, img in zip(paths, (img0, img1), strict=True):
        cv2.imwrite(str(path), img)
    k0, _, k1 = _grid_matches(affine, (520, 400), seed=4)
    scores = np.linspace(0.1, 1, len(k0)).astype(np.float32)
    conf = RefineConfig(min_refined=min_refined)
    raw = [("a", "b", k0, k1, scores)]
    named = {"a": paths[0], "b": paths[1]}
    _, _, r0, r1, rs, _ = next(refine_pairs(raw, named, conf))
    matches = {"keypoints0": k0, "keypoints1": k1, "scores": scores, "time_s": 0.0}
    out = refined(matches, tuple(paths), ResizeConfig(), conf)
    if min_refined > len(k0):
        np.testing.assert_array_equal(out["keypoints1"], k1)  # all, unrefined
    else:
        assert 0 < len(r0) < 0.7 * len(k0)  # the flat half dropped
    np.testing.assert_array_equal(out["keypoints0"], r0)
    np.testing.assert_allclose(out["keypoints1"], r1, atol=1e-4)
    np.testing.assert_array_equal(out["scores"], rs)
