"""The SIFT baseline of the SfM commands sees the pixels the project reads."""

import json
import os
import shutil
import tempfile
from collections import namedtuple
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.cli import main
from oamatcher_sfm.errors import DiskFullError
from oamatcher_sfm.io.h5 import MIN_FREE_BYTES
from oamatcher_sfm.sfm.images import scan_images
from oamatcher_sfm.sfm.output import LOCK_NAME, STAGING_NAME
from oamatcher_sfm.sfm.sift import (
    FEATURE_BYTES,
    LOG_BYTES,
    SiftOptions,
    features_bytes,
    sift_database,
)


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


def _crops(shared_data, folder, count=2):
    photos = shared_data / "strecha" / "fountain-P11" / "images"
    folder.mkdir()
    for k in range(count):
        bgr = cv2.imread(str(photos / f"000{k}.jpg"))[200:600, 300:900]
        cv2.imwrite(str(folder / f"{k}.png"), bgr)
    return folder


def _disk(monkeypatch, free):
    """`shutil.disk_usage` of a 1 GiB disk with `free()` bytes free."""
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(
        shutil, "disk_usage", lambda path: usage(2**30, 2**30 - free(), free())
    )


def _keypoints(database):
    with pycolmap.Database.open(str(database)) as db:
        return db.num_keypoints(), db.num_matches()


def test_a_disk_without_room_for_the_features_stops_before_colmap_writes(
    tmp_path, shared_data, monkeypatch
):
    # SQLite's full disk in COLMAP's extraction thread aborted the process
    # (rc 134: no sentence, the run's lock and staging left behind)
    root = _crops(shared_data, tmp_path / "photos")
    _disk(monkeypatch, lambda: MIN_FREE_BYTES + 2**20)
    database = tmp_path / "database.db"
    with pytest.raises(DiskFullError, match=f"disk is full: {database} could not"):
        _sift(root, database)
    assert _keypoints(database) == (0, 0)


def test_a_disk_filled_while_extracting_stops_before_the_matches(
    tmp_path, shared_data, monkeypatch
):
    root = _crops(shared_data, tmp_path / "photos")
    extract = pycolmap.extract_features
    calls = []

    def counted(*args, **kwargs):
        calls.append(kwargs["image_names"])
        return extract(*args, **kwargs)

    monkeypatch.setattr(pycolmap, "extract_features", counted)
    _disk(monkeypatch, lambda: 2**29 if not calls else MIN_FREE_BYTES + 2**20)
    database = tmp_path / "database.db"
    with pytest.raises(DiskFullError, match=f"disk is full: {database} could not"):
        _sift(root, database)
    keypoints, matches = _keypoints(database)
    assert calls == [["0.png", "1.png"]] and keypoints > 600 and matches == 0


def test_the_room_asked_for_holds_the_photo_with_the_most_features(shared_data):
    # 13144 SIFT features at COLMAP's max_num_features 8192: two orientations
    # at some keypoints
    photo = "51091044_3486849416.jpg"
    root = shared_data / "sfm" / "sacre_coeur" / "images"
    infos, _ = scan_images(root, [photo], progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        database = Path(tmp) / "database.db"
        sift_database(root, infos, [], database)
        keypoints = _keypoints(database)[0]
        written = os.path.getsize(database)
    assert keypoints > 8192
    options = pycolmap.FeatureExtractionOptions()
    assert keypoints * FEATURE_BYTES < written < 1.05 * keypoints * FEATURE_BYTES
    assert written < features_bytes(0, options) - LOG_BYTES < 1.3 * written


def test_a_full_disk_at_the_sift_features_is_one_sentence_and_no_lock(
    tmp_path, shared_data, monkeypatch, capsys
):
    root = _crops(shared_data, tmp_path / "photos")
    _disk(monkeypatch, lambda: MIN_FREE_BYTES + 2**20)
    out = tmp_path / "run"
    argv = ["reconstruct", "--images", str(root), "--output", str(out)]
    assert main([*argv, "--matcher", "sift", "--no-progress"]) == 2
    said = f"the disk is full: {out / 'database.db'} could not be written"
    assert capsys.readouterr().err.startswith(f"error: {said}")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stopped"] == {"stage": "match", "reason": summary["error"]}
    assert not (out / LOCK_NAME).exists() and not (out / STAGING_NAME).exists()


def test_a_full_disk_at_the_gray_copies_names_the_output(
    tmp_path, shared_data, monkeypatch, capsys
):
    # 'the disk is full: OUTPUT/tmpbwe112yd/1.png could not be written': the
    # scratch folder of the 8-bit copies, gone when the run stops
    import errno

    root = _crops(shared_data, tmp_path / "photos")
    for path in root.iterdir():  # 16-bit copies, as a camera's 12-bit data
        cv2.imwrite(str(path), cv2.imread(str(path)).astype(np.uint16) * 16)
    write = Path.write_bytes

    def full_at_copies(path, data):
        if path.parent.name.startswith("tmp"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return write(path, data)

    monkeypatch.setattr(Path, "write_bytes", full_at_copies)
    out = tmp_path / "run"
    argv = ["reconstruct", "--images", str(root), "--output", str(out)]
    assert main([*argv, "--matcher", "sift", "--no-progress"]) == 2
    said = f"error: the disk is full: {out} could not be written (what was there"
    assert capsys.readouterr().err.startswith(said)
    assert sorted(p.name for p in out.iterdir() if p.name.startswith("tmp")) == []
