import cv2
import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.io.images import read_image
from oamatcher_sfm.io.lists import quote_name
from oamatcher_sfm.sfm.images import list_image_files, read_image_list, scan_images


def test_image_kinds_read_alike_by_us_and_colmap(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "sub").mkdir()
    cv2.imwrite(str(tmp_path / "g16.png"), rng.integers(0, 65535, (30, 40), np.uint16))
    cv2.imwrite(str(tmp_path / "gray.jpg"), rng.integers(0, 255, (50, 20), np.uint8))
    cv2.imwrite(
        str(tmp_path / "sub" / "rgba.png"), rng.integers(0, 255, (25, 35, 4), np.uint8)
    )
    (tmp_path / ".hidden.jpg").write_bytes(b"")
    (tmp_path / "readme.md").write_text("x")
    names, skipped = list_image_files(tmp_path)
    assert names == ["g16.png", "gray.jpg", "sub/rgba.png"]
    assert list(skipped) == ["readme.md"]
    infos, skipped = scan_images(tmp_path, progress=False)
    assert [i.name for i in infos] == names and [i.folder for i in infos] == [
        "",
        "",
        "sub",
    ]
    for info in infos:
        up = read_image(info.path)
        bitmap = pycolmap.Bitmap.read(str(info.path), False)
        assert up.shape == (info.height, info.width, 3) and up.dtype == np.uint8
        assert (bitmap.width, bitmap.height) == (info.width, info.height)
        assert info.orientation == 1 and info.focal is None


def test_links_the_scan_does_not_follow_are_reported(tmp_path):
    # they were passed over in silence: a linked folder of photos went unused
    root, other = tmp_path / "images", tmp_path / "other"
    root.mkdir()
    other.mkdir()
    for folder in (root, other):
        cv2.imwrite(str(folder / "a.png"), np.zeros((20, 20), np.uint8))
    (root / "b.png").symlink_to(other / "a.png")  # a link to a file is read
    (root / "more").symlink_to(other)
    (root / "gone.jpg").symlink_to(tmp_path / "missing.jpg")
    (root / "x.jpg").symlink_to(root / "y.jpg")
    (root / "y.jpg").symlink_to(root / "x.jpg")
    names, skipped = list_image_files(root)
    assert names == ["a.png", "b.png"]
    assert sorted(skipped) == ["gone.jpg", "more", "x.jpg", "y.jpg"]
    assert skipped["more"].startswith("a link to a folder, not followed")
    for name in ("gone.jpg", "x.jpg", "y.jpg"):
        assert skipped[name].startswith("a broken link (its target is missing")


def test_files_in_hidden_folders_are_left_out_as_glob_does(tmp_path):
    # a viewer's .thumbnails copies and a .git store were matched as photos
    root = tmp_path / ".photos"  # the folder given may itself be hidden
    for folder in ("", ".thumbnails", ".git/objects", "sub/.cache", "sub"):
        (root / folder).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / folder / "a.png"), np.zeros((20, 20), np.uint8))
    (root / ".git" / "HEAD").write_text("ref: refs/heads/main\n")
    (root / "sub" / ".cache" / "notes.txt").write_text("x")
    (root / "readme.md").write_text("x")
    names, skipped = list_image_files(root)
    assert names == ["a.png", "sub/a.png"]
    assert list(skipped) == ["readme.md"]
    assert [i.name for i in scan_images(root, progress=False)[0]] == names


def test_tiny_images_are_skipped_before_matching(tmp_path):
    rng = np.random.default_rng(1)
    cv2.imwrite(str(tmp_path / "ok.png"), rng.integers(0, 255, (40, 60), np.uint8))
    cv2.imwrite(str(tmp_path / "dot.png"), np.zeros((1, 1), np.uint8))
    cv2.imwrite(str(tmp_path / "line.png"), np.zeros((4, 300), np.uint8))
    infos, skipped = scan_images(tmp_path, progress=False)
    assert [i.name for i in infos] == ["ok.png"]
    assert sorted(skipped) == ["dot.png", "line.png"]
    assert "too small" in skipped["dot.png"] and "1x1" in skipped["dot.png"]


def test_a_strip_too_narrow_at_the_matching_size_is_skipped(tmp_path):
    rng = np.random.default_rng(3)
    cv2.imwrite(str(tmp_path / "strip.png"), rng.integers(0, 255, (40, 2000), np.uint8))
    cv2.imwrite(str(tmp_path / "wide.png"), rng.integers(0, 255, (300, 2000), np.uint8))
    infos, skipped = scan_images(tmp_path, progress=False, resize_max=320)
    assert [i.name for i in infos] == ["wide.png"]  # 320x48 as matched
    assert skipped == {
        "strip.png": "it is too narrow to match at --resize 320 (2000x40 is matched "
        "at 320x6, need 16 px or more on each side); give --resize 800 or more, or "
        "crop it into pieces"
    }
    for resize_max in (800, None):  # matched at 800x16, or as stored
        infos, skipped = scan_images(tmp_path, progress=False, resize_max=resize_max)
        assert len(infos) == 2 and skipped == {}


def test_image_digest_is_of_the_file_content(tmp_path):
    rng = np.random.default_rng(2)
    a = rng.integers(0, 255, (40, 60), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), a)
    cv2.imwrite(str(tmp_path / "b.png"), a)
    first = {i.name: i.digest for i in scan_images(tmp_path, progress=False)[0]}
    assert first["a.png"] == first["b.png"] and len(first["a.png"]) == 64
    cv2.imwrite(str(tmp_path / "b.png"), 255 - a)  # replaced in place, same name
    second = {i.name: i.digest for i in scan_images(tmp_path, progress=False)[0]}
    assert second["a.png"] == first["a.png"] and second["b.png"] != first["b.png"]


def test_an_image_list_reads_names_with_a_hash_or_quotes(tmp_path):
    # `photo#1.jpg` was cut to `photo` ("names 1 files missing: photo")
    names = ["photo#1.jpg", "#2.jpg", "a b.jpg", "it's.jpg"]
    for name in names:
        cv2.imwrite(str(tmp_path / name), np.zeros((20, 20), np.uint8))
    lines = [
        "# kept for the model",
        "photo#1.jpg  # the first",
        quote_name("#2.jpg"),
        "a b.jpg",
        quote_name("it's.jpg") + "  # quoted as the pairs files are",
        "",
    ]
    (tmp_path / "list.txt").write_text("\n".join(lines))
    assert read_image_list(tmp_path / "list.txt", tmp_path) == names
    (tmp_path / "list.txt").write_text("'a b.jpg' 'it''s.jpg'\n")
    with pytest.raises(DataError, match="line 1 of image list .* holds 2 quoted"):
        read_image_list(tmp_path / "list.txt", tmp_path)


def test_copies_of_one_photo_are_named_in_a_warning(tmp_path, caplog):
    rng = np.random.default_rng(5)
    a = rng.integers(0, 255, (40, 60), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), a)
    cv2.imwrite(str(tmp_path / "b.png"), 255 - a)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "a copy.png").write_bytes((tmp_path / "a.png").read_bytes())
    (tmp_path / "link.png").symlink_to(tmp_path / "a.png")
    with caplog.at_level("WARNING"):
        infos, skipped = scan_images(tmp_path, progress=False)
    assert len(infos) == 4 and skipped == {}  # warned about, still used
    warnings = [r.getMessage() for r in caplog.records if "same bytes" in r.message]
    assert warnings == [
        "a.png, link.png, sub/a copy.png hold the same bytes (one photo under 3 "
        "names): they are matched with no parallax and registered at the same "
        "place; remove the copies unless that is meant"
    ]


def test_an_image_list_names_images_inside_the_folder_one_way(tmp_path):
    root = tmp_path / "images"
    (root / "sub").mkdir(parents=True)
    cv2.imwrite(str(root / "a.png"), np.zeros((20, 20), np.uint8))
    cv2.imwrite(str(tmp_path / "out.png"), np.zeros((20, 20), np.uint8))
    for name, hint in [
        ("./a.png", "write a.png"),
        ("sub/../a.png", "write a.png"),
        ("../out.png", "keep to the images under it"),
        ("../images/sub/b.png", "write sub/b.png"),
        (str(tmp_path / "out.png"), "keep to the images under it"),
        (str(root / "sub" / "b.png"), "write sub/b.png"),  # was 'keep to the images'
        (str(root), "keep to the images under it"),
    ]:
        (tmp_path / "list.txt").write_text(f"a.png\n{name}\n")
        with pytest.raises(DataError, match=f"image list .* names the image.*{hint}$"):
            read_image_list(tmp_path / "list.txt", root)
    (tmp_path / "list.txt").write_text("a.png\n")
    assert read_image_list(tmp_path / "list.txt", root) == ["a.png"]


def test_run_folders_inside_the_image_folder_are_left_out(tmp_path):
    # `reconstruct --images DIR --output DIR/out` run twice matched its own
    # out/model.png and out/pairs.png as photos (registered 6 of 8)
    root = tmp_path / "photos"
    runs = {
        "out": "reconstruct.log",  # a reconstruct / triangulate run
        "busy": ".oamatcher-sfm.lock",  # a run still writing
        "eval": "summary.json",  # with matches.h5: an eval run's figures
        "mvs": "run-colmap-geometric.sh",  # undistorted copies (export, COLMAP)
    }
    for folder in (
        "",
        "mine",
        "out",
        "out/sparse",
        "busy",
        "eval/figures",
        "mvs/images",
    ):
        (root / folder).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / folder / "a.png"), np.zeros((20, 20), np.uint8))
    for folder, marker in runs.items():
        (root / folder / marker).write_text("{}")
    (root / "eval" / "matches.h5").write_bytes(b"")
    (root / "mine" / "summary.json").write_text("{}")  # someone's file, no run
    names, skipped = list_image_files(root)
    assert names == ["a.png", "mine/a.png"]
    assert sorted(skipped) == ["busy/", "eval/", "mine/summary.json", "mvs/", "out/"]
    assert "oamatcher-sfm reconstruction" in skipped["out/"]
    assert "oamatcher-sfm evaluation" in skipped["eval/"]
    assert [i.name for i in scan_images(root, progress=False)[0]] == names
