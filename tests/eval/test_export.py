"""Protocol resizing and the match cache of the eval runs."""

from __future__ import annotations

import numpy as np
import pytest

from oamatcher_sfm.errors import DataError
from oamatcher_sfm.eval.export import (
    MatchCache,
    ResizeConfig,
    protocol_size,
    resize_for_protocol,
)


def test_protocol_sizes():
    megadepth = ResizeConfig(max_side=840, divisor=8)
    assert protocol_size(1600, 1200, megadepth) == (840, 624)  # 630 -> 624
    assert protocol_size(1200, 1600, megadepth) == (624, 840)
    assert protocol_size(600, 400, megadepth) == (840, 560)  # LoFTR upscales too
    assert protocol_size(1296, 968, ResizeConfig(size=(640, 480), divisor=8)) == (
        640,
        480,
    )
    hpatches = ResizeConfig(short_side=480, divisor=8)
    assert protocol_size(800, 640, hpatches) == (600, 480)
    assert protocol_size(329, 278, hpatches) == (568, 480)
    image = np.zeros((640, 800, 3), np.uint8)
    small, scale = resize_for_protocol(image, hpatches)
    assert small.shape == (480, 600, 3) and scale == (0.75, 0.75)
    same, one = resize_for_protocol(image, ResizeConfig())
    assert same is image and one == (1.0, 1.0)


def test_match_cache_round_trip_and_signature(tmp_path):
    result = {
        "keypoints0": np.array([[1.5, 2.5]]),
        "keypoints1": np.array([[3.0, 4.0]]),
        "scores": np.array([0.9]),
        "overlap_mask0": np.ones((2, 3), bool),
        "time_s": 0.25,
        "size0": (800, 640),
        "size1": (640, 480),
    }
    path = tmp_path / "matches.h5"
    with MatchCache(path, "sift a") as cache:
        assert "s/a_s/b" not in cache
        cache.write("s/a_s/b", result)
    with MatchCache(path, "sift a") as cache:
        back = cache.read("s/a_s/b")
        np.testing.assert_allclose(back["keypoints0"], [[1.5, 2.5]])
        assert back["overlap_mask0"].shape == (2, 3) and back["time_s"] == 0.25
        assert back["size1"] == (640, 480) and "overlap_mask1" not in back
        with pytest.raises(DataError, match="not in the match cache"):
            cache.read("missing")
    with pytest.raises(DataError, match="other matcher settings"):
        MatchCache(path, "sift b").__enter__()


def test_an_unreadable_match_cache_is_moved_aside(tmp_path, caplog):
    path = tmp_path / "matches.h5"
    result = {"keypoints0": [[1.5, 2.5]], "keypoints1": [[3, 4]], "scores": [0.5]}
    result |= {"time_s": 0.25, "size0": (800, 640), "size1": (640, 480)}
    with MatchCache(path, "sift a") as cache:
        cache.write("s/a_s/b", result)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with MatchCache(path, "sift a") as cache:
        assert "s/a_s/b" not in cache  # matched again
    aside = tmp_path / "matches.unreadable.h5"
    assert aside.read_bytes() == data[: len(data) // 2]
    assert f"{path} cannot be read" in caplog.text


def test_summaries_and_tables_are_replaced_whole_or_not_at_all(tmp_path, monkeypatch):
    from oamatcher_sfm.eval.export import write_csv, write_json
    from oamatcher_sfm.io import lists

    summary, table = tmp_path / "summary.json", tmp_path / "pairs.csv"
    write_json(summary, {"auc@5": 0.5, "pairs": 2})
    write_csv(table, ["a", "b"], [{"a": 1, "b": "x y", "_hidden": 0}])
    assert table.read_bytes() == b"a,b\r\n1,x y\r\n"  # as csv writes files
    before = summary.read_text(), table.read_text()

    def killed(*_):  # a run stopped before the new file is moved into place
        raise KeyboardInterrupt

    monkeypatch.setattr(lists.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        write_json(summary, {"auc@5": float("nan"), "pairs": 3})
    with pytest.raises(KeyboardInterrupt):
        write_csv(table, ["a", "b"], [{"a": 2, "b": "z"}])
    assert (summary.read_text(), table.read_text()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pairs.csv", "summary.json"]


@pytest.mark.parametrize("command", ["eval-pose", "eval-homography"])
def test_an_output_that_is_a_file_is_one_sentence(
    shared_data, tmp_path, capsys, command
):
    from oamatcher_sfm.cli import main

    taken = tmp_path / "results.txt"
    taken.write_text("someone's notes")
    inputs = {
        "eval-pose": ["--scene-info", shared_data / "strecha/Herz-Jesus-P8"],
        "eval-homography": ["--data", shared_data / "homography/graf"],
    }[command]
    for output in (taken, taken / "run"):
        argv = [command, *inputs, "--output", output, "--matcher", "sift"]
        assert main([str(a) for a in argv]) == 2
        err = capsys.readouterr().err
        assert (
            err
            == f"error: --output {output} is a file (or inside one); give a folder\n"
        )
    assert taken.read_text() == "someone's notes"


def test_an_output_of_something_else_is_left_as_it_was(shared_data, tmp_path, capsys):
    from oamatcher_sfm.cli import main

    graf = shared_data / "homography" / "graf"
    data = tmp_path / "graf"
    data.mkdir()
    (data / "pairs.txt").write_text(
        f"{graf}/img1.png {graf}/img2.png {graf}/H_img1_img2.txt\n"
    )
    run = tmp_path / "reconstruction"  # what `reconstruct` leaves
    (run / "sparse" / "0").mkdir(parents=True)
    (run / "summary.json").write_text('{"finished": true, "images_dir": "/photos"}')
    (run / "matches.h5").write_bytes(b"the run's hloc matches")
    notes = tmp_path / "notes"  # or a folder of someone's own summary
    notes.mkdir()
    (notes / "summary.json").write_text('{"mine": 1}')
    before = {
        p: p.read_bytes() for p in (*run.iterdir(), *notes.iterdir()) if p.is_file()
    }
    argv = ["eval-homography", "--data", str(data), "--matcher", "sift"]
    for output, first in ((run, "sparse"), (notes, "summary.json")):
        for extra in ([], ["--overwrite"]):
            assert main([*argv, "--output", str(output), *extra]) == 2
            err = capsys.readouterr().err
            assert f"--output {output} holds files that are not of an eval run" in err
            assert f"(first: {first})" in err
    assert {p: p.read_bytes() for p in before} == before
    assert sorted(p.name for p in notes.iterdir()) == ["summary.json"]
    out = tmp_path / "eval"  # an earlier eval run's folder is reused
    for _ in range(2):
        assert main([*argv, "--output", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "matches.h5",
        "pairs.csv",
        "summary.json",
    ]


def test_one_run_at_a_time_holds_the_cache_and_its_folder(tmp_path):
    result = {
        "keypoints0": np.array([[1.0, 2.0]]),
        "keypoints1": np.array([[3.0, 4.0]]),
        "scores": np.array([0.5]),
        "time_s": 0.1,
        "size0": (8, 8),
        "size1": (8, 8),
    }
    path = tmp_path / "run" / "matches.h5"
    with MatchCache(path, "sift a") as cache:
        cache.write("s/a_s/b", result)
        # a second run, rematching with --overwrite, while the first writes
        with pytest.raises(DataError, match=r"--output .*run is in use by another"):
            MatchCache(path, "sift a", fresh=True).__enter__()
        assert "s/a_s/b" in cache
    with MatchCache(path, "sift a") as cache:  # released: cached, then dropped
        assert "s/a_s/b" in cache
    with MatchCache(path, "sift a", fresh=True) as cache:
        assert "s/a_s/b" not in cache
    with pytest.raises(DataError, match="other matcher settings"):
        MatchCache(path, "sift b").__enter__()
    assert [p.name for p in path.parent.iterdir()] == ["matches.h5"]  # no lock left


def test_eval_caches_of_16_bit_images_by_the_older_reader_are_not_held(tmp_path):
    # a pair was held while both files' sha256 matched, whatever read them
    import hashlib

    import cv2

    from oamatcher_sfm.io.images import image_file_digest

    rng = np.random.default_rng(2)
    photo = rng.integers(0, 256, (24, 32, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), photo)
    cv2.imwrite(str(tmp_path / "b.png"), photo.astype(np.uint16) * 16)  # 12-bit
    cv2.imwrite(str(tmp_path / "c.jpg"), photo)
    paths = {n: tmp_path / n for n in ("a.png", "b.png", "c.jpg")}
    sha = {n: hashlib.sha256(p.read_bytes()).hexdigest() for n, p in paths.items()}
    assert image_file_digest(paths["a.png"]) == sha["a.png"]  # 8-bit: as before
    assert image_file_digest(paths["c.jpg"]) == sha["c.jpg"]
    assert image_file_digest(paths["b.png"]).startswith(sha["b.png"] + " ")
    result = {
        "keypoints0": np.zeros((1, 2)),
        "keypoints1": np.zeros((1, 2)),
        "scores": np.ones(1),
        "time_s": 0.1,
        "size0": (32, 24),
        "size1": (32, 24),
    }
    with MatchCache(tmp_path / "matches.h5", "sift a") as cache:
        for key, (n0, n1) in {
            "ac": ("a.png", "c.jpg"),
            "ab": ("a.png", "b.png"),
        }.items():
            cache.write(key, {**result, "digests": (sha[n0], sha[n1])})  # old keys
        assert cache.holds("ac", (paths["a.png"], paths["c.jpg"]))
        assert not cache.holds("ab", (paths["a.png"], paths["b.png"]))
        digests = tuple(image_file_digest(paths[n]) for n in ("a.png", "b.png"))
        cache.write("ab", {**result, "digests": digests})  # matched again
        assert cache.holds("ab", (paths["a.png"], paths["b.png"]))
