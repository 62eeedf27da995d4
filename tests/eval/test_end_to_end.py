"""Small end-to-end eval runs: CLI, cache reuse, figures, the pixel conventions."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from oamatcher_sfm.cli import main
from oamatcher_sfm.data.scene_info import load_scene_infos
from oamatcher_sfm.errors import DataError
from oamatcher_sfm.eval import metrics
from oamatcher_sfm.eval.export import EvalJob, ResizeConfig
from oamatcher_sfm.eval.homography import (
    HomographyEvalConfig,
    HomographyPair,
    evaluate_pair,
    run_homography_eval,
    summarize,
)
from oamatcher_sfm.eval.pose import PoseEvalConfig, run_pose_eval
from oamatcher_sfm.io.align import RefineConfig


class NoMatching:
    """A matcher that must not be called (the cache has everything)."""

    def signature(self) -> str:
        raise AssertionError("unused: the signature is passed in")

    def match(self, image0, image1):
        raise AssertionError("the cache should have answered")


def test_eval_pose_cli_with_sift_then_cache(shared_data, tmp_path, capsys):
    scene = shared_data / "strecha" / "fountain-P11" / "scene_info.npz"
    out = tmp_path / "pose"
    args = ["eval-pose", "--scene-info", str(scene), "--output", str(out)]
    args += ["--matcher", "sift", "--max-pairs", "2", "--resize", "480"]
    assert main([*args, "--save-figures"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pairs"] == 2 and summary["failures"] == 0
    # Neighbouring fountain views: SIFT gets the pose within a few degrees.
    assert summary["auc@20"] > 0.7 and summary["auc@5"] > 0.3
    assert summary["precision@0.0001"] > 0.5 and summary["matches_per_pair"] > 100
    assert summary["config"]["resize"]["max_side"] == 480
    rows = list(csv.DictReader(open(out / "pairs.csv")))
    assert [r["image1"] for r in rows] == ["images/0001.jpg", "images/0002.jpg"]
    assert float(rows[0]["pose_err"]) < 5.0
    figures = sorted(p.name for p in (out / "figures").iterdir())
    assert "pose_error_curve.png" in figures and len(figures) == 3
    assert cv2.imread(str(out / "figures" / "pose_error_curve.png")) is not None
    assert '"auc@5"' in capsys.readouterr().out

    # Rerun from the cache, with the same signature: no matching, same numbers.
    conf = PoseEvalConfig(resize=ResizeConfig(max_side=480, divisor=8), max_pairs=2)
    signature = summary["signature"].split(" | resize")[0]
    job = EvalJob(output=out, matcher="sift", signature=signature)
    again = run_pose_eval(load_scene_infos(scene), NoMatching(), job, conf)
    assert again["auc@5"] == summary["auc@5"]
    # Other settings on the same cache are refused with a clear error.
    assert main([*args[:-1], "640"]) == 2
    assert "other matcher settings" in capsys.readouterr().err
    # --overwrite drops the cache and rematches with the new settings.
    assert main([*args[:-1], "400", "--max-pairs", "1", "--overwrite"]) == 0
    assert json.loads((out / "summary.json").read_text())["pairs"] == 1


class ExactHomographyMatcher:
    """Returns matches that are exact under H in the frames it is given.

    It sees the images resized by the protocol; it knows the stored sizes, so it
    builds H in the resized frames with the pixel-centre convention. The eval
    must map the keypoints back so that the corner error is ~0.
    """

    def __init__(self, H: np.ndarray, size0: tuple, size1: tuple, noise: float = 0.0):
        self.H, self.size0, self.size1 = H, size0, size1
        self.noise = noise  # px of uniform error added to keypoints1 in each axis

    def match(self, image0, image1):
        def centre_scale(size, image):
            sx, sy = image.shape[1] / size[0], image.shape[0] / size[1]
            return np.array([[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1]])

        S0 = centre_scale(self.size0, image0)
        S1 = centre_scale(self.size1, image1)
        H_small = S1 @ self.H @ np.linalg.inv(S0)
        xs, ys = np.meshgrid(np.arange(8, 200, 16.0), np.arange(8, 200, 16.0))
        k0 = np.stack([xs.ravel(), ys.ravel()], 1)
        k1 = metrics.warp_points(k0, H_small)
        rng = np.random.default_rng(0)
        k1 = k1 + rng.uniform(-self.noise, self.noise, k1.shape)
        return {"keypoints0": k0, "keypoints1": k1, "confidence": np.ones(len(k0))}


def _graf_sequence(shared_data, data):
    """A one-pair sequence folder `data` (graf 1 -> 2) and the pair's H."""
    graf = shared_data / "homography" / "graf"
    data.mkdir()
    (data / "pairs.txt").write_text(
        f"{graf}/img1.png {graf}/img2.png {graf}/H_img1_img2.txt\n"
    )
    return data, np.loadtxt(graf / "H_img1_img2.txt")


def test_homography_pipeline_keeps_pixel_conventions(shared_data, tmp_path):
    data, H = _graf_sequence(shared_data, tmp_path / "seq")
    matcher = ExactHomographyMatcher(H, (800, 640), (800, 640))
    job = EvalJob(output=tmp_path / "out", matcher="exact", signature="exact")
    unrefined = HomographyEvalConfig(refine=RefineConfig(enabled=False))
    summary = run_homography_eval(data, matcher, job, unrefined)
    assert summary["pairs"] == 1 and summary["failures"] == 0
    assert summary["corner_median_px"] < 1e-3 and summary["covisible_median_px"] < 1e-3
    assert summary["corner<1px"] == 1.0
    assert summary["per_sequence"]["seq"]["corner<1px"] == 1.0
    assert summary["mean_match_precision"] == 1.0


def test_homography_eval_refines_the_matches_in_the_photos(shared_data, tmp_path):
    # graf 1 -> 2 with 2 px (at the matching size) of error on every keypoint1: the
    # refinement in the stored photos brings them back under 1 px, and the figures
    # draw the matches that were evaluated (refined), not the cached ones.
    data, H = _graf_sequence(shared_data, tmp_path / "seq")
    matcher = ExactHomographyMatcher(H, (800, 640), (800, 640), noise=2.0)
    summaries = {}
    for refine in (False, True):
        conf = HomographyEvalConfig(refine=RefineConfig(enabled=refine))
        job = EvalJob(
            output=tmp_path / "out",
            matcher="noisy",
            signature="noisy",
            save_figures=True,
        )
        summaries[refine] = run_homography_eval(data, matcher, job, conf)
    raw, refined = summaries[False], summaries[True]
    assert raw["mean_mma@1px"] < 0.2 and raw["mean_num_matches"] == 144
    assert refined["mean_mma@1px"] > 0.7 and refined["mean_num_matches"] > 100
    assert refined["mean_mma@3px"] > 0.95 > raw["mean_mma@3px"]
    assert refined["corner_median_px"] < raw["corner_median_px"]
    assert refined["config"]["refine"]["enabled"] is True
    assert any((tmp_path / "out" / "figures").glob("*_matches.png"))


def test_eval_homography_cli_sift_and_show_matches(shared_data, tmp_path):
    graf = shared_data / "homography" / "graf"
    data, _ = _graf_sequence(shared_data, tmp_path / "graf2")
    out = tmp_path / "homography"
    args = [
        "eval-homography",
        "--data",
        str(data),
        "--output",
        str(out),
        "--matcher",
        "sift",
    ]
    assert main([*args, "--save-figures"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    # graf 1 -> 2 is an easy viewpoint change for SIFT.
    assert summary["corner<3px"] == 1.0 and summary["mean_match_precision"] > 0.8
    assert (out / "figures" / "corner_error_curve.png").exists()
    png = tmp_path / "show" / "m.png"
    assert main(_show_matches(graf, png, "--matcher", "sift", "--resize", "400")) == 0
    image = cv2.imread(str(png))
    assert image is not None and image.shape[1] > 800  # two images side by side


def _show_matches(graf, png, *options: str) -> list[str]:
    """`show-matches` of graf 1 -> 2 into `png` with `options`."""
    images = [str(graf / "img1.png"), str(graf / "img2.png")]
    return ["show-matches", *images, "--output", str(png), *options]


def test_missing_data_is_a_clear_error(tmp_path, capsys):
    assert (
        main(
            [
                "eval-homography",
                "--data",
                str(tmp_path),
                "--output",
                str(tmp_path / "o"),
                "--matcher",
                "sift",
            ]
        )
        == 2
    )
    assert "no pairs.txt" in capsys.readouterr().err
    with pytest.raises(DataError):
        load_scene_infos(tmp_path / "none.npz")


def test_oamatcher_random_weights_plumbing(shared_data, tmp_path, capsys):
    """The network path: overlap masks reach the cache and the figures; pictures
    of an earlier run are replaced only when asked."""
    graf = shared_data / "homography" / "graf"
    png = tmp_path / "oa.png"
    args = _show_matches(graf, png, "--weights", "random", "--device", "cpu")
    args += ["--resize", "256"]
    code = main(args)
    assert code == 0
    overlap = tmp_path / "oa_overlap.png"
    assert png.exists() and overlap.exists()
    overlap.write_bytes(b"kept")  # a picture of an earlier run beside the new one
    png.unlink()
    assert main(args) == 2  # refused before matching: nothing is replaced
    assert "oa_overlap.png already exists; pass --overwrite" in capsys.readouterr().err
    assert not png.exists() and overlap.read_bytes() == b"kept"
    assert main([*args, "--overwrite"]) == 0
    assert cv2.imread(str(png)) is not None and cv2.imread(str(overlap)) is not None


def test_mean_matching_accuracy_is_each_pairs_share_of_matches_within_t_px(tmp_path):
    # A shift by H plus known errors along x: 4 at 0.5 px, 3 at 2, 2 at 4, 1 at 10.
    H = np.array([[1.0, 0, 5], [0, 1, -3], [0, 0, 1]])
    rng = np.random.default_rng(0)
    k0 = rng.uniform(50, 550, (10, 2))
    err = np.array([0.5] * 4 + [2.0] * 3 + [4.0] * 2 + [10.0])
    k1 = k0 + [5, -3] + np.stack([err, np.zeros(10)], 1)
    size = np.array([600, 600])
    matches = {"keypoints0": k0, "keypoints1": k1, "size0": size, "size1": size}
    pair = HomographyPair("s", tmp_path, "a.png", "b.png", H)
    conf = HomographyEvalConfig()
    row = evaluate_pair({**matches, "time_s": 0.1}, pair, conf)
    assert (row["mma@1px"], row["mma@3px"], row["mma@5px"]) == (0.4, 0.7, 0.9)
    exact = evaluate_pair(
        {**matches, "keypoints1": k0 + [5, -3], "time_s": 0.1}, pair, conf
    )
    assert exact["mma@1px"] == 1.0
    out = summarize([row, exact], conf)  # averaged over pairs, not pooled
    assert out["mean_mma@1px"] == pytest.approx(0.7)
    assert out["mean_mma@5px"] == pytest.approx(0.95)


@pytest.mark.parametrize("command", ["eval-pose", "eval-homography", "show-matches"])
def test_the_evals_take_the_matchers_precision(tmp_path, command):
    from oamatcher_sfm.cli import build_parser
    from oamatcher_sfm.eval.export import job_matcher

    inputs = {"show-matches": ["a.png", "b.png", "--output", str(tmp_path / "m.png")]}
    argv = [command, *inputs.get(command, ["--output", str(tmp_path)])]
    argv += ["--scene-info", "s.npz"] if command == "eval-pose" else []
    argv += ["--data", "d"] if command == "eval-homography" else []
    argv += ["--weights", "random", "--precision", "bf16"]
    args = build_parser().parse_args(argv)
    spec = args.command_spec
    # as `Command.run` builds it: the inputs left out keep the job's defaults
    keys = [key for key, _ in spec.inputs.values() if hasattr(args, key)]
    job = spec.job(**{key: getattr(args, key) for key in keys})
    assert job.precision == "bf16" and job_matcher(job).precision == "bf16"


def test_a_cached_pair_whose_image_changed_is_matched_again(shared_data, tmp_path):
    graf = shared_data / "homography" / "graf"
    data = tmp_path / "seq"
    data.mkdir()
    for name in ("img1.png", "img2.png", "H_img1_img2.txt"):
        (data / name).write_bytes((graf / name).read_bytes())
    (data / "pairs.txt").write_text("img1.png img2.png H_img1_img2.txt\n")
    H = np.loadtxt(graf / "H_img1_img2.txt")

    class Counting(ExactHomographyMatcher):
        calls = 0

        def match(self, image0, image1):
            Counting.calls += 1
            return super().match(image0, image1)

    matcher = Counting(H, (800, 640), (800, 640))
    job = EvalJob(output=tmp_path / "out", matcher="exact", signature="exact")
    conf = HomographyEvalConfig(refine=RefineConfig(enabled=False))
    run_homography_eval(data, matcher, job, conf)
    run_homography_eval(data, matcher, job, conf)
    assert Counting.calls == 1  # the second run read the cache
    # the same name, the same pixels, other bytes: a file the cache has not seen
    pixels = cv2.imread(str(data / "img2.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(data / "img2.png"), pixels, [cv2.IMWRITE_PNG_COMPRESSION, 0])
    summary = run_homography_eval(data, matcher, job, conf)
    assert Counting.calls == 2 and summary["corner<1px"] == 1.0


def test_a_run_leaves_only_its_own_results_in_its_folder(shared_data, tmp_path, caplog):
    data, H = _graf_sequence(shared_data, tmp_path / "seq")
    matcher = ExactHomographyMatcher(H, (800, 640), (800, 640))
    conf = HomographyEvalConfig(refine=RefineConfig(enabled=False))
    out = tmp_path / "out"
    job = EvalJob(output=out, matcher="exact", signature="exact", save_figures=True)
    run_homography_eval(data, matcher, job, conf)
    assert sorted(p.name for p in (out / "figures").iterdir()) == [
        "0000_seq_img1_img2_matches.png",
        "corner_error_curve.png",
    ]
    # without --save-figures: not the first run's pictures beside these results
    run_homography_eval(data, NoMatching(), replace(job, save_figures=False), conf)
    assert not (out / "figures").exists()
    assert "removed the 2 figure(s) of an earlier run from" in caplog.text
    assert json.loads((out / "summary.json").read_text())["corner<1px"] == 1.0

    class Interrupted:
        def match(self, image0, image1):
            raise KeyboardInterrupt

    # --overwrite drops the cache and what was made from it, before matching: an
    # interrupted run does not leave 'exact's summary beside 'other's matches
    other = replace(job, matcher="other", signature="other", overwrite=True)
    with pytest.raises(KeyboardInterrupt):
        run_homography_eval(data, Interrupted(), other, conf)
    assert [p.name for p in out.iterdir() if not p.name.startswith(".")] == [
        "matches.h5"
    ]
