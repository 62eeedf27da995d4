"""The pose benchmark's runs (`run_pose_eval`): which pairs share the match cache."""

from __future__ import annotations

import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from oamatcher_sfm.data.scene_info import load_scene_info
from oamatcher_sfm.errors import DataError
from oamatcher_sfm.eval.export import EvalJob
from oamatcher_sfm.eval.pose import PoseEvalConfig, run_pose_eval
from oamatcher_sfm.matcher import make_matcher


class NoMatching:
    def match(self, image0, image1):
        raise AssertionError("nothing should be matched")


def _scene(folder, names, pairs=((0, 1),)):
    folder.mkdir(parents=True)
    raw = {
        "image_paths": np.array(names, dtype=object),
        "intrinsics": np.array([np.eye(3)] * len(names), dtype=object),
        "poses": np.array([np.eye(4)] * len(names), dtype=object),
        "pair_infos": [(np.array(p), 0.5, np.zeros(4)) for p in pairs],
    }
    (folder / "scene_info.npz").write_bytes(pickle.dumps(raw, protocol=4))
    return load_scene_info(folder / "scene_info.npz")


def test_two_scenes_of_one_name_are_refused_before_matching(tmp_path):
    # Two exports into folders of the same name: the same image names, other photos.
    a = _scene(tmp_path / "site_a" / "export", ["images/1.jpg", "images/2.jpg"])
    b = _scene(tmp_path / "site_b" / "export", ["images/1.jpg", "images/2.jpg"])
    assert a.name == b.name == "export"
    job = EvalJob(output=tmp_path / "out", matcher="none", signature="none")
    with pytest.raises(DataError, match="both name the scene 'export'") as err:
        run_pose_eval([a, b], NoMatching(), job)
    assert f"{a.path} and {b.path}" in str(err.value)
    assert not (tmp_path / "out" / "matches.h5").exists()


def test_runs_to_compare_are_checked_before_matching(tmp_path):
    scene = _scene(tmp_path / "scene", ["images/1.jpg", "images/2.jpg"])
    homography = tmp_path / "homography_run"  # an eval run of the other kind
    homography.mkdir()
    (homography / "summary.json").write_text('{"matcher": "sift", "signature": "s"}')
    (homography / "pairs.csv").write_text("sequence,corner_err\ngraf,1.5\n")
    out = tmp_path / "out"
    job = EvalJob(output=out, matcher="none", signature="none", save_figures=True)
    for compare, message in (
        (tmp_path / "missing", "cannot read the eval run .*missing .*No such file"),
        (homography, "homography_run .its pairs.csv has no column pose_err"),
        (out, "--compare .*out is the --output of this run"),
    ):
        with pytest.raises(DataError, match=message):
            run_pose_eval([scene], NoMatching(), replace(job, compare=(compare,)))
    with pytest.raises(DataError, match="error curve of --save-figures; add --save"):
        run_pose_eval(
            [scene],
            NoMatching(),
            replace(job, save_figures=False, compare=(homography,)),
        )
    assert not out.exists()


def test_scannet_scenes_without_the_scannet_preset_are_warned(shared_data, tmp_path):
    from oamatcher_sfm.data.scene_info import load_scene_infos
    from oamatcher_sfm.eval.pose import megadepth, preset_warning, scannet

    scenes = load_scene_infos(shared_data / "pose" / "scannet_sample")
    assert preset_warning(scenes, megadepth()) == (
        f"the images of {scenes[0].path} are named as ScanNet's "
        "(images/scene0711_00_frame-001680.jpg), but they are matched at longer "
        "side 840 with the epipolar threshold 0.0001; LoFTR's ScanNet protocol is "
        "--preset scannet (640x480, 5e-4)"
    )
    assert preset_warning(scenes, scannet()) is None
    fountain = load_scene_infos(shared_data / "strecha" / "fountain-P11")
    assert preset_warning(fountain, megadepth()) is None
    # LoFTR's ScanNet layout, and names that only look alike
    names = ["scene0711_00/color/0.jpg", "scene0711_00/color/15.jpg"]
    assert "scene0711_00/color/0.jpg" in preset_warning(
        [_scene(tmp_path / "loftr", names)], megadepth()
    )
    names = ["myscene0001_01.jpg", "scene12_3.jpg"]
    assert preset_warning([_scene(tmp_path / "mine", names)], megadepth()) is None


def test_missing_images_are_one_sentence_before_matching(tmp_path):
    from oamatcher_sfm.eval.homography import run_homography_eval

    scene = _scene(tmp_path / "scene", ["images/1.jpg", "images/2.jpg"])
    job = EvalJob(output=tmp_path / "out", matcher="none", signature="none")
    with pytest.raises(DataError, match=r"2 of the images named in the scene-info"):
        run_pose_eval([scene], NoMatching(), job)
    with pytest.raises(DataError, match=r"unless --images names their root"):
        run_pose_eval([scene], NoMatching(), job)  # LoFTR's files: where to look
    with pytest.raises(
        DataError, match=r"under --images .*/root/images/1.jpg.*--images"
    ):
        run_pose_eval([scene], NoMatching(), job, images=tmp_path / "root")
    seq = tmp_path / "seq"
    seq.mkdir()
    (seq / "H.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    (seq / "a.png").write_bytes(b"")
    (seq / "pairs.txt").write_text("a.png b.png H.txt\n")
    with pytest.raises(DataError, match=r"1 of the images named in pairs.txt .*b.png"):
        run_homography_eval(seq, NoMatching(), job)
    assert not job.output.exists()


def test_pairs_the_match_cache_cannot_tell_apart_are_refused(tmp_path):
    scene = _scene(tmp_path / "s", ["a/b.jpg", "a-b.jpg", "c.jpg"], [(0, 2), (1, 2)])
    job = EvalJob(output=tmp_path / "out", matcher="none", signature="none")
    with pytest.raises(DataError, match=r"s/a/b.jpg s/c.jpg and s/a-b.jpg s/c.jpg"):
        run_pose_eval([scene], NoMatching(), job)


class FewMatches:
    """Ten matches on the diagonal, the same in both images."""

    def match(self, image0, image1):
        k = np.stack([np.linspace(20, 300, 10)] * 2, 1)
        return {"keypoints0": k, "keypoints1": k, "confidence": np.ones(10)}


def test_intrinsics_for_another_size_of_the_images_are_warned(
    shared_data, tmp_path, caplog
):
    graf = shared_data / "homography" / "graf"  # 800x640
    K = np.array([[700.0, 0, 399.5], [0, 700, 319.5], [0, 0, 1]])
    scene = _scene(tmp_path / "s", [str(graf / "img1.png"), str(graf / "img2.png")])
    job = EvalJob(output=tmp_path / "out", matcher="few", signature="few")
    conf = replace(
        PoseEvalConfig(), refine=replace(PoseEvalConfig().refine, enabled=False)
    )
    T1 = np.eye(4)
    T1[:3, 3] = (1.0, 0.0, 0.0)
    for Ks, warned in (((K, K), False), ((K, np.diag([2.0, 2, 1]) @ K), True)):
        info = replace(scene, intrinsics=Ks, poses=(np.eye(4), T1))
        caplog.clear()
        summary = run_pose_eval([info], FewMatches(), job, conf)
        assert summary["pairs"] == 1
        assert ("K is likely for another size" in caplog.text) is warned
    assert "the principal point of 1 images lies more than a fifth" in caplog.text
    assert "(799.0, 639.0) in 800x640" in caplog.text


def test_images_with_an_exif_orientation_are_scored_in_their_stored_frame(
    shared_data, tmp_path, monkeypatch
):
    # the scene-info K and poses are for the stored pixels (COLMAP's frame, as
    # the scene-info export writes them); the images are matched upright.
    # Herz-Jesus-P8 0000-0001 with an orientation 6 tag on both files (the same
    # pixels): matched upright and scored with the stored-frame K, R / t errors
    # were 4.4 / 50 degrees, untagged 0.05 / 0.23
    monkeypatch.syspath_prepend(str(Path(__file__).parents[1] / "sfm"))
    from exif_jpeg import exif_app1

    scene = shared_data / "strecha" / "Herz-Jesus-P8"
    raw = pickle.loads((scene / "scene_info.npz").read_bytes())
    folder = tmp_path / "tagged"
    (folder / "images").mkdir(parents=True)
    for name in raw["image_paths"][:2]:
        jpg = (scene / name).read_bytes()
        (folder / name).write_bytes(jpg[:2] + exif_app1(6) + jpg[2:])
    raw["pair_infos"] = [p for p in raw["pair_infos"] if list(p[0]) == [0, 1]]
    (folder / "scene_info.npz").write_bytes(pickle.dumps(raw, protocol=4))
    info = load_scene_info(folder / "scene_info.npz")
    job = EvalJob(output=tmp_path / "out", matcher="sift", signature="sift")
    conf = replace(
        PoseEvalConfig(), refine=replace(PoseEvalConfig().refine, enabled=False)
    )
    summary = run_pose_eval([info], make_matcher("sift"), job, conf)
    row = (tmp_path / "out" / "pairs.csv").read_text().splitlines()[1].split(",")
    R_err, t_err = float(row[7]), float(row[8])
    assert summary["pairs"] == 1 and R_err < 0.5 and t_err < 1.0
    assert summary["auc@5"] > 0.9


def test_the_stored_frame_reads_each_file_once_a_run(monkeypatch, tmp_path):
    from oamatcher_sfm.eval import pose

    calls = []
    monkeypatch.setattr(pose, "exif_orientation", lambda p: calls.append(p) or 6)
    matches = {
        "keypoints0": np.array([[1.0, 2.0]]),
        "keypoints1": np.array([[3.0, 4.0]]),
        "size0": (40, 30),
        "size1": (40, 30),
    }
    a, b, c = (tmp_path / n for n in ("a.jpg", "b.jpg", "c.jpg"))
    known: dict = {}
    first = pose.stored_frame(matches, (a, b), known)
    pose.stored_frame(matches, (a, c), known)
    assert calls == [a, b, c]  # a's tag kept for its second pair
    assert first["size0"] == (30, 40)  # orientation 6: stored sideways
