"""model.png and pairs.png on pycolmap's synthetic scene: what is drawn where."""

import cv2
import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.sfm import plots
from oamatcher_sfm.sfm.plots import PlotConfig


@pytest.fixture()
def scene(tmp_path):
    """6 images, exhaustive synthetic matches in a database, one image unregistered."""
    pycolmap.set_random_seed(5)
    opts = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=6, num_points3D=200
    )
    opts.inlier_match_ratio = 0.7  # tentative matches outnumber the inliers
    db_path = tmp_path / "database.db"
    with pycolmap.Database.open(str(db_path)) as db:
        rec = pycolmap.synthesize_dataset(opts, db)
        ids, geoms = db.read_two_view_geometries()
        assert len(ids) == 15
    for point in rec.points3D.values():
        point.color = np.array([0, 255, 0], np.uint8)  # pure green, easy to find
    names = sorted(im.name for im in rec.images.values())
    return rec, db_path, names


def test_scene_axes_follow_a_rotation_of_the_world(scene):
    rec, _, _ = scene
    axes = plots.scene_axes(rec)
    assert np.allclose(axes @ axes.T, np.eye(3), atol=1e-9)
    up = -np.mean(
        [
            rec.images[i].cam_from_world().rotation.matrix()[1]
            for i in rec.reg_image_ids()
        ],
        axis=0,
    )
    assert axes[2] @ up / np.linalg.norm(up) > 0.999
    rot = pycolmap.Rotation3d(
        np.array([0.3, -0.2, 0.5, 0.8]) / np.linalg.norm([0.3, -0.2, 0.5, 0.8])
    )
    rec.transform(pycolmap.Sim3d(2.0, rot, np.array([1.0, 2.0, 3.0])))
    turned = plots.scene_axes(rec)
    assert np.allclose(turned[2], rot.matrix() @ axes[2], atol=1e-6)


def test_model_png_draws_points_and_cameras_where_they_are(scene, tmp_path):
    rec, db_path, names = scene
    paths = plots.write_pictures(tmp_path, rec, db_path, names)
    assert [p.name for p in paths] == ["pairs.png", "model.png"]
    img = cv2.imread(str(tmp_path / "model.png"))
    conf = PlotConfig()
    assert img.shape == (40 + conf.view_size, 2 * conf.view_size + 2, 3)
    green = (img[..., 1] == 255) & (img[..., 0] == 0) & (img[..., 2] == 0)
    left, right = green[40:, : conf.view_size], green[40:, conf.view_size + 2 :]
    assert left.sum() > 300 and right.sum() > 300  # the points, in both views
    # Each camera centre is drawn in the camera colour at its projection.
    right_ax, forward, up = plots.scene_axes(rec)
    top = np.stack([right_ax, forward])
    view = plots._View(top, plots._points(rec)[0], plots._centres(rec), conf.view_size)
    for i in rec.reg_image_ids():
        x, y = np.round(view(rec.images[i].projection_center())[0]).astype(int)
        patch = img[40 + y - 2 : 40 + y + 3, x - 2 : x + 3].reshape(-1, 3)
        assert any(np.abs(patch.astype(int) - plots.CAMERA).sum(1) < 60)


def test_pairs_png_marks_inliers_and_unregistered(scene, tmp_path):
    rec, db_path, names = scene
    missing = names[2]
    rec.deregister_frame(rec.images[_id(rec, missing)].frame_id)
    tentative, verified = plots.pair_counts(db_path)
    assert len(tentative) == len(verified) == 15
    assert all(verified[p] < tentative[p] for p in verified)
    plots.write_pictures(tmp_path, rec, db_path, names)
    img = cv2.imread(str(tmp_path / "pairs.png"))
    cell, pad = 640 // 6 if 640 // 6 < 44 else 44, 40

    def colour(r, c):
        return tuple(int(v) for v in img[pad + r * cell + 5, pad + c * cell + 5])

    assert colour(2, 2) == plots.NOT_REGISTERED and colour(0, 0) == plots.REGISTERED
    lo, top = plots.count_scale([*tentative.values(), *verified.values()])
    assert (lo, top) == (26, 260)  # a decade below the largest count
    count = verified[(names[0], names[1])]
    assert colour(0, 1) == plots._colour(count, lo, top)  # above: verified inliers
    assert colour(1, 0) == plots._colour(tentative[(names[0], names[1])], lo, top)


def test_no_model_still_draws_the_pairs(scene, tmp_path):
    _, db_path, names = scene
    paths = plots.write_pictures(tmp_path, None, db_path, names)
    assert [p.name for p in paths] == ["pairs.png"]
    assert not (tmp_path / "model.png").exists()


def _id(rec, name):
    return next(i for i, im in rec.images.items() if im.name == name)
