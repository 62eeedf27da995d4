"""Localization on pycolmap's synthetic data: a known pose is recovered."""

import copy
import json
from dataclasses import replace

import cv2
import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.eval import metrics
from oamatcher_sfm.io.align import Pyramid, RefineConfig
from oamatcher_sfm.io.colmap_model import resolve_model
from oamatcher_sfm.io.geometry import ImagePoints
from oamatcher_sfm.io.lists import write_text
from oamatcher_sfm.sfm.localize import (
    LocalizeConfig,
    LocalizeRunConfig,
    Queries,
    best_per_point,
    lift_matches,
    localize,
    points_on_model,
    search_hint,
    select_database,
    write_results,
)
from oamatcher_sfm.sfm.poses import read_poses, read_query_list, write_poses

QUERY_ID = 4
QUIET = LocalizeConfig(progress=False)


class GeometricMatcher:
    """Matches made from the synthetic ground truth, with the Matcher interface.

    `extract` reads the image id painted into pixel (0, 0). For the query and a
    database image it returns every 3D point the database image observes and the
    query sees, as a dense matcher would: the database side `offset` px off the
    model keypoint in a random direction (a dense matcher never lands on a
    merged keypoint exactly), the query side where the scene point seen there
    projects (on the plane through the 3D point parallel to the database image)
    plus 0.3 px noise, and 30 % outliers that snap to wrong points.
    """

    def __init__(self, model, query_pose, query_camera, seed=0, offset=0.8):
        self.model, self.pose, self.camera = model, query_pose, query_camera
        self.rng = np.random.default_rng(seed)
        self.offset = offset

    def extract(self, image):
        return int(image[0, 0, 0]) + 256 * int(image[0, 0, 1])

    def match_features(self, query_id, db_id):
        if query_id != QUERY_ID or db_id not in self.model.images:
            # an image the ground truth does not know: nothing matches
            return {k: np.zeros((0, 2)) for k in ("keypoints0", "keypoints1")} | {
                "confidence": np.zeros(0)
            }
        db = self.model.images[db_id]
        obs = [p for p in db.points2D if p.has_point3D()]
        xyz = np.array([self.model.points3D[p.point3D_id].xyz for p in obs])
        n_all = len(obs)
        angle = self.rng.uniform(0, 2 * np.pi, n_all)
        offset = self.offset * np.stack([np.cos(angle), np.sin(angle)], 1)
        kd = np.array([p.xy for p in obs]) + offset  # COLMAP convention here
        # the scene point seen at kd, at the depth of the model's point
        db_cam = self.model.cameras[db.camera_id]
        depth = (db.cam_from_world() * xyz)[:, 2:]
        rays = np.hstack([db_cam.cam_from_img(kd), np.ones((n_all, 1))])
        seen = db.cam_from_world().inverse() * (rays * depth)
        cam_pts = self.pose * seen
        proj = self.camera.img_from_cam(cam_pts)
        w, h = self.camera.width, self.camera.height
        vis = (cam_pts[:, 2] > 0) & (proj[:, 0] >= 0) & (proj[:, 0] < w)
        vis &= (proj[:, 1] >= 0) & (proj[:, 1] < h)
        n = int(vis.sum())
        kq = proj[vis] - 0.5 + self.rng.normal(0, 0.3, (n, 2))
        kd = kd[vis] - 0.5
        outliers = int(0.3 * n / 0.7)
        kq = np.vstack([kq, self.rng.uniform(0, [w, h], (outliers, 2))])
        kd = np.vstack([kd, kd[self.rng.integers(0, n, outliers)][::-1]])
        return {
            "keypoints0": kq,
            "keypoints1": kd,
            "confidence": self.rng.uniform(0.5, 1.0, len(kq)),
        }


def _paint(path, image_id, width, height):
    image = np.full((height, width, 3), 128, np.uint8)
    image[0, 0] = (image_id % 256, image_id // 256, 0)  # BGR: id in B and G
    image[0, 0] = image[0, 0, ::-1]  # read back as RGB by read_image
    cv2.imwrite(str(path), image)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = 8
    options.num_points3D = 300
    pycolmap.set_random_seed(0)
    model = pycolmap.synthesize_dataset(options)
    query = model.images[QUERY_ID]
    pose = pycolmap.Rigid3d(query.cam_from_world().matrix())
    camera = copy.deepcopy(model.cameras[query.camera_id])
    model.deregister_frame(query.frame_id)  # the model no longer knows the query
    root = tmp_path_factory.mktemp("synthetic")
    (root / "db").mkdir()
    (root / "q").mkdir()
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        _paint(root / "db" / image.name, image_id, camera.width, camera.height)
    _paint(root / "q" / "query.png", QUERY_ID, camera.width, camera.height)
    _paint(root / "q" / "other.png", 999, camera.width, camera.height)
    (root / "q" / "broken.png").write_bytes(b"not a png")
    db = {q: sorted(model.images[i].name for i in model.reg_image_ids()) for q in (
        "query.png", "other.png", "broken.png")}  # fmt: skip
    return model, pose, camera, root, db


def _errors(found: pycolmap.Rigid3d, gt: pycolmap.Rigid3d) -> tuple[float, float]:
    dr = found.rotation.matrix() @ gt.rotation.matrix().T
    angle = np.degrees(np.arccos(np.clip((np.trace(dr) - 1) / 2, -1, 1)))
    c_found = -found.rotation.matrix().T @ found.translation
    c_gt = -gt.rotation.matrix().T @ gt.translation
    return float(angle), float(np.linalg.norm(c_found - c_gt))


def test_known_intrinsics_recover_the_pose(scene):
    model, pose, camera, root, db = scene
    matcher = GeometricMatcher(model, pose, camera)
    queries = Queries(["query.png"], root / "q", {"query.png": camera}, db)
    results = localize(model, root / "db", queries, matcher, QUIET)
    (res,) = results
    assert res.pose is not None, res.reason
    rot, pos = _errors(res.pose, pose)
    # Cameras ~5 units from points in [-1, 1]^3, 0.3 px noise, 30 % outliers.
    assert rot < 0.05 and pos < 0.01, (rot, pos)
    assert res.num_2d3d > 200 and res.num_inliers > 150
    assert len(res.db_images) == 7 and res.focal_from == "given"


def test_prior_focal_is_refined(scene):
    model, pose, camera, root, db = scene
    matcher = GeometricMatcher(model, pose, camera, seed=1)
    queries = Queries(["query.png"], root / "q", db_images=db)
    (res,) = localize(model, root / "db", queries, matcher, QUIET)
    assert res.focal_from == "prior" and res.pose is not None, res.reason
    assert abs(res.camera["params"][0] - 1280) < 0.01 * 1280  # prior was 1228.8
    rot, pos = _errors(res.pose, pose)
    assert rot < 0.2 and pos < 0.05, (rot, pos)


def test_failures_are_reported_not_dropped(scene, tmp_path):
    model, pose, camera, root, db = scene
    matcher = GeometricMatcher(model, pose, camera)
    names = ["query.png", "other.png", "broken.png"]
    queries = Queries(names, root / "q", {"query.png": camera}, db)
    results = localize(model, root / "db", queries, matcher, QUIET)
    assert [r.name for r in results] == names
    assert results[0].pose is not None
    assert results[1].pose is None and "2D-3D" in results[1].reason
    assert results[2].pose is None and "unreadable" in results[2].reason
    log = write_results(results, tmp_path / "poses.txt", tmp_path / "log.json", {})
    assert log["localized"] == 1 and set(log["failed"]) == {"other.png", "broken.png"}
    saved = json.loads((tmp_path / "log.json").read_text())
    assert [q["status"] for q in saved["per_query"]] == ["ok", "failed", "failed"]
    poses = read_poses(tmp_path / "poses.txt")
    assert list(poses) == ["query.png"]
    np.testing.assert_allclose(
        poses["query.png"].matrix(), results[0].pose.matrix(), atol=1e-9
    )


def test_a_given_camera_of_another_size_than_the_query_is_refused(scene):
    model, pose, camera, root, db = scene
    matcher = GeometricMatcher(model, pose, camera)
    w, h = camera.width, camera.height
    model_name = camera.model.name
    twice = pycolmap.Camera.create_from_model_name(0, model_name, 1, 2 * w, 2 * h)
    twice.params = camera.params * 2  # the same camera at twice the resolution
    queries = Queries(["query.png"], root / "q", {"query.png": twice}, db)
    (res,) = localize(model, root / "db", queries, matcher, QUIET)
    assert res.pose is None and res.num_matches == 0  # refused before matching
    assert res.reason == (
        f"its camera in the query list is {2 * w}x{2 * h} but the image is stored "
        f"at {w}x{h}; give the intrinsics of the image as stored"
    )


def test_db_pairs_naming_images_outside_the_model_say_so(scene):
    model, pose, camera, root, _ = scene
    matcher = GeometricMatcher(model, pose, camera)
    db = {"query.png": ["not_in_model.png"]}  # other.png: not in the pairs file
    queries = Queries(["query.png", "other.png"], root / "q", {}, db)
    named, left_out = localize(model, root / "db", queries, matcher, QUIET)
    assert named.pose is None and named.reason == (
        "no database image to match: none of the 1 named for it "
        "(such as 'not_in_model.png') is registered in the model"
    )
    assert left_out.reason == (
        "no database image to match (none retrieved, or none in --db-pairs)"
    )
    # matching searches cannot help a query that was matched with nothing
    assert search_hint(LocalizeRunConfig(), [named, left_out]) is None


def test_lift_snaps_to_nearest_keypoint_with_a_3d_point():
    image = pycolmap.Image(
        name="a", keypoints=np.array([[10.5, 10.5], [20.5, 10.5], [30.5, 10.5]])
    )
    image.points2D[0].point3D_id = 7
    image.points2D[2].point3D_id = 9
    # Project convention: keypoint 0 is at (10, 10), keypoint 2 at (30, 10);
    # (19.6, 10) is nearest to keypoint 1, which has no 3D point: dropped.
    matches = np.array([[10.8, 9.5], [19.6, 10.0], [31.5, 10.0], [27.0, 10.0]])
    idx, ids, snapped = lift_matches(matches, image, radius=2.0)
    np.testing.assert_array_equal(idx, [0, 2])
    np.testing.assert_array_equal(ids, [7, 9])
    np.testing.assert_allclose(snapped, [[10, 10], [30, 10]])


def test_query_points_move_onto_the_scene_points_of_the_model_keypoints():
    """A textured database photo and a query that shows it under a homography;
    dense matches on an 8-px grid, each up to 1.8 px from the model keypoint it
    is snapped to. The network's query points are that far from the keypoints'
    scene points; moved (offset through the local affine, then aligned in the
    photos) they land on them."""
    rng = np.random.default_rng(0)
    noise = rng.uniform(0, 1, (240, 320)).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), 2)
    db_photo = (noise - noise.min()) / np.ptp(noise)
    H = np.array([[0.9, 0.08, 12.0], [-0.05, 1.05, 6.0], [2e-4, -1e-4, 1.0]])
    query_photo = cv2.warpPerspective(db_photo, H, (320, 240), flags=cv2.INTER_CUBIC)
    xx, yy = np.meshgrid(np.arange(40, 240, 8.0), np.arange(40, 180, 8.0))
    kd = np.stack([xx.ravel(), yy.ravel()], 1)
    kq = metrics.warp_points(kd, H) + rng.normal(0, 0.2, kd.shape)
    angle = rng.uniform(0, 2 * np.pi, len(kd))
    radius = rng.uniform(0.5, 1.8, len(kd))
    snapped = kd + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
    idx = np.arange(len(kd))
    conf = RefineConfig()
    pyramids = [
        Pyramid(p, conf.levels, conf.blur_sigma) for p in (db_photo, query_photo)
    ]
    db = ImagePoints(pyramids[0], snapped)
    keep, moved = points_on_model(
        db, lambda pts: ImagePoints(pyramids[1], pts), (kq, kd, idx), conf, 1.0
    )
    truth = metrics.warp_points(snapped, H)
    network = np.linalg.norm(kq - truth, axis=1)
    error = np.linalg.norm(moved - truth[keep], axis=1)
    assert keep.mean() > 0.9
    assert np.median(network) > 1.0 and np.median(error) < 0.1, (
        np.median(network),
        np.median(error),
    )


def test_best_per_point_keeps_the_most_confident():
    ids = np.array([5, 3, 5, 3, 8])
    scores = np.array([0.2, 0.9, 0.7, 0.1, 0.5])
    assert best_per_point(np.zeros((5, 2)), ids, scores).tolist() == [1, 2, 4]


def test_a_rerun_reads_the_stored_ranking_and_a_changed_query_ranks_again(
    scene, tmp_path, monkeypatch
):
    import shutil

    from oamatcher_sfm.sfm import retrieval

    model, pose, camera, root, _ = scene
    shutil.copytree(root / "q", tmp_path / "q")
    ranked = []

    def rank(db, queries, conf, matcher=None, progress=False):
        ranked.append(list(queries.names))
        return {q: sorted(db.names)[: conf.depth] for q in queries.names}

    monkeypatch.setattr(retrieval, "rank_images", rank)
    matcher = GeometricMatcher(model, pose, camera)
    queries = Queries(["query.png"], tmp_path / "q", {"query.png": camera})
    store = tmp_path / "out" / "poses.txt.retrieval.json"
    conf = replace(QUIET, num_db=3)
    (first,) = localize(model, root / "db", queries, matcher, conf, ranking=store)
    assert ranked == [["query.png"]] and store.is_file()
    assert first.db_images == sorted(first.db_images) and len(first.db_images) == 3
    (again,) = localize(model, root / "db", queries, matcher, conf, ranking=store)
    assert ranked == [["query.png"]] and again.db_images == first.db_images
    _paint(tmp_path / "q" / "query.png", 999, camera.width, camera.height)
    localize(model, root / "db", queries, matcher, conf, ranking=store)
    assert ranked == [["query.png"], ["query.png"]]


def test_covisibility_selection_grows_from_retrieved_seeds(scene):
    model = scene[0]
    names = sorted(model.images[i].name for i in model.reg_image_ids())
    ranking = {"q": names[::-1]}
    conf = LocalizeConfig(db_selection="covisibility", covisibility_seeds=1, num_db=3)
    chosen = select_database(ranking, model, conf)["q"]
    # The seed first; every synthetic image sees all points: ties broken by name.
    assert chosen == [names[-1], names[0], names[1]]
    conf = LocalizeConfig(num_db=2)
    assert select_database(ranking, model, conf) == {"q": names[::-1][:2]}


def test_failed_queries_get_the_searches_not_yet_on_as_one_hint():
    from oamatcher_sfm.sfm.localize import UNREADABLE, QueryResult

    conf = LocalizeRunConfig()  # no search is on by default
    ok = QueryResult("ok.jpg", pose=pycolmap.Rigid3d())
    failed = [QueryResult(f"q{i}.jpg", reason="only 7 PnP inliers") for i in (1, 2)]
    unread = QueryResult("x.jpg", reason=f"{UNREADABLE}: cannot read image x.jpg")
    hint = search_hint(conf, [ok, *failed, unread])  # no search reads an image
    assert hint.startswith("2 of the queries are not localized: ")
    for option in ("--upright search", "--scale-search 0.5 0.25", "--rectify"):
        assert option in hint
    upright = replace(conf.localize.upright, mode="search")
    some = replace(conf, localize=replace(conf.localize, upright=upright), rectify=True)
    one = search_hint(some, failed[:1])
    assert one.startswith("1 of the queries is not localized: if it is zoomed in")
    assert "--scale-search" in one and "--upright" not in one and "--rectify" not in one
    assert search_hint(replace(some, scale_search=(0.5,)), failed) is None
    assert search_hint(conf, [ok, unread]) is None  # every readable query localized
    assert search_hint(replace(conf, matcher="sift"), failed) is None


def test_query_list_poses_and_model_resolution(tmp_path):
    (tmp_path / "q.txt").write_text("a.jpg\nb.jpg PINHOLE 640 480 500 500 320 240\n")
    names, cams = read_query_list(tmp_path / "q.txt")
    assert names == ["a.jpg", "b.jpg"] and list(cams) == ["b.jpg"]
    assert cams["b.jpg"].params.tolist() == [500, 500, 320, 240]
    (tmp_path / "bad.txt").write_text("c.jpg PINHOLE 640 480 500\n")
    with pytest.raises(DataError, match="line 1"):
        read_query_list(tmp_path / "bad.txt")
    # sizes pycolmap rejects with a TypeError, cameras no pose can come from
    for size, params, why in (
        ("-640 480", "500 500 320 240", "width and height must be positive"),
        ("640 0", "500 500 320 240", "width and height must be positive"),
        ("640 480", "nan 500 320 240", "finite, the focal positive"),
        ("640 480", "-500 600 320 240", "finite, the focal positive"),
    ):
        (tmp_path / "bad.txt").write_text(f"c.jpg PINHOLE {size} {params}\n")
        with pytest.raises(DataError, match=f"line 1 of .*bad.txt.*{why}"):
            read_query_list(tmp_path / "bad.txt")
    pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0, 0, 1.0, 1])), [1, 2, 3])
    write_poses(tmp_path / "p.txt", {"x.jpg": pose})
    line = (tmp_path / "p.txt").read_text().split()
    assert line[0] == "x.jpg" and np.allclose(
        [float(v) for v in line[1:]], [0.7071068, 0, 0, 0.7071068, 1, 2, 3]
    )
    # Names with spaces, `#` or quotes survive the round trip, quoted.
    odd = {"a b.jpg": pose, "c#1.jpg": pose, "it's.jpg": pose, "d/e.jpg": pose}
    write_poses(tmp_path / "odd.txt", odd)
    back = read_poses(tmp_path / "odd.txt")
    assert list(back) == list(odd)
    assert np.allclose(back["a b.jpg"].translation, [1, 2, 3])
    (tmp_path / "q2.txt").write_text("'a b.jpg' PINHOLE 640 480 500 500 320 240 # x\n")
    assert read_query_list(tmp_path / "q2.txt")[0] == ["a b.jpg"]
    (tmp_path / "bad_pose.txt").write_text("x.jpg 1 0 0 0 1 2 three\n")
    with pytest.raises(DataError, match="line 1 of .*bad_pose.txt"):
        read_poses(tmp_path / "bad_pose.txt")
    zero, nan = ("0 0 0 0 1 2 3", "quaternion is zero"), ("1 0 0 0 nan 2 3", "finite")
    for values, why in (zero, nan):
        (tmp_path / "bad_pose.txt").write_text(
            f"ok.jpg 1 0 0 0 1 2 3\nx.jpg {values}\n"
        )
        with pytest.raises(DataError, match=f"line 2 of .*bad_pose.txt .*{why}"):
            read_poses(tmp_path / "bad_pose.txt")
    for line, fields in (("x.jpg", "1 field"), ("x.jpg 1 0 0 0", "5 fields")):
        (tmp_path / "bad_pose.txt").write_text(f"{line}\n")
        with pytest.raises(DataError, match=rf"tx ty tz` \({fields}\)$"):
            read_poses(tmp_path / "bad_pose.txt")
    with pytest.raises(DataError, match="does not exist"):
        read_poses(tmp_path / "missing.txt")
    with pytest.raises(DataError, match="no COLMAP model"):
        resolve_model(tmp_path)
    (tmp_path / "run" / "sparse" / "0").mkdir(parents=True)
    (tmp_path / "run" / "sparse" / "0" / "cameras.bin").write_bytes(b"")
    (tmp_path / "run" / "summary.json").write_text('{"images_dir": "/x/images"}')
    model_dir, images = resolve_model(tmp_path / "run")
    assert model_dir == tmp_path / "run" / "sparse" / "0" and str(images) == "/x/images"


def test_a_corrupt_or_pointless_model_is_refused_before_matching(scene, tmp_path):
    from oamatcher_sfm.sfm.localize import LocalizeJob, main
    from oamatcher_sfm.sfm.pairs import reference_model

    model, _, _, root, _ = scene
    conf = LocalizeRunConfig(matcher="sift")
    # images.bin cut short (IndexError), images.txt cut mid-line (ValueError)
    for ext, write in ("bin", model.write_binary), ("txt", model.write_text):
        bad = tmp_path / ext
        bad.mkdir()
        write(str(bad))
        images = bad / f"images.{ext}"
        images.write_bytes(images.read_bytes()[:300])
        job = LocalizeJob(bad, root / "q", tmp_path / "poses.txt", images=root / "db")
        with pytest.raises(DataError, match=f"cannot read the COLMAP model in .*{ext}"):
            main(conf, job)
        with pytest.raises(DataError, match=f"cannot read the COLMAP model in .*{ext}"):
            reference_model(bad)
    # known poses without 3D points (a ground-truth model): nothing to lift to
    points = copy.deepcopy(model)
    for point_id in list(points.points3D):
        points.delete_point3D(point_id)
    (tmp_path / "gt").mkdir()
    points.write_binary(str(tmp_path / "gt"))
    with pytest.raises(DataError, match="no registered image or no 3D point"):
        main(conf, replace(job, model=tmp_path / "gt"))
    assert not job.output.exists()


def test_a_log_that_would_replace_the_poses_is_refused(scene, tmp_path):
    from oamatcher_sfm.sfm.localize import LocalizeJob, main

    model, _, _, root, _ = scene
    model.write_binary(str(tmp_path))
    poses = tmp_path / "poses.txt"
    job = LocalizeJob(tmp_path, root / "q", poses, images=root / "db", log=poses)
    with pytest.raises(DataError, match="--log .*poses.txt is the poses file"):
        main(LocalizeRunConfig(matcher="sift"), job)
    assert not poses.exists()


def _sample_run(tmp, matcher: str):
    """The embedded sample reconstructed under `tmp` from 8 of its 10 views with
    `matcher`: (sample folder, run folder, the two names held out)."""
    import os

    from oamatcher_sfm.cli import main
    from oamatcher_sfm.data.sample import ensure_sample

    sample = ensure_sample(tmp / "sample")
    names = sorted(p.name for p in (sample / "images").iterdir())
    held_out = names[3], names[7]
    (tmp / "db").mkdir()
    for n in names:
        if n not in held_out:
            os.symlink(sample / "images" / n, tmp / "db" / n)
    run = tmp / "run"
    args = ["reconstruct", "--images", str(tmp / "db"), "--output", str(run)]
    assert main([*args, "--matcher", matcher, "--no-progress"]) == 0
    return sample, run, held_out


@pytest.mark.slow
def test_cli_localizes_held_out_sample_images(tmp_path, capsys):
    """`reconstruct` 8 of the embedded sample's 10 views with SIFT, then
    `localize` the other 2 through the CLI and compare with the GT poses."""
    from oamatcher_sfm.cli import main
    from oamatcher_sfm.eval.sfm_accuracy import compare_to_ground_truth

    sample, run, queries = _sample_run(tmp_path, "sift")
    gt = pycolmap.Reconstruction(str(sample / "sparse_gt"))
    camera = gt.cameras[1]
    params = " ".join(str(p) for p in camera.params)
    lines = [f"{q} {camera.model.name} {camera.width} {camera.height} {params}"
             for q in queries] + ["missing.jpg"]  # fmt: skip
    (tmp_path / "queries.txt").write_text("\n".join(lines) + "\n")
    poses = tmp_path / "poses.txt"
    code = main([
        "localize", "--model", str(run), "--queries", str(tmp_path / "queries.txt"),
        "--query-images", str(sample / "images"), "--output", str(poses),
        "--matcher", "sift", "--num-db", "4", "--no-progress",
    ])  # fmt: skip
    assert code == 0
    assert "not localized: missing.jpg" in capsys.readouterr().out
    log = json.loads(poses.with_suffix(".txt.json").read_text())
    assert log["localized"] == 2 and list(log["failed"]) == ["missing.jpg"]
    align = compare_to_ground_truth(
        pycolmap.Reconstruction(str(run / "sparse" / "0")), gt
    )
    s, R_a = align["scale"], np.array(align["rotation"])
    t_a = np.array(align["translation"])
    gt_by_name = {im.name: im for im in gt.images.values()}
    extent = align["gt_extent"]
    for name, pose in read_poses(poses).items():
        R = pose.rotation.matrix()
        centre = s * R_a @ (-R.T @ pose.translation) + t_a
        ref = gt_by_name[name].cam_from_world()
        ref_centre = -ref.rotation.matrix().T @ ref.translation
        dR = R @ R_a.T @ ref.rotation.matrix().T
        angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        assert angle < 0.5, (name, angle)
        # The model aligns to GT within 0.03 % of the extent, but its
        # self-calibrated camera (f +0.3 %, k = 0.004) is not the GT camera the
        # queries are given: their depth shifts by ~1.2 % of the extent.
        error = np.linalg.norm(centre - ref_centre)
        assert error < 0.02 * extent, (
            name,
            error / extent,
            align["center_error_median"],
        )


@pytest.fixture(scope="module")
def sample_model(tmp_path_factory):
    """`_sample_run` with the shipped model, once for the tests that localize."""
    return _sample_run(tmp_path_factory.mktemp("sample_model"), "oamatcher")


def _centre_errors(sample, run, poses, truth_of):
    """Camera-centre errors of the poses file, as fractions of the GT extent."""
    from oamatcher_sfm.eval.sfm_accuracy import compare_to_ground_truth

    gt = pycolmap.Reconstruction(str(sample / "sparse_gt"))
    model = pycolmap.Reconstruction(str(run / "sparse" / "0"))
    align = compare_to_ground_truth(model, gt)
    s, R_a = align["scale"], np.array(align["rotation"])
    t_a = np.array(align["translation"])
    gt_by_name = {im.name: im.cam_from_world() for im in gt.images.values()}
    errors = {}
    for name, pose in read_poses(poses).items():
        R = pose.rotation.matrix()
        centre = s * R_a @ (-R.T @ pose.translation) + t_a
        ref = gt_by_name[truth_of(name)]
        error = np.linalg.norm(centre + ref.rotation.matrix().T @ ref.translation)
        errors[name] = error / align["gt_extent"]
    return errors


@pytest.mark.slow
def test_cli_localizes_sample_queries_onto_the_model_keypoints(sample_model, tmp_path):
    """`localize` the sample's 2 held-out views through the CLI, one stored a
    quarter turn round (found by the upright search): with the query points
    aligned onto the model keypoints the camera centres are within 0.1 % of the
    scene's extent (the network's points, `--no-refine`, give 0.5-0.9 %)."""
    import os

    from oamatcher_sfm.cli import main

    sample, run, (turned, plain) = sample_model
    (tmp_path / "q").mkdir()
    image = cv2.imread(str(sample / "images" / turned))
    rotated = cv2.rotate(image, cv2.ROTATE_90_CLOCKWISE)
    cv2.imwrite(str(tmp_path / "q" / "turned.jpg"), rotated)
    os.symlink(sample / "images" / plain, tmp_path / "q" / plain)
    poses = tmp_path / "poses.txt"
    assert main([
        "localize", "--model", str(run), "--queries", str(tmp_path / "q"),
        "--output", str(poses), "--upright", "search", "--num-db", "4",
        "--no-progress",
    ]) == 0  # fmt: skip
    errors = _centre_errors(
        sample, run, poses, lambda n: turned if n == "turned.jpg" else n
    )
    assert sorted(errors) == sorted(["turned.jpg", plain])
    assert all(e < 1e-3 for e in errors.values()), errors


@pytest.mark.slow
def test_cli_scale_search_localizes_a_zoomed_query(sample_model, tmp_path):
    """A held-out view zoomed 2.5x (its centre 40 % cut out and enlarged, the
    camera's focal scaled with it): matched as given its pose is far off (5.8
    times the extent, measured by hand); `--scale-search 0.5 0.25` matches the
    pairs again with the query shrunk and finds it within 2 % of the extent
    (measured 0.5 %: an enlarged crop is blurred)."""
    from oamatcher_sfm.cli import main

    sample, run, (_, name) = sample_model
    image = cv2.imread(str(sample / "images" / name))
    gt = pycolmap.Reconstruction(str(sample / "sparse_gt"))
    camera = next(iter(gt.cameras.values()))
    fx, fy, cx, cy = camera.params  # PINHOLE 640 x 480
    crop = image[144 : 144 + 192, 192 : 192 + 256]
    zoom = cv2.resize(crop, (640, 480), interpolation=cv2.INTER_CUBIC)
    (tmp_path / "q").mkdir()
    cv2.imwrite(str(tmp_path / "q" / "zoom.jpg"), zoom)
    params = [2.5 * fx, 2.5 * fy, 2.5 * (cx - 192), 2.5 * (cy - 144)]
    line = "zoom.jpg PINHOLE 640 480 " + " ".join(f"{v:.6f}" for v in params)
    (tmp_path / "queries.txt").write_text(line + "\n")
    poses = tmp_path / "poses.txt"
    assert main([
        "localize", "--model", str(run), "--queries", str(tmp_path / "queries.txt"),
        "--query-images", str(tmp_path / "q"), "--output", str(poses),
        "--num-db", "4", "--scale-search", "0.5", "0.25", "--no-progress",
    ]) == 0  # fmt: skip
    errors = _centre_errors(sample, run, poses, lambda n: name)
    assert errors["zoom.jpg"] < 0.02, errors


def _localize_job(scene, tmp_path, monkeypatch):
    """A `localize` job of the synthetic query (`main`, `GeometricMatcher`)."""
    from oamatcher_sfm.sfm.localize import LocalizeJob

    model, pose, camera, root, db = scene
    monkeypatch.setattr(
        "oamatcher_sfm.matcher.make_matcher_for",
        lambda conf: GeometricMatcher(model, pose, camera),
    )
    (tmp_path / "model").mkdir()
    model.write_binary(str(tmp_path / "model"))
    pairs = "".join(f"query.png {d}\n" for d in db["query.png"])
    (tmp_path / "db_pairs.txt").write_text(pairs)
    (tmp_path / "q.txt").write_text("query.png\n")
    return LocalizeJob(
        tmp_path / "model",
        tmp_path / "q.txt",
        tmp_path / "out" / "poses.txt",
        images=root / "db",
        query_images=root / "q",
        db_pairs=tmp_path / "db_pairs.txt",
    )


def test_a_run_stopped_between_the_log_and_the_poses_reruns(
    scene, tmp_path, monkeypatch, capsys
):
    from oamatcher_sfm.sfm import localize as L

    job = _localize_job(scene, tmp_path, monkeypatch)
    conf = LocalizeRunConfig(localize=QUIET)
    writes = []

    def stop_at_the_second(path, text):  # Ctrl-C between the two writes
        if writes:
            raise KeyboardInterrupt
        writes.append(path)
        write_text(path, text)

    monkeypatch.setattr(L, "write_text", stop_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        L.main(conf, job)
    assert writes == [tmp_path / "out" / "poses.txt.json"]
    monkeypatch.setattr(L, "write_text", write_text)
    assert L.main(conf, job) == 0  # no --overwrite needed
    assert "localized 1 of 1 queries" in capsys.readouterr().out
    assert list(read_poses(job.output)) == ["query.png"]
    assert not list((tmp_path / "out").glob(".*"))  # no lock left
    # a complete result, or a poses file of another tool, is never replaced
    with pytest.raises(DataError, match="poses file .*poses.txt already exists"):
        L.main(conf, job)
    log = tmp_path / "out" / "poses.txt.json"
    log.unlink()
    with pytest.raises(DataError, match="poses file .*poses.txt already exists"):
        L.main(conf, job)
    job.output.unlink()
    log.write_text('{"queries": 3}')  # a log without its poses' digest
    with pytest.raises(DataError, match="log .*poses.txt.json already exists"):
        L.main(conf, job)


def test_two_runs_writing_one_poses_file_are_refused(scene, tmp_path, monkeypatch):
    from oamatcher_sfm.sfm import localize as L
    from oamatcher_sfm.sfm.output import OutputLock

    job = _localize_job(scene, tmp_path, monkeypatch)
    with OutputLock(tmp_path / "out", ".poses.txt.lock"):  # the other run
        with pytest.raises(DataError, match="--output .*out is in use by another"):
            L.main(LocalizeRunConfig(localize=QUIET), job)
    assert not job.output.exists()


def _two_model_run(scene, tmp_path):
    """A `reconstruct` output whose sparse/1 holds images 1 and 2 of the scene,
    sparse/0 the others."""
    model, _, _, root, _ = scene
    run = tmp_path / "run"
    for k, ids in ((0, (1, 2)), (1, (3, 5, 6, 7, 8))):
        part = copy.deepcopy(model)
        for i in ids:  # the images of the other model
            part.deregister_frame(part.images[i].frame_id)
        (run / "sparse" / str(k)).mkdir(parents=True)
        part.write_binary(str(run / "sparse" / str(k)))
    (run / "summary.json").write_text(json.dumps({"images_dir": str(root / "db")}))
    return run, [model.images[i].name for i in (1, 2)]


def test_queries_of_another_model_of_the_run_name_it(
    scene, tmp_path, monkeypatch, capsys
):
    from oamatcher_sfm.sfm import localize as L

    job = _localize_job(scene, tmp_path, monkeypatch)
    run, second = _two_model_run(scene, tmp_path)
    (tmp_path / "db_pairs.txt").write_text(f"query.png {second[0]}\n")
    assert L.main(LocalizeRunConfig(localize=QUIET), replace(job, model=run)) == 1
    out = capsys.readouterr().out
    assert (
        f"{run} holds 2 models (sparse/0: 5 images, sparse/1: 2 images): the "
        f"queries are localized against the largest, {run / 'sparse' / '0'}, in "
        "its frame"
    ) in out
    assert (
        f"not localized: query.png: in another model: 1 of its 1 database images "
        f"(such as '{second[0]}') are registered in {run / 'sparse' / '1'}, not in "
        f"the model localized against; localize it with --model {run / 'sparse' / '1'}"
    ) in out
    # the model it names, its image folder found as the run's
    again = replace(job, model=run / "sparse" / "1", images=None, overwrite=True)
    assert L.main(LocalizeRunConfig(localize=QUIET), again) == 0
    assert "localized 1 of 1 queries" in capsys.readouterr().out
    # retrieval ranks the other model's images too; a query they win is not matched
    model, pose, camera, root, _ = scene
    first = sorted(
        model.images[i].name for i in model.reg_image_ids() if i not in (1, 2)
    )
    ranked = {"query.png": second + first, "other.png": first + second}

    def rank(db, queries, conf, matcher):
        # num_db, the other model's images, and one for the query's own photo
        assert sorted(db.names) == sorted(first + second) and conf.depth == 2 + 2 + 1
        return {q: ranked[q] for q in queries.names}

    monkeypatch.setattr(L, "rank_images", rank)
    part = pycolmap.Reconstruction(str(run / "sparse" / "0"))
    conf = replace(QUIET, num_db=2)
    queries = Queries(["query.png", "other.png"], root / "q")
    elsewhere = {n: "run/sparse/1" for n in second}
    matcher = GeometricMatcher(model, pose, camera)
    moved, kept = localize(
        part, root / "db", queries, matcher, conf, elsewhere=elsewhere
    )
    assert moved.reason.startswith("in another model: 2 of its 2 database images")
    assert moved.num_matches == 0 and moved.db_images == []
    assert kept.db_images == first[:2]


def test_a_query_listed_twice_is_localized_and_counted_once(
    scene, tmp_path, monkeypatch, capsys
):
    from oamatcher_sfm.sfm import localize as L

    job = _localize_job(scene, tmp_path, monkeypatch)
    (tmp_path / "q.txt").write_text("query.png\nquery.png\n")
    assert L.main(LocalizeRunConfig(localize=QUIET), job) == 0
    assert "localized 1 of 1 queries" in capsys.readouterr().out
    log = json.loads(job.output.with_suffix(".txt.json").read_text())
    assert log["queries"] == log["localized"] == len(log["per_query"]) == 1


def test_image_folders_that_are_not_there_are_refused_before_matching(
    scene, tmp_path, monkeypatch
):
    from oamatcher_sfm.sfm import localize as L

    job = _localize_job(scene, tmp_path, monkeypatch)
    conf = LocalizeRunConfig(localize=QUIET)
    for flag, field in (("--images", "images"), ("--query-images", "query_images")):
        with pytest.raises(DataError, match=f"{flag} .*nope is not a folder"):
            L.main(conf, replace(job, **{field: tmp_path / "nope"}))
    assert not job.output.exists()  # every query unreadable was a result


def test_a_relative_image_folder_of_a_run_read_from_elsewhere_is_one_sentence(
    scene, tmp_path, monkeypatch
):
    from oamatcher_sfm.sfm import localize as L

    job = _localize_job(scene, tmp_path, monkeypatch)
    run, _ = _two_model_run(scene, tmp_path)
    (run / "summary.json").write_text('{"images_dir": "photos"}')  # as given
    with pytest.raises(DataError) as err:
        L.main(LocalizeRunConfig(localize=QUIET), replace(job, model=run, images=None))
    assert str(err.value) == (
        f"the image folder photos that {run / 'summary.json'} records is not a "
        "folder from here (a relative path is read from where the command runs); "
        "pass --images"
    )


def test_db_pairs_that_name_no_query_are_refused_before_matching(
    scene, tmp_path, monkeypatch
):
    from oamatcher_sfm.sfm import localize as L

    model, *_ = scene
    job = _localize_job(scene, tmp_path, monkeypatch)
    db = model.images[1].name
    conf = LocalizeRunConfig(localize=QUIET)
    for text, tail in ((f"{db} query.png\n", "db_image`"), ("# none\n", "holds none")):
        (tmp_path / "db_pairs.txt").write_text(text)  # reversed, or empty
        with pytest.raises(DataError) as err:
            L.main(conf, job)
        assert str(err.value).startswith(
            f"--db-pairs {tmp_path / 'db_pairs.txt'} names none of the 1 queries "
            "(such as 'query.png') first on a line; its lines are `query db_image`"
        ) and str(err.value).endswith(tail)
    assert not job.output.exists()


class _ResizingMatcher(GeometricMatcher):
    """A GeometricMatcher that says it matches images at `resize_max`."""

    def __init__(self, *args, resize_max: int):
        super().__init__(*args)
        self.conf = replace(LocalizeRunConfig(), resize_max=resize_max)


def test_an_image_too_narrow_at_the_matching_size_is_not_matched(
    scene, tmp_path, caplog
):
    # At 1024 px a side, a 2048x24 image is matched at 1024x12: under the 16 px
    # a side reconstruct/match refuse; a query gets the reason, a database
    # image is left out of the matches (with one warning), the others still
    # localize the query.
    model, pose, camera, root, db = scene
    queries_root, db_root = tmp_path / "q", tmp_path / "db"
    queries_root.mkdir()
    db_root.mkdir()
    for path in (root / "db").iterdir():
        (db_root / path.name).symlink_to(path)
    narrow_db = db["query.png"][0]
    (db_root / narrow_db).unlink()
    _paint(db_root / narrow_db, 1, 2048, 24)
    _paint(queries_root / "wide.png", QUERY_ID, 2048, 24)
    (queries_root / "query.png").symlink_to(root / "q" / "query.png")
    names = ["wide.png", "query.png"]
    pairs = {"wide.png": db["query.png"], "query.png": db["query.png"]}
    queries = Queries(names, queries_root, {"query.png": camera}, pairs)
    matcher = _ResizingMatcher(model, pose, camera, resize_max=1024)
    wide, ok = localize(model, db_root, queries, matcher, QUIET)
    assert wide.pose is None and wide.reason == (
        "query too narrow: it is too narrow to match at --resize 1024 (2048x24 is "
        "matched at 1024x12, need 16 px or more on each side); give --resize 1366 "
        "or more, or crop it into pieces"
    )
    assert ok.pose is not None, ok.reason
    assert len(ok.db_images) == 6 and narrow_db not in ok.db_images
    warned = [r.message for r in caplog.records if narrow_db in r.message]
    assert warned == [
        f"database image {narrow_db} is not matched: it is too narrow to match at "
        "--resize 1024 (2048x24 is matched at 1024x12, need 16 px or more on each "
        "side); give --resize 1366 or more, or crop it into pieces"
    ]


def test_intrinsics_naming_no_query_are_refused_and_queries_left_out_named(
    tmp_path, caplog
):
    # hloc's queries_with_intrinsics.txt names queries from the dataset root
    # (query/a.png) where --queries is the query folder itself (a.png)
    from oamatcher_sfm.sfm.localize import LocalizeJob, read_queries

    folder = tmp_path / "q"
    folder.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(folder / name), np.full((48, 64, 3), 99, np.uint8))
    intrinsics = tmp_path / "intrinsics.txt"
    job = LocalizeJob(tmp_path / "model", folder, tmp_path / "p.txt")
    job = replace(job, intrinsics=intrinsics)
    intrinsics.write_text("query/a.png PINHOLE 64 48 50 51 32 24\n")
    with pytest.raises(DataError) as err:
        read_queries(job)
    assert str(err.value) == (
        f"--intrinsics {intrinsics} gives a camera to none of the 2 queries (its "
        "first name 'query/a.png', the first query 'a.png'); its names must be the "
        f"queries' names, relative to {folder}"
    )
    intrinsics.write_text("a.png\n")
    with pytest.raises(DataError, match=r"intrinsics.txt holds no camera; its lines"):
        read_queries(job)
    intrinsics.write_text("a.png PINHOLE 64 48 50 51 32 24\n")
    queries = read_queries(job)
    assert queries.names == ["a.png", "b.png"] and list(queries.cameras) == ["a.png"]
    np.testing.assert_allclose(queries.cameras["a.png"].params, [50, 51, 32, 24])
    assert (
        caplog.text.count(
            f"1 of the 2 queries have no camera in {intrinsics} (first: b.png): their "
            "focal length comes from EXIF or the prior"
        )
        == 1
    )


def test_a_query_that_is_a_photo_of_the_model_is_not_matched_with_itself(
    scene, tmp_path, monkeypatch, caplog
):
    # --queries the model's own image folder: retrieval ranks each query's own
    # photo first; it is left out, and num_db other images are matched
    from oamatcher_sfm.sfm import retrieval

    model, pose, camera, root, _ = scene
    names = sorted(model.images[i].name for i in model.reg_image_ids())

    def rank(db, queries, conf, matcher=None, progress=False):
        return {q: [q] + [n for n in sorted(db.names) if n != q] for q in queries.names}

    monkeypatch.setattr(retrieval, "rank_images", rank)
    matcher = GeometricMatcher(model, pose, camera)
    queries = Queries(names[:2], root / "db")
    conf, store = replace(QUIET, num_db=3), tmp_path / "poses.txt.retrieval.json"
    results = localize(model, root / "db", queries, matcher, conf, ranking=store)
    assert [r.db_images for r in results] == [names[1:4], [names[0], *names[2:4]]]
    warned = "2 queries are photos of the model's image folder (first: "
    assert caplog.text.count(warned + f"{names[0]}): each is matched with the") == 1
    # covisibility grows the query's own photo back from its seed: left out too
    seeded = replace(conf, db_selection="covisibility", covisibility_seeds=1)
    (res, _) = localize(model, root / "db", queries, matcher, seeded, ranking=store)
    assert res.db_images == names[1:4]  # the seed, then the others by name
    # also a copy under another name, in --db-pairs
    (tmp_path / "copy.png").write_bytes((root / "db" / names[1]).read_bytes())
    db = {"copy.png": names[:3]}
    copy = Queries(["copy.png"], tmp_path, db_images=db)
    (res,) = localize(model, root / "db", copy, matcher, QUIET)
    assert res.db_images == [names[0], names[2]]
