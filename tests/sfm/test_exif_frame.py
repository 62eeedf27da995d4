"""Keypoints live in the frame COLMAP reads, also for EXIF-rotated photos.

Image B is stored rotated (pixels = np.rot90(upright)) with EXIF orientation 6, so
viewers, our reader and the matcher see it upright, while COLMAP reads the stored
pixels. The database must hold B's camera and keypoints in the stored frame.
"""

import cv2
import numpy as np
import pycolmap
from exif_jpeg import write_jpeg_with_exif

from oamatcher_sfm.baselines import SiftMatcher
from oamatcher_sfm.io import colmap_db, h5
from oamatcher_sfm.io.colmap_db import CameraConfig
from oamatcher_sfm.io.images import read_image
from oamatcher_sfm.sfm.images import scan_images
from oamatcher_sfm.sfm.match import MatchConfig, match_pairs
from oamatcher_sfm.sfm.merge import merge_matches
from oamatcher_sfm.sfm.reconstruct import write_database

SHIFT = (24, 16)  # B upright (u, v) shows A at (u + 24, v + 16)


def _canvas(seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (75, 100, 3)).astype(np.uint8)
    return cv2.resize(noise, (400, 300), interpolation=cv2.INTER_CUBIC)


def test_rotated_image_keypoints_are_in_the_stored_frame(tmp_path):
    canvas = _canvas()
    a = canvas[:240, :320]
    b_up = canvas[SHIFT[1] : SHIFT[1] + 240, SHIFT[0] : SHIFT[0] + 320]
    b_raw = np.ascontiguousarray(np.rot90(b_up, 1))  # stored 240 wide, 320 high
    root = tmp_path / "images"
    root.mkdir()
    cv2.imwrite(str(root / "a.png"), a[..., ::-1])
    write_jpeg_with_exif(root / "b.jpg", b_raw, orientation=6, focal_35mm=35)
    assert read_image(root / "b.jpg").shape == (240, 320, 3)  # upright for matching
    bitmap = pycolmap.Bitmap.read(str(root / "b.jpg"), True)
    assert (bitmap.width, bitmap.height) == (240, 320)  # COLMAP: stored pixels

    infos, skipped = scan_images(root, progress=False)
    assert skipped == {} and [i.orientation for i in infos] == [1, 6]
    by_name = {i.name: i for i in infos}
    raw = tmp_path / "raw.h5"
    match_pairs(
        SiftMatcher(), by_name, [("a.png", "b.jpg")], raw, MatchConfig(progress=False)
    )
    merged = merge_matches(h5.iter_raw(raw))
    db = tmp_path / "database.db"
    ids = write_database(merged, infos, db, CameraConfig(mode="per_image"))

    with pycolmap.Database.open(str(db)) as d:
        cams = {c.camera_id: c for c in d.read_all_cameras()}
        cam_b = cams[d.read_image_with_name("b.jpg").camera_id]
    assert (cam_b.width, cam_b.height) == (240, 320)
    assert cam_b.has_prior_focal_length  # from the EXIF 35 mm focal length
    ka = colmap_db.read_keypoints(db, ids["a.png"])
    kb = colmap_db.read_keypoints(db, ids["b.jpg"])
    m = colmap_db.read_matches(db, ids["a.png"], ids["b.jpg"])
    assert len(m) > 100
    # Stored pixel (c, r) of B is upright (u, v) = (319 - r, c), by np.rot90's
    # definition: out[r, c] = in[c, W - 1 - r].
    xr, yr = kb[m[:, 1], 0], kb[m[:, 1], 1]
    expect_a = np.stack([319 - yr + SHIFT[0], xr + SHIFT[1]], 1)
    err = np.linalg.norm(ka[m[:, 0]] - expect_a, axis=1)
    assert np.median(err) < 0.5 and np.mean(err < 2.0) > 0.9
    # The stored-frame pixels under B's keypoints are the A pixels they match.
    stored = bitmap.to_array().astype(float)
    xi, yi = np.round(xr).astype(int), np.round(yr).astype(int)
    ai = np.round(ka[m[:, 0]]).astype(int)
    diff = np.abs(stored[yi, xi] - a[ai[:, 1], ai[:, 0]].astype(float)).mean()
    assert diff < 20  # a wrong frame gives the ~85 of unrelated texture
