"""`oamatcher-sfm reconstruct` end to end on the embedded sample (SIFT baseline:
the untrained network cannot reconstruct), and `triangulate` on its GT poses."""

import contextlib
import io
import json

import h5py
import pycolmap
import pytest

from oamatcher_sfm.cli import main
from oamatcher_sfm.data.sample import ensure_sample
from oamatcher_sfm.eval.sfm_accuracy import compare_to_ground_truth


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    ensure_sample(root / "oamatcher-sfm" / "sample-v1")
    return root


def test_reconstruct_sample_outputs_and_accuracy(cache, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache))
    sample = cache / "oamatcher-sfm" / "sample-v1"
    out = tmp_path / "run"
    args = ["reconstruct", "--output", str(out), "--matcher", "sift", "--no-progress"]
    assert main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["finished"] and s["images_found"] == 10 and s["registered"] == 10
    assert s["pairs"] == 24  # the sample's default: sequential, window 3
    assert s["points3D"] > 1000 and s["mean_track_length"] > 3.0
    assert s["mean_reprojection_error"] < 1.0
    assert set(s["time_s"]) >= {"read_images", "match", "verify", "mapping"}
    with pycolmap.Database.open(str(out / "database.db")) as db:
        assert db.num_images() == 10 and db.num_verified_image_pairs() > 20
    with h5py.File(out / "features.h5") as f:
        assert set(f["000.jpg"]) == {"keypoints", "scores", "image_size"}
        assert list(f["000.jpg"]["image_size"][()]) == [640, 480]
    with h5py.File(out / "matches.h5") as f:
        assert set(f["000.jpg/001.jpg"]) == {"matches0", "matching_scores0"}
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert model.num_reg_images() == 10
    assert (out / "points.ply").stat().st_size > 10_000
    acc = compare_to_ground_truth(model, sample / "sparse_gt")
    assert acc["center_error_rel_median"] < 0.01
    # The summary of a sample run carries the same comparison.
    assert s["ground_truth"]["num_registered"] == 10
    assert s["ground_truth"]["center_error_median"] == pytest.approx(
        acc["center_error_median"], rel=1e-6
    )
    assert acc["rotation_error_median"] < 0.5
    # A finished run is never replaced without --overwrite.
    capsys.readouterr()
    assert main(args) == 2
    assert "already holds a finished run" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--mapper", "global"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["registered"] >= 9 and s["config"]["mapper"]["mapper"] == "global"


def test_sample_without_checkpoint_says_what_to_do(cache, tmp_path, monkeypatch):
    from oamatcher_sfm import matcher

    # An installation whose shipped checkpoint went missing.
    monkeypatch.setattr(matcher, "DEFAULT_WEIGHTS", tmp_path / "gone.pt")
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache))
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(["reconstruct", "--output", str(tmp_path / "o"), "--no-progress"])
    assert rc == 2 and "default checkpoint" in err.getvalue()
    assert "--weights PATH.pt" in err.getvalue()


@pytest.mark.slow
def test_triangulate_on_known_poses(cache, tmp_path):
    sample = cache / "oamatcher-sfm" / "sample-v1"
    out = tmp_path / "tri"
    args = ["triangulate", "--reference", str(sample / "sparse_gt"), "--images",
            str(sample / "images"), "--output", str(out), "--matcher", "sift",
            "--pairs", "sequential", "--window", "2", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["registered"] == 10 and s["points3D"] > 1000
    assert s["mean_reprojection_error"] < 1.0
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    gt = pycolmap.Reconstruction(str(sample / "sparse_gt"))
    for image_id, image in gt.images.items():  # poses kept as given
        diff = model.images[image_id].cam_from_world().matrix() - (
            image.cam_from_world().matrix()
        )
        assert abs(diff).max() < 1e-9
