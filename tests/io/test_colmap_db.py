import os
from dataclasses import dataclass

import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.errors import DataError, DiskFullError
from oamatcher_sfm.io import colmap_db
from oamatcher_sfm.io.colmap_db import CameraConfig


@dataclass(frozen=True)
class Img:
    name: str
    width: int
    height: int
    focal: float | None = None

    @property
    def folder(self) -> str:
        return self.name.rpartition("/")[0]


IMAGES = [
    Img("a/1.jpg", 640, 480, 500.0),
    Img("a/2.jpg", 640, 480, 500.0),
    Img("b/3.jpg", 480, 640),
]


def test_database_round_trip_through_pycolmap(tmp_path):
    path = tmp_path / "database.db"
    ids = colmap_db.create_database(path, IMAGES, CameraConfig(mode="auto"))
    kpts = {
        "a/1.jpg": np.array([[0.0, 0.0], [639.0, 479.0], [10.25, 20.75]]),
        "a/2.jpg": np.array([[5.0, 6.0], [7.0, 8.0]]),
        "b/3.jpg": np.zeros((0, 2)),
    }
    colmap_db.write_keypoints(path, ids, kpts)
    n = colmap_db.write_matches(
        path, ids, [("a/1.jpg", "a/2.jpg", np.array([[0, 1], [2, 0]]))]
    )
    assert n == 1
    with pycolmap.Database.open(str(path)) as db:
        counts = (db.num_images(), db.num_cameras(), db.num_frames(), db.num_rigs())
        assert counts == (3, 2, 3, 2)
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        images = {i.name: i for i in db.read_all_images()}
        cam1 = cams[images["a/1.jpg"].camera_id]
        assert images["a/2.jpg"].camera_id == cam1.camera_id
        assert (cam1.width, cam1.height, cam1.model_name) == (640, 480, "SIMPLE_RADIAL")
        assert cam1.focal_length == 500.0 and cam1.has_prior_focal_length
        cam3 = cams[images["b/3.jpg"].camera_id]
        assert cam3.focal_length == pytest.approx(1.2 * 640)
        assert not cam3.has_prior_focal_length
        # COLMAP sees the corner convention: the centre of pixel (0, 0) is 0.5.
        raw = db.read_keypoints(ids["a/1.jpg"])[:, :2]
        np.testing.assert_allclose(raw, kpts["a/1.jpg"] + 0.5)
        m = db.read_matches(ids["a/1.jpg"], ids["a/2.jpg"])
        np.testing.assert_array_equal(m, [[0, 1], [2, 0]])
    back = colmap_db.read_keypoints(path, ids["a/1.jpg"])
    np.testing.assert_allclose(back, kpts["a/1.jpg"], atol=1e-4)
    assert colmap_db.read_image_ids(path) == ids


def test_camera_modes(tmp_path):
    for mode, cams in (("single", None), ("per_folder", 2), ("per_image", 3)):
        path = tmp_path / f"{mode}.db"
        if cams is None:
            with pytest.raises(DataError, match="same size"):
                colmap_db.create_database(path, IMAGES, CameraConfig(mode=mode))
            continue
        colmap_db.create_database(path, IMAGES, CameraConfig(mode=mode))
        with pycolmap.Database.open(str(path)) as db:
            assert db.num_cameras() == cams
    ids = colmap_db.create_database(
        tmp_path / "s.db", IMAGES[:2], CameraConfig(mode="single")
    )
    assert len(ids) == 2
    with pytest.raises(DataError, match="already exists"):
        colmap_db.create_database(tmp_path / "s.db", IMAGES[:2])


def test_database_from_model_keeps_ids(tmp_path):
    pycolmap.set_random_seed(1)
    opts = pycolmap.SyntheticDatasetOptions(num_frames_per_rig=3, num_rigs=1)
    rec = pycolmap.synthesize_dataset(opts)
    ids = colmap_db.create_database_from_model(tmp_path / "m.db", rec)
    assert ids == {im.name: im_id for im_id, im in rec.images.items()}
    with pycolmap.Database.open(str(tmp_path / "m.db")) as db:
        for cam in db.read_all_cameras():
            np.testing.assert_allclose(cam.params, rec.cameras[cam.camera_id].params)


def test_known_camera_params(tmp_path):
    conf = CameraConfig(mode="single", model="PINHOLE", params="500,501,320.5,240.25")
    colmap_db.create_database(tmp_path / "k.db", IMAGES[:2], conf)
    with pycolmap.Database.open(str(tmp_path / "k.db")) as db:
        (cam,) = db.read_all_cameras()
    np.testing.assert_allclose(cam.params, [500, 501, 320.5, 240.25])
    assert cam.has_prior_focal_length
    # too few, not finite (the mapper then made no model), a negative focal
    for params in ["1,2", "500,500,nan,240", "-500,500,320,240"]:
        with pytest.raises(DataError, match="4 comma-separated numbers for PINHOLE"):
            colmap_db.create_database(
                tmp_path / "bad.db",
                IMAGES[:1],
                CameraConfig(model="PINHOLE", params=params),
            )
        # nothing half-written left: the next try (same path) is not refused
        assert list(tmp_path.glob("bad.db*")) == []
    ids = colmap_db.create_database(tmp_path / "bad.db", IMAGES[:1])
    assert colmap_db.read_image_ids(tmp_path / "bad.db") == ids == {"a/1.jpg": 1}


def test_known_camera_params_need_images_of_one_size(tmp_path):
    # One principal point (320, 240) fits the 640x480 images; kept fixed, it would
    # sit at the corner of a 320x240 one.
    images = [*IMAGES[:2], Img("a/small.jpg", 320, 240)]
    conf = CameraConfig(model="PINHOLE", params="500,500,320,240")
    with pytest.raises(DataError, match=r"are of 2 sizes \(640x480, 320x240\)"):
        colmap_db.create_database(tmp_path / "mixed.db", images, conf)
    assert not (tmp_path / "mixed.db").exists()
    ids = colmap_db.create_database(tmp_path / "one.db", IMAGES[:2], conf)
    assert len(ids) == 2


def test_a_focal_prior_must_be_positive():
    # a negative prior made cameras of negative focal length, which COLMAP took
    for prior in (-1.0, 0.0, float("nan")):
        with pytest.raises(DataError, match="must be a positive factor"):
            colmap_db.check_camera_config(CameraConfig(focal_prior=prior))
    colmap_db.check_camera_config(CameraConfig(focal_prior=0.8))


def _without_first_frame(rec: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """The model less its first frame: its ids start at 2, as a subset of a
    model's images (a fresh database counts from 1)."""
    sub = pycolmap.Reconstruction()
    for camera in rec.cameras.values():
        sub.add_camera(camera)
    for rig in rec.rigs.values():
        sub.add_rig(rig)
    for frame_id in sorted(rec.frames)[1:]:
        frame = pycolmap.Frame()
        frame.frame_id, frame.rig_id = frame_id, rec.frames[frame_id].rig_id
        frame.rig_from_world = rec.frames[frame_id].rig_from_world
        for data_id in rec.frames[frame_id].data_ids:
            frame.add_data_id(data_id)
        sub.add_frame(frame)
    for image_id, image in rec.images.items():
        if image.frame_id in sub.frames:
            kept = pycolmap.Image(image.name, camera_id=image.camera_id)
            kept.image_id, kept.frame_id = image_id, image.frame_id
            sub.add_image(kept)
    for frame_id in sub.frames:
        sub.register_frame(frame_id)
    return sub


@pytest.mark.parametrize(
    ("rigs", "cameras", "subset"),
    [(1, 2, False), (2, 1, False), (1, 1, True)],
    ids=["rig-of-two-cameras", "two-rigs", "subset-of-a-model"],
)
def test_point_triangulator_takes_the_database_of_a_model(
    tmp_path, rigs, cameras, subset
):
    # triangulate's path: a database from the reference, the model's own
    # observations as keypoints and matches, verified, then COLMAP's point
    # triangulator with the poses fixed. It refused the database when its rigs
    # or frames were numbered otherwise than the model's.
    from oamatcher_sfm.io.geometry import from_colmap
    from oamatcher_sfm.sfm import mapping

    pycolmap.set_random_seed(1)
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=rigs, num_cameras_per_rig=cameras, num_frames_per_rig=4
    )
    options.num_points3D, options.num_points2D_without_point3D = 60, 0
    full = pycolmap.synthesize_dataset(options)
    ref = _without_first_frame(full) if subset else full
    db = tmp_path / "database.db"
    ids = colmap_db.create_database_from_model(db, ref)
    assert ids == {im.name: im_id for im_id, im in ref.images.items()}
    observed = {im.name: im.points2D for im in full.images.values() if im.name in ids}
    colmap_db.write_keypoints(
        db, ids, {n: from_colmap([p.xy for p in pts]) for n, pts in observed.items()}
    )
    seen = {
        n: {p.point3D_id: k for k, p in enumerate(pts) if p.has_point3D()}
        for n, pts in observed.items()
    }
    names = sorted(seen)
    pairs = [(a, b) for k, a in enumerate(names) for b in names[k + 1 :]]
    matches = [
        (a, b, [[seen[a][p], seen[b][p]] for p in sorted(seen[a].keys() & seen[b])])
        for a, b in pairs
    ]
    colmap_db.write_matches(db, ids, matches)
    assert mapping.verify(db, mapping.MapperConfig()) == len(pairs)
    out = tmp_path / "out"
    out.mkdir()
    model = pycolmap.triangulate_points(ref, str(db), str(tmp_path), str(out))
    assert model.num_reg_images() == len(ref.images) == 4 * rigs * cameras - subset
    assert model.num_points3D() == 60
    truth = np.array([p.xyz for p in full.points3D.values()])
    for point in model.points3D.values():
        assert np.linalg.norm(truth - point.xyz, axis=1).min() < 1e-6


# What pycolmap 4.2 says when SQLite cannot make a database on a full disk (a
# 40 MB tmpfs with 40 KB left): a warning on fd 2, and an error without the reason.
FULL_WARNING = (
    "W20261221 23:25:51.002430 140136189102976 database.cc:53] Failed to open "
    "database with registered factory, because: [database_sqlite.cc:2376] SQLite "
    "error: database or disk is full. Trying next registered factory.\n"
)


def _open_on_a_full_disk(path):
    os.write(2, FULL_WARNING.encode())
    raise RuntimeError("No registered database factory succeeded.")


def test_a_full_disk_when_the_database_is_made(tmp_path, monkeypatch, capfd):
    monkeypatch.setattr(pycolmap.Database, "open", _open_on_a_full_disk)
    path = tmp_path / "database.db"
    with pytest.raises(DiskFullError, match=f"disk is full: {path} could not be"):
        colmap_db.create_database(path, IMAGES)
    assert list(tmp_path.iterdir()) == []
    assert "Trying next" not in capfd.readouterr().err  # the sentence says it


def test_a_file_that_is_not_a_database_is_named(tmp_path):
    path = tmp_path / "database.db"
    path.write_text("not a database\n")
    reason = "SQLite: file is not a database"
    with pytest.raises(DataError, match=f"COLMAP database {path} \\({reason}\\)"):
        colmap_db.write_keypoints(path, {"a.jpg": 1}, {"a.jpg": np.zeros((1, 2))})


def test_sqlite_reason_of_colmaps_words():
    assert colmap_db.sqlite_reason(FULL_WARNING) == "database or disk is full"
    written = "[database_sqlite.cc:1201] SQLite error: database or disk is full"
    assert colmap_db.sqlite_reason(written) == "database or disk is full"
    assert colmap_db.sqlite_reason("Mismatch\nmore") == "Mismatch"
