"""--upright: turning and mapping back exactly, the retry rule, and the shipped
model finding the turn of a rotated copy."""

import cv2
import numpy as np
import pytest
from exif_jpeg import write_jpeg_with_exif

from oamatcher_sfm.eval.metrics import warp_points
from oamatcher_sfm.io.geometry import turn, unturn_points
from oamatcher_sfm.io.images import read_image, stored_pixels
from oamatcher_sfm.matcher import make_matcher
from oamatcher_sfm.sfm import h5
from oamatcher_sfm.sfm.images import inspect_image
from oamatcher_sfm.sfm.match import MatchConfig, match_pairs
from oamatcher_sfm.sfm.upright import (
    UprightConfig,
    image_reader,
    matching_infos,
    search_turns,
)


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_unturn_maps_every_pixel_back_exactly(k):
    image = np.arange(5 * 7 * 3).reshape(5, 7, 3)
    turned = turn(image, k)
    h, w = turned.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w]
    pts = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    back = unturn_points(pts, k, (7, 5)).astype(int)
    assert (image[back[:, 1], back[:, 0]] == turned[ys.ravel(), xs.ravel()]).all()
    # Sub-pixel points move with the same affine map.
    mid = unturn_points(pts[:1] + 0.25, k, (7, 5))
    assert np.allclose(mid, unturn_points(pts[:1], k, (7, 5)) + _step(k) * 0.25)


def _step(k):
    # d(original)/d(turned) of a +0.25 shift along both axes, per turn
    return np.array({0: [1, 1], 1: [1, -1], 2: [-1, -1], 3: [-1, 1]}[k])


@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_none_mode_reads_the_stored_pixels(tmp_path, orientation):
    rng = np.random.default_rng(orientation)
    raw = cv2.resize(rng.integers(0, 255, (6, 8, 3), dtype=np.uint8), (64, 48))
    path = write_jpeg_with_exif(tmp_path / "a.jpg", raw, orientation)
    stored = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    info = inspect_image(tmp_path, "a.jpg")
    got = image_reader("none")(info)
    assert got.shape == (48, 64, 3) and (got == stored[..., ::-1]).all()
    assert (stored_pixels(read_image(path), orientation, (64, 48)) == got).all()
    # the infos the pair run and localize read with (orientation 1): the upright
    # pixels were taken for the stored ones (3), or refused (6, 8: ValueError)
    as_matched = image_reader("none")(matching_infos({"a": info}, "none")["a"])
    assert (as_matched == got).all()


def test_none_mode_matches_the_stored_pixels(shared_data, tmp_path):
    # a photo and the same stored pixels tagged as turned by 180 degrees: with
    # --upright none the matches are the identity (before: 1 of 104, the second
    # image read upright; tagged 6 or 8 it was a ValueError)
    img = read_image(shared_data / "train_photos" / "test" / "100007.jpg")
    write_jpeg_with_exif(tmp_path / "a.jpg", img, 1)
    write_jpeg_with_exif(tmp_path / "b.jpg", img, 3)
    infos = {n: inspect_image(tmp_path, n) for n in ("a.jpg", "b.jpg")}
    matcher = make_matcher("oamatcher", None, "cpu", 320, {})
    pair = [("a.jpg", "b.jpg")]
    conf = MatchConfig(upright=UprightConfig(mode="none"), progress=False)
    match_pairs(matcher, infos, pair, tmp_path / "raw.h5", conf)
    _, _, k0, k1, _ = next(iter(h5.iter_raw(tmp_path / "raw.h5", pair)))
    assert len(k0) > 500
    assert (np.linalg.norm(k1 - k0, axis=1) < 2).mean() > 0.95


def _matches(k0, k1):
    return {"keypoints0": k0, "keypoints1": k1, "confidence": np.ones(len(k0))}


def test_search_keeps_the_turn_with_most_inliers_and_maps_it_back():
    rng = np.random.default_rng(0)
    size1 = (120, 80)  # (w, h) of image 1 as stored
    k0 = rng.uniform(0, 80, (60, 2))
    k1 = k0 * 1.2 + [5.0, 3.0]  # a consistent geometry in image 1's own frame
    garbage = rng.uniform(0, 80, (60, 2))

    def match_turned(k):
        if k != 2:
            return _matches(k0, garbage)
        # image 1 turned by 180 degrees: where its points land there
        return _matches(k0, np.stack([119 - k1[:, 0], 79 - k1[:, 1]], 1))

    conf = UprightConfig(mode="search", min_inliers=50, ransac_px=1.0)
    found = search_turns(_matches(k0, garbage), match_turned, size1, conf)
    assert found.turn == 2 and found.inliers[2] == 60 and max(found.inliers[1::2]) < 50
    assert np.allclose(found.matches["keypoints1"], k1)
    # Enough inliers: never retried.
    good = search_turns(_matches(k0, k1), lambda k: pytest.fail("retried"), size1, conf)
    assert good.turn == 0 and good.inliers == (60,)


def test_shipped_model_finds_the_turn_of_a_rotated_copy(shared_data, tmp_path):
    img = read_image(shared_data / "homography" / "graf" / "img1.png")
    img = cv2.resize(img, (320, 256))
    (tmp_path / "im").mkdir()
    cv2.imwrite(str(tmp_path / "im" / "a.png"), img[..., ::-1])
    cv2.imwrite(str(tmp_path / "im" / "b.png"), turn(img, 1)[..., ::-1])  # clockwise
    infos = {n: inspect_image(tmp_path / "im", n) for n in ("a.png", "b.png")}
    matcher = make_matcher("oamatcher", None, "cpu", 320)
    pair = [("a.png", "b.png")]
    stats = {}
    for mode in ("exif", "search"):
        conf = MatchConfig(upright=UprightConfig(mode=mode), progress=False)
        raw = tmp_path / f"{mode}.h5"
        stats[mode] = match_pairs(matcher, infos, pair, raw, conf)
        _, _, k0, k1, _ = next(iter(h5.iter_raw(raw, pair)))
        truth = np.stack([255 - k0[:, 1], k0[:, 0]], 1)  # clockwise: (h-1-y, x)
        stats[mode + "_ok"] = int((np.linalg.norm(k1 - truth, axis=1) < 4).sum())
    assert stats["exif"].turned == 0 and stats["search"].turned == 1
    assert stats["search_ok"] > 100 and stats["search_ok"] > 5 * stats["exif_ok"]


def test_scale_search_in_the_pair_run_finds_a_zoomed_copy(shared_data, tmp_path):
    # The SfM path (features per image, `PairRun`) searches as `Matcher.match`
    # does: a photo and a copy at 0.4 of its size, matched at most 400 px, the
    # photo's right half masked; the try with the photo shrunk by half (and its
    # mask with it) is kept, its keypoints back in the stored pixels of both
    # images, none in the masked half. The cache key names the search.
    img = read_image(shared_data / "train_photos" / "test" / "100007.jpg")
    small = cv2.resize(img, None, fx=0.4, fy=0.4, interpolation=cv2.INTER_AREA)
    (tmp_path / "im").mkdir()
    cv2.imwrite(str(tmp_path / "im" / "a.png"), img[..., ::-1])
    cv2.imwrite(str(tmp_path / "im" / "b.png"), small[..., ::-1])
    infos = {n: inspect_image(tmp_path / "im", n) for n in ("a.png", "b.png")}
    (tmp_path / "masks").mkdir()
    mask = np.zeros(img.shape[:2], np.uint8)
    half = img.shape[1] // 2
    mask[:, half:] = 255
    cv2.imwrite(str(tmp_path / "masks" / "a.png.png"), mask)
    cv2.imwrite(str(tmp_path / "masks" / "b.png.png"), np.zeros(small.shape[:2]))
    s = np.array([small.shape[1] / img.shape[1], small.shape[0] / img.shape[0]])
    pair = [("a.png", "b.png")]
    found = {}
    for scales in ((), (0.5, 2.0)):
        matcher = make_matcher("oamatcher", None, "cpu", 400, {"scale_search": scales})
        raw = tmp_path / f"{len(scales)}.h5"
        conf = MatchConfig(masks=tmp_path / "masks", progress=False)
        match_pairs(matcher, infos, pair, raw, conf)
        _, _, k0, k1, _ = next(iter(h5.iter_raw(raw, pair)))
        sig = h5.raw_done(raw).popitem()[1][2]
        assert ("scale_search=(0.5, 2.0)" in sig) == bool(scales)
        assert k0[:, 0].max() < half + 16  # a whole cell in the mask is ignored
        err = np.linalg.norm((k0 + 0.5) * s - 0.5 - k1, axis=1)  # pixels of b
        found[scales] = int((err < 2).sum()), len(k0)
        assert k0.max(0)[0] <= img.shape[1] and k1.max(0)[0] <= small.shape[1]
    (plain, n_plain), (searched, n_searched) = found.values()
    assert searched > 100 and searched > 0.8 * n_searched
    assert plain < 0.3 * n_plain and searched > 5 * plain


def test_rectify_in_the_pair_run_matches_a_tilted_copy(
    tilted_photo, tmp_path, counting
):
    # The SfM path rectifies as `Matcher.match` does: a photo against a copy seen
    # tilted far back, matched at most 400 px, the copy's left quarter masked. The
    # try with the copy warped back by the homography of the matches as given is
    # kept (MatchStats.rectified), its keypoints in the stored pixels of both
    # images, none in the masked quarter, the matches as given made once. The
    # cache key names it.
    img, tilted, H = tilted_photo(0.42, 0.35)
    h, w = img.shape[:2]
    (tmp_path / "im").mkdir()
    cv2.imwrite(str(tmp_path / "im" / "a.png"), img[..., ::-1])
    cv2.imwrite(str(tmp_path / "im" / "b.png"), tilted[..., ::-1])
    infos = {n: inspect_image(tmp_path / "im", n) for n in ("a.png", "b.png")}
    (tmp_path / "masks").mkdir()
    mask = np.zeros((h, w), np.uint8)
    mask[:, : w // 4] = 255
    cv2.imwrite(str(tmp_path / "masks" / "b.png.png"), mask)
    cv2.imwrite(str(tmp_path / "masks" / "a.png.png"), np.zeros((h, w), np.uint8))
    pair = [("a.png", "b.png")]
    found = {}
    for rectify in (False, True):
        opts = {"rectify": rectify}
        matcher = counting(make_matcher("oamatcher", None, "cpu", 400, opts))
        raw = tmp_path / f"{rectify}.h5"
        conf = MatchConfig(masks=tmp_path / "masks", progress=False)
        stats = match_pairs(matcher, infos, pair, raw, conf)
        assert stats.rectified == int(rectify)
        # as given, at the three other turns (the pair does not verify as
        # given), and rectified: the matches as given are not made again
        assert matcher.calls == 1 + 3 + rectify
        _, _, k0, k1, _ = next(iter(h5.iter_raw(raw, pair)))
        sig = h5.raw_done(raw).popitem()[1][2]
        assert ("rectify" in sig.split()) == rectify
        assert k1[:, 0].min() > w // 4 - 16  # a whole cell in the mask is ignored
        assert k1.max(0)[0] <= w and k1.max(0)[1] <= h
        err = np.linalg.norm(warp_points(k0, H) - k1, axis=1)
        found[rectify] = int((err < 2).sum()), len(k0)
    (plain, n_plain), (rect, n_rect) = found.values()
    assert rect > 200 and rect > 0.8 * n_rect
    assert plain < 0.4 * n_plain and rect > 4 * plain


def test_a_bad_scale_search_is_one_sentence_before_anything_is_written(
    tmp_path, capsys
):
    from oamatcher_sfm.cli import main

    (tmp_path / "im").mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / "im" / name), np.full((64, 64), 128, np.uint8))
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    images, out = str(tmp_path / "im"), tmp_path / "out"
    for args in (
        ["reconstruct", "--images", images, "--scale-search", "1"],
        ["reconstruct", "--images", images, "--matcher", "sift", "--scale-search", "2"],
        ["match", "--images", images, "--pairs-file", str(tmp_path / "pairs.txt")]
        + ["--scale-search", "9"],
    ):
        assert main([*args, "--output", str(out)]) == 2
        err = capsys.readouterr().err
        assert "--scale-search" in err and len(err.strip().splitlines()) == 1
        assert not out.exists()


def test_rectify_with_sift_is_one_sentence_before_anything_is_written(tmp_path, capsys):
    from oamatcher_sfm.cli import main

    (tmp_path / "im").mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / "im" / name), np.full((64, 64), 128, np.uint8))
    out = tmp_path / "out"
    for args in (
        ["reconstruct", "--images", str(tmp_path / "im")],
        ["eval-homography", "--data", str(tmp_path / "im")],
    ):
        assert (
            main([*args, "--matcher", "sift", "--rectify", "--output", str(out)]) == 2
        )
        err = capsys.readouterr().err
        assert "--rectify" in err and len(err.strip().splitlines()) == 1
        assert not out.exists()


def test_images_left_out_get_the_searches_not_yet_on_as_one_hint():
    from dataclasses import replace

    from oamatcher_sfm.sfm.reconstruct import ReconstructConfig, search_hint

    default = ReconstructConfig()  # the turn search is on by default
    exif = replace(default.match, upright=replace(default.match.upright, mode="exif"))
    conf = replace(default, match=exif)
    hint = search_hint(conf, True, ["a.jpg", "b.jpg"])
    assert hint.startswith("2 of the images are not registered (a.jpg, b.jpg)")
    assert "--upright search" in hint and "--scale-search 0.5 2" in hint
    assert "if they see a plane from far to the side, with --rectify" in hint
    upright = default.match
    only_scale = search_hint(replace(default, rectify=True), True, ["a.jpg"])
    assert "--upright" not in only_scale and "--scale-search" in only_scale
    assert only_scale.startswith("1 of the images is not registered (a.jpg): if its")
    assert "--rectify" not in only_scale
    assert "if it sees a plane" in search_hint(default, True, ["a.jpg"])
    many = search_hint(conf, True, [f"{i}.jpg" for i in range(7)])
    assert "4.jpg and 2 more" in many and "5.jpg" not in many
    all_on = replace(conf, match=upright, scale_search=(0.5, 2.0), rectify=True)
    assert search_hint(all_on, True, ["a.jpg"]) is None
    assert search_hint(conf, True, []) is None  # all registered
    assert search_hint(conf, False, ["a.jpg"]) is None  # SIFT: nothing to search
