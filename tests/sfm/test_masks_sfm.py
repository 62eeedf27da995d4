"""--masks in the pipeline: matching keeps masked stored pixels free of matches (EXIF
rotated images included), the cache knows the masks, bad masks are one line."""

from dataclasses import replace

import cv2
import numpy as np
import pytest
from exif_jpeg import write_jpeg_with_exif

from oamatcher_sfm.cli import main
from oamatcher_sfm.matcher import Matcher, MatcherConfig
from oamatcher_sfm.model.config import (
    BackboneConfig,
    MatchingConfig,
    OAMatcherConfig,
    TransformerConfig,
)
from oamatcher_sfm.model.oamatcher import OAMatcher
from oamatcher_sfm.sfm import h5
from oamatcher_sfm.sfm.images import scan_images
from oamatcher_sfm.sfm.match import MatchConfig, match_pairs


def _tiny_matcher():
    import torch

    torch.manual_seed(0)
    model = OAMatcher(
        OAMatcherConfig(
            backbone=BackboneConfig(initial_dim=16, block_dims=(16, 24, 32)),
            transformer=TransformerConfig(nhead=2),
            matching=MatchingConfig(refine=False),
        )
    )
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    return Matcher(conf=conf, device="cpu", model=model)


def _texture(seed, w=128, h=96):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (h // 4, w // 4, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


@pytest.fixture()
def folder(tmp_path):
    images, masks = tmp_path / "images", tmp_path / "masks"
    images.mkdir()
    masks.mkdir()
    # a.jpg is stored 96 wide x 128 high with EXIF orientation 6 (upright 128x96).
    write_jpeg_with_exif(images / "a.jpg", _texture(0, 96, 128), 6)
    cv2.imwrite(str(images / "b.png"), _texture(1))
    mask_a = np.zeros((128, 96), np.uint8)
    mask_a[:64] = 255  # the top half of the stored pixels
    cv2.imwrite(str(masks / "a.jpg.png"), mask_a)
    cv2.imwrite(str(masks / "b.png.png"), np.zeros((96, 128), np.uint8))
    return images, masks


def test_no_match_on_masked_stored_pixels(folder, tmp_path):
    images, masks = folder
    infos, skipped = scan_images(images, progress=False)
    assert not skipped and infos[0].orientation == 6
    by_name = {i.name: i for i in infos}
    matcher = _tiny_matcher()
    free = tmp_path / "free.h5"
    match_pairs(
        matcher, by_name, [("a.jpg", "b.png")], free, MatchConfig(progress=False)
    )
    k0 = next(iter(h5.iter_raw(free, [("a.jpg", "b.png")])))[2]
    assert (k0[:, 1] < 64).sum() >= 2  # stored frame: matches in the top half
    raw = tmp_path / "masked.h5"
    conf = MatchConfig(masks=masks)
    match_pairs(
        matcher, by_name, [("a.jpg", "b.png")], raw, replace(conf, progress=False)
    )
    k0 = next(iter(h5.iter_raw(raw, [("a.jpg", "b.png")])))[2]
    assert len(k0) >= 2 and (k0[:, 1] > 64 - 4).all()
    # The cache is keyed on the masks: the unmasked pair is matched again.
    again = match_pairs(
        matcher, by_name, [("a.jpg", "b.png")], free, replace(conf, progress=False)
    )
    assert (again.matched, again.skipped) == (1, 0)
    k0 = next(iter(h5.iter_raw(free, [("a.jpg", "b.png")])))[2]
    assert (k0[:, 1] > 64 - 4).all()


def test_missing_mask_is_one_line_naming_the_image(folder, tmp_path, capsys):
    images, masks = folder
    (masks / "b.png.png").unlink()
    for matcher in ("sift", "oamatcher"):
        rc = main(
            [
                "reconstruct", "--images", str(images), "--output",
                str(tmp_path / matcher), "--masks", str(masks), "--matcher", matcher,
                "--weights", "random", "--no-progress",
            ]
        )  # fmt: skip
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1
        assert "no mask for image b.png: expected" in err and "b.png.png" in err


def test_a_mask_of_colmaps_convention_is_refused_not_left_unregistered(
    folder, tmp_path, capsys
):
    images, masks = folder
    cv2.imwrite(str(masks / "b.png.png"), np.full((96, 128), 255, np.uint8))
    for matcher in ("sift", "oamatcher"):
        out = tmp_path / matcher
        args = ["--images", images, "--output", out, "--masks", masks]
        args += ["--matcher", matcher, "--weights", "random", "--no-progress"]
        rc = main(["reconstruct", *map(str, args)])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1
        assert f"mask {masks / 'b.png.png'} of image b.png ignores every pixel" in err
        assert "opposite of COLMAP's black = ignore" in err
        assert not (out / "sparse").exists()
