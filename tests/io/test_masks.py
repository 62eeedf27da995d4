"""User masks: the 1/8-cell rule, the EXIF frame, the file errors, and the matchers
(OAMatcher and SIFT) that must not start a match on a masked cell."""

import cv2
import numpy as np
import pytest
import torch

from oamatcher_sfm.baselines import SiftMatcher
from oamatcher_sfm.errors import DataError
from oamatcher_sfm.io.images import read_image
from oamatcher_sfm.io.masks import (
    colmap_masks,
    ignored_cells,
    read_mask,
    read_upright_mask,
    to_upright,
)
from oamatcher_sfm.matcher import Matcher, MatcherConfig
from tests.sfm.exif_jpeg import write_jpeg_with_exif
from tests.test_matcher import tiny_model


def test_cell_is_ignored_when_half_or_more_is_masked():
    ignore = np.zeros((16, 32), bool)
    ignore[:, :12] = True  # cell 0 fully, cell 1 half (4 of 8 columns)
    ignore[:, 16:19] = True  # cell 2: 3 of 8 columns
    cells = ignored_cells(ignore, (16, 32), (2, 4))
    assert cells.tolist() == [[True, True, False, False]] * 2
    # At half resolution the fraction is that of the original pixels.
    big = np.kron(ignore, np.ones((2, 2), bool))
    assert (ignored_cells(big, (16, 32), (2, 4)) == cells).all()
    # Padding cells (beyond the image) are never "masked" by the user.
    assert ignored_cells(ignore, (16, 32), (3, 5))[2].sum() == 0


@pytest.mark.parametrize("orientation", range(1, 9))
def test_mask_follows_the_exif_rotation_of_its_image(tmp_path, orientation):
    raw = np.zeros((48, 64, 3), np.uint8)
    raw[4:20, 8:40] = 255  # an off-centre block: every flip/turn moves it
    path = write_jpeg_with_exif(tmp_path / "a.jpg", raw, orientation)
    upright = read_image(path)[..., 0] > 127
    assert (to_upright(raw[..., 0] > 127, orientation) == upright).all()


def _write(path, array):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), array)


def test_mask_files_missing_misnamed_and_wrong_size(tmp_path):
    masks = tmp_path / "masks"
    kept_corner = np.full((6, 8), 255, np.uint8)
    kept_corner[5, 7] = 0
    _write(masks / "sub" / "a.jpg.png", kept_corner)
    assert read_mask(masks, "sub/a.jpg", (8, 6)).sum() == 47
    with pytest.raises(
        DataError, match=r"no mask for image b.jpg: expected .*b.jpg.png"
    ):
        read_mask(masks, "b.jpg", (8, 6))
    _write(masks / "c.png", np.zeros((6, 8), np.uint8))
    with pytest.raises(DataError, match=r"found .*c.png: name it c.jpg.png"):
        read_mask(masks, "c.jpg", (8, 6))
    with pytest.raises(DataError, match=r"is 8x6 but image sub/a.jpg is 6x8"):
        read_mask(masks, "sub/a.jpg", (6, 8))
    # COLMAP's copy means the opposite: 0 = ignore.
    out = colmap_masks(masks, ["sub/a.jpg"], {"sub/a.jpg": (8, 6)}, tmp_path / "cm")
    assert (cv2.imread(str(out / "sub" / "a.jpg.png"), 0) == 255 - kept_corner).all()
    rgb = np.zeros((6, 8, 3), np.uint8)
    rgb[0, 0, 2] = 1  # any nonzero channel counts
    _write(masks / "d.jpg.png", rgb)
    got = read_upright_mask(masks, "d.jpg", (8, 6), 1)
    assert got.sum() == 1 and got[0, 0]


def test_a_mask_that_ignores_every_pixel_is_refused(tmp_path):
    # COLMAP's "keep everything" mask (all white) read in this convention
    masks = tmp_path / "masks"
    _write(masks / "a.jpg.png", np.full((6, 8), 255, np.uint8))
    with pytest.raises(DataError) as err:
        read_mask(masks, "a.jpg", (8, 6))
    assert str(err.value) == (
        f"mask {masks / 'a.jpg.png'} of image a.jpg ignores every pixel (here "
        "nonzero = ignore, the opposite of COLMAP's black = ignore); invert it "
        "(255 - mask) or leave the image out with --image-list"
    )


def _textured(seed, shape=(96, 128)):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (shape[0] // 4, shape[1] // 4, 3), dtype=np.uint8)
    return cv2.resize(small, shape[::-1], interpolation=cv2.INTER_CUBIC)


def test_matcher_starts_no_match_in_masked_cells():
    conf = MatcherConfig(resize_max=64, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model(refine=False))
    a, b = _textured(0), _textured(1)
    free = m.match(a, b)
    assert (free["keypoints0"][:, 0] < 64).any()  # left half matched without a mask
    mask = np.zeros(a.shape[:2], bool)
    mask[:, :64] = True  # left half of image0 (stored 128 wide, matched at 64)
    out = m.match(a, b, mask0=mask)
    assert len(out["keypoints0"]) > 0 and (out["keypoints0"][:, 0] > 64).all()
    via_features = m.match_features(m.extract(a, mask=mask), m.extract(b))
    assert np.allclose(via_features["keypoints0"], out["keypoints0"])
    mask1 = np.zeros(b.shape[:2], bool)
    mask1[48:] = True  # bottom half of image1: no coarse cell there
    out1 = m.match(a, b, mask1=mask1)
    assert len(out1["keypoints1"]) > 0
    assert (out1["keypoints1"][:, 1] < 48 + 8).all()  # fine offsets stay near
    with pytest.raises(ValueError, match="mask of shape"):
        m.match(a, b, mask0=mask[:10])


def test_a_mask_of_0_and_255_a_tensor_or_a_list_ignores_the_cells_of_its_bools():
    # A 0 / 255 mask (as cv2.imread gives a mask file) was averaged as numbers:
    # every cell with one masked pixel of 64 was ignored (here the cell of the
    # lone pixel too); a tensor or a list failed with AttributeError ('astype').
    conf = MatcherConfig(resize_max=None, threshold=0.0, precision="fp32")
    m = Matcher(conf=conf, device="cpu", model=tiny_model(refine=False))
    a = _textured(0, (64, 64))
    mask = np.zeros((64, 64), bool)
    mask[:, :20] = True  # cells of columns 0, 1 whole, of column 2 half (4 of 8)
    mask[40, 40] = True  # one pixel of one cell
    want = m.extract(a, mask=mask)["mask"]
    assert (~want[0]).sum() == 16 + 8  # columns 0, 1 and 2: column 2 at 0.5
    for same in (mask.astype(np.uint8) * 255, torch.from_numpy(mask), mask.tolist()):
        assert torch.equal(m.extract(a, mask=same)["mask"], want)
    with pytest.raises(ValueError, match=r"mask of shape \(64, 10\) \(bool\).*"):
        m.extract(a, mask=mask[:, :10])


def test_sift_drops_keypoints_on_masked_pixels():
    a = _textured(2, (240, 320))
    sift = SiftMatcher()
    full = sift.extract(a)
    mask = np.zeros(a.shape[:2], bool)
    mask[:, 160:] = True
    kept = sift.extract(a, mask)
    assert (full.keypoints[:, 0] > 160).sum() > 20
    assert len(kept.keypoints) > 20 and (kept.keypoints[:, 0] <= 160).all()
