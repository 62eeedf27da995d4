"""Name lists: quoting, atomic writes, and refusing to replace a file."""

import errno
import os

import pycolmap
import pytest

from oamatcher_sfm.errors import DataError, DiskFullError
from oamatcher_sfm.io.lists import (
    check_new,
    quote_name,
    read_lines,
    split_line,
    strip_comment,
    write_lines,
    write_text,
)


def test_names_round_trip_through_a_line(tmp_path):
    names = ["plain.jpg", "a b.jpg", "c#1.jpg", "it's.jpg", 'q"x.jpg', "back\\s.jpg"]
    line = " ".join(quote_name(n) for n in names) + "  # a comment\n"
    assert line.startswith("plain.jpg 'a b.jpg' c#1.jpg ")  # hloc's where it can
    assert split_line(line, tmp_path / "f.txt", 1) == names
    assert split_line("   # only a comment", tmp_path / "f.txt", 2) == []
    with pytest.raises(DataError, match="line 3 of .*f.txt cannot be read"):
        split_line("'a b.jpg c.jpg", tmp_path / "f.txt", 3)


def test_a_windows_path_outside_quotes_is_named_not_read_without_backslashes(
    tmp_path,
):
    # the shell rules read sub\deeper\n.jpg as 'subdeepern.jpg', which match
    # then reported missing; hloc reads the backslashes as letters
    path = tmp_path / "pairs.txt"
    with pytest.raises(DataError) as err:
        split_line("sub\\deeper\\n.jpg b.jpg", path, 4)
    assert str(err.value) == (
        f"line 4 of {path} names 'sub\\deeper\\n.jpg': names use '/' between "
        "folders (write sub/deeper/n.jpg), and a name holding a backslash is "
        "written in quotes"
    )
    # the escapes of the shell rules, and backslashes inside quotes, still read
    line = "a\\ b.jpg \\#1.jpg 'c\\d.jpg' \"e\\\\f.jpg\" it\\'s.jpg"
    assert split_line(line, path, 5) == [
        "a b.jpg",
        "#1.jpg",
        "c\\d.jpg",
        "e\\f.jpg",
        "it's.jpg",
    ]


NAMES = {  # name -> as a list writes it
    "a#b.jpg": "a#b.jpg",
    "x/y#1/z#.jpg": "x/y#1/z#.jpg",
    "é#ü/名前.png": "é#ü/名前.png",
    "#a.jpg": "'#a.jpg'",
    "a b.jpg": "'a b.jpg'",
    "a\tb.jpg": "'a\tb.jpg'",
    "it's.jpg": "'it'\"'\"'s.jpg'",
    '"q".jpg': "'\"q\".jpg'",
    "back\\s.jpg": "'back\\s.jpg'",
    "dir one/#1 x.jpg": "'dir one/#1 x.jpg'",
}


def test_only_names_the_reader_would_misread_are_quoted(tmp_path):
    # hloc's and COLMAP's readers split at spaces and know no quotes: every
    # name holding a `#` was quoted ('a#b.jpg'), which they read as "'a#b.jpg'"
    from oamatcher_sfm.sfm.images import read_image_list
    from oamatcher_sfm.sfm.pairs import read_pairs, write_pairs
    from oamatcher_sfm.sfm.poses import read_poses, read_query_list, write_poses

    assert {n: quote_name(n) for n in NAMES} == NAMES
    names = list(NAMES)
    pairs = list(zip(names, names[1:] + names[:1], strict=True))
    assert read_pairs(write_pairs(tmp_path / "pairs.txt", pairs)) == pairs
    pose = pycolmap.Rigid3d(pycolmap.Rotation3d([0.1, 0.2, 0.3, 0.9]), [1, 2, 3])
    poses = read_poses(write_poses(tmp_path / "poses.txt", dict.fromkeys(names, pose)))
    assert list(poses) == names
    for name in names:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).touch()
    write_lines(tmp_path / "list.txt", (quote_name(n) + "\n" for n in names))
    assert read_image_list(tmp_path / "list.txt", tmp_path) == names
    assert read_query_list(tmp_path / "list.txt") == (names, {})


@pytest.mark.parametrize(
    ("line", "fields"),
    [
        ("photo#1.jpg photo#2.jpg", ["photo#1.jpg", "photo#2.jpg"]),
        ("a#.jpg b.jpg  # a comment", ["a#.jpg", "b.jpg"]),
        ("a.jpg b.jpg\t#tab, then a comment", ["a.jpg", "b.jpg"]),
        ("#a.jpg b.jpg", []),
        ("'#1.jpg' b.jpg", ["#1.jpg", "b.jpg"]),
        ("\\#1.jpg 'x #y.jpg'#z #c", ["#1.jpg", "x #y.jpg#z"]),
        ('"a b#.jpg" c.jpg', ["a b#.jpg", "c.jpg"]),
        ("a\\ #b.jpg c.jpg", ["a #b.jpg", "c.jpg"]),
        ('"a\\" #b.jpg" c.jpg', ['a" #b.jpg', "c.jpg"]),
    ],
)
def test_a_hash_starts_a_comment_only_at_the_start_or_after_a_space(
    tmp_path, line, fields
):
    # shlex cut `photo#1.jpg` at the `#`: "line 1 of pairs file has 1 fields"
    assert split_line(line, tmp_path / "pairs.txt", 1) == fields


def test_image_lists_and_pairs_files_share_the_comment_rule():
    # an image list line is its name as written: quotes are part of it
    assert strip_comment("it's #1.jpg", quotes=False) == "it's "
    assert strip_comment("it's #1.jpg") == "it's #1.jpg"  # an open quote
    assert strip_comment("photo#1.jpg # the first", quotes=False) == "photo#1.jpg "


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


def _disk_fills_midway(monkeypatch):
    """Path.write_bytes writes half its data, then the disk is full."""
    from pathlib import Path

    def half_then_full(self, data):
        with open(self, "wb") as f:
            f.write(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_bytes", half_then_full)


def test_a_full_disk_keeps_the_old_file_and_says_so_in_one_sentence(
    tmp_path, monkeypatch, capsys
):
    # it was OSError's traceback, naming the temporary .partial file
    import cv2
    import numpy as np

    from oamatcher_sfm.cli import main

    for k in range(3):
        cv2.imwrite(str(tmp_path / f"{k}.png"), np.full((90, 120), 40 * k, np.uint8))
    out = tmp_path / "lists" / "pairs.txt"
    write_text(out, "0.png 1.png\n")
    with monkeypatch.context() as full:
        _disk_fills_midway(full)
        with pytest.raises(DiskFullError, match=f"the disk is full: {out} could"):
            write_text(out, "0.png 2.png\n" * 100)
        argv = ["pairs", "--images", str(tmp_path), "--output", str(out)]
        assert main([*argv, "--overwrite"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [f"error: {DiskFullError(out)}"] and "rerun the same" in err[0]
    assert out.read_text() == "0.png 1.png\n"
    assert sorted(p.name for p in out.parent.iterdir()) == ["pairs.txt"]
    assert main([*argv, "--overwrite"]) == 0  # space freed: the same command
    assert out.read_text().splitlines() == ["0.png 1.png", "0.png 2.png", "1.png 2.png"]
    # a full disk met by another writer (a log line) is the same sentence
    from oamatcher_sfm.sfm import pairs

    def log_line(*args):
        raise OSError(errno.ENOSPC, "No space left on device", "run.log")

    monkeypatch.setattr(pairs, "write_pairs", log_line)
    assert main([*argv, "--overwrite"]) == 2
    assert capsys.readouterr().err.endswith(f"error: {DiskFullError('run.log')}\n")


def test_an_existing_file_is_replaced_only_when_asked(tmp_path):
    path = tmp_path / "poses.txt"
    check_new(path, False, "poses file")  # nothing there: fine
    path.write_text("x\n")
    with pytest.raises(DataError, match="poses file .*poses.txt already exists"):
        check_new(path, False, "poses file")
    check_new(path, True, "poses file")
    with pytest.raises(DataError, match="poses file .* is a folder"):
        check_new(tmp_path, True, "poses file")  # even with --overwrite
    # under a file, its folder cannot be made: said before any work, not at the end
    with pytest.raises(DataError, match="poses.txt/a/p.txt lies under the file .*"):
        check_new(path / "a" / "p.txt", True, "poses file")


def test_every_list_reader_says_what_is_wrong_with_a_file_that_is_not_a_list(
    tmp_path, shared_data
):
    from oamatcher_sfm.sfm.images import read_image_list
    from oamatcher_sfm.sfm.pairs import read_pairs
    from oamatcher_sfm.sfm.poses import read_poses, read_query_list

    photo = shared_data / "strecha" / "fountain-P11" / "images" / "0000.jpg"
    readers = {
        "pairs file": read_pairs,
        "query list": read_query_list,
        "poses file": read_poses,
        "image list": lambda p: read_image_list(p, tmp_path),
    }
    for what, read in readers.items():
        with pytest.raises(DataError, match=f"{what} .*0000.jpg is not a text file"):
            read(photo)  # a photo passed where the list goes
    with pytest.raises(DataError, match="query list .* is not a file"):
        read_query_list(tmp_path)  # a folder
    with pytest.raises(DataError, match="query list .*none.txt is not a file"):
        read_query_list(tmp_path / "none.txt")
    # Windows editors start the file with a byte-order mark: not part of a name.
    (tmp_path / "pairs.txt").write_text("\ufeffa.jpg b.jpg\n", encoding="utf-8")
    assert read_lines(tmp_path / "pairs.txt", "pairs file") == ["a.jpg b.jpg"]
    assert read_pairs(tmp_path / "pairs.txt") == [("a.jpg", "b.jpg")]


def test_an_append_on_a_full_disk_leaves_the_file_as_it_was(tmp_path, disk_with_room):
    from oamatcher_sfm.io import lists

    old, new = tmp_path / "old.jsonl", tmp_path / "new.jsonl"
    old.write_text('{"step": 1}\n')
    disk_with_room(lists, 5)
    for path in (old, new):
        with pytest.raises(DiskFullError, match=f"^the disk is full: {path} could"):
            lists.append_text(path, '{"step": 2}\n')
    assert old.read_text() == '{"step": 1}\n' and not new.exists()
    lists.append_text(old, "")  # nothing to write: no room needed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.jsonl"]
