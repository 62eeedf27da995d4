"""Post-mapping helpers on a synthetic pycolmap model (exact projections)."""

import numpy as np
import pycolmap

from oamatcher_sfm.sfm.postmap import observations, predicted_affines, project


def _model():
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = 4
    options.num_points3D = 60
    options.num_points2D_without_point3D = 0
    pycolmap.set_random_seed(0)
    return pycolmap.synthesize_dataset(options)


def test_observations_of_a_synthetic_model_reproject_exactly():
    model = _model()
    obs = observations(model)
    assert len(obs["point"]) == sum(p.track.length() for p in model.points3D.values())
    assert np.median(obs["error"]) < 1e-3


def test_predicted_affines_map_offsets_on_the_plane_facing_the_reference():
    model = _model()
    obs = observations(model)
    ref = np.zeros(len(obs["point"]), np.int64)
    first = {}
    for k, p in enumerate(obs["point"].tolist()):
        ref[k] = first.setdefault(p, k)
    affine = predicted_affines(model, obs, ref)
    np.testing.assert_allclose(
        affine[ref], np.broadcast_to(np.eye(2), affine.shape), atol=1e-9
    )
    # A point a little to the side on the plane through X facing the reference
    # camera: its offsets in both views are related by the predicted map.
    rot = model.images[int(obs["image"][ref[0]])].cam_from_world().rotation.matrix()
    other = np.flatnonzero(
        (obs["point"] == obs["point"][0]) & (ref != np.arange(len(ref)))
    )
    k = other[0]
    centre = model.images[int(obs["image"][0])].projection_center()
    step = 2e-3 * np.linalg.norm(obs["xyz"][0] - centre) * (rot[0] + 0.5 * rot[1])
    x = np.stack([obs["xyz"][0], obs["xyz"][0] + step])
    d_ref = np.diff(project(model, np.repeat(obs["image"][0], 2), x), axis=0)[0]
    d_k = np.diff(project(model, np.repeat(obs["image"][k], 2), x), axis=0)[0]
    np.testing.assert_allclose(affine[k] @ d_ref, d_k, rtol=0.02, atol=0.02)


def test_known_intrinsics_stay_through_the_bundle_adjustment(tmp_path):
    import cv2

    from oamatcher_sfm.io.align import RefineConfig
    from oamatcher_sfm.sfm.postmap import PostMapConfig, refine_model

    paths = {}
    for image in _model().images.values():
        camera = image.camera
        paths[image.name] = tmp_path / image.name
        blank = np.zeros((camera.height, camera.width), np.uint8)
        cv2.imwrite(str(paths[image.name]), blank)
    for known in (False, True):
        model = _model()
        (camera,) = model.cameras.values()
        given = camera.params.copy()
        given[camera.focal_length_idxs()] *= 1.05  # off the truth: BA would move it
        camera.params = given
        refine_model(model, paths, RefineConfig(), PostMapConfig(True), not known)
        after = next(iter(model.cameras.values())).params
        assert np.array_equal(after, given) == known, (given, after)


def test_refined_observations_reach_the_database_and_features(tmp_path):
    # COLMAP's point_triangulator and image_registrator (and hloc) read the keypoints
    # of database.db / features.h5 beside sparse/0: they must be the refined ones.
    import shutil

    import pycolmap

    from oamatcher_sfm.data.sample import ensure_sample
    from oamatcher_sfm.io import colmap_db, h5
    from oamatcher_sfm.sfm.postmap import PostMapConfig
    from oamatcher_sfm.sfm.reconstruct import ReconstructConfig, reconstruct

    sample = ensure_sample(tmp_path / "cache" / "oamatcher-sfm" / "sample-v1")
    images = tmp_path / "images"
    images.mkdir()
    for k in range(3):
        shutil.copy(sample / "images" / f"00{k}.jpg", images / f"{k}.jpg")
    out = tmp_path / "run"
    conf = ReconstructConfig(
        matcher="sift", postmap=PostMapConfig(enabled=True), progress=False
    )
    summary = reconstruct(images, out, conf)
    assert summary["registered"] == 3 and sum(summary["post_mapping"]["moved"]) > 100
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    for image_id, image in model.images.items():
        xy = np.array([p.xy for p in image.points2D])
        stored = colmap_db.read_keypoints(out / "database.db", image_id)
        np.testing.assert_allclose(stored, xy - 0.5, atol=1e-4)
        np.testing.assert_allclose(
            h5.read_features(out / "features.h5", image.name)[0], xy - 0.5, atol=1e-4
        )
    # COLMAP's triangulator on the two files keeps the refined positions
    again = pycolmap.triangulate_points(
        pycolmap.Reconstruction(str(out / "sparse" / "0")),
        str(out / "database.db"),
        str(images),
        str(tmp_path / "tri"),
    )
    for image_id, image in again.images.items():
        xy = np.array([p.xy for p in image.points2D])
        before = np.array([p.xy for p in model.images[image_id].points2D])
        np.testing.assert_allclose(xy, before, atol=1e-4)
