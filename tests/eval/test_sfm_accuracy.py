"""SfM accuracy against the Strecha GT model, on a transformed, perturbed copy."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.eval.sfm_accuracy import (
    SfmAccuracyConfig,
    align_centres,
    compare_to_ground_truth,
    main,
)


def test_pycolmap_alignment_recovers_a_similarity_despite_an_outlier():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(10, 3))
    R = pycolmap.Rotation3d(
        np.array([0.2, -0.1, 0.3, 0.9]) / np.linalg.norm([0.2, -0.1, 0.3, 0.9])
    ).matrix()
    dst = 3.0 * src @ R.T + np.array([1.0, -2.0, 0.5])
    dst[4] += 10.0
    sim, inliers = align_centres(src, dst, 0.01, SfmAccuracyConfig())
    assert sim.scale == pytest.approx(3.0)
    np.testing.assert_allclose(sim.rotation.matrix(), R, atol=1e-9)
    np.testing.assert_allclose(sim.translation, [1.0, -2.0, 0.5], atol=1e-9)
    assert inliers.tolist() == [k != 4 for k in range(10)]


def perturbed_copy(gt_path):
    """GT in another frame (scale 2.5), one image unregistered, one centre moved."""
    rec = pycolmap.Reconstruction(str(gt_path))
    q = np.array([0.1, 0.2, 0.3, 0.9])
    rec.transform(
        pycolmap.Sim3d(
            2.5, pycolmap.Rotation3d(q / np.linalg.norm(q)), np.array([1.0, 2.0, 3.0])
        )
    )
    names = {im.name: im for im in rec.images.values()}
    rec.deregister_frame(names["0010.jpg"].frame_id)
    frame = rec.frames[names["0003.jpg"].frame_id]
    pose = frame.rig_from_world
    frame.rig_from_world = pycolmap.Rigid3d(
        pose.rotation, pose.translation + np.array([5.0, 0.0, 0.0])
    )
    return rec


def test_compare_to_ground_truth_on_strecha(shared_data):
    gt = shared_data / "strecha" / "fountain-P11" / "sparse_gt"
    result = compare_to_ground_truth(perturbed_copy(gt), gt)
    assert result["num_gt_images"] == 11 and result["num_registered"] == 10
    assert result["registered_fraction"] == pytest.approx(10 / 11)
    assert result["missing"] == ["0010.jpg"]
    assert result["aligned"] and result["num_aligned_inliers"] == 9
    assert result["scale"] == pytest.approx(1 / 2.5)
    per = result["per_image"]
    assert not per["0003.jpg"]["alignment_inlier"]
    # The moved centre is 5 rec units = 2 GT units off; the others are exact.
    assert per["0003.jpg"]["center_error"] == pytest.approx(2.0, rel=1e-6)
    assert per["0000.jpg"]["center_error"] < 1e-6
    assert result["rotation_error_max"] < 1e-4
    # Unregistered images count as failures in the fractions.
    assert result["center<0.01extent"] == pytest.approx(9 / 11)
    # The GT against itself: everything exact.
    same = compare_to_ground_truth(gt, gt)
    assert same["registered_fraction"] == 1.0 and same["center_error_max"] < 1e-9


def test_script_and_errors(shared_data, tmp_path, capsys):
    gt = shared_data / "strecha" / "Herz-Jesus-P8" / "sparse_gt"
    assert main([str(gt), str(gt), "--output", str(tmp_path / "r.json")]) == 0
    assert '"registered_fraction": 1.0' in capsys.readouterr().out
    assert (tmp_path / "r.json").exists()
    with pytest.raises(DataError, match="no COLMAP model in .*nothing"):
        compare_to_ground_truth(tmp_path / "nothing", gt)


def test_a_reconstruct_output_is_compared_by_its_largest_model(
    shared_data, tmp_path, capsys
):
    """As export, localize and triangulate take it: REC may be the run folder."""
    gt = shared_data / "strecha" / "fountain-P11" / "sparse_gt"
    run = tmp_path / "run"
    perturbed_copy(gt).write(str(_mkdir(run / "sparse" / "0")))
    pycolmap.Reconstruction(str(gt)).write(str(_mkdir(run / "sparse" / "1")))
    (run / "summary.json").write_text('{"images_dir": "/x/images"}')
    assert main([str(run), str(gt)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"] == str(run / "sparse" / "0")
    assert out["other_models_not_compared"] == [str(run / "sparse" / "1")]
    assert out["num_registered"] == 10 and out["num_aligned_inliers"] == 9


def _mkdir(path):
    path.mkdir(parents=True)
    return path


def test_an_existing_output_is_kept_without_overwrite(shared_data, tmp_path, capsys):
    gt = shared_data / "strecha" / "Herz-Jesus-P8" / "sparse_gt"
    out = tmp_path / "r.json"
    out.write_text("earlier result\n")
    assert main([str(gt), str(gt), "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--output {out} already exists; pass --overwrite" in err
    assert out.read_text() == "earlier result\n"
    assert main([str(gt), str(gt), "--output", str(out), "--overwrite"]) == 0
    assert json.loads(out.read_text())["registered_fraction"] == 1.0
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no partial file
    assert main([str(gt), str(gt), "--output", str(tmp_path)]) == 2
    assert "is a folder; pass the path of a file" in capsys.readouterr().err
