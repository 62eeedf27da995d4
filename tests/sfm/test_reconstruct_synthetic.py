"""Merge -> database -> verification -> mapping on pycolmap's synthetic scene.

The dense matcher is replaced by what one returns: exact points in image0 and
noisy sub-pixel points in image1, plus outliers; the rest is the real pipeline.
"""

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.io.colmap_db import CameraConfig
from oamatcher_sfm.io.geometry import from_colmap
from oamatcher_sfm.sfm import mapping
from oamatcher_sfm.sfm.images import ImageInfo
from oamatcher_sfm.sfm.mapping import MapperConfig
from oamatcher_sfm.sfm.merge import merge_matches, track_statistics
from oamatcher_sfm.sfm.pairs import pairs_exhaustive
from oamatcher_sfm.sfm.reconstruct import write_database


def _synthetic(seed=2):
    pycolmap.set_random_seed(seed)
    opts = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=7, num_points3D=300
    )
    opts.num_points2D_without_point3D = 0
    return pycolmap.synthesize_dataset(opts)


def _dense_raw(gt, names, noise=0.3, outliers=0.1, seed=0):
    rng = np.random.default_rng(seed)
    by_name = {im.name: im for im in gt.images.values()}
    obs = {}
    for name in names:
        im = by_name[name]
        obs[name] = {
            p.point3D_id: from_colmap(np.asarray(p.xy))
            for p in im.points2D
            if p.has_point3D()
        }
    for a, b in pairs_exhaustive(names):
        common = sorted(set(obs[a]) & set(obs[b]))
        k0 = np.array([obs[a][p] for p in common])
        k1 = np.array([obs[b][p] for p in common]) + rng.normal(
            0, noise, (len(common), 2)
        )
        n_out = int(outliers * len(common))
        k1[:n_out] = rng.uniform(0, 700, (n_out, 2))
        yield a, b, k0, k1, rng.uniform(0.3, 1.0, len(common)).astype(np.float32)


def _centre_error(model, gt):
    sim = pycolmap.align_reconstructions_via_proj_centers(model, gt, 1.0)
    assert sim is not None
    model.transform(sim)
    gt_c = {im.name: im.projection_center() for im in gt.images.values()}
    err = [
        np.linalg.norm(im.projection_center() - gt_c[im.name])
        for im in model.images.values()
        if im.has_pose
    ]
    scene = np.linalg.norm(np.ptp(np.array(list(gt_c.values())), axis=0))
    return max(err) / scene


@pytest.mark.parametrize("mapper", ["incremental", "global"])
def test_synthetic_reconstruction(tmp_path, mapper):
    gt = _synthetic()
    names = sorted(im.name for im in gt.images.values())
    cam = next(iter(gt.cameras.values()))
    infos = [ImageInfo(n, Path(n), cam.width, cam.height) for n in names]
    merged = merge_matches(_dense_raw(gt, names))
    stats = track_statistics(merged)
    assert stats["histogram"].get(7, 0) >= 250  # long tracks survive the merge
    db = tmp_path / "database.db"
    write_database(merged, infos, db, CameraConfig(mode="single"))
    conf = MapperConfig(mapper=mapper, num_threads=1)
    assert mapping.verify(db, conf) == 21
    models = mapping.run_mapper(db, tmp_path, conf, tmp_path / "scratch")
    paths = mapping.write_models(models, tmp_path / "sparse", tmp_path / "points.ply")
    s = mapping.model_statistics(models[0])
    assert s["registered"] == 7 and s["points3D"] >= 250
    assert s["mean_track_length"] > 5.0 and s["mean_reprojection_error"] < 1.0
    assert _centre_error(models[0], gt) < 0.01
    assert pycolmap.Reconstruction(str(paths[0])).num_reg_images() == 7
    assert (tmp_path / "points.ply").stat().st_size > 1000


def _odd_database(tmp_path, noise=0.3, outliers=0.1):
    """The synthetic scene under names with spaces, `#` and accents."""
    gt = _synthetic()
    names = sorted(im.name for im in gt.images.values())
    odd = {n: f"dir {k % 2}/a b #{k} é.jpg" for k, n in enumerate(names)}
    cam = next(iter(gt.cameras.values()))
    infos = [ImageInfo(odd[n], Path(n), cam.width, cam.height) for n in names]
    raw = [
        (odd[a], odd[b], k0, k1, s)
        for a, b, k0, k1, s in _dense_raw(gt, names, noise, outliers)
    ]
    db = tmp_path / "database.db"
    write_database(merge_matches(iter(raw)), infos, db, CameraConfig(mode="single"))
    return db, sorted(odd.values())


def test_names_with_spaces_reach_a_model(tmp_path):
    db, names = _odd_database(tmp_path)
    conf = MapperConfig(num_threads=1)
    assert mapping.verify(db, conf) == 21
    models = mapping.run_mapper(db, tmp_path, conf, tmp_path / "scratch")
    assert sorted(im.name for im in models[0].images.values()) == names
    assert models[0].num_reg_images() == 7


def _inliers(db):
    with pycolmap.Database.open(str(db)) as d:
        _, geometries = d.read_two_view_geometries()
    return [np.asarray(g.inlier_matches).copy() for g in geometries]


def test_verification_repeats_with_the_seed(tmp_path):
    db, _ = _odd_database(tmp_path, noise=3.0, outliers=0.6)
    conf = MapperConfig(num_threads=1, seed=0)
    mapping.verify(db, conf)
    first = _inliers(db)
    mapping.verify(db, conf)  # earlier results are replaced, not kept
    second = _inliers(db)
    assert len(first) == 21
    assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))


def _poses(model):
    return {
        im.name: np.r_[
            im.cam_from_world().rotation.quat, im.cam_from_world().translation
        ]
        for im in model.images.values()
        if im.has_pose
    }


def test_a_reconstruction_repeats_with_the_default_settings(tmp_path):
    # Verification runs on every core (each pair's RANSAC is seeded); the mapper's
    # bundle adjustment on one thread, as more make Ceres sum in whatever order
    # its threads finish (a real collection registered 9 or 10 of 10 images run
    # to run that way).
    conf = MapperConfig()
    assert conf.num_threads == -1 and conf.mapper_threads == 1
    db, _ = _odd_database(tmp_path, noise=2.0, outliers=0.4)
    runs = []
    for k in range(2):
        mapping.verify(db, conf)
        models = mapping.run_mapper(db, tmp_path, conf, tmp_path / f"scratch{k}")
        runs.append(models[0])
    first, second = (_poses(m) for m in runs)
    assert len(first) == 7 and first.keys() == second.keys()
    assert all(np.array_equal(first[n], second[n]) for n in first)
    points = [sorted(tuple(p.xyz) for p in m.points3D.values()) for m in runs]
    assert len(points[0]) >= 200 and points[0] == points[1]


def test_the_smallest_model_follows_the_number_of_images():
    conf = MapperConfig(num_threads=1)
    assert mapping.min_model_size(conf, 2) == 2
    assert mapping.min_model_size(conf, 10) == 3
    assert mapping.min_model_size(MapperConfig(min_model_size=5), 2) == 5


def test_known_camera_params_of_one_size_are_refused_before_matching(tmp_path):
    import cv2

    from oamatcher_sfm.errors import DataError
    from oamatcher_sfm.sfm.reconstruct import ReconstructConfig, reconstruct

    class Exploding:
        def signature(self):
            return "exploding"

        def match(self, image0, image1):
            raise AssertionError("matched before the cameras were checked")

    rng = np.random.default_rng(0)
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "a.png"), rng.integers(0, 255, (480, 640), np.uint8))
    cv2.imwrite(str(images / "b.png"), rng.integers(0, 255, (240, 320), np.uint8))
    camera = CameraConfig(model="PINHOLE", params="500,500,320,240")
    conf = ReconstructConfig(camera=camera, progress=False)
    with pytest.raises(DataError, match="are of 2 sizes"):
        reconstruct(images, tmp_path / "out", conf, matcher=Exploding())
    assert not (tmp_path / "out" / "raw_matches.h5").exists()


def test_odd_api_configs_are_one_sentence_before_the_folder_is_made(tmp_path):
    from dataclasses import replace

    from oamatcher_sfm.errors import DataError
    from oamatcher_sfm.sfm.reconstruct import ReconstructConfig, reconstruct

    base = ReconstructConfig(weights="random", progress=False)
    for conf, text in [
        (replace(base, max_matches=0), "max_matches 0: give None or at least 1"),
        (replace(base, max_matches=-5), "max_matches -5: give None or at least 1"),
        (
            replace(base, mapper=MapperConfig(min_num_matches=0)),
            "min_num_matches of 1 or more .* got 0 and 4.0",
        ),
        (
            replace(base, mapper=MapperConfig(ransac_max_error=0.0)),
            "ransac_max_error above 0, got 15 and 0.0",
        ),
    ]:
        with pytest.raises(DataError, match=text):
            reconstruct(tmp_path, tmp_path / "out", conf)
        assert not (tmp_path / "out").exists()
