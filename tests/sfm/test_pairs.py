"""Pair selection on constructed collections whose answers can be checked by hand."""

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.sfm.pairs import (
    PairsConfig,
    PairSources,
    check_model,
    dedupe_pairs,
    make_pairs,
    pairs_covisibility,
    pairs_from_ranking,
    pairs_loop_closures,
    pairs_spatial,
    poses_of_model,
    read_pairs,
    write_pairs,
)

NAMES = [f"f{i}.jpg" for i in range(6)]


def test_dedupe_drops_self_and_reversed_pairs():
    pairs = [("a", "b"), ("b", "a"), ("a", "a"), ("c", "a"), ("a", "c")]
    assert dedupe_pairs(pairs) == [("a", "b"), ("c", "a")]


def test_retrieval_top_k_pairs():
    ranking = {"a": ["b", "c", "d"], "b": ["a", "d", "c"], "c": ["d", "a", "b"]}
    assert pairs_from_ranking(ranking, 1) == [("a", "b"), ("c", "d")]
    assert pairs_from_ranking(ranking, 2) == [
        ("a", "b"),
        ("a", "c"),
        ("b", "d"),
        ("c", "d"),
    ]
    with pytest.raises(ValueError):
        pairs_from_ranking(ranking, 0)


def test_loop_closures_only_beyond_the_window():
    # f0 looks like f5 (the sequence comes back to its start), f1 like f4.
    ranking = {
        "f0.jpg": ["f1.jpg", "f5.jpg", "f2.jpg"],
        "f1.jpg": ["f0.jpg", "f4.jpg"],
        "f5.jpg": ["f4.jpg", "f0.jpg"],
    }
    loops = pairs_loop_closures(NAMES, ranking, k=1, window=2)
    assert loops == [("f0.jpg", "f5.jpg"), ("f1.jpg", "f4.jpg")]


def test_sequential_with_loop_closures_through_make_pairs(monkeypatch, tmp_path):
    ranking = {n: [] for n in NAMES}
    ranking["f0.jpg"] = ["f1.jpg", "f5.jpg"]
    asked = []

    def rank(images, queries, conf, *args):
        asked.append(conf.depth)
        return ranking

    monkeypatch.setattr("oamatcher_sfm.sfm.pairs.rank_images", rank)
    conf = PairsConfig(method="sequential", window=1, loop_closures=1)
    pairs = make_pairs(conf, NAMES, PairSources(root=tmp_path))
    # Deep enough for one loop closure behind the two frames of the window.
    assert asked == [3]
    expect = [(NAMES[i], NAMES[i + 1]) for i in range(5)] + [("f0.jpg", "f5.jpg")]
    assert pairs == expect
    path = write_pairs(tmp_path / "pairs.txt", pairs)
    assert path.read_text().splitlines()[-1] == "f0.jpg f5.jpg"
    assert read_pairs(path) == expect


def test_sequential_pairs_follow_frame_numbers_not_text_order(tmp_path):
    # ffmpeg's frame%d.jpg: sorted as text, frame1 was paired with frame10
    names = sorted(f"v/frame{i}.jpg" for i in (1, 2, 3, 9, 10, 11))
    assert names[:2] == ["v/frame1.jpg", "v/frame10.jpg"]
    conf = PairsConfig(method="sequential", window=1)
    pairs = make_pairs(conf, names, PairSources(root=tmp_path))
    assert [(a[7:-4], b[7:-4]) for a, b in pairs] == [
        ("1", "2"),
        ("2", "3"),
        ("3", "9"),
        ("9", "10"),
        ("10", "11"),
    ]
    # zero-padded names, and folders before their frames, keep their order
    padded = ["a/f0009.jpg", "a/f0010.jpg", "b/f0001.jpg", "b2/x.jpg", "b10/x.jpg"]
    pairs = make_pairs(conf, padded, PairSources(root=tmp_path))
    assert [b for _, b in pairs] == [
        "a/f0010.jpg",
        "b/f0001.jpg",
        "b2/x.jpg",
        "b10/x.jpg",
    ]


def test_a_pairs_line_of_bare_names_with_spaces_says_to_quote_them(tmp_path):
    # as hloc's pairs_from_* write them: a reader cannot tell where a name ends
    path = tmp_path / "pairs.txt"
    path.write_text("a b.jpg c.jpg\n")
    with pytest.raises(DataError, match=r"has 3 fields; .* in quotes, as 'a b.jpg'"):
        read_pairs(path)
    path.write_text("'a b.jpg' c.jpg\n")
    assert read_pairs(path) == [("a b.jpg", "c.jpg")]
    path.write_text("a.jpg\n")
    with pytest.raises(
        DataError, match=r"has 1 field; each line must be `name0 name1`$"
    ):
        read_pairs(path)


def _model() -> pycolmap.Reconstruction:
    """Images a, b, c on the x axis looking down +z; a-b share 2 points, b-c 1."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.PINHOLE, 100.0, 200, 100
    )
    rec.add_camera_with_trivial_rig(cam)
    for i, name in enumerate(["a.jpg", "b.jpg", "c.jpg"], 1):
        image = pycolmap.Image(
            name=name, keypoints=np.zeros((4, 2)), camera_id=1, image_id=i
        )
        pose = pycolmap.Rigid3d(np.hstack([np.eye(3), [[-float(i)], [0], [0]]]))
        rec.add_image_with_trivial_frame(image, pose)
    for elements in ([(1, 0), (2, 0)], [(1, 1), (2, 1)], [(2, 2), (3, 0)]):
        track = pycolmap.Track()
        for image_id, idx in elements:
            track.add_element(image_id, idx)
        rec.add_point3D(np.array([0.0, 0.0, 5.0]), track)
    return rec


def test_covisibility_top_k_by_shared_points():
    rec = _model()
    assert pairs_covisibility(rec, 1) == [("a.jpg", "b.jpg"), ("c.jpg", "b.jpg")]
    assert pairs_covisibility(rec, 2) == [("a.jpg", "b.jpg"), ("b.jpg", "c.jpg")]
    assert pairs_covisibility(rec, 2, min_shared=2) == [("a.jpg", "b.jpg")]
    conf = PairsConfig(method="covisibility", num_pairs=2)
    pairs = make_pairs(conf, ["a.jpg", "b.jpg"], PairSources(model=rec))
    assert pairs == [("a.jpg", "b.jpg")]
    with pytest.raises(DataError, match="model"):
        make_pairs(conf, ["a.jpg"])


def test_spatial_nearest_centres_with_distance_and_angle():
    centres = {"a": [0, 0, 0], "b": [1, 0, 0], "c": [2.5, 0, 0], "d": [10, 0, 0]}
    centres = {k: np.array(v, float) for k, v in centres.items()}
    assert pairs_spatial(centres, 1) == [("a", "b"), ("c", "b"), ("d", "c")]
    assert pairs_spatial(centres, 1, max_distance=5) == [("a", "b"), ("c", "b")]
    dirs = {k: np.array([0, 0, 1.0]) for k in centres}
    dirs["b"] = np.array([1.0, 0, 0])  # b looks sideways: 90 deg from the others
    assert pairs_spatial(centres, 1, directions=dirs, max_angle=45) == [
        ("a", "c"),
        ("d", "c"),
    ]


def test_spatial_from_model_poses():
    rec = _model()
    centres, dirs = poses_of_model(rec)
    np.testing.assert_allclose(centres["b.jpg"], [2.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(dirs["c.jpg"], [0, 0, 1.0], atol=1e-12)
    conf = PairsConfig(method="spatial", num_pairs=1)
    names = ["a.jpg", "b.jpg", "c.jpg"]
    # b is 1 from both: the stable sort keeps the first name.
    assert make_pairs(conf, names, PairSources(model=rec)) == [
        ("a.jpg", "b.jpg"),
        ("c.jpg", "b.jpg"),
    ]


def test_a_reference_of_other_images_or_without_points_is_refused(caplog):
    rec = _model()
    check_model("covisibility", ["a.jpg", "b.jpg"], rec, Path("m"))  # fine
    check_model("exhaustive", ["x.jpg"], pycolmap.Reconstruction(), Path("m"))
    with pytest.raises(DataError, match=r"none of the 2 images is in model m, which "
                       r"holds 3 images \(such as 'a.jpg'\)"):  # fmt: skip
        check_model("spatial", ["x.jpg", "y.jpg"], rec, Path("m"))
    with caplog.at_level("WARNING"):
        check_model("spatial", ["a.jpg", "new.jpg", "b.jpg"], rec, Path("m"))
    assert "1 of 3 images are not in model m (such as 'new.jpg')" in caplog.text
    posed = pycolmap.Reconstruction(rec)  # the same poses, no 3D points
    for point_id in list(posed.point3D_ids()):
        posed.delete_point3D(point_id)
    check_model("spatial", ["a.jpg", "b.jpg"], posed, Path("m"))
    with pytest.raises(DataError, match="model m has no 3D points"):
        check_model("covisibility", ["a.jpg", "b.jpg"], posed, Path("m"))


def test_make_pairs_rejects_unknown_method():
    with pytest.raises(DataError, match="unknown pairs method"):
        make_pairs(PairsConfig(method="random"), NAMES)


def test_cli_pairs_writes_the_file(tmp_path, capsys):
    import cv2

    from oamatcher_sfm.cli import main

    (tmp_path / "img").mkdir()
    for i in range(4):
        cv2.imwrite(str(tmp_path / "img" / f"{i}.png"), np.zeros((16, 16, 3), np.uint8))
    (tmp_path / "img" / "notes.txt").write_text("not an image")
    out = tmp_path / "pairs.txt"
    args = ["pairs", "--images", str(tmp_path / "img"), "--output", str(out)]
    assert main([*args, "--method", "sequential", "--window", "1"]) == 0
    assert out.read_text() == "0.png 1.png\n1.png 2.png\n2.png 3.png\n"
    # An existing file is kept unless --overwrite (checked before any work).
    assert main([*args, "--method", "exhaustive"]) == 2
    assert "already exists; pass --overwrite" in capsys.readouterr().err
    assert out.read_text() == "0.png 1.png\n1.png 2.png\n2.png 3.png\n"
    assert main([*args, "--method", "exhaustive", "--overwrite"]) == 0
    assert len(out.read_text().splitlines()) == 6
    assert main([*args, "--method", "covisibility", "--overwrite"]) == 2
    assert "model" in capsys.readouterr().err
    assert len(out.read_text().splitlines()) == 6  # a failed run writes nothing
    # reconstruct's names of the options work too
    rec = _model()
    rec.write(str(tmp_path))
    again = [*args, "--overwrite", "--pairs", "covisibility", "--reference"]
    assert main([*again, str(tmp_path)]) == 2
    assert "none of the 4 images is in model" in capsys.readouterr().err
    assert len(out.read_text().splitlines()) == 6
    assert main([*args, "--overwrite", "--pairs", "sequential", "--window", "1"]) == 0
    assert len(out.read_text().splitlines()) == 3


def test_cli_pairs_names_the_files_it_leaves_out(tmp_path, caplog):
    # iPhone .HEIC photos and a linked folder were left out of the pairs without
    # a word ('1 pairs of 2 images'), where reconstruct names each
    import os

    import cv2

    from oamatcher_sfm.cli import main

    (tmp_path / "img").mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / "img" / name), np.zeros((16, 16, 3), np.uint8))
    (tmp_path / "img" / "IMG_1.HEIC").write_bytes(b"\0\0\0\x18ftypheic")
    os.symlink(tmp_path / "img", tmp_path / "img" / "loop")
    out = tmp_path / "pairs.txt"
    assert main(["pairs", "--images", str(tmp_path / "img"), "--output", str(out)]) == 0
    assert out.read_text() == "a.png b.png\n"
    skipped = [r.getMessage() for r in caplog.records if "skipping" in r.getMessage()]
    assert skipped == [
        "skipping IMG_1.HEIC: not an image file (extension .HEIC)",
        "skipping loop: a link to a folder, not followed (links can loop); give "
        "that folder as --images or link its files one by one",
    ]


def test_cli_pairs_refuses_a_name_with_a_line_break_before_any_work(
    tmp_path, capsys, monkeypatch
):
    import cv2

    from oamatcher_sfm.cli import main
    from oamatcher_sfm.sfm import pairs

    def no_work(*args, **kwargs):
        raise AssertionError("pairs were selected before the names were checked")

    monkeypatch.setattr(pairs, "make_pairs", no_work)
    (tmp_path / "img").mkdir()
    for name in ("a.png", "b\nc.png", "d.png"):
        cv2.imwrite(str(tmp_path / "img" / name), np.zeros((16, 16, 3), np.uint8))
    out = tmp_path / "pairs.txt"
    args = ["pairs", "--images", str(tmp_path / "img"), "--output", str(out)]
    assert main([*args, "--method", "retrieval"]) == 2
    assert capsys.readouterr().err == (
        "error: the image name 'b\\nc.png' holds a line break, which a list file "
        "(one entry a line) cannot hold; rename the image\n"
    )
    assert not out.exists()


def test_cli_pairs_of_one_image_or_none_is_a_sentence(tmp_path, capsys):
    import cv2

    from oamatcher_sfm.cli import main

    (tmp_path / "img").mkdir()
    out = tmp_path / "pairs.txt"
    args = ["pairs", "--images", str(tmp_path / "img"), "--output", str(out)]
    assert main(args) == 2
    assert capsys.readouterr().err.startswith("error: no image to pair in ")
    cv2.imwrite(str(tmp_path / "img" / "a.png"), np.zeros((16, 16, 3), np.uint8))
    for method in ("exhaustive", "sequential"):
        assert main([*args, "--method", method]) == 2
        err = capsys.readouterr().err
        assert "only one image (a.png) to pair in" in err and err.count("\n") == 1
    assert not out.exists()  # not an empty pairs file that matches nothing


def test_spatial_pairs_in_blocks_of_rows_are_the_same(monkeypatch):
    # the distance matrix is taken SPATIAL_ROWS images at a time: blocks of 7
    # rows give the pairs of one block of all 50
    from oamatcher_sfm.sfm import pairs as module

    rng = np.random.default_rng(0)
    centres = {f"{i:03d}.jpg": rng.uniform(0, 10, 3) for i in range(50)}
    dirs = {n: rng.normal(size=3) for n in centres}
    want = pairs_spatial(centres, 4, max_distance=3.0, directions=dirs, max_angle=90)
    monkeypatch.setattr(module, "SPATIAL_ROWS", 7)
    got = pairs_spatial(centres, 4, max_distance=3.0, directions=dirs, max_angle=90)
    assert got == want and len(want) > 30


def test_spatial_pairs_break_ties_by_name():
    # centres on a grid: many neighbours at one distance; the k nearest are the
    # first k by name among them, as a stable sort of the whole row gives
    centres = {f"{i:03d}": np.array([i % 5, i // 5, 0.0]) for i in range(25)}
    names = sorted(centres)
    pos = np.stack([centres[n] for n in names])
    for k in (1, 3, 8, 30):
        want = []
        for i, name in enumerate(names):
            dist = np.linalg.norm(pos - pos[i], axis=1)
            dist[i] = np.inf
            order = np.argsort(dist, kind="stable")[:k]
            want += [(name, names[j]) for j in order if np.isfinite(dist[j])]
        assert pairs_spatial(centres, k) == dedupe_pairs(want), k


def test_a_reference_run_of_several_models_says_which_gives_the_pairs(tmp_path, caplog):
    from oamatcher_sfm.sfm.pairs import reference_model

    rec, run = _model(), tmp_path / "run"
    for k in (0, 1):
        (run / "sparse" / str(k)).mkdir(parents=True)
        rec.write_binary(str(run / "sparse" / str(k)))
    (run / "summary.json").write_text('{"images_dir": "/photos"}')
    assert reference_model(run).num_reg_images() == rec.num_reg_images()
    assert (
        f"{run} holds 2 models: pairs from the largest, {run / 'sparse' / '0'} "
        f"(pass {run / 'sparse' / '1'} for another)"
    ) in caplog.text
    caplog.clear()
    reference_model(run / "sparse" / "1")
    assert "holds" not in caplog.text


def test_cli_pairs_names_the_options_its_method_does_not_use(tmp_path, caplog):
    import cv2

    from oamatcher_sfm.cli import main

    (tmp_path / "img").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "img" / f"{i}.png"), np.zeros((16, 16, 3), np.uint8))
    args = ["pairs", "--images", str(tmp_path / "img"), "--overwrite", "--output"]
    args.append(str(tmp_path / "pairs.txt"))
    # --window without --method sequential: exhaustive pairs, and one line says so
    assert main([*args, "--window", "1", "--weights", "x.pt"]) == 0
    assert len((tmp_path / "pairs.txt").read_text().splitlines()) == 3
    warned = "--window, --weights are not used by --method exhaustive"
    assert caplog.text.count(warned) == 1
    caplog.clear()
    assert main([*args, "--method", "sequential", "--window", "1"]) == 0
    assert "not used" not in caplog.text
    # typed with their defaults, as unused as other values
    assert PairsConfig().num_pairs == 10 and PairsConfig().window == 5
    assert main([*args, "--num-pairs", "10", "--window", "5"]) == 0
    assert "--num-pairs, --window are not used by --method exhaustive" in caplog.text


def test_cli_spatial_pairs_of_a_poses_file_keep_to_max_angle(tmp_path):
    from oamatcher_sfm.cli import main

    # c.jpg sits between a.jpg and b.jpg but is turned 180 degrees about y (its
    # optical axis opposite theirs); d.jpg is turned 20 degrees about y
    turn = np.radians(20) / 2
    poses = tmp_path / "poses.txt"
    poses.write_text(
        "a.jpg 1 0 0 0 0 0 0\nb.jpg 1 0 0 0 0.2 0 0\nc.jpg 0 0 1 0 0.1 0 0\n"
        f"d.jpg {np.cos(turn)} 0 {np.sin(turn)} 0 0.3 0 0\n"
    )
    out = tmp_path / "pairs.txt"
    args = ["pairs", "--poses", str(poses), "--output", str(out), "--method"]
    args += ["spatial", "--num-pairs", "3", "--overwrite", "--max-angle"]
    assert main([*args, "30"]) == 0
    assert out.read_text() == "a.jpg b.jpg\na.jpg d.jpg\nb.jpg d.jpg\n"
    assert main([*args, "10"]) == 0
    assert out.read_text() == "a.jpg b.jpg\n"


@pytest.mark.parametrize("method", ["exhaustive", "sequential", "retrieval"])
def test_cli_pairs_skip_and_name_the_files_reconstruct_skips(tmp_path, caplog, method):
    # exhaustive and sequential paired an empty, a truncated and a 1x480 image
    # (15 pairs of 6 images); retrieval dropped the 1x480 one without a word
    import cv2

    from oamatcher_sfm.cli import main

    img = tmp_path / "img"
    img.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        noise = rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)
        cv2.imwrite(str(img / f"{k}.jpg"), cv2.GaussianBlur(noise, (5, 5), 0))
    (img / "empty.jpg").write_bytes(b"")
    (img / "cut.jpg").write_bytes((img / "0.jpg").read_bytes()[:600])
    cv2.imwrite(str(img / "thin.png"), np.full((480, 1, 3), 128, np.uint8))
    out = tmp_path / "pairs.txt"
    args = ["pairs", "--images", str(img), "--output", str(out), "--method", method]
    assert main(args) == 0
    assert sorted(out.read_text().splitlines()) == [
        "0.jpg 1.jpg",
        "0.jpg 2.jpg",
        "1.jpg 2.jpg",
    ]
    said = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert said == [
        "skipping cut.jpg: the JPEG is truncated (no end marker); re-copy it",
        "skipping empty.jpg: the file is empty; remove or replace it",
        "skipping thin.png: it is too small to match (1x480, need 16 px or more on "
        "each side)",
    ]
