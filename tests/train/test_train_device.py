"""pipelines/train_device.sh on the CPU with its tiny configuration, on data made
by pipelines/train_device_data.py (photos + a reconstructed scene, resized)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.model.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def _data(shared_data, colmap_scene, dest: Path) -> Path:
    photos = dest / "src_photos"
    for sub in ("train", "val"):  # a few photos keep the copy small
        (photos / sub).mkdir(parents=True)
        for p in sorted((shared_data / "train_photos" / sub).glob("*.jpg"))[:3]:
            (photos / sub / p.name).write_bytes(p.read_bytes())
    scenes = dest / "src_scenes"
    scenes.mkdir()
    (scenes / "sample").symlink_to(colmap_scene)
    cmd = [sys.executable, str(ROOT / "pipelines" / "train_device_data.py"),
           str(dest / "data"), "--photos", str(photos), "--scenes", str(scenes),
           "--max-side", "320"]  # fmt: skip
    subprocess.run(cmd, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return dest / "data"


def test_device_data_rescales_the_model(shared_data, colmap_scene, tmp_path):
    data = _data(shared_data, colmap_scene, tmp_path)
    small = pycolmap.Reconstruction(str(data / "scenes" / "sample" / "sparse" / "0"))
    full = pycolmap.Reconstruction(str(colmap_scene / "sparse" / "0"))
    cam_s, cam_f = next(iter(small.cameras.values())), next(iter(full.cameras.values()))
    assert (cam_s.width, cam_s.height) == (320, 240)
    assert np.isclose(cam_s.focal_length, cam_f.focal_length / 2)
    im_s, im_f = small.images[1], full.images[1]
    assert np.allclose(im_s.points2D[0].xy, im_f.points2D[0].xy / 2)
    assert small.num_points3D() == full.num_points3D()


def test_train_device_tiny_run(shared_data, colmap_scene, tmp_path):
    data = _data(shared_data, colmap_scene, tmp_path)
    out = tmp_path / "out"
    env = {**os.environ, "TRAIN_DEVICE_TINY": "1", "PYTHON": sys.executable}
    script = ROOT / "pipelines" / "train_device.sh"
    proc = subprocess.run(
        ["bash", str(script), str(data), str(out)],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    _, meta = load_checkpoint(out / "model.pt")
    assert meta["extra"]["step"] == 2
    cfg = json.loads(meta["extra"]["train_config"])
    assert cfg["data"]["kind"] == "homography+synthetic+colmap"
    assert cfg["data"]["scale"] == [0.25, 4.0]
    assert (out / "train.log").read_text() and (out / "val.jsonl").is_file()


def test_device_data_keeps_the_stored_frame_of_an_exif_photo(pipeline_script, tmp_path):
    # the model describes the stored pixels; the copy, written without a tag,
    # must hold them, not the EXIF-turned image squeezed into the camera's size
    import importlib.util

    import cv2

    spec = importlib.util.spec_from_file_location(
        "exif_jpeg", ROOT / "tests" / "sfm" / "exif_jpeg.py"
    )
    exif_jpeg = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(exif_jpeg)
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=2, num_points3D=50,
        camera_width=64, camera_height=48, camera_params=[80.0, 32.0, 24.0, 0.0],
    )  # fmt: skip
    rec = pycolmap.synthesize_dataset(options)
    scene = tmp_path / "scene"
    (scene / "sparse" / "0").mkdir(parents=True)
    (scene / "images").mkdir()
    stored = np.zeros((48, 64, 3), np.uint8)
    stored[:, :32] = 255  # left half white, as stored
    for image in rec.images.values():
        image.name = image.name.replace(".png", ".jpg")
        exif_jpeg.write_jpeg_with_exif(scene / "images" / image.name, stored, 6)
    rec.write(str(scene / "sparse" / "0"))
    copy = pipeline_script("train_device_data").copy_scene
    assert copy(scene, tmp_path / "out", 32) == 2
    name = next(iter(rec.images.values())).name
    small = cv2.imread(str(tmp_path / "out" / "images" / name), cv2.IMREAD_GRAYSCALE)
    assert small.shape == (24, 32)
    assert small[:, :14].min() > 200 and small[:, 18:].max() < 50
