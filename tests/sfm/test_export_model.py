"""`oamatcher-sfm export`: every format is loaded back and checked against the model."""

import json

import cv2
import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.cli import main
from oamatcher_sfm.sfm.export import nerfstudio_transform


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A synthetic model (2 SIMPLE_RADIAL cameras, 6 images, 60 points) and images."""
    root = tmp_path_factory.mktemp("scene")
    pycolmap.set_random_seed(3)
    opts = pycolmap.SyntheticDatasetOptions(
        num_rigs=2, num_cameras_per_rig=1, num_frames_per_rig=3, num_points3D=60
    )
    opts.camera_width, opts.camera_height = 160, 120
    opts.camera_params = [200.0, 80.0, 60.0, 0.05]
    rec = pycolmap.synthesize_dataset(opts)
    (root / "model").mkdir()
    rec.write_binary(str(root / "model"))
    (root / "images").mkdir()
    rng = np.random.default_rng(0)
    for image in rec.images.values():
        pixels = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
        cv2.imwrite(str(root / "images" / image.name), pixels)
    return root, rec


def _export(capsys, root, out, fmt, *extra):
    args = ["export", "--model", root / "model", "--output", out, "--format", fmt]
    rc = main([str(a) for a in (*args, *extra)])
    return rc, capsys.readouterr()


@pytest.mark.parametrize("fmt", ["colmap-text", "colmap-bin"])
def test_colmap_exports_load_back(scene, tmp_path, capsys, fmt):
    root, rec = scene
    rc, _ = _export(capsys, root, tmp_path / fmt, fmt)
    assert rc == 0
    suffix = ".txt" if fmt == "colmap-text" else ".bin"
    assert (tmp_path / fmt / f"images{suffix}").is_file()
    back = pycolmap.Reconstruction(str(tmp_path / fmt))
    assert back.num_reg_images() == rec.num_reg_images() == 6
    assert back.num_points3D() == rec.num_points3D() == 60
    for i, image in rec.images.items():
        pose = back.images[i].cam_from_world()
        assert np.allclose(pose.matrix(), image.cam_from_world().matrix(), atol=1e-6)


def test_ply_has_every_point(scene, tmp_path, capsys):
    root, rec = scene
    assert _export(capsys, root, tmp_path / "ply", "ply")[0] == 0
    header = (tmp_path / "ply" / "points.ply").read_bytes().split(b"end_header")[0]
    assert b"element vertex 60" in header


def test_nerfstudio_transforms(scene, tmp_path, capsys):
    root, rec = scene
    out = tmp_path / "ns"
    rc, _ = _export(capsys, root, out, "nerfstudio", "--images", root / "images")
    assert rc == 0
    data = json.loads((out / "transforms.json").read_text())
    assert len(data["frames"]) == 6 and (out / "sparse_pc.ply").is_file()
    by_id = {f["colmap_im_id"]: f for f in data["frames"]}
    for i, image in rec.images.items():
        frame = by_id[i]
        assert (out / frame["file_path"]).resolve() == (root / "images" / image.name)
        assert frame["camera_model"] == "OPENCV" and frame["w"] == 160  # 2 cameras
        cam = rec.cameras[image.camera_id]
        assert frame["fl_x"] == cam.params[0] and frame["k1"] == cam.params[3]
        assert frame["k2"] == frame["p1"] == frame["p2"] == 0.0
        c2w = np.array(frame["transform_matrix"])
        # The camera centre, and the optical axis is -z in nerfstudio's frame.
        assert np.allclose(c2w[:3, 3], image.projection_center(), atol=1e-9)
        assert np.allclose(-c2w[:3, 2], image.viewing_direction(), atol=1e-9)


def test_nerfstudio_axes_on_a_known_pose():
    # Identity pose: the camera looks down +z of the world, y down (OpenCV).
    c2w = nerfstudio_transform(pycolmap.Rigid3d())
    assert np.allclose(c2w, np.diag([1.0, -1.0, -1.0, 1.0]))


def test_undistorted_model_and_images(scene, tmp_path, capsys):
    root, rec = scene
    out = tmp_path / "mvs"
    rc, _ = _export(capsys, root, out, "undistorted", "--images", root / "images")
    assert rc == 0
    back = pycolmap.Reconstruction(str(out / "sparse"))
    assert back.num_reg_images() == 6
    assert {c.model.name for c in back.cameras.values()} == {"PINHOLE"}
    for image in back.images.values():
        assert cv2.imread(str(out / "images" / image.name)) is not None


def test_scene_info_is_the_undistorted_model(scene, tmp_path, capsys):
    from oamatcher_sfm.data.scene_info import load_scene_info

    root, rec = scene
    out = tmp_path / "si"
    args = ("--images", root / "images", "--min-shared", "10")
    rc, _ = _export(capsys, root, out, "scene-info", *args)
    assert rc == 0
    back = pycolmap.Reconstruction(str(out / "sparse"))
    info = load_scene_info(out / "scene_info.npz")
    by_name = {im.name: im for im in back.images.values()}
    pairs = list(info.pairs())
    # every pair of the 6 images that shares 10 points or more, once
    counts = {}
    for point in back.points3D.values():
        ids = sorted({e.image_id for e in point.track.elements})
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                counts[ids[a], ids[b]] = counts.get((ids[a], ids[b]), 0) + 1
    assert len(pairs) == sum(n >= 10 for n in counts.values()) > 0
    for pair in pairs:
        im0 = by_name[pair.image0.removeprefix("images/")]
        im1 = by_name[pair.image1.removeprefix("images/")]
        assert cv2.imread(str(out / pair.image0)) is not None
        assert 0 < pair.overlap <= 1
        # COLMAP's K, as LoFTR's and the staged files hold it
        fx, fy, cx, cy = back.cameras[im0.camera_id].params
        assert np.allclose(pair.K0, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        rel = im1.cam_from_world() * im0.cam_from_world().inverse()
        assert np.allclose(pair.T_0to1[:3], rel.matrix(), atol=1e-9)
    # a 3D point of image 0 projects where COLMAP says, through K and T0
    im = by_name[pairs[0].image0.removeprefix("images/")]
    p2d = next(p for p in im.points2D if p.has_point3D())
    x = pairs[0].T0[:3] @ np.r_[back.points3D[p2d.point3D_id].xyz, 1.0]
    uv = (pairs[0].K0 @ x)[:2] / x[2]
    assert np.allclose(uv, np.asarray(p2d.xy), atol=1e-6)


def _with_points(rec: pycolmap.Reconstruction, names: list[str]) -> None:
    """Deregister the images of `rec` not in `names` and give those 40 points
    seen by all of them (near the point closest to their optical axes)."""
    ids = [i for i, im in rec.images.items() if im.name in names]
    for i in set(rec.images) - set(ids):
        rec.deregister_frame(rec.images[i].frame_id)
    A, b = np.zeros((3, 3)), np.zeros(3)
    for i in ids:
        d = rec.images[i].viewing_direction()
        A += np.eye(3) - np.outer(d, d)
        b += (np.eye(3) - np.outer(d, d)) @ rec.images[i].projection_center()
    points = np.linalg.solve(A, b) + np.random.default_rng(0).normal(0, 0.5, (40, 3))
    for i in ids:
        image, camera = rec.images[i], rec.cameras[rec.images[i].camera_id]
        uv = [camera.img_from_cam(image.cam_from_world() * x) for x in points]
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(p) for p in uv])
    for k, x in enumerate(points):
        track = pycolmap.Track()
        for i in ids:
            track.add_element(i, k)
        rec.add_point3D(x, track, np.zeros(3, np.uint8))


def test_scene_info_round_trip_matches_the_staged_file(shared_data, tmp_path, capsys):
    # The Strecha ground truth exported to scene-info reads back as the staged
    # scene_info.npz of the scene (made from the same cameras): the same K (COLMAP's
    # principal point, as LoFTR's files hold it), the same relative poses.
    from oamatcher_sfm.data.scene_info import load_scene_info

    scene = shared_data / "strecha" / "fountain-P11"
    rec = pycolmap.Reconstruction(str(scene / "sparse_gt"))
    names = ["0003.jpg", "0004.jpg", "0005.jpg"]
    _with_points(rec, names)
    (tmp_path / "model").mkdir()
    rec.write_binary(str(tmp_path / "model"))
    rc, _ = _export(
        capsys, tmp_path, tmp_path / "si", "scene-info", "--images", scene / "images"
    )
    assert rc == 0
    exported = load_scene_info(tmp_path / "si" / "scene_info.npz")
    staged = {
        (p.image0, p.image1): p
        for p in load_scene_info(scene / "scene_info.npz").pairs()
    }
    pairs = exported.pairs()
    assert [(p.image0, p.image1) for p in pairs] == [
        ("images/0003.jpg", "images/0004.jpg"),
        ("images/0003.jpg", "images/0005.jpg"),
        ("images/0004.jpg", "images/0005.jpg"),
    ]
    for pair in pairs:
        gt = staged[pair.image0, pair.image1]
        assert np.abs(pair.K0 - gt.K0).max() < 1e-6
        assert np.abs(pair.K1 - gt.K1).max() < 1e-6
        assert np.abs(pair.T_0to1 - gt.T_0to1).max() < 1e-9
    assert np.allclose(pairs[0].K0[:2, 2], [760.345, 503.405], atol=1e-9)


def _twelve_bit_copies(images, out):
    """16-bit PNGs of 12-bit samples (0..4095) of the images, which the project
    reads back as the 8-bit originals."""
    out.mkdir()
    for path in images.iterdir():
        pixels = cv2.imread(str(path)).astype(np.int64)
        cv2.imwrite(str(out / path.name), (pixels * 4095 // 255).astype(np.uint16))
    return out


def test_undistorted_12_bit_photos_are_their_8_bit_copies(scene, tmp_path, capsys):
    # COLMAP's reader keeps the high byte of 16-bit samples: the undistorted
    # images of 12-bit photos were 16-bit PNGs of 17 grey levels (0..4112)
    root, rec = scene
    twelve = _twelve_bit_copies(root / "images", tmp_path / "twelve")
    for out, images in (("a", twelve), ("b", root / "images")):
        rc, _ = _export(capsys, root, tmp_path / out, "undistorted", "--images", images)
        assert rc == 0
    for image in rec.images.values():
        deep = (tmp_path / "a" / "images" / image.name).read_bytes()
        assert deep == (tmp_path / "b" / "images" / image.name).read_bytes()
        assert cv2.imread(str(tmp_path / "a" / "images" / image.name)).mean() > 100


def test_undistorted_12_bit_photos_are_not_linked(scene, tmp_path):
    # A PINHOLE camera needs no undistortion: COLMAP links the file as it is,
    # which MVS reads nearly black; the 8-bit image replaces the link, and the
    # photo it led to is left as it was
    from oamatcher_sfm.sfm.export import ExportConfig, export_model

    root, rec = scene
    twelve = _twelve_bit_copies(root / "images", tmp_path / "twelve")
    before = {p.name: p.read_bytes() for p in twelve.iterdir()}
    pinhole = pycolmap.Reconstruction(rec)
    for camera in pinhole.cameras.values():
        f, cx, cy, _ = camera.params
        camera.model = pycolmap.CameraModelId.PINHOLE
        camera.params = [f, f, cx, cy]
    (tmp_path / "model").mkdir()
    pinhole.write_binary(str(tmp_path / "model"))
    conf = ExportConfig(format="undistorted", copy="softlink")
    export_model(tmp_path / "model", tmp_path / "out", conf, twelve)
    for image in rec.images.values():
        out = tmp_path / "out" / "images" / image.name
        assert not out.is_symlink()
        expected = cv2.imread(str(root / "images" / image.name))
        assert np.array_equal(cv2.imread(str(out), cv2.IMREAD_UNCHANGED), expected)
    assert {p.name: p.read_bytes() for p in twelve.iterdir()} == before


def test_bad_inputs_are_one_line(scene, tmp_path, capsys):
    root, _ = scene
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    rc, cap = _export(capsys, root, out, "ply")
    assert rc == 2 and "not empty; pass --overwrite" in cap.err
    assert cap.err.count("\n") == 1 and (out / "keep.txt").exists()
    (out / "points.ply").write_text("an earlier export")
    rc, _ = _export(capsys, root, out, "ply", "--overwrite")
    assert rc == 0 and (out / "keep.txt").read_text() == "x"  # not ours: kept
    assert b"element vertex 60" in (out / "points.ply").read_bytes()
    rc, cap = _export(capsys, root, tmp_path / "u", "undistorted")
    assert rc == 2 and "pass --images DIR" in cap.err
    rc = main(["export", "--model", str(tmp_path), "--output", str(tmp_path / "x")])
    assert rc == 2 and "no COLMAP model" in capsys.readouterr().err


@pytest.mark.parametrize("fmt", ["undistorted", "scene-info"])
def test_missing_images_are_refused_before_writing(scene, tmp_path, capsys, fmt):
    root, rec = scene
    some = tmp_path / "some"
    some.mkdir()
    names = sorted(image.name for image in rec.images.values())
    for name in names[:4]:  # two of the six images are not there
        (some / name).write_bytes((root / "images" / name).read_bytes())
    out = tmp_path / "out"
    rc, cap = _export(capsys, root, out, fmt, "--images", some)
    assert rc == 2 and cap.err.count("\n") == 1
    assert f"2 of the 6 images of the model are not in --images {some}" in cap.err
    assert f"(first: {names[4]})" in cap.err
    assert not out.exists()


def test_a_corrupt_model_is_one_line(scene, tmp_path, capsys):
    root, _ = scene
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "cameras.txt").write_text("1 PINHOLE 160 120 200 200 80 60\n")
    (bad / "images.txt").write_text("1 2 3\n")  # cut short: no pose, no name
    (bad / "points3D.txt").write_text("")
    rc = main(["export", "--model", str(bad), "--output", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert err.startswith(f"error: cannot read the COLMAP model in {bad} (")
    assert not (tmp_path / "out").exists()


def test_overwrite_never_deletes_the_inputs(scene, tmp_path, capsys):
    root, rec = scene
    project = tmp_path / "project"  # COLMAP's layout: images/ and sparse/0 inside
    model = project / "sparse" / "0"
    model.mkdir(parents=True)
    rec.write_binary(str(model))
    (project / "images").mkdir()
    for image in rec.images.values():
        (project / "images" / image.name).write_bytes(
            (root / "images" / image.name).read_bytes()
        )
    args = ["export", "--model", model, "--images", project / "images"]
    args += ["--format", "undistorted"]
    rc = main([str(a) for a in (*args, "--output", project, "--overwrite")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert f"--overwrite would delete {project / 'images'}" in err
    assert len(list((project / "images").iterdir())) == 6
    assert pycolmap.Reconstruction(str(model)).num_reg_images() == 6
    # nor is the model folder itself an earlier export to replace
    args = ["export", "--model", model, "--output", model, "--format", "colmap-bin"]
    rc = main([str(a) for a in (*args, "--overwrite")])
    assert rc == 2 and "--overwrite would delete" in capsys.readouterr().err
    assert pycolmap.Reconstruction(str(model)).num_reg_images() == 6


def test_an_interrupted_export_leaves_the_folder_as_it_was(
    scene, tmp_path, capsys, monkeypatch
):
    from oamatcher_sfm.sfm import export

    root, _ = scene
    out = tmp_path / "si"
    args = ("--images", root / "images")

    def interrupted(*_):  # where a SIGTERM during the undistorter lands
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(export, "scene_info_of", interrupted)
        assert _export(capsys, root, out, "scene-info", *args)[0] == 130
    assert not out.exists()  # as it was: the export made the folder, and removed it
    assert _export(capsys, root, out, "scene-info", *args)[0] == 0  # the same again
    before = (out / "scene_info.npz").read_bytes()
    with monkeypatch.context() as patch:  # an --overwrite cut short keeps the last
        patch.setattr(export, "scene_info_of", interrupted)
        rc, _ = _export(capsys, root, out, "scene-info", *args, "--overwrite")
        assert rc == 130
    assert (out / "scene_info.npz").read_bytes() == before
    assert len(list((out / "images").iterdir())) == 6
    assert sorted(p.name for p in out.iterdir()) == sorted(
        export._WRITTEN["scene-info"]
    )


def test_a_second_export_into_a_folder_in_use_is_refused(
    scene, tmp_path, capsys, monkeypatch
):
    from oamatcher_sfm.sfm import export

    root, _ = scene
    out = tmp_path / "si"
    args = ("--images", root / "images", "--overwrite")
    scene_info_of = export.scene_info_of
    second = []

    def meanwhile(*a):  # another export of the same folder starts midway
        monkeypatch.setattr(export, "scene_info_of", scene_info_of)
        second.append(_export(capsys, root, out, "scene-info", *args))
        return scene_info_of(*a)

    monkeypatch.setattr(export, "scene_info_of", meanwhile)
    rc, cap = _export(capsys, root, out, "scene-info", *args)
    ((rc2, cap2),) = second
    assert rc2 == 2 and f"--output {out} is in use by another run" in cap2.err
    assert rc == 0 and len(list((out / "images").iterdir())) == 6
    assert (out / "scene_info.npz").is_file() and not (out / ".staging").exists()


def test_names_with_spaces_are_kept_or_refused(scene, tmp_path, capsys):
    root, rec = scene
    spaced = pycolmap.Reconstruction(rec)
    first = min(spaced.images)
    spaced.images[first].name = "my photos/a b.png"
    (tmp_path / "model").mkdir()
    spaced.write_binary(str(tmp_path / "model"))
    rc, cap = _export(capsys, tmp_path, tmp_path / "text", "colmap-text")
    assert rc == 2 and cap.err.count("\n") == 1  # COLMAP would read back "my"
    assert "1 image names hold spaces (first: 'my photos/a b.png')" in cap.err
    assert not (tmp_path / "text").exists()
    assert _export(capsys, tmp_path, tmp_path / "bin", "colmap-bin")[0] == 0
    back = pycolmap.Reconstruction(str(tmp_path / "bin"))
    assert back.images[first].name == "my photos/a b.png"


def test_a_scene_info_without_a_pair_is_refused(scene, tmp_path, capsys):
    root, rec = scene
    assert rec.num_points3D() == 60
    out = tmp_path / "si"
    args = ("--images", root / "images", "--min-shared", "61")
    rc, cap = _export(capsys, root, out, "scene-info", *args)
    assert rc == 2 and cap.err.count("\n") == 1
    assert "no two images of the model in" in cap.err and "see 61 3D points" in cap.err
    assert not out.exists()  # not even the undistorted images, nor the folder


def test_images_that_do_not_fit_the_cameras_are_one_sentence(scene, tmp_path):
    import subprocess
    import sys

    root, rec = scene
    other = tmp_path / "other"
    other.mkdir()
    names = sorted(image.name for image in rec.images.values())
    for name in names:
        image = cv2.imread(str(root / "images" / name))
        cv2.imwrite(str(other / name), cv2.resize(image, (80, 60)))
    out = tmp_path / "out"

    def export():  # in a process of its own: COLMAP aborted the whole process
        argv = ["export", "--model", root / "model", "--images", other]
        argv += ["--output", out, "--format", "undistorted"]
        cli = [sys.executable, "-m", "oamatcher_sfm.cli", *map(str, argv)]
        return subprocess.run(cli, capture_output=True, text=True, timeout=120)

    done = export()
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert f"image {other / names[0]} is 80x60 but its camera" in done.stderr
    (other / names[0]).write_bytes(b"not an image")
    done = export()
    assert done.returncode == 2
    assert f"image {other / names[0]} cannot be read but its camera" in done.stderr
    assert not out.exists()


def test_nerfstudio_needs_the_images_it_names(scene, tmp_path, capsys):
    root, rec = scene
    rc, cap = _export(capsys, root, tmp_path / "ns", "nerfstudio")
    assert rc == 2 and cap.err.count("\n") == 1  # bare names nerfstudio cannot open
    assert "--format nerfstudio writes the paths of the images: pass --images" in (
        cap.err
    )
    some = tmp_path / "some"
    some.mkdir()
    names = sorted(image.name for image in rec.images.values())
    (some / names[0]).write_bytes((root / "images" / names[0]).read_bytes())
    rc, cap = _export(capsys, root, tmp_path / "ns", "nerfstudio", "--images", some)
    assert rc == 2 and "5 of the 6 images of the model are not in --images" in cap.err
    assert not (tmp_path / "ns").exists()


def test_options_a_format_ignores_are_refused(scene, tmp_path, capsys):
    root, _ = scene
    for fmt, option, message in (
        ("ply", "--max-image-size=800", "--max-image-size is for --format undist"),
        ("nerfstudio", "--max-image-size=800", "--format nerfstudio writes none"),
        ("colmap-bin", "--min-shared=5", "--min-shared is for --format scene-info"),
        ("undistorted", "--min-shared=5", "--format undistorted lists none"),
        # typed with their defaults, as refused as other values
        ("ply", "--max-image-size=-1", "--max-image-size is for --format undist"),
        ("colmap-bin", "--min-shared=15", "--min-shared is for --format scene-info"),
    ):
        rc, cap = _export(capsys, root, tmp_path / "x", fmt, option, "--images", root)
        assert rc == 2 and message in cap.err and not (tmp_path / "x").exists()


def test_a_run_of_several_models_says_which_is_exported(scene, tmp_path, caplog):
    from oamatcher_sfm.sfm.export import ExportConfig, export_model

    root, rec = scene
    run = tmp_path / "run"
    for k in (0, 1):
        (run / "sparse" / str(k)).mkdir(parents=True)
        rec.write_binary(str(run / "sparse" / str(k)))
    conf = ExportConfig(format="ply")
    export_model(run, tmp_path / "ply", conf)
    assert (
        f"{run} holds 2 models: exporting the largest, {run / 'sparse' / '0'} (pass "
        f"--model {run / 'sparse' / '1'} for another)"
    ) in caplog.text
    caplog.clear()
    export_model(run / "sparse" / "1", tmp_path / "one", conf)
    assert "holds" not in caplog.text


@pytest.mark.parametrize(
    "fmt",
    ["colmap-text", "colmap-bin", "ply", "nerfstudio", "undistorted", "scene-info"],
)
def test_a_disk_that_cannot_hold_the_model_stops_before_writing(
    scene, tmp_path, capsys, monkeypatch, fmt
):
    # COLMAP's write_binary / write_text / export_PLY say nothing of a full disk:
    # the export left empty or cut files and printed them as written; its
    # undistorter ended the process (a segfault: the lock and .staging left)
    import shutil
    from collections import namedtuple

    from oamatcher_sfm.io import h5

    root, _ = scene
    usage = namedtuple("usage", "total used free")(2**30, 2**30 - 2**20, 2**20)
    with monkeypatch.context() as full:
        full.setattr(h5.shutil, "disk_usage", lambda path: usage)
        rc, said = _export(
            capsys, root, tmp_path / fmt, fmt, "--images", root / "images"
        )
    out = tmp_path / fmt
    assert (
        rc == 2 and f"error: the disk is full: {out} could not be written" in said.err
    )
    assert not out.exists() or not list(out.iterdir())
    assert shutil.disk_usage(tmp_path).free > 0  # the real disk, untouched


def _as_jpegs(rec, images, shared_data):
    """`rec` with its images renamed .jpg, and crops of a photo under those names."""
    photo = cv2.imread(
        str(shared_data / "strecha" / "fountain-P11" / "images" / "0000.jpg")
    )
    renamed = pycolmap.Reconstruction(rec)
    images.mkdir()
    for k, image in enumerate(renamed.images.values()):
        image.name = image.name.replace(".png", ".jpg")
        crop = photo[300 + 40 * k : 420 + 40 * k, 500:660]
        cv2.imwrite(str(images / image.name), crop, [cv2.IMWRITE_JPEG_QUALITY, 90])
    return renamed


@pytest.mark.parametrize("kind", ["png", "jpg"])
def test_the_room_asked_for_an_undistorted_export_holds_it(
    scene, tmp_path, shared_data, kind
):
    from oamatcher_sfm.sfm.export import ExportConfig, export_model, undistorted_bytes

    root, rec = scene
    images = root / "images"
    if kind == "jpg":  # COLMAP writes them again at quality 100
        images = tmp_path / "images"
        rec = _as_jpegs(rec, images, shared_data)
    (tmp_path / "model").mkdir()
    rec.write_binary(str(tmp_path / "model"))
    conf = ExportConfig(format="undistorted")
    asked = undistorted_bytes(rec, images, conf)
    export_model(tmp_path / "model", tmp_path / "out", conf, images)
    out = tmp_path / "out"
    written = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    assert written < asked < (1.2 if kind == "png" else 2.5) * written


def test_a_disk_that_fills_at_the_scene_info_leaves_nothing_written(
    scene, tmp_path, capsys, monkeypatch
):
    # OSError's errno 28 named 'a file', not scene_info.npz
    import builtins
    import errno
    import io

    def full_at_scene_info(path, mode="r", *args, **kwargs):
        if "scene_info.npz" in str(path) and "w" in mode:
            raise OSError(errno.ENOSPC, "No space left on device")
        return opened(path, mode, *args, **kwargs)

    opened = builtins.open
    monkeypatch.setattr(builtins, "open", full_at_scene_info)
    monkeypatch.setattr(io, "open", full_at_scene_info)
    root, _ = scene
    out = tmp_path / "si"
    rc, said = _export(capsys, root, out, "scene-info", "--images", root / "images")
    named = out / "scene_info.npz"
    assert rc == 2
    assert said.err == f"error: the disk is full: {named} could not be written" + (
        " (what was there is kept); free space or choose another folder, and rerun "
        "the same command (it starts over)\n"
    )
    assert not out.exists()


def test_a_disk_that_fills_at_a_deep_image_says_so(
    scene, tmp_path, capsys, monkeypatch
):
    # FreeImage cuts a file short on a full disk and Bitmap.write says True:
    # the export ended with rc 0 and an undistorted image cv2 cannot read
    import collections
    import shutil

    root, rec = scene
    twelve = _twelve_bit_copies(root / "images", tmp_path / "twelve")
    write, usage = pycolmap.Bitmap.write, shutil.disk_usage
    full = []

    def cut_short(bitmap, path, *args):
        ok = write(bitmap, path, *args)
        with open(path, "r+b") as f:
            f.truncate(4096)
        full.append(path)  # the disk is full from here on
        return ok

    def free(path):
        Usage = collections.namedtuple("Usage", "total used free")
        return Usage(10**9, 10**9, 0) if full else usage(path)

    monkeypatch.setattr(pycolmap.Bitmap, "write", cut_short)
    monkeypatch.setattr(shutil, "disk_usage", free)
    out = tmp_path / "out"
    rc, said = _export(capsys, root, out, "undistorted", "--images", twelve)
    first = min(image.name for image in rec.images.values())
    assert rc == 2 and len(full) == 1
    assert said.err.startswith(
        f"error: the disk is full: {out / 'images' / first} could not be written"
    )
    assert not out.exists()
