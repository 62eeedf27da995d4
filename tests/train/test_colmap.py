"""COLMAP reconstructions as training data: the embedded sample is reconstructed
with SIFT inside the test, and its depth maps and ground-truth correspondences are
checked against the sample's rendered depth and true cameras."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from oamatcher_sfm.cli import main
from oamatcher_sfm.data import synthetic
from oamatcher_sfm.data.sample import sample_cameras, sample_scene
from oamatcher_sfm.errors import DataError
from oamatcher_sfm.train.datasets.colmap import (
    ColmapDataConfig,
    ColmapPairs,
    ColmapScenes,
    densify,
    find_model,
    split_pairs,
)
from oamatcher_sfm.train.datasets.megadepth import scale_intrinsics
from oamatcher_sfm.train.groundtruth import (
    DepthWarp,
    cell_centres,
    coarse_gt,
    warp_depth,
)
from oamatcher_sfm.train.sampling import collate

pytestmark = pytest.mark.slow
SIDE = 320


@pytest.fixture(scope="module")
def scenes(colmap_scene):
    return ColmapScenes(colmap_scene, ColmapDataConfig(max_side=SIDE))


@pytest.fixture(scope="module")
def truth():
    return sample_scene(), sample_cameras()


def _true_depth(truth, view) -> np.ndarray:
    scene, cams = truth
    K, T = cams[int(view.name[:3])]
    h, w = view.size
    _, depth = synthetic.render(scene, scale_intrinsics(K, *view.scale), T, (w, h))
    return depth


def test_depth_maps_agree_with_the_rendered_depth(scenes, truth):
    assert len(scenes.views) == 10 and len(scenes.pairs) >= 20
    ratios = []
    for view in scenes.views:
        true = _true_depth(truth, view)
        kept = (view.depth > 0) & (true > 0)
        assert kept.mean() > 0.4, view.name  # much of the image is supervised
        r = true[kept] / view.depth[kept]
        ratios.append(np.median(r))
        dev = np.abs(r / np.median(r) - 1)
        assert np.percentile(dev, 90) < 0.04, view.name
    # One similarity for the whole model: the same scale in every view.
    assert np.ptp(ratios) / np.median(ratios) < 0.01


def test_correspondences_agree_with_the_true_geometry(scenes, truth):
    ds = ColmapPairs(scenes, list(range(len(scenes.pairs))))
    _, cams = truth
    errors = []
    for n in range(4):
        item = ds[n]
        batch = collate([item])
        gt = coarse_gt(batch)
        assert gt.b_ids.numel() > 100
        a, b, _ = scenes.pairs[ds.pair_of(n)]
        va, vb = scenes.views[a], scenes.views[b]
        (Ka, Ta), (Kb, Tb) = cams[int(va.name[:3])], cams[int(vb.name[:3])]
        depths = []
        for v in (va, vb):
            d = torch.zeros(SIDE, SIDE)
            h, w = v.size
            d[:h, :w] = torch.from_numpy(_true_depth(truth, v))
            depths.append(d[None])
        pts = cell_centres(SIDE // 8, SIDE // 8)
        geo = DepthWarp(
            depths[0],
            depths[1],
            torch.from_numpy(scale_intrinsics(Ka, *va.scale)).float()[None],
            torch.from_numpy(scale_intrinsics(Kb, *vb.scale)).float()[None],
            torch.from_numpy(Tb @ np.linalg.inv(Ta)).float()[None],
        )
        b = torch.zeros(len(pts), dtype=torch.long)
        true_pts, true_ok = warp_depth(pts, b, geo)
        ok = gt.w_valid0[0] & true_ok
        assert ok.sum() > 100
        errors.append((gt.w_pt0[0][ok] - true_pts[ok]).norm(dim=1))
    err = torch.cat(errors)
    assert err.median() < 0.5 and torch.quantile(err, 0.9) < 2.5


def test_densify_fills_between_points_and_stops_at_edges():
    sparse = np.zeros((64, 64), np.float32)
    sparse[::4, :32:4] = 2.0  # a plane at 2 m on the left half
    sparse[::4, 32::4] = 8.0  # another at 8 m on the right half
    dense = densify(sparse, ColmapDataConfig(sigma=3.0 / 64))
    assert np.allclose(dense[:, :20], 2.0, rtol=1e-3)  # filled between points
    assert np.allclose(dense[:, 41:], 8.0, rtol=1e-3)
    assert (dense[:, 22:38] == 0).all()  # around the depth edge: unknown


def test_split_pairs_holds_out_every_tenth():
    train, val = split_pairs(25, 2)
    assert val == [0, 10] and len(train) == 23 and not set(train) & set(val)


def test_train_cli_on_a_reconstruction(colmap_scene, tmp_path):
    out = tmp_path / "run"
    argv = ["train", "--preset", "colmap", "--data", str(colmap_scene),
            "--out", str(out), "--max-side", "160", "--steps", "2",
            "--max-matches", "32",
            "--val-pairs", "2", "--validate-every", "2", "--precision", "fp32",
            "--threads", "1", "--workers", "0", "--log-every", "1"]  # fmt: skip
    assert main(argv) == 0
    val = [json.loads(x) for x in (out / "val.jsonl").read_text().splitlines()]
    assert val[-1]["step"] == 2 and "auc@5" in val[-1]
    losses = [json.loads(x) for x in (out / "losses.jsonl").read_text().splitlines()]
    assert np.isfinite(losses[-1]["loss"])


def test_scene_without_a_model_is_one_sentence(tmp_path):
    (tmp_path / "images").mkdir()
    with pytest.raises(DataError, match="no COLMAP model"):
        ColmapScenes(tmp_path)


def test_undistort_moves_a_point_to_its_pinhole_position():
    import pycolmap

    from oamatcher_sfm.train.datasets.colmap import View, _intrinsics, undistort

    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 300.0, 320, 240)
    cam.params = [300.0, 160.0, 120.0, 0.2]
    K = _intrinsics(cam)
    p = np.array([250.0, 200.0])  # pinhole pixel, stored frame (pixel centres)
    d = np.asarray(cam.img_from_cam(np.linalg.inv(K) @ [*p, 1.0])) - 0.5
    ys, xs = np.mgrid[0:240, 0:320]
    blob = np.exp(-((xs - d[0]) ** 2 + (ys - d[1]) ** 2) / (2 * 2.0**2))
    view = View("a", None, K, np.eye(4), (120, 160), (0.5, 0.5), cam, np.zeros(0))
    small = cv2.resize(
        blob.astype(np.float32), (160, 120), interpolation=cv2.INTER_AREA
    )

    def centroid(img):
        w = np.clip(img - 0.2 * img.max(), 0, None)
        return np.array(
            [(w * np.mgrid[0:120, 0:160][k]).sum() / w.sum() for k in (1, 0)]
        )

    expected = (p + 0.5) * 0.5 - 0.5
    assert np.abs(centroid(undistort(small, view)) - expected).max() < 0.3
    assert np.abs(centroid(small) - expected).max() > 1  # what distortion moved


def _synthetic_model(root, frames: int = 3, points: int = 60) -> list[str]:
    """A pycolmap synthetic model of 64x48 cameras in ``root/sparse/0``; its
    image names (.jpg), sorted (no image written)."""
    import pycolmap

    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=frames,
        num_points3D=points, camera_width=64, camera_height=48,
        camera_params=[80.0, 32.0, 24.0, 0.0],
    )  # fmt: skip
    rec = pycolmap.synthesize_dataset(options)
    for image in rec.images.values():  # JPEGs, to carry an EXIF orientation
        image.name = image.name.replace(".png", ".jpg")
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write(str(root / "sparse" / "0"))
    (root / "images").mkdir()
    return sorted(im.name for im in rec.images.values())


def _exif_app1(orientation: int) -> bytes:
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "sfm" / "exif_jpeg.py"
    spec = importlib.util.spec_from_file_location("exif_jpeg", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.exif_app1(orientation)


def test_model_images_missing_on_disk_are_one_sentence(tmp_path):
    names = _synthetic_model(tmp_path)
    for name in names[:2]:  # the third image is not on disk
        cv2.imwrite(str(tmp_path / "images" / name), np.zeros((8, 8), np.uint8))
    with pytest.raises(DataError, match=f"1 of the 3 images .*first: {names[2]}"):
        ColmapScenes(tmp_path, ColmapDataConfig(max_side=64))


def test_find_model_takes_a_folder_with_cameras_and_images_of_one_format(tmp_path):
    def model(folder, *files):
        folder.mkdir(parents=True, exist_ok=True)
        for name in files:
            (folder / name).write_bytes(b"")
        return folder

    model(tmp_path / "sparse" / "0", "cameras.bin")  # cameras alone: skipped
    model(tmp_path / "sparse", "cameras.bin", "images.txt")  # two formats: skipped
    with pytest.raises(DataError, match="no COLMAP model"):
        find_model(tmp_path)
    b = model(tmp_path / "b", "cameras.txt", "images.txt")
    model(tmp_path / "c", "cameras.bin", "images.bin")
    assert find_model(tmp_path) == b  # the first by name, after sparse/0, sparse
    sparse = model(tmp_path / "sparse", "images.bin")
    assert find_model(tmp_path) == sparse
    first = model(tmp_path / "sparse" / "0", "images.bin")
    assert find_model(tmp_path) == first


def test_a_missing_image_in_a_sub_folder_is_named_with_it(tmp_path):
    import pycolmap

    names = _synthetic_model(tmp_path)
    model = tmp_path / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(model))
    for image in rec.images.values():
        image.name = f"day1/{image.name}"
    rec.write(str(model))
    (tmp_path / "images" / "day1").mkdir()
    for name in names[1:]:
        cv2.imwrite(str(tmp_path / "images" / "day1" / name), np.zeros((8, 8)))
    with pytest.raises(DataError, match=f"first: day1/{names[0]}\\)"):
        ColmapScenes(tmp_path, ColmapDataConfig(max_side=64))


def _textured_images(folder, names: list[str]) -> list[np.ndarray]:
    """A random 48x64 texture per image, written as JPEG into ``folder``; the
    stored pixels."""
    rng = np.random.default_rng(0)
    stored = []
    for name in names:
        gray = cv2.GaussianBlur(rng.uniform(0, 255, (48, 64)), (0, 0), 2)
        gray = gray.astype(np.uint8)
        quality = [cv2.IMWRITE_JPEG_QUALITY, 100]
        cv2.imwrite(str(folder / name), gray, quality)
        stored.append(cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE))
    return stored


@pytest.mark.parametrize("orientation", [3, 6])
def test_images_are_read_in_the_stored_frame_of_the_model(tmp_path, orientation):
    # COLMAP's cameras describe the stored pixels; an EXIF turn (even one whose
    # size fits the camera, 3) gave the network pixels the geometry did not fit
    names = _synthetic_model(tmp_path, points=300)
    stored = _textured_images(tmp_path / "images", names)
    path = tmp_path / "images" / names[0]
    jpg = path.read_bytes()
    path.write_bytes(jpg[:2] + _exif_app1(orientation) + jpg[2:])
    scenes = ColmapScenes(tmp_path, ColmapDataConfig(max_side=64, min_shared=10))
    k = [v.name for v in scenes.views].index(names[0])
    image = scenes.view_item(k)["image"][0, :48, :64].numpy()
    assert np.abs(image - stored[0] / 255.0).max() < 0.02


def test_images_resized_or_damaged_since_the_model_are_one_sentence_at_once(tmp_path):
    # caught only when a pair of the image was first drawn, maybe hours into a run
    names = _synthetic_model(tmp_path, points=300)
    _textured_images(tmp_path / "images", names)
    small = np.zeros((24, 32), np.uint8)
    cv2.imwrite(str(tmp_path / "images" / names[1]), small)
    conf = ColmapDataConfig(max_side=64, min_shared=10)
    with pytest.raises(DataError) as err:
        ColmapScenes(tmp_path, conf)
    assert str(err.value) == (
        f"1 of the 3 images of the COLMAP model {tmp_path / 'sparse' / '0'} do not "
        f"fit it: {names[1]} is 32x24 but its camera is 64x48; train on the "
        "images the model was made from (not resized, rotated or damaged "
        "copies), or reconstruct it again"
    )
    jpg = (tmp_path / "images" / names[2]).read_bytes()
    (tmp_path / "images" / names[2]).write_bytes(jpg[: len(jpg) // 2])
    with pytest.raises(DataError) as err:
        ColmapScenes(tmp_path, conf)
    assert "2 of the 3 images of the COLMAP model" in str(err.value)
    assert f"{names[1]} is 32x24 but its camera is 64x48; {names[2]}: the " in str(
        err.value
    )
    assert "JPEG is truncated" in str(err.value)


def test_a_truncated_model_file_is_one_sentence(tmp_path):
    # pycolmap raises IndexError / MemoryError on some truncations
    _synthetic_model(tmp_path)
    images = tmp_path / "sparse" / "0" / "images.bin"
    images.write_bytes(images.read_bytes()[:200])
    with pytest.raises(DataError, match="cannot read the COLMAP model in"):
        ColmapScenes(tmp_path, ColmapDataConfig(max_side=64))


@pytest.mark.parametrize("kind", ["file", "missing"])
def test_data_that_is_not_a_folder_is_one_sentence(tmp_path, kind):
    data = tmp_path / "model.bin"
    if kind == "file":
        data.write_bytes(b"\0")
    with pytest.raises(DataError, match="model.bin is not a folder"):
        ColmapScenes(data)


def test_the_scenes_of_a_mixed_kind_are_named_by_their_option(shared_data, tmp_path):
    # --kind homography+colmap --scenes S: the sentences about S named --data,
    # the photo folder of the homography pairs
    from oamatcher_sfm.train.config import preset
    from oamatcher_sfm.train.run import build_datasets

    names = _synthetic_model(tmp_path / "scene", points=300)
    _textured_images(tmp_path / "scene" / "images", names[1:])  # one missing
    cfg = preset("homography").replace(
        data__kind="homography+colmap",
        data__root=str(shared_data / "train_photos"),
        data__max_side=64,
    )
    cases = [
        (tmp_path / "nowhere", f"--scenes {tmp_path / 'nowhere'} is not a folder"),
        (tmp_path / "scene", "restore them or point --scenes at the scene"),
    ]
    for scenes, says in cases:
        with pytest.raises(DataError) as err:
            build_datasets(cfg.replace(data__scenes=str(scenes)))
        assert says in str(err.value) and "--data" not in str(err.value)


def test_a_reconstruct_output_finds_its_recorded_images(tmp_path):
    # `reconstruct --output OUT` writes OUT/sparse/0 and OUT/summary.json with
    # images_dir, and no OUT/images
    out = tmp_path / "out"
    names = _synthetic_model(out, points=300)
    photos = tmp_path / "photos"
    (out / "images").rename(photos)
    _textured_images(photos, names)
    (out / "summary.json").write_text(json.dumps({"images_dir": str(photos)}))
    cfg = ColmapDataConfig(max_side=64, min_shared=10)
    for data in (out, out / "sparse" / "0", tmp_path):  # also as a folder of scenes
        scenes = ColmapScenes(data, cfg)
        assert [v.path for v in scenes.views] == [photos / n for n in names]


def test_a_reconstruct_output_whose_images_moved_is_named(tmp_path, caplog):
    # the run's photos moved or deleted: the sentence said the folder held no
    # images/ folder and no scene (as of a folder without a model), and a folder
    # of runs left that run out without a word
    gone = tmp_path / "photos"
    runs = tmp_path / "runs"
    for run in ("a", "b"):
        names = _synthetic_model(runs / run, points=300)
        _textured_images(runs / run / "images", names)
    (runs / "b" / "images").rename(gone)
    (runs / "b" / "summary.json").write_text(json.dumps({"images_dir": str(gone)}))
    shutil.rmtree(gone)
    with pytest.raises(DataError) as err:
        ColmapScenes(runs / "b", ColmapDataConfig(max_side=64))
    assert str(err.value) == (
        f"{runs / 'b'} is a reconstruction of the images in {gone}, which is not "
        f"there any more; restore that folder, or put its images in "
        f"{runs / 'b' / 'images'}."
    )
    with caplog.at_level("WARNING"):
        scenes = ColmapScenes(runs, ColmapDataConfig(max_side=64, min_shared=10))
    assert {v.path.parent for v in scenes.views} == {runs / "a" / "images"}
    assert f"{runs / 'b'} is a reconstruction of the images in {gone}" in caplog.text
    assert "training goes on without it" in caplog.text


def _edit_model(root, edit) -> None:
    import pycolmap

    model = root / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(model))
    edit(rec)
    rec.write(str(model))


def test_non_finite_points_are_left_out(tmp_path):
    names = _synthetic_model(tmp_path, points=300)
    _textured_images(tmp_path / "images", names)
    bad = []

    def spoil(rec):
        for pid in sorted(rec.points3D)[:5]:
            rec.points3D[pid].xyz = np.array([np.inf, 0.0, np.nan])
            bad.append(pid)

    _edit_model(tmp_path, spoil)
    scenes = ColmapScenes(tmp_path, ColmapDataConfig(max_side=64, min_shared=10))
    seen = np.concatenate([v.points for v in scenes.views])
    assert len(seen) > 100 and not set(bad) & set(seen.tolist())


def test_a_non_finite_pose_is_one_sentence(tmp_path):
    names = _synthetic_model(tmp_path, points=300)
    _textured_images(tmp_path / "images", names)

    def spoil(rec):
        image = rec.images[sorted(rec.reg_image_ids())[1]]
        pose = image.frame.rig_from_world
        pose.translation = np.array([np.nan, 0.0, 0.0])
        image.frame.rig_from_world = pose

    _edit_model(tmp_path, spoil)
    with pytest.raises(DataError, match=f"non-finite pose .*first: {names[1]}"):
        ColmapScenes(tmp_path, ColmapDataConfig(max_side=64, min_shared=10))


def test_the_other_models_of_a_run_are_named_as_not_used(tmp_path, caplog):
    import shutil

    names = _synthetic_model(tmp_path, points=300)
    _textured_images(tmp_path / "images", names)
    shutil.copytree(tmp_path / "sparse" / "0", tmp_path / "sparse" / "1")
    with caplog.at_level("WARNING"):
        scenes = ColmapScenes(tmp_path, ColmapDataConfig(max_side=64, min_shared=10))
    assert len(scenes.views) == 3
    assert "sparse/0 only, not on the run's other models (sparse/1)" in caplog.text


def test_a_model_of_poses_only_is_told_to_triangulate(tmp_path):
    names = _synthetic_model(tmp_path, points=300)
    _textured_images(tmp_path / "images", names)

    def poses_only(rec):
        for pid in list(rec.points3D):
            rec.delete_point3D(pid)

    _edit_model(tmp_path, poses_only)
    with pytest.raises(DataError, match="has no 3D points .*oamatcher-sfm triangulate"):
        ColmapScenes(tmp_path, ColmapDataConfig(max_side=64))


def test_a_small_model_trains_with_a_lower_min_shared(tmp_path, capsys):
    # 40 points seen by each of 3 images: no pair shares the default 50, and
    # --min-shared could not be lowered from the command line
    scene = tmp_path / "scene"  # the runs beside it: never inside --data
    names = _synthetic_model(scene, points=40)
    _textured_images(scene / "images", names)
    argv = ["train", "--preset", "colmap", "--data", str(scene), "--max-side",
            "64", "--steps", "1", "--max-matches", "16", "--val-pairs", "1",
            "--validate-every", "0", "--precision", "fp32", "--threads", "1",
            "--workers", "0"]  # fmt: skip
    assert main([*argv, "--out", str(tmp_path / "default")]) == 2
    assert capsys.readouterr().err == (
        f"error: no image pair in {scene} shares 50 3D points or more with an "
        "overlap of 0.1 or more; the reconstruction is too sparse to train on at "
        "these settings (lower --min-shared or --min-overlap).\n"
    )
    out = tmp_path / "lower"
    assert main([*argv, "--out", str(out), "--min-shared", "10"]) == 0
    assert capsys.readouterr().out == f"model checkpoint: {out / 'model.pt'}\n"
    assert (out / "model.pt").is_file()
