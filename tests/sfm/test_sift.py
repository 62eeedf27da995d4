"""The SIFT baseline of the SfM commands sees the pixels the project reads."""

import cv2
import numpy as np

from oamatcher_sfm.sfm.images import scan_images
from oamatcher_sfm.sfm.sift import SiftOptions, sift_database


def _sift(root, database, masks=None):
    infos, _ = scan_images(root, progress=False)
    options = SiftOptions(max_image_size=320, masks=masks)
    return sift_database(root, infos, [("0.png", "1.png")], database, options)


def test_12_bit_photos_in_16_bit_pngs_give_the_keypoints_of_their_8_bit_copies(
    tmp_path, shared_data
):
    # COLMAP's reader scaled 12-bit samples by 65535: a dark image with no
    # keypoint, so `reconstruct --matcher sift` registered no image
    photos = shared_data / "strecha" / "fountain-P11" / "images"
    for kind in ("eight", "twelve"):
        (tmp_path / kind).mkdir()
    for k in range(2):
        bgr = cv2.imread(str(photos / f"000{k}.jpg"))[200:600, 300:900]
        cv2.imwrite(str(tmp_path / "eight" / f"{k}.png"), bgr)
        twelve = (bgr.astype(np.int64) * 4095 // 255).astype(np.uint16)  # 0..4095
        cv2.imwrite(str(tmp_path / "twelve" / f"{k}.png"), twelve)
    eight = _sift(tmp_path / "eight", tmp_path / "eight.db")
    twelve = _sift(tmp_path / "twelve", tmp_path / "twelve.db")
    assert min(len(k) for k in eight.keypoints.values()) > 300
    for name, kpts in eight.keypoints.items():
        np.testing.assert_allclose(twelve.keypoints[name], kpts, atol=0.05)
    pair = ("0.png", "1.png")
    assert len(twelve.matches[pair][0]) == len(eight.matches[pair][0]) > 100
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "eight",
        "eight.db",
        "twelve",
        "twelve.db",
    ]  # no scratch copies left
    (tmp_path / "masks").mkdir()
    for k in range(2):  # the top half ignored (nonzero)
        mask = np.zeros((400, 600), np.uint8)
        mask[:200] = 255
        cv2.imwrite(str(tmp_path / "masks" / f"{k}.png.png"), mask)
    masked = _sift(tmp_path / "twelve", tmp_path / "masked.db", tmp_path / "masks")
    for name, kpts in masked.keypoints.items():
        assert (kpts[:, 1] >= 199.5).all()
        assert len(kpts) == (eight.keypoints[name][:, 1] >= 199.5).sum()
