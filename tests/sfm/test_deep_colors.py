"""The colours of a model's points are those of the photos as the project reads
them, also for files of more than 8 bits per sample (COLMAP's reader keeps the
high byte of 16-bit samples: 12-bit data nearly black)."""

import cv2
import numpy as np
import pycolmap

from oamatcher_sfm.cli import main
from oamatcher_sfm.sfm import mapping


def _photos(shared_data, tmp_path):
    """Three fountain-P11 crops as 8-bit PNGs and as 12-bit samples (0..4095) in
    16-bit PNGs, which the project reads back as the 8-bit ones."""
    photos = shared_data / "strecha" / "fountain-P11" / "images"
    for kind in ("eight", "twelve"):
        (tmp_path / kind).mkdir()
    for k in range(3):
        bgr = cv2.imread(str(photos / f"000{k + 3}.jpg"))[150:650, 250:1000]
        cv2.imwrite(str(tmp_path / "eight" / f"{k}.png"), bgr)
        twelve = (bgr.astype(np.int64) * 4095 // 255).astype(np.uint16)
        cv2.imwrite(str(tmp_path / "twelve" / f"{k}.png"), twelve)
    return tmp_path / "eight", tmp_path / "twelve"


def _colors(model: pycolmap.Reconstruction) -> np.ndarray:
    return np.array([model.points3D[i].color for i in sorted(model.points3D)], float)


def test_points_of_12_bit_photos_have_their_8_bit_colours(shared_data, tmp_path):
    eight, twelve = _photos(shared_data, tmp_path)
    model = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.PINHOLE, 700, 750, 500
    )
    model.add_camera_with_trivial_rig(camera)
    rng = np.random.default_rng(0)
    for k in range(3):
        xy = rng.uniform([0, 0], [750, 500], (50, 2))
        image = pycolmap.Image(
            name=f"{k}.png",
            points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in xy]),
            camera_id=1,
            image_id=k + 1,
        )
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    for j in range(50):  # point j seen at the j-th point of each image
        track = pycolmap.Track()
        for k in range(3):
            track.add_element(k + 1, j)
        model.add_point3D(rng.normal(0, 1, 3) + [0, 0, 5], track, np.zeros(3, np.uint8))
    plain = pycolmap.Reconstruction(model)
    plain.extract_colors_for_all_images(str(eight))
    as_mapped = pycolmap.Reconstruction(model)
    as_mapped.extract_colors_for_all_images(str(twelve))  # COLMAP's own reading
    assert _colors(as_mapped).max() <= 16 and _colors(plain).mean() > 60

    assert mapping.recolor_deep([as_mapped], twelve, tmp_path / "scratch") == 1
    np.testing.assert_array_equal(_colors(as_mapped), _colors(plain))
    assert not (tmp_path / "scratch").exists()
    before = _colors(plain)
    assert mapping.recolor_deep([plain], eight, tmp_path / "scratch") == 0
    np.testing.assert_array_equal(_colors(plain), before)  # 8-bit: as COLMAP made


def test_reconstruct_of_12_bit_photos_has_bright_points(shared_data, tmp_path, capsys):
    # before: mean colour about 6 of 255 (at most 16), the 8-bit copies about 100
    eight, twelve = _photos(shared_data, tmp_path)
    models = {}
    for images in (eight, twelve):
        out = tmp_path / f"run_{images.name}"
        args = ["reconstruct", "--images", images, "--output", out]
        args += ["--matcher", "sift", "--resize", "320", "--no-progress"]
        assert main([str(a) for a in args]) == 0, capsys.readouterr().err
        models[images.name] = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    deep, plain = models["twelve"], models["eight"]
    plain.extract_colors_for_all_images(str(eight))  # as the deep run colours
    assert deep.num_points3D() > 100
    assert abs(deep.num_points3D() - plain.num_points3D()) < 0.1 * plain.num_points3D()
    assert _colors(plain).mean() > 60
    assert abs(_colors(deep).mean() - _colors(plain).mean()) < 1
    ply = (tmp_path / "run_twelve" / "points.ply").read_bytes()
    assert ply == _ply(deep, tmp_path / "again.ply")  # written after recolouring
    out = tmp_path / "tri"  # the 8-bit run's poses, the 12-bit photos
    args = ["triangulate", "--reference", tmp_path / "run_eight", "--images", twelve]
    args += ["--output", out, "--matcher", "sift", "--resize", "320", "--no-progress"]
    assert main([str(a) for a in args]) == 0, capsys.readouterr().err
    tri = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert tri.num_points3D() > 100
    assert abs(_colors(tri).mean() - _colors(plain).mean()) < 1


def _ply(model: pycolmap.Reconstruction, path) -> bytes:
    model.export_PLY(str(path))
    return path.read_bytes()
