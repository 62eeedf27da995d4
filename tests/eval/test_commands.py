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
