"""Model folders as written: the space a model takes, checked before COLMAP's
writers run (they say nothing of a full disk)."""

import shutil
from collections import namedtuple

import pycolmap
import pytest

from oamatcher_sfm.errors import DiskFullError
from oamatcher_sfm.io.colmap_model import model_bytes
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
