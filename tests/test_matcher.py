"""Matcher: arrays of odd sizes in, original-pixel coordinates out."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from oamatcher_sfm.errors import CheckpointError
from oamatcher_sfm.eval.metrics import warp_points
from oamatcher_sfm.io.geometry import turn
from oamatcher_sfm.io.images import read_image
from oamatcher_sfm.matcher import (
    TURN_MIN_INLIERS,
    Matcher,
    MatcherConfig,
    needs_search,
)
from oamatcher_sfm.model.checkpoint import save_checkpoint
from oamatcher_sfm.model.config import (
    BackboneConfig,
    MatchingConfig,
    OAMatcherConfig,
    TransformerConfig,
)
from oamatcher_sfm.model.oamatcher import OAMatcher
from oamatcher_sfm.sfm.upright import UprightConfig


@pytest.fixture(autouse=True)
def _one_thread():
    # tiny tensors: on a shared 2-core machine, OpenMP waits dominate otherwise
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_model(refine: bool = True) -> OAMatcher:
    torch.manual_seed(0)
    return OAMatcher(
        OAMatcherConfig(
            backbone=BackboneConfig(initial_dim=16, block_dims=(16, 24, 32)),
            transformer=TransformerConfig(nhead=2),
            matching=MatchingConfig(refine=refine),
        )
    )


def _images():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, (100, 130, 3), dtype=np.uint8)
    b = rng.random((61, 83)).astype(np.float32)
    return a, b


def test_coordinates_in_original_pixels():
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model(refine=False))
    a, b = _images()
    out = m.match(a, b)
    n = len(out["keypoints0"])
    assert (
        n > 0 and out["keypoints1"].shape == (n, 2) and out["confidence"].shape == (n,)
    )
    assert out["keypoints0"].dtype == np.float32
    # a: 100x130 -> 49x64 (sx = 64/130, sy = 49/100); cell centres 8j + 3.5
    sx, sy = 64 / 130, 49 / 100
    cx = (8 * np.arange(8) + 4.0) / sx - 0.5
    cy = (8 * np.arange(7) + 4.0) / sy - 0.5
    kp = out["keypoints0"]
    assert np.abs(kp[:, :1] - cx[None]).min(1).max() < 1e-3
    assert np.abs(kp[:, 1:] - cy[None]).min(1).max() < 1e-3
    # b: 61x83 -> 47x64, padded to 48x64; clipped to the original image
    assert (out["keypoints1"][:, 0] <= 82.5).all()
    assert (out["keypoints1"][:, 1] <= 60.5).all()
    assert out["overlap_mask0"].shape == (7, 8) and out["overlap_mask1"].shape == (6, 8)


def test_extract_reuse_and_batches_of_any_size():
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32", batch_size=2)
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    a, b = _images()
    fa, fb = m.extract(a), m.extract(b)
    direct = m.match(a, b)
    reused = m.match_features(fa, fb)
    for key in ("keypoints0", "keypoints1", "confidence"):
        np.testing.assert_allclose(reused[key], direct[key], rtol=1e-5, atol=1e-4)
    outs = m.match_pairs([(a, b), (b, a), (a, a)])
    assert len(outs) == 3
    for out, (x, y) in zip(outs, [(a, b), (b, a), (a, a)], strict=True):
        for name, im in (("keypoints0", x), ("keypoints1", y)):
            kp = out[name]
            assert (kp >= -0.5).all() and (kp[:, 0] <= im.shape[1] - 0.5).all()
            assert (kp[:, 1] <= im.shape[0] - 0.5).all()


def test_weights_default_missing_and_checkpoint(tmp_path, monkeypatch):
    from oamatcher_sfm import matcher

    # An installation that lost its shipped checkpoint says so and what to do.
    monkeypatch.setattr(matcher, "DEFAULT_WEIGHTS", tmp_path / "oamatcher_default.pt")
    with pytest.raises(CheckpointError, match="oamatcher_default.pt.*reinstall"):
        Matcher(device="cpu")
    path = save_checkpoint(tmp_path / "w.pt", tiny_model())
    m = Matcher(weights=path, conf=MatcherConfig(precision="fp32"), device="cpu")
    assert m.model.conf.backbone.initial_dim == 16 and not m.model.training


def test_bf16_path_runs():
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="bf16")
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    out = m.match(*_images())
    assert (
        out["keypoints0"].dtype == np.float32 and out["confidence"].dtype == np.float32
    )


def test_signature_names_the_weights_and_the_settings(tmp_path):
    path = save_checkpoint(tmp_path / "a.pt", tiny_model())
    a = Matcher(weights=path, device="cpu")
    assert Matcher(weights=path, device="cpu").signature() == a.signature()
    # Same file name, other tensors: another identity.
    other = tiny_model()
    with torch.no_grad():
        next(other.parameters()).add_(1.0)
    save_checkpoint(tmp_path / "a.pt", other)
    assert Matcher(weights=path, device="cpu").signature() != a.signature()
    # The shipped checkpoint and random weights differ.
    shipped = Matcher(device="cpu").signature()
    assert Matcher(weights="random", device="cpu").signature() != shipped
    # Settings that change the matches change it; the batch size does not.
    conf = MatcherConfig()
    for changed in ({"resize_max": 640}, {"threshold": 0.5}, {"refine": False}):
        other = Matcher(conf=replace(conf, **changed), device="cpu")
        assert other.signature() != shipped
    same = Matcher(conf=replace(conf, batch_size=1), device="cpu")
    assert same.signature() == shipped
    assert "sha256=" in shipped


def test_refine_false_keeps_the_coarse_matches_at_cell_centres():
    img0, img1 = _images()
    conf = MatcherConfig(resize_max=None, threshold=0.0, precision="fp32")
    fine = Matcher(model=tiny_model(), conf=conf, device="cpu")
    coarse = Matcher(model=tiny_model(), conf=replace(conf, refine=False), device="cpu")
    a, b = fine.match(img0, img1), coarse.match(img0, img1)
    assert len(b["keypoints0"]) == len(a["keypoints0"]) > 0
    np.testing.assert_array_equal(a["keypoints0"], b["keypoints0"])
    # unresized input: the keypoints of image 1 are cell centres 8 j + 3.5
    np.testing.assert_array_equal((b["keypoints1"] - 3.5) % 8, 0.0)
    assert not np.array_equal(a["keypoints1"], b["keypoints1"])
    # fine confidence 1: the coarse confidence alone, at least the refined one
    assert np.all(b["confidence"] >= a["confidence"] - 1e-6)


def test_max_matches_keeps_the_most_confident_coarse_matches():
    img0, img1 = _images()
    conf = MatcherConfig(resize_max=None, threshold=0.0, precision="fp32")
    full = Matcher(model=tiny_model(), conf=conf, device="cpu").match(img0, img1)
    capped = Matcher(
        model=tiny_model(), conf=replace(conf, max_matches=3), device="cpu"
    ).match(img0, img1)
    assert len(full["keypoints0"]) > 3 and len(capped["keypoints0"]) == 3
    # the kept keypoints are matches of the full run (same coarse cells)
    full0 = {tuple(k) for k in full["keypoints0"].tolist()}
    assert {tuple(k) for k in capped["keypoints0"].tolist()} <= full0
    with pytest.raises(ValueError, match="max_matches"):
        replace(conf, max_matches=0)


def test_scale_search_matches_across_a_scale_change(shared_data):
    # A real photo against itself at 0.4 of its size. As given, the network does
    # not match across that scale; the try with image 0 shrunk by half does and is
    # kept for having the most epipolar inliers; the other way round, the try
    # with image 1 shrunk (R = 2). Precision: the share of matches within 2 px of
    # where the scaling puts them, in pixels of the small image.
    a = read_image(shared_data / "train_photos" / "test" / "100007.jpg")
    b = cv2.resize(a, None, fx=0.4, fy=0.4, interpolation=cv2.INTER_AREA)
    s = np.array([b.shape[1] / a.shape[1], b.shape[0] / a.shape[0]])

    def precision(out, forward=True):
        big, small = (out[f"keypoints{i}"] for i in ((0, 1) if forward else (1, 0)))
        return float(np.mean(np.linalg.norm((big + 0.5) * s - 0.5 - small, axis=1) < 2))

    conf = MatcherConfig(resize_max=None, precision="fp32")
    plain = Matcher(conf=conf, device="cpu")
    search = Matcher(conf=replace(conf, scale_search=(0.5, 2.0)), device="cpu")
    as_given, searched = plain.match(a, b), search.match(a, b)
    assert precision(as_given) < 0.2
    assert precision(searched) > 0.6
    assert len(searched["keypoints0"]) > 2 * len(as_given["keypoints0"])
    assert precision(search.match(b, a), forward=False) > 0.6
    # keypoints stay in the original pixels of each image
    assert searched["keypoints0"].max(0)[0] <= a.shape[1] - 0.5
    assert search.signature() != plain.signature()
    assert "scale_search" not in plain.signature()  # old caches stay valid
    for bad in ((1.0,), (16.0,), (0.0,)):
        with pytest.raises(ValueError, match="scale_search"):
            replace(conf, scale_search=bad)


def test_turn_search_matches_a_photo_turned_sideways_or_upside_down(shared_data):
    # The network is not rotation invariant: a real photo against its copy turned
    # by 180 degrees gave matches of which under a tenth lie within 3 px of where
    # the turn puts them. With turn_search the try with image 1 turned back is
    # kept (k = 1: its sides swap); the pair of the photo with itself, matched as
    # given, is not tried: 3 turns x 2 searched pairs = 6 images extracted.
    a = read_image(shared_data / "train_photos" / "test" / "100007.jpg")
    h, w = a.shape[:2]

    def precision(out, k):
        x, y = out["keypoints0"].T
        where = {1: (h - 1 - y, x), 2: (w - 1 - x, h - 1 - y)}[k]
        err = np.linalg.norm(np.stack(where, 1) - out["keypoints1"], axis=1)
        return float(np.mean(err < 3))

    conf = MatcherConfig(resize_max=320, precision="fp32")
    plain = Matcher(conf=conf, device="cpu")
    search = Matcher(conf=replace(conf, turn_search=True), device="cpu")
    turned = {k: turn(a, k) for k in (1, 2)}
    assert precision(plain.match(a, turned[2]), 2) < 0.1
    extracted = []
    extract = search._extract_batch
    search._extract_batch = lambda p: extracted.append(len(p)) or extract(p)
    same, *found = search.match_pairs([(a, a), (a, turned[1]), (a, turned[2])])
    assert sum(extracted) == 6
    assert len(same["keypoints0"]) > 500
    # image 1's own grid as given: 481 x 321 pixels at 320 x 214, 40 x 27 cells
    for (k, out), cells in zip(enumerate(found, 1), [(40, 27), (27, 40)], strict=True):
        assert len(out["keypoints0"]) > 500 and precision(out, k) > 0.9
        assert out["overlap_mask1"].shape == cells
    assert "turn_search" in search.signature()
    assert "turn_search" not in plain.signature()  # old caches stay valid
    assert TURN_MIN_INLIERS == UprightConfig().min_inliers  # as --upright search


def test_rectify_matches_across_a_strong_tilt(tilted_photo):
    # A real photo against a copy seen tilted far back (its top edge shrunk to a
    # fifth of the width). As given, few matches and most wrong; the homography
    # of those that fit warps the copy back into the photo's frame, and that try
    # matches nearly everything. Precision: the share within 2 px of where the
    # tilt puts them.
    a, b, H = tilted_photo(0.4, 0.3)
    h, w = a.shape[:2]

    def precision(out):
        err = np.linalg.norm(
            warp_points(out["keypoints0"], H) - out["keypoints1"], axis=1
        )
        return float(np.mean(err < 2))

    # the network's matches (no photo refinement), as the SfM searches see them
    conf = MatcherConfig(resize_max=None, precision="fp32", photo_refine=False)
    plain = Matcher(conf=conf, device="cpu")
    rect = Matcher(conf=replace(conf, rectify=True), device="cpu")
    as_given, rectified = plain.match(a, b), rect.match(a, b)
    assert precision(as_given) < 0.3
    assert precision(rectified) > 0.8
    assert len(rectified["keypoints0"]) > 4 * len(as_given["keypoints0"])
    # keypoints in the pixels of each image; the overlap mask on image 1's grid
    assert (rectified["keypoints1"] >= -0.5).all()
    assert (rectified["keypoints1"] <= [w - 0.5, h - 0.5]).all()
    assert rectified["overlap_mask1"].shape == as_given["overlap_mask1"].shape
    # image 1's mask holds in the warped try: nothing matched in its left half
    mask1 = np.zeros((h, w), bool)
    mask1[:, : w // 2] = True
    masked = rect.match(a, b, None, mask1)
    assert precision(masked) > 0.8
    assert masked["keypoints1"][:, 0].min() > w // 2 - 8
    assert rect.signature() != plain.signature()
    assert "rectify" not in plain.signature()  # old caches stay valid


def test_photo_refine_aligns_the_matches_in_the_images_as_given(tilted_photo):
    # A real photo against a copy tilted back a little: under 30 % of the
    # network's matches (photo_refine False) are within half a pixel of the
    # truth; refined in the images, over 90 %, on the same image-0 keypoints.
    # Errors in pixels of image 1, against where the tilt puts image 0's keypoint.
    a, b, H = tilted_photo(0.12, 0.08)

    def errors(out):
        diff = warp_points(out["keypoints0"], H) - out["keypoints1"]
        return np.linalg.norm(diff, axis=1)

    conf = MatcherConfig(precision="fp32")
    network = Matcher(conf=replace(conf, photo_refine=False), device="cpu")
    refined = Matcher(conf=conf, device="cpu")
    raw, out = network.match(a, b), refined.match(a, b)
    assert np.mean(errors(raw) < 0.5) < 0.4
    assert np.mean(errors(out) < 0.5) > 0.85
    assert np.median(errors(out)) < 0.3 * np.median(errors(raw))
    # the matches not aligned are dropped; the kept ones keep their image-0 points
    n = len(out["keypoints0"])
    assert 0.5 * len(raw["keypoints0"]) < n <= len(raw["keypoints0"])
    assert out["keypoints1"].shape == (n, 2) and out["confidence"].shape == (n,)
    assert out["keypoints1"].dtype == np.float32
    raw0 = {tuple(k) for k in raw["keypoints0"].tolist()}
    assert {tuple(k) for k in out["keypoints0"].tolist()} <= raw0
    assert "photo_refine" in refined.signature()
    assert "photo_refine" not in network.signature()  # the pipelines' caches


def test_scale_search_tries_only_the_pairs_that_need_it(shared_data):
    # In one batch: a photo against itself (its matches fit one geometry: not
    # searched) and against its 0.4 copy (searched). Each try extracts the shrunk
    # images of the searched pairs only: one image per try.
    a = read_image(shared_data / "train_photos" / "test" / "100007.jpg")
    b = cv2.resize(a, None, fx=0.4, fy=0.4, interpolation=cv2.INTER_AREA)
    conf = MatcherConfig(resize_max=None, precision="fp32", scale_search=(0.5, 2.0))
    search = Matcher(conf=conf, device="cpu")
    extracted = []
    extract = search._extract_batch
    search._extract_batch = lambda p: extracted.append(len(p)) or extract(p)
    same, zoomed = search.match_pairs([(a, a), (a, b)])
    assert extracted == [1, 1]
    k0, k1 = same["keypoints0"], same["keypoints1"]
    assert len(k0) > 1000 and np.mean(np.linalg.norm(k0 - k1, axis=1) < 1) > 0.95
    s = np.array([b.shape[1] / a.shape[1], b.shape[0] / a.shape[0]])
    err = np.linalg.norm(
        (zoomed["keypoints0"] + 0.5) * s - 0.5 - zoomed["keypoints1"], axis=1
    )
    assert np.mean(err < 2) > 0.6
    # the rule: fewer than half of the matches, or than 8, are inliers
    ten, hundred = ({"keypoints0": np.zeros((n, 2))} for n in (10, 100))
    assert needs_search(ten, 7) and not needs_search(ten, 8)
    assert needs_search(hundred, 49) and not needs_search(hundred, 50)
    assert needs_search({"keypoints0": np.zeros((0, 2))}, 0)


@pytest.mark.parametrize(
    ("changed", "named"),
    [
        ({"resize_max": -5}, "resize_max -5"),
        ({"resize_max": 0}, "resize_max 0"),
        ({"threshold": 1.5}, "threshold 1.5"),
        ({"threshold": -0.1}, "threshold -0.1"),
        ({"batch_size": 0}, "batch_size 0"),
    ],
)
def test_config_values_that_would_match_nothing_are_refused(changed, named):
    # Unchecked, resize_max -5 shrank every image to one pixel and threshold 1.5
    # kept no match (both silently: zero matches), and batch_size 0 failed in
    # range() deep in match_pairs.
    with pytest.raises(ValueError, match=named):
        replace(MatcherConfig(precision="fp32"), **changed)


@pytest.mark.parametrize(
    ("changed", "named"),
    [
        ({"max_matches": 2.5}, "max_matches 2.5: give a whole number or None"),
        ({"max_matches": "10"}, "max_matches '10': give a whole number"),
        ({"max_matches": True}, "max_matches True: give a whole number"),
        ({"resize_max": 100.5}, "resize_max 100.5: give a whole number"),
        ({"resize_max": "840"}, "resize_max '840': give a whole number"),
        ({"batch_size": 1.5}, "batch_size 1.5: give a whole number"),
        ({"pad_multiple": 0}, "pad_multiple 0: give a multiple of 8"),
        ({"pad_multiple": -8}, "pad_multiple -8: give a multiple of 8"),
        ({"threshold": "0.2"}, "threshold '0.2': give a number or None"),
        ({"threshold": float("nan")}, "threshold nan"),
        ({"scale_search": 0.5}, "scale_search 0.5: give a tuple of relative scales"),
        ({"scale_search": ("a",)}, "scale_search \\('a',\\): give a tuple"),
        ({"scale_search": (0.5, 1.0)}, "scale_search \\[1.0\\]"),
        ({"precision": "fp16"}, "precision 'fp16': use auto, fp32, bf16"),
        ({"preset": "nope"}, "preset 'nope': use paper, small"),
        ({"refine": "no"}, "refine 'no': give True or False"),
        ({"photo_refine": None}, "photo_refine None: give True or False"),
        ({"device": "mps"}, "device 'mps': use auto, cpu or cuda"),
        ({"device": "cuda:x"}, "device 'cuda:x': use auto, cpu or cuda"),
    ],
)
def test_config_values_of_the_wrong_kind_are_refused_when_the_config_is_made(
    changed, named
):
    # Each used to pass MatcherConfig and Matcher and fail, if at all, at match
    # time (max_matches 2.5 and batch_size 1.5 in torch / range(), pad_multiple 0
    # by dividing by zero), or went on with a wrong meaning (refine='no' is
    # truthy), or raised a bare TypeError ('840' < 8) or torch's RuntimeError
    # (mps) from deep inside the model.
    with pytest.raises(ValueError, match=named):
        MatcherConfig(**changed)


def test_a_list_of_scales_is_the_tuple_of_the_same_scales():
    # the signature (the cache key) must not tell [0.5] from (0.5,)
    assert MatcherConfig(scale_search=[0.5, 2]).scale_search == (0.5, 2.0)
    with pytest.raises(ValueError, match="device 'mps': use auto, cpu or cuda"):
        Matcher(device="mps", model=tiny_model())


def test_config_values_at_the_edges_of_their_ranges_match():
    a, b = _images()
    conf = MatcherConfig(resize_max=8, threshold=0.0, batch_size=1, precision="fp32")
    out = Matcher(conf=conf, device="cpu", model=tiny_model()).match(a, b)
    assert out["overlap_mask0"].shape == (1, 1)
    conf = replace(conf, resize_max=64, threshold=1.0)
    Matcher(conf=conf, device="cpu", model=tiny_model()).match(a, b)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a machine without a GPU")
def test_a_device_this_machine_lacks_is_named_in_one_sentence():
    # torch alone says "Torch not compiled with CUDA enabled" (an AssertionError)
    # from deep inside model.to, or lists its device types for a typo.
    for name in ("cuda", "cuda:1"):
        with pytest.raises(ValueError, match=f"device '{name}'.*no CUDA GPU"):
            Matcher(conf=MatcherConfig(device=name), model=tiny_model())
    with pytest.raises(ValueError, match="device 'gpu': use auto, cpu or cuda"):
        Matcher(device="gpu", model=tiny_model())


@pytest.mark.parametrize(
    ("image", "named"),
    [
        (np.zeros((40, 50, 2), np.uint8), r"shape \(40, 50, 2\): give \(H, W\)"),
        (np.zeros((40, 50, 5), np.uint8), r"shape \(40, 50, 5\): give \(H, W\)"),
        (np.zeros((3, 40, 50)), r"\(3, 40, 50\) is channels-first.*moveaxis"),
        (torch.zeros(3, 40, 50), r"channels-first.*image\.permute\(1, 2, 0\)"),
        (
            torch.zeros(1, 3, 40, 50),
            r"is a batch of one image and channels-first; give \(H, W\) or "
            r"\(H, W, C\), e.g. image\[0\]\.permute\(1, 2, 0\)",
        ),
        (None, r"type NoneType \(object\): give a path or an array of numbers"),
        (b"a.jpg", r"type bytes \(\|S5\): give a path or an array"),
        (np.zeros((40, 50), np.complex64), r"type ndarray \(complex64\)"),
        (np.zeros((7, 50), np.uint8), r"shape \(7, 50\).*H and W at least 8"),
    ],
)
def test_inputs_that_are_not_images_are_named_in_one_sentence(image, named):
    # A 2- or 5-channel array used to reach cv2.cvtColor (an OpenCV error of
    # template arguments); None or bytes were read as 'image of shape ()'.
    m = Matcher(conf=MatcherConfig(precision="fp32"), device="cpu", model=tiny_model())
    with pytest.raises(ValueError, match=named):
        m.match(image, _images()[0])


def test_tensors_and_lists_of_pixels_match_as_their_arrays():
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    a, b = _images()
    want = m.match(a, b)
    assert len(want["keypoints0"]) > 0
    as_tensors = torch.from_numpy(a), torch.from_numpy(b).requires_grad_()
    for got in (m.match(*as_tensors), m.match(a, b.tolist())):
        np.testing.assert_array_equal(got["keypoints0"], want["keypoints0"])
        np.testing.assert_array_equal(got["keypoints1"], want["keypoints1"])


def test_torch_layouts_as_advised_and_bfloat16_tensors_match():
    # A bfloat16 tensor (image or mask) raised numpy's "TypeError: Got unsupported
    # ScalarType BFloat16"; the advice for a channels-first tensor,
    # np.moveaxis(image, 0, -1), raised a TypeError of torch's transpose.
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    a, b = _images()
    batch = torch.from_numpy(a).permute(2, 0, 1)[None] / 255.0  # kornia's layout
    want = m.match(a / 255.0, b)
    got = m.match(batch[0].permute(1, 2, 0), b)  # as the error advises
    np.testing.assert_allclose(got["keypoints1"], want["keypoints1"], atol=1e-4)
    mask = np.zeros(b.shape, bool)
    mask[:, 40:] = True
    rounded = torch.from_numpy(b).bfloat16()
    want = m.match(a, rounded.float().numpy(), mask1=mask)
    got = m.match(a, rounded, mask1=torch.from_numpy(mask).bfloat16())
    assert 0 < len(got["keypoints1"]) < len(m.match(a, b)["keypoints1"])
    for key in ("keypoints0", "keypoints1", "confidence"):
        np.testing.assert_array_equal(got[key], want[key])


def test_masks_are_read_as_mask_files_and_nan_or_paths_are_refused():
    # A mask PNG read as colour ((H, W, 3), 0 / 255) was refused, although mask files
    # are read so; a mask of NaN left the image no match unsaid; a mask's path was
    # "mask of shape () (<U5)".
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    a, b = _images()
    mask = np.zeros(b.shape, bool)
    mask[:, 40:] = True
    want = m.match(a, b, mask1=mask)
    assert 0 < len(want["keypoints1"]) < len(m.match(a, b)["keypoints1"])
    colour = np.repeat(mask[..., None].astype(np.uint8) * 255, 3, axis=2)
    got = m.match(a, b, mask1=colour)
    for key in ("keypoints0", "keypoints1", "confidence"):
        np.testing.assert_array_equal(got[key], want[key])
    for bad, named in [
        (np.full(b.shape, np.nan), "the mask has NaN values"),
        ("m.png", "mask m.png is a path; give its pixels"),
    ]:
        with pytest.raises(ValueError, match=named):
            m.match(a, b, mask1=bad)


def test_a_blank_image_gets_no_matches_with_every_key():
    # The network matched a uniform grey image against itself (17 matches with the
    # shipped weights) and against a photo (8), all near the bottom-left border.
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    a, b = _images()
    grey = np.full((60, 90), 128, np.uint8)
    assert len(m.match(a, a)["keypoints0"]) > 0
    for pair in ((grey, grey), (grey, a), (b, np.zeros((40, 40, 3)))):
        outs = m.match(*pair), m.match_features(*map(m.extract, pair))
        for out in outs:
            assert out["keypoints0"].shape == out["keypoints1"].shape == (0, 2)
            assert out["keypoints0"].dtype == out["keypoints1"].dtype == np.float32
            assert out["confidence"].shape == (0,)
            assert out["confidence"].dtype == np.float32
            assert out["overlap_mask0"].dtype == bool
            assert out["overlap_mask0"].ndim == out["overlap_mask1"].ndim == 2


def test_a_pair_in_a_batch_of_other_sizes_matches_as_alone():
    # Batched with images of other sizes, a pair was padded to the largest, which
    # changed its matches (the backbone's cells next to the padding) and put its
    # masks on the largest image's grid ((13, 17) for an image of (8, 11) cells
    # alone). Now a batch holds only pairs of one padded size: the same matches,
    # within float noise of the kernels' batch sizes.
    conf = MatcherConfig(resize_max=None, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    a, b = _images()  # 100 x 130 and 61 x 83
    c = np.ascontiguousarray(a[:61, :83])  # b's size
    pairs = [(b, a), (a, b), (b, c), (b, b[:40, :50]), (c, b)]
    for pair, got in zip(pairs, m.match_pairs(pairs), strict=True):
        alone = m.match(*pair)
        assert len(alone["keypoints0"]) > 10
        for key in ("keypoints0", "overlap_mask0", "overlap_mask1"):  # cells
            np.testing.assert_array_equal(got[key], alone[key])
        for key in ("keypoints1", "confidence"):
            np.testing.assert_allclose(got[key], alone[key], rtol=0, atol=1e-4)
    assert got["overlap_mask1"].shape == (8, 11)  # 61 x 83 pixels: 8 x 11 cells


def test_the_scale_search_batches_only_images_of_one_padded_size():
    # Images of 49 and 56 rows are padded alike (56), their halves (24 and 28
    # rows) are not: the search's tries of the two pairs were one backbone batch
    # padded to 32 rows. Threshold 1 keeps no match, so that both pairs are tried.
    conf = MatcherConfig(resize_max=None, threshold=1.0, scale_search=(0.5,))
    m = Matcher(conf=replace(conf, precision="fp32"), device="cpu", model=tiny_model())
    a, _ = _images()
    batches = []
    batch = m._batch
    m._batch = lambda prepared: batches.append(prepared) or batch(prepared)
    outs = m.match_pairs([(a[:49], a), (a[:56], a)])
    heights = [[p["gray"].shape[0] for p in b] for b in batches]
    assert heights == [[49, 56], [100, 100], [24], [28]]
    for out in outs:  # no match: still arrays of the documented shapes
        assert out["keypoints0"].shape == out["keypoints1"].shape == (0, 2)
        assert out["keypoints1"].dtype == out["confidence"].dtype == np.float32


def test_images_with_nan_or_0_to_255_floats_are_refused():
    # Both used to come back as zero matches (NaN spreads over every cell) or as
    # matches of an input the network was not trained on, with no word why.
    a, b = _images()
    m = Matcher(
        conf=MatcherConfig(resize_max=64, precision="fp32"),
        device="cpu",
        model=tiny_model(),
    )
    with_nan = b.copy()
    with_nan[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        m.match(a, with_nan)
    with pytest.raises(ValueError, match="float64 image has values from 0 to 254"):
        m.match(a.astype(np.float64), b)
    with pytest.raises(ValueError, match="float32 image has values from -0.4998"):
        m.extract(b - 0.5)
    # a red in 0..2 was judged by its gray (at most 0.6) and matched
    red = np.zeros(a.shape, np.float32)
    red[..., 0] = a[..., 0] / 127.0
    with pytest.raises(ValueError, match="float32 image has values from 0 to 2;"):
        m.match(red, b)
    # the same images in [0, 1], uint8 and uint16 match alike
    ref = m.match(a, b)
    for same in (a / 255.0, a.astype(np.uint16) * 257):
        out = m.match(same, b)
        np.testing.assert_allclose(out["keypoints0"], ref["keypoints0"], atol=1e-3)


def test_integer_pixels_of_any_dtype_are_their_grey_levels():
    # Lists of pixels, int64 tensors and int32 arrays (of 8- or 12-bit levels) were
    # refused ("the int64 image has values from 0 to 254 ... divide 0..255 floats
    # by 255"); they match as the uint8 / uint16 arrays of the same levels.
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    a, b = _images()
    twelve = a.astype(np.uint16) * 16  # 12-bit levels
    cases = [
        (a.astype(np.int32), a),
        (a.tolist(), a),
        (twelve.astype(np.int32), twelve),
        (torch.from_numpy(a.astype(np.int64)), a),
    ]
    for image, same in cases:
        got, want = m.match(image, b), m.match(same, b)
        assert len(want["keypoints0"]) > 0
        for key in ("keypoints0", "keypoints1", "confidence"):
            np.testing.assert_array_equal(got[key], want[key])
    wide = a.astype(np.int64)
    for bad, named in ((wide - 1, "from -1 to 253"), (wide * 300, "from 0 to 76200")):
        with pytest.raises(ValueError, match=f"int64 image has values {named}; give"):
            m.match(bad, b)


def test_match_pairs_with_masks_of_another_count_says_so():
    # zip(strict=True) raised "zip() argument 2 is shorter than argument 1"
    a, b = _images()
    m = Matcher(conf=MatcherConfig(precision="fp32"), device="cpu", model=tiny_model())
    with pytest.raises(ValueError, match="1 mask pairs for 2 image pairs"):
        m.match_pairs([(a, b), (b, a)], [(None, None)])
    with pytest.raises(ValueError, match="2 mask pairs for 1 image pairs"):
        m.match_pairs([(a, b)], [(None, None)] * 2)


def test_match_pairs_takes_iterables_of_pairs_and_names_what_is_no_pair():
    # A generator or a zip raised "object of type 'zip' has no len()"; a flat list
    # of images or a pair of three "too many values to unpack (expected 2)".
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    a, b = _images()
    want = m.match_pairs([(a, b), (b, a)])
    mask = np.zeros(b.shape, bool)
    for got in (
        m.match_pairs(zip([a, b], [b, a], strict=True)),
        m.match_pairs((pair for pair in [(a, b), (b, a)]), iter([(None, None)] * 2)),
    ):
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g["keypoints1"], w["keypoints1"])
    for pairs, masks, named in [
        (["a.jpg", "b.jpg"], None, r"^pair 0 is 'a.jpg': give one \(image0, image1\)"),
        ([(a, b), (a, b, a)], None, r"^pair 1 is tuple of 3: give one \(image0, "),
        ([(a, b)], [mask], r"^mask pair 0 is ndarray: give one \(mask0, mask1\)"),
        (5, None, r"^int for the pairs: give a list of one \(image0, image1\)"),
    ]:
        with pytest.raises(ValueError, match=named):
            m.match_pairs(pairs, masks)


def test_match_features_refuses_the_features_of_another_matcher():
    # Same architecture, other weights: the features were matched as if they
    # were this matcher's, giving matches that mean nothing, with no error.
    a, b = _images()
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    other = tiny_model()
    with torch.no_grad():
        next(other.parameters()).mul_(-1.0)
    stranger = Matcher(conf=conf, device="cpu", model=other)
    with pytest.raises(ValueError, match="feats1 were extracted by another matcher"):
        m.match_features(m.extract(a), stranger.extract(b))
    bf16 = Matcher(conf=replace(conf, precision="bf16"), model=tiny_model())
    with pytest.raises(ValueError, match="feats0 .*precision=bf16"):
        m.match_features(bf16.extract(a), m.extract(b))
    # another resize setting of the same matcher is a scale, not another network:
    # it matches, each image's keypoints in its own original pixels
    small = Matcher(conf=replace(conf, resize_max=32), model=tiny_model())
    out = m.match_features(m.extract(a), small.extract(b))
    assert len(out["keypoints0"]) > 0
    assert (out["keypoints1"][:, 0] <= b.shape[1] - 0.5).all()


@pytest.mark.parametrize(
    ("arguments", "named"),
    [
        ({"conf": {"resize_max": 64}}, r"^conf of type dict: give a MatcherConfig, e"),
        ({"weights": ""}, r"^weights '': give None \(the shipped checkpoint\)"),
        ({"weights": 3}, r"^weights 3: give None"),
        ({"model": "oamatcher.pt"}, r"^model of type str: give an OAMatcher"),
    ],
)
def test_matcher_arguments_of_the_wrong_type_are_named(arguments, named):
    # hloc's dict confs raised "'dict' object has no attribute 'preset'", weights=3
    # "expected str, bytes or os.PathLike object, not int", weights="" "checkpoint .
    # is a folder", a model of a str "'str' object has no attribute 'state_dict'".
    with pytest.raises(ValueError, match=named):
        Matcher(device="cpu", **arguments)


def test_match_features_of_what_extract_did_not_give_is_named():
    # images raised "'numpy.ndarray' object has no attribute 'get'", a dict of
    # other keys KeyError: 'fine'
    a, b = _images()
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model())
    fa = m.extract(a)
    for feats0, feats1, named in [
        (a, m.extract(b), "feats0 of type ndarray is no extract"),
        (fa, {"coarse": fa["coarse"]}, r"feats1 of type dict is no extract\(\) output"),
    ]:
        with pytest.raises(ValueError, match=f"^{named}"):
            m.match_features(feats0, feats1)
