"""Native fd-2 output captured for one call: dropped lines only, the rest kept."""

import os

from oamatcher_sfm.io.stderr import kept_lines, with_stderr, without_stderr_lines


def test_with_stderr_returns_the_value_and_what_fd2_got(capfd):
    value, text = with_stderr(lambda: os.write(2, b"libjpeg: hello\n"))
    assert (value, text) == (15, "libjpeg: hello\n")
    assert capfd.readouterr().err == ""


def test_only_the_dropped_lines_are_left_out(capfd):
    def native() -> int:
        os.write(2, b"WARNING clustering 9 points to 3 centroids\n")
        os.write(2, b"F20261221 faiss: out of memory\nWARNING clustering x\n")
        return 7

    assert without_stderr_lines(native, ("WARNING clustering",)) == 7
    assert capfd.readouterr().err == "F20261221 faiss: out of memory\n"


def test_kept_lines_keeps_text_without_a_newline_and_other_warnings():
    text = "WARNING clustering a\nWARNING other\ntail"
    assert kept_lines(text, ("WARNING clustering",)) == "WARNING other\ntail"
