import cv2
import numpy as np
import pycolmap

from oamatcher_sfm.io.images import read_image
from oamatcher_sfm.sfm.images import list_image_files, scan_images


def test_image_kinds_read_alike_by_us_and_colmap(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "sub").mkdir()
    cv2.imwrite(str(tmp_path / "g16.png"), rng.integers(0, 65535, (30, 40), np.uint16))
    cv2.imwrite(str(tmp_path / "gray.jpg"), rng.integers(0, 255, (50, 20), np.uint8))
    cv2.imwrite(
        str(tmp_path / "sub" / "rgba.png"), rng.integers(0, 255, (25, 35, 4), np.uint8)
    )
    (tmp_path / ".hidden.jpg").write_bytes(b"")
    (tmp_path / "readme.md").write_text("x")
    names, skipped = list_image_files(tmp_path)
    assert names == ["g16.png", "gray.jpg", "sub/rgba.png"]
    assert list(skipped) == ["readme.md"]
    infos, skipped = scan_images(tmp_path, progress=False)
    assert [i.name for i in infos] == names and [i.folder for i in infos] == [
        "",
        "",
        "sub",
    ]
    for info in infos:
        up = read_image(info.path)
        bitmap = pycolmap.Bitmap.read(str(info.path), False)
        assert up.shape == (info.height, info.width, 3) and up.dtype == np.uint8
        assert (bitmap.width, bitmap.height) == (info.width, info.height)
        assert info.orientation == 1 and info.focal is None
