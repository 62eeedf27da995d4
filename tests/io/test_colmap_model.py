"""Model folders as written: the space a model takes, checked before COLMAP's
writers run (they say nothing of a full disk)."""

import shutil
from collections import namedtuple

import pycolmap
import pytest

from oamatcher_sfm.errors import DataError, DiskFullError
from oamatcher_sfm.io.colmap_model import model_bytes, read_model
from oamatcher_sfm.sfm import mapping


def _model() -> pycolmap.Reconstruction:
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_points3D = 2000
    return pycolmap.synthesize_dataset(options)


def test_model_bytes_is_what_the_binary_files_and_ply_take(tmp_path):
    model = _model()
    mapping.write_models([model], tmp_path / "sparse", tmp_path / "points.ply")
    written = sum(p.stat().st_size for p in tmp_path.rglob("*") if p.is_file())
    assert written <= model_bytes(model) <= 1.05 * written


def test_a_disk_that_cannot_hold_the_models_stops_before_them(tmp_path, monkeypatch):
    # on a 40 MB tmpfs with 5 KB left, write_binary and export_PLY left empty
    # files and no error; the run went on
    usage = namedtuple("usage", "total used free")(2**30, 2**30 - 2**20, 2**20)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage)
    sparse = tmp_path / "sparse"
    with pytest.raises(DiskFullError, match=f"disk is full: {sparse / '0'} could"):
        mapping.write_models([_model()], sparse, tmp_path / "points.ply")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("ext", ["bin", "txt"])
def test_a_model_of_poses_without_its_points3d_file_reads_with_no_point(tmp_path, ext):
    # COLMAP's known-poses recipe has people write cameras and images and an
    # empty points3D file; without it pycolmap said 'rigs, cameras, frames,
    # images, points3D files do not exist', and triangulate --reference stopped
    model = _model()
    folder = tmp_path / ext
    folder.mkdir()
    write = model.write_binary if ext == "bin" else model.write_text
    write(str(folder))
    (folder / f"points3D.{ext}").unlink()
    for name in ("rigs", "frames"):  # absent from models of older COLMAP versions
        (folder / f"{name}.{ext}").unlink()
    read = read_model(folder)
    assert read.num_reg_images() == model.num_reg_images() > 0
    assert read.num_points3D() == 0
    for image_id, image in read.images.items():
        assert image.num_points2D() == model.images[image_id].num_points2D()
        assert not any(p.has_point3D() for p in image.points2D)
        assert image.cam_from_world().matrix() == pytest.approx(
            model.images[image_id].cam_from_world().matrix()
        )
    kept = sorted(p.name for p in folder.iterdir())
    assert kept == [f"cameras.{ext}", f"images.{ext}"]  # the folder as it was
    (folder / f"images.{ext}").unlink()  # cameras alone: not a model to read
    with pytest.raises(DataError, match=f"cannot read the COLMAP model in {folder}"):
        read_model(folder)
