"""The pairs of a homography folder (`load_homography_pairs`): what is read, and
what is refused in one sentence."""

from __future__ import annotations

import numpy as np
import pytest

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.eval.homography import (
    HomographyEvalConfig,
    load_homography_pairs,
    summarize,
)


def _folder(tmp_path, H_text: str):
    seq = tmp_path / "seq"
    seq.mkdir()
    (seq / "H.txt").write_text(H_text)
    (seq / "pairs.txt").write_text("a.png b.png H.txt\n")
    return seq


@pytest.mark.parametrize(
    "H_text",
    ["nan 0 0\n0 1 0\n0 0 1\n", "1 0 inf\n0 1 0\n0 0 1\n", "1 2 3\n2 4 6\n0 0 1\n"],
)
def test_a_ground_truth_that_is_not_a_homography_is_refused(tmp_path, H_text):
    seq = _folder(tmp_path, H_text)
    with pytest.raises(DataError, match="not a finite invertible 3x3 matrix") as err:
        load_homography_pairs(seq)
    assert str(seq / "H.txt") in str(err.value)


def test_a_homography_is_read_as_given(tmp_path):
    seq = _folder(tmp_path, "1 0 5\n0 2 -3\n0 0.001 1\n")
    (pair,) = load_homography_pairs(seq)
    assert (pair.sequence, pair.image0, pair.image1) == ("seq", "a.png", "b.png")
    assert np.array_equal(pair.H, [[1, 0, 5], [0, 2, -3], [0, 0.001, 1]])


def test_a_folder_without_a_pair_is_refused(tmp_path, capsys):
    from oamatcher_sfm.cli import main

    seq = _folder(tmp_path, "1 0 0\n0 1 0\n0 0 1\n")
    (seq / "pairs.txt").write_text("# every pair left out\n\n")
    args = ["eval-homography", "--data", str(tmp_path), "--output", str(tmp_path / "o")]
    assert main([*args, "--matcher", "sift"]) == 2
    err = capsys.readouterr().err
    assert (
        err == f"error: no pair in {seq / 'pairs.txt'}; add lines 'imgA imgB H_file'.\n"
    )
    assert not (tmp_path / "o" / "summary.json").exists()


def test_a_pairs_file_that_is_not_text_is_refused(tmp_path):
    seq = _folder(tmp_path, "1 0 0\n0 1 0\n0 0 1\n")
    (seq / "pairs.txt").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(DataError, match="is not a text file") as err:
        load_homography_pairs(seq)
    assert str(err.value).startswith(
        f"homography pairs file {seq / 'pairs.txt'} is not a text file ("
    )


def test_pairs_files_are_read_as_the_other_lists(tmp_path):
    seq = _folder(tmp_path, "1 0 0\n0 1 0\n0 0 1\n")
    (seq / "pairs.txt").write_text(
        "  # an indented comment\n"
        "a.png b.png H.txt  # a comment after a pair\n"
        "'photo 1.png' \"sub dir/é #2.png\" H.txt\n"
    )
    pairs = load_homography_pairs(seq)
    assert [(p.image0, p.image1) for p in pairs] == [
        ("a.png", "b.png"),
        ("photo 1.png", "sub dir/é #2.png"),
    ]
    (seq / "pairs.txt").write_text("a.png 'b.png H.txt\n")
    with pytest.raises(DataError, match=r"line 1 of .*pairs.txt cannot be read"):
        load_homography_pairs(seq)


def test_data_may_be_the_pairs_file_itself(tmp_path):
    seq = _folder(tmp_path, "1 0 0\n0 1 0\n0 0 1\n")
    (seq / "mine.txt").write_text("b.png a.png H.txt\n")
    (pair,) = load_homography_pairs(seq / "mine.txt")
    assert (pair.sequence, pair.folder, pair.image0) == (seq.name, seq, "b.png")


@pytest.mark.parametrize(
    "H_bytes",
    [
        b"1,0,5\n0,2,-3\n0,0.001,1\n",  # commas, as np.savetxt(delimiter=",")
        b"1, 0, 5\n0, 2, -3\n0, 0.001, 1\n",
        b"\xef\xbb\xbf1 0 5\r\n0 2 -3\r\n0 0.001 1\r\n",  # a Windows editor's file
        b"# A -> B\n\t1  0\t5 \n0 2 -3\n\n0 0.001 1\n",
    ],
)
def test_an_h_file_may_separate_its_numbers_by_commas_or_spaces(tmp_path, H_bytes):
    seq = _folder(tmp_path, "")
    (seq / "H.txt").write_bytes(H_bytes)
    (pair,) = load_homography_pairs(seq)
    assert np.array_equal(pair.H, [[1, 0, 5], [0, 2, -3], [0, 0.001, 1]])


@pytest.mark.parametrize(
    ("H_bytes", "reason"),
    [
        (b"1 0 5 0 2 -3 0 0.001 1\n", "not a 3x3 matrix"),  # one line: no guess
        (b"1 0 5\n0 2 -3\n", "not a 3x3 matrix"),
        (b"0,5 0 10\n0 1 0\n0 0 1\n", r"3x3 matrix \(4/3/3 numbers"),  # 0,5: 0.5
        (b"1 0 x\n0 1 0\n0 0 1\n", "cannot read"),
        (b"\x89PNG\r\n\x1a\n\x00\xff", "cannot read"),
    ],
)
def test_an_h_file_that_is_not_three_lines_of_three_numbers_is_refused(
    tmp_path, H_bytes, reason
):
    seq = _folder(tmp_path, "")
    (seq / "H.txt").write_bytes(H_bytes)
    with pytest.raises(DataError, match=reason) as err:
        load_homography_pairs(seq)
    assert str(seq / "H.txt") in str(err.value)
    assert "three lines of three numbers" in str(err.value)


def test_a_pair_without_a_covisible_point_is_a_failure_in_the_median():
    # image 1 against a copy, the ground truth 5000 px away: no grid point of A
    # lands in B, so its co-visible error is NaN (eval-homography of graf img1
    # against img2, img3 and that copy, SIFT)
    rows = [
        {"corner_err": c, "covisible_err": v, "failure": ""}
        for c, v in ((0.92, 0.51), (2.93, 1.10), (5000.0, float("nan")))
    ]
    for row in rows:
        row.update(num_matches=1000, match_precision=0.9, time_s=1.0)
        row.update({"mma@1px": 0.5, "mma@3px": 0.8, "mma@5px": 0.9})
    out = summarize(rows, HomographyEvalConfig())
    assert out["covisible<3px"] == pytest.approx(2 / 3)
    assert out["covisible_median_px"] == pytest.approx(1.10)
    assert out["corner_median_px"] == pytest.approx(2.93)
