"""Name lists: quoting, atomic writes, and refusing to replace a file."""

import os

import pytest

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.io.lists import (
    check_new,
    quote_name,
    split_line,
    write_lines,
    write_text,
)


def test_names_round_trip_through_a_line(tmp_path):
    names = ["plain.jpg", "a b.jpg", "c#1.jpg", "it's.jpg", 'q"x.jpg', "back\\s.jpg"]
    line = " ".join(quote_name(n) for n in names) + "  # a comment\n"
    assert line.startswith("plain.jpg 'a b.jpg' 'c#1.jpg' ")  # hloc's where it can
    assert split_line(line, tmp_path / "f.txt", 1) == names
    assert split_line("   # only a comment", tmp_path / "f.txt", 2) == []
    with pytest.raises(DataError, match="line 3 of .*f.txt cannot be read"):
        split_line("'a b.jpg c.jpg", tmp_path / "f.txt", 3)


def test_a_failed_write_leaves_the_old_file_and_no_partial(tmp_path, monkeypatch):
    path = tmp_path / "sub" / "pairs.txt"
    write_lines(path, ["a b\n", "c d\n"])
    assert path.read_text() == "a b\nc d\n"

    def lines():
        yield "e f\n"
        raise KeyboardInterrupt  # Ctrl-C while the lines are made

    with pytest.raises(KeyboardInterrupt):
        write_lines(path, lines())
    assert path.read_text() == "a b\nc d\n"

    def no_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", no_replace)
    with pytest.raises(OSError, match="disk full"):
        write_text(path, "new\n")
    assert path.read_text() == "a b\nc d\n"
    assert sorted(p.name for p in path.parent.iterdir()) == ["pairs.txt"]


def test_an_existing_file_is_replaced_only_when_asked(tmp_path):
    path = tmp_path / "poses.txt"
    check_new(path, False, "poses file")  # nothing there: fine
    path.write_text("x\n")
    with pytest.raises(DataError, match="poses file .*poses.txt already exists"):
        check_new(path, False, "poses file")
    check_new(path, True, "poses file")
