"""pipelines/train_device.sh on the CPU with its tiny configuration, on data made
by pipelines/train_device_data.py (photos + a reconstructed scene, resized)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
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


# Stands in for the trainer: like it, it writes its last lines (the checkpoint's
# report) after the signal, and exits 130 once they are out.
FAKE_TRAINER = """import pathlib, signal, sys, time
out = pathlib.Path(sys.argv[sys.argv.index("--out") + 1])
stop = []
for sig in (signal.SIGINT, signal.SIGTERM):
    signal.signal(sig, lambda *_: stop.append(1))
print("started", flush=True)
while not stop:
    time.sleep(0.01)
time.sleep(0.3)  # the checkpoint being written
print("saved at step 3", flush=True)
(out / "saved").touch()
sys.exit(130)
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_the_process_group_lets_the_run_save(tmp_path, sig):
    # Ctrl-C in a terminal, or a scheduler's SIGTERM, reaches tee as well: the
    # trainer's writes after it must not meet a closed pipe
    (tmp_path / "data" / "photos").mkdir(parents=True)
    fake = tmp_path / "python"
    fake.write_text(f"#!{sys.executable}\n{FAKE_TRAINER}")
    fake.chmod(0o755)
    out = tmp_path / "out"
    script = ROOT / "pipelines" / "train_device.sh"
    proc = subprocess.Popen(
        ["bash", str(script), str(tmp_path / "data"), str(out)],
        env={**os.environ, "PYTHON": str(fake)}, start_new_session=True,
    )  # fmt: skip
    log = out / "train.log"
    deadline = time.time() + 30
    while "started" not in (log.read_text() if log.is_file() else ""):
        assert time.time() < deadline and proc.poll() is None
        time.sleep(0.02)
    os.killpg(proc.pid, sig)
    assert proc.wait(timeout=30) == 130
    assert (out / "saved").is_file()
    assert log.read_text().splitlines() == ["started", "saved at step 3"]


def test_a_rerun_keeps_the_log_of_the_run_it_resumes(tmp_path):
    (tmp_path / "data" / "photos").mkdir(parents=True)
    fake = tmp_path / "python"
    fake.write_text(f"#!{sys.executable}\nimport sys\nprint('step', len(sys.argv))\n")
    fake.chmod(0o755)
    out = tmp_path / "out"
    cmd = ["bash", str(ROOT / "pipelines" / "train_device.sh"), str(tmp_path / "data")]
    for _ in range(2):
        env = {**os.environ, "PYTHON": str(fake)}
        subprocess.run([*cmd, str(out)], env=env, check=True, capture_output=True)
    lines = (out / "train.log").read_text().splitlines()
    assert len(lines) == 2 and lines[0] == lines[1] and lines[0].startswith("step ")
