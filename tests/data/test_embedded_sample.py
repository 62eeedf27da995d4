"""The embedded sample: deterministic, idempotent, a valid COLMAP GT model, and
reconstructable by pycolmap's SIFT pipeline with the ground-truth cameras."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.data import sample as smp
from oamatcher_sfm.errors import DataError


@pytest.fixture(scope="module")
def sample_dir(tmp_path_factory) -> Path:
    return smp.ensure_sample(tmp_path_factory.mktemp("sample") / "s")


def _tree(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_layout_and_metadata(sample_dir):
    names = sorted(p.name for p in (sample_dir / "images").iterdir())
    assert names == [f"{i:03d}.jpg" for i in range(10)]
    assert sorted(p.name for p in (sample_dir / "sparse_gt").iterdir()) == [
        "cameras.txt",
        "frames.txt",
        "images.txt",
        "points3D.txt",
        "rigs.txt",
    ]
    meta = json.loads((sample_dir / "sample.json").read_text())
    assert meta["version"] == smp.SAMPLE_VERSION and meta["config"]["seed"] == 0
    K = np.array(meta["K_opencv"])
    assert meta["colmap_camera"]["params"] == pytest.approx(
        [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
    )
    assert meta["colmap_camera"]["params"][2:] == [320.0, 240.0]  # 640x480 centre
    assert sorted(meta["files"]) == sorted(_tree(sample_dir).keys() - {"sample.json"})


def test_idempotent_and_a_stale_sample_is_regenerated_byte_for_byte(
    sample_dir, tmp_path
):
    dest = tmp_path / "copy"
    shutil.copytree(sample_dir, dest)
    stamps = {p: p.stat().st_mtime_ns for p in dest.rglob("*")}
    assert smp.ensure_sample(dest) == dest
    assert {p: p.stat().st_mtime_ns for p in dest.rglob("*")} == stamps  # untouched
    jpg = dest / "images" / "001.jpg"
    good = jpg.read_bytes()
    jpg.write_bytes(b"truncated")
    assert not smp._is_complete(dest, smp.SampleConfig())  # damaged: would redo
    jpg.write_bytes(good)
    meta = json.loads((dest / "sample.json").read_text())
    meta["generator"] = "0" * 64  # as if an older package had written it
    (dest / "sample.json").write_text(json.dumps(meta))
    smp.ensure_sample(dest)  # renders it all again: same seed, same bytes
    assert _tree(dest) == _tree(sample_dir)
    assert [p.name for p in tmp_path.iterdir()] == ["copy"]  # no temp folder left


def test_refuses_a_foreign_folder(tmp_path):
    (tmp_path / "mine.txt").write_text("user data")
    with pytest.raises(DataError, match="not a sample folder"):
        smp.ensure_sample(tmp_path)
    with pytest.raises(DataError, match="mine.txt"):
        smp.ensure_sample(tmp_path / "mine.txt")
    assert [p.name for p in tmp_path.iterdir()] == ["mine.txt"]
    assert (tmp_path / "mine.txt").read_text() == "user data"


def test_default_dir_respects_xdg_cache_home(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert smp.default_sample_dir() == tmp_path / "oamatcher-sfm" / "sample-v1"
    monkeypatch.delenv("XDG_CACHE_HOME")
    home = Path(os.path.expanduser("~"))
    assert smp.default_sample_dir(3, 2).parent == home / ".cache" / "oamatcher-sfm"


def test_gt_model_reads_in_pycolmap_with_the_rendered_cameras(sample_dir):
    rec = pycolmap.Reconstruction(str(sample_dir / "sparse_gt"))
    assert rec.num_images() == 10 and rec.num_points3D() == 0
    cam = rec.cameras[1]
    assert cam.model == pycolmap.CameraModelId.PINHOLE
    assert (cam.width, cam.height) == (640, 480)
    views = smp.sample_cameras()
    by_name = {im.name: im for im in rec.images.values()}
    for i, (K, T) in enumerate(views):
        im = by_name[f"{i:03d}.jpg"]
        assert np.allclose(cam.calibration_matrix()[:2, 2], K[:2, 2] + 0.5)
        assert np.allclose(im.cam_from_world().matrix(), T[:3], atol=1e-12)
    # A world point projects to the same pixel in COLMAP (+0.5) as in the project.
    K, T = views[4]
    X = np.array([0.3, -0.2, 0.7])
    x = K @ (T[:3, :3] @ X + T[:3, 3])
    colmap_xy = cam.img_from_cam(by_name["004.jpg"].cam_from_world() * X)
    assert np.allclose(colmap_xy, x[:2] / x[2] + 0.5)


@pytest.mark.slow
def test_sift_reconstructs_the_sample_with_the_gt_cameras(sample_dir, tmp_path):
    db = tmp_path / "database.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 2
    cpu = pycolmap.Device.cpu
    pycolmap.extract_features(
        db,
        sample_dir / "images",
        camera_mode=pycolmap.CameraMode.SINGLE,
        extraction_options=extraction,
        device=cpu,
    )
    pycolmap.match_exhaustive(db, device=cpu)
    models = pycolmap.incremental_mapping(db, sample_dir / "images", tmp_path / "sp")
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    assert rec.num_reg_images() == 10
    assert rec.num_points3D() > 2000
    assert rec.compute_mean_reprojection_error() < 0.5
    assert rec.compute_mean_track_length() > 3.5
    gt = pycolmap.Reconstruction(str(sample_dir / "sparse_gt"))
    gt_centres = {im.name: im.projection_center() for im in gt.images.values()}
    names = [im.name for im in rec.images.values()]
    src = np.array([im.projection_center() for im in rec.images.values()])
    dst = np.array([gt_centres[n] for n in names])
    sim = pycolmap.estimate_sim3d(src, dst)
    err = np.linalg.norm(
        (sim.matrix() @ np.c_[src, np.ones(len(src))].T).T - dst, axis=1
    )
    span = np.linalg.norm(dst - dst.mean(0), axis=1).max()
    assert span > 3.0 and err.max() < 0.01  # metres: under 0.3 % of the rig span
    focal = rec.cameras[next(iter(rec.cameras))].params[0]
    assert focal == pytest.approx(gt.cameras[1].params[0], rel=0.01)
