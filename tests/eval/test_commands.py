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


def test_sizes_and_counts_in_range_are_kept():
    argv = [*INPUTS["eval-pose"], "--resize", "640", "--max-pairs", "3"]
    args = build_parser().parse_args(["eval-pose", *argv])
    assert (args.resize, args.max_pairs) == (640, 3)
