"""The eval command lines: sizes and counts are checked when they are parsed."""

from __future__ import annotations

import pytest

from oamatcher_sfm.cli import build_parser

INPUTS = {
    "eval-pose": ["--scene-info", "s.npz", "--output", "o"],
    "eval-homography": ["--data", "d", "--output", "o"],
    "show-matches": ["a.png", "b.png", "--output", "m.png"],
}


@pytest.mark.parametrize(
    ("command", "flag", "value"),
    [
        ("eval-pose", "--resize", "0"),  # matched at 8x8: no match, AUC 0
        ("eval-pose", "--max-pairs", "-1"),  # every pair but the last
        ("eval-pose", "--max-pairs", "0"),
        ("eval-homography", "--short-side", "-480"),
        ("show-matches", "--resize", "0"),
    ],
)
def test_sizes_and_counts_out_of_range_are_refused(capsys, command, flag, value):
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, *INPUTS[command], flag, value])
    err = capsys.readouterr().err
    assert f"argument {flag}: must be" in err and f"got {value}" in err


@pytest.mark.parametrize(
    ("command", "flag", "value"),
    [
        ("eval-homography", "--ransac-px", "0"),  # every match an outlier
        ("eval-homography", "--ransac-px", "-3"),
        ("eval-homography", "--ransac-px", "nan"),
        ("show-matches", "--ransac-px", "0"),
        ("show-matches", "--ransac-px", "inf"),
        ("eval-pose", "--min-overlap", "nan"),  # no pair is above NaN
        ("eval-pose", "--min-overlap", "1"),
        ("eval-pose", "--min-overlap", "-0.5"),
    ],
)
def test_thresholds_out_of_range_are_refused(capsys, command, flag, value):
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, *INPUTS[command], flag, value])
    err = capsys.readouterr().err
    assert f"argument {flag}: must be a number" in err and f"got {value}" in err


def test_sizes_and_counts_in_range_are_kept():
    argv = [*INPUTS["eval-pose"], "--resize", "640", "--max-pairs", "3"]
    args = build_parser().parse_args(["eval-pose", *argv])
    assert (args.resize, args.max_pairs) == (640, 3)
    args = build_parser().parse_args(["eval-pose", *argv, "--min-overlap", "0.1"])
    assert args.min_overlap == 0.1
    argv = [*INPUTS["eval-homography"], "--ransac-px", "1.5"]
    assert build_parser().parse_args(["eval-homography", *argv]).ransac_px == 1.5


def test_show_matches_refuses_a_missing_image_or_drawing_over_one(tmp_path, capsys):
    import cv2
    import numpy as np

    from oamatcher_sfm.cli import main

    photo, other = tmp_path / "a.png", tmp_path / "m_overlap.png"
    cv2.imwrite(str(photo), np.full((64, 64, 3), 100, np.uint8))
    kept = photo.read_bytes()
    other.write_bytes(kept)
    missing = tmp_path / "b.png"
    args = [
        "show-matches",
        str(photo),
        str(missing),
        "--output",
        str(tmp_path / "x.png"),
    ]
    assert main([*args, "--matcher", "sift"]) == 2
    err = capsys.readouterr().err
    assert err == f"error: cannot read image {missing}: no such file; check the path\n"
    # --overwrite replaces pictures, never a photo drawn (a.png, or m_overlap.png
    # beside the picture m.png)
    for output in ("a.png", "m.png"):
        args = ["show-matches", str(photo), str(other), "--overwrite", "--weights"]
        assert main([*args, "random", "--output", str(tmp_path / output)]) == 2
        assert "would replace the image" in capsys.readouterr().err
        assert photo.read_bytes() == kept and other.read_bytes() == kept


def test_show_matches_draws_a_large_photo_shrunk(tmp_path):
    import cv2
    import numpy as np

    from oamatcher_sfm.cli import main

    rng = np.random.default_rng(0)
    small = cv2.resize(rng.integers(0, 255, (60, 80, 3), np.uint8), (800, 600))
    cv2.imwrite(str(tmp_path / "small.png"), small)
    cv2.imwrite(str(tmp_path / "large.png"), cv2.resize(small, (4000, 3000)))
    png = tmp_path / "m.png"
    args = [str(tmp_path / "large.png"), str(tmp_path / "small.png"), "--output"]
    args += [str(png), "--matcher", "sift", "--resize", "400"]
    assert main(["show-matches", *args]) == 0
    # 4000 x 3000 drawn at 2000 x 1500, 800 x 600 as stored, 10 px apart, under
    # two caption lines (50 px)
    assert cv2.imread(str(png)).shape == (1550, 2810, 3)


@pytest.mark.parametrize(
    ("command", "inputs"),
    [
        ("eval-pose", ["--scene-info", "scenes"]),
        ("eval-homography", ["--data", "hpatches"]),
        ("show-matches", ["a.png", "b.png"]),
    ],
)
def test_oamatcher_options_typed_with_sift_are_refused(
    tmp_path, capsys, command, inputs
):
    # As reconstruct/localize refuse them: before any file is read, also when
    # typed with its default value (--precision auto).
    from oamatcher_sfm.cli import main

    output = tmp_path / "out.png"  # a folder name for the evals
    args = [command, *inputs, "--output", str(output), "--matcher", "sift"]
    cases = {
        ("--precision", "auto"): "--precision is for the oamatcher matcher, not sift "
        "(SIFT runs in float32); leave it out with --matcher sift\n",
        ("--rectify",): "--rectify is for the oamatcher matcher, not sift (SIFT "
        "describes its keypoints in their own affine frames already); leave it out "
        "with --matcher sift\n",
        ("--scale-search", "0.5"): "--scale-search is for the oamatcher matcher, "
        "not sift (SIFT detects its keypoints across scales already); leave it out "
        "with --matcher sift\n",
    }
    for typed, refusal in cases.items():
        assert main([*args, *typed]) == 2
        assert capsys.readouterr().err == f"error: {refusal}"
    assert not output.exists()


def test_show_matches_reads_image_names_beginning_with_a_dash(tmp_path, monkeypatch):
    # argparse took -a.png for an unknown option: "the following arguments are
    # required: image1"
    from pathlib import Path

    import cv2
    import numpy as np

    from oamatcher_sfm.cli import main

    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    photo = cv2.resize(rng.integers(0, 255, (30, 40, 3), np.uint8), (320, 240))
    cv2.imwrite("-a.png", photo)
    cv2.imwrite("b.png", photo[::-1])
    args = build_parser().parse_args(
        ["show-matches", "-a.png", "b.png", "--output", "m.png"]
    )
    assert (args.image0, args.image1) == (Path("-a.png"), Path("b.png"))
    args = ["-a.png", "b.png", "--output", "m.png", "--matcher", "sift"]
    assert main(["show-matches", *args]) == 0
    assert cv2.imread("m.png").shape == (290, 650, 3)  # both, 10 px apart, captions
    # after --, every argument is a name (argparse's rule), flags before it
    args = ["--output", "n.png", "--matcher", "sift", "--", "b.png", "-a.png"]
    assert main(["show-matches", *args]) == 0 and Path("n.png").is_file()


def test_an_image_name_with_a_dash_that_names_no_file_is_one_sentence(
    tmp_path, monkeypatch, capsys
):
    import cv2
    import numpy as np

    from oamatcher_sfm.cli import main

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit):
        main(["show-matches", "-a.png", "b.png", "--output", "m.png"])
    err = capsys.readouterr().err.splitlines()[-1]
    assert err.endswith(
        "error: -a.png begins with '-' but is no option and no existing file; "
        "write a file name that begins with '-' as ./-a.png"
    )
    # an output to be written: the same sentence, not argparse's
    cv2.imwrite("b.png", np.zeros((8, 8), np.uint8))
    with pytest.raises(SystemExit):
        main(["show-matches", "b.png", "b.png", "--output", "-m.png"])
    assert (
        "write a file name that begins with '-' as ./-m.png" in capsys.readouterr().err
    )
