"""reconstruct --image-list, --reference (covisibility / spatial pairs from a prior
model) and the pair options it shares with `pairs`."""

import cv2
import numpy as np
import pycolmap
import pytest

from oamatcher_sfm.cli import build_parser, main
from oamatcher_sfm.errors import DataError
from oamatcher_sfm.options import config_from_args
from oamatcher_sfm.sfm.arguments import reconstruct_options
from oamatcher_sfm.sfm.images import read_image_list
from oamatcher_sfm.sfm.pairs import (
    pairs_covisibility,
    pairs_spatial,
    poses_of_model,
    read_pairs,
)
from oamatcher_sfm.sfm.reconstruct import ReconstructConfig


@pytest.fixture()
def prior(tmp_path):
    """A 6-image synthetic model and a folder of (unrelated) images of its names."""
    pycolmap.set_random_seed(7)
    opts = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=6, num_points3D=80
    )
    opts.camera_width, opts.camera_height = 160, 120
    opts.camera_params = [200.0, 80.0, 60.0, 0.0]
    rec = pycolmap.synthesize_dataset(opts)
    (tmp_path / "model").mkdir()
    rec.write_binary(str(tmp_path / "model"))
    images = tmp_path / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for image in rec.images.values():
        small = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)
        cv2.imwrite(str(images / image.name), cv2.resize(small, (160, 120)))
    return tmp_path, rec, sorted(im.name for im in rec.images.values())


def _reconstruct(tmp_path, out, *extra):
    args = ["reconstruct", "--images", tmp_path / "images", "--output", out]
    args += ["--matcher", "sift", "--no-progress", *extra]
    return main([str(a) for a in args])


def test_image_list_and_covisibility_from_reference(prior, capsys):
    tmp_path, rec, names = prior
    chosen = [names[4], names[0], names[2], names[3]]
    (tmp_path / "list.txt").write_text("# the images to use\n" + "\n".join(chosen))
    out = tmp_path / "run"
    _reconstruct(
        tmp_path, out, "--image-list", tmp_path / "list.txt", "--pairs",
        "covisibility", "--num-pairs", 2, "--reference", tmp_path / "model",
    )  # fmt: skip
    capsys.readouterr()  # noise images: the run itself may stop at verification
    pairs = read_pairs(out / "pairs.txt")
    keep = set(chosen)
    expect = [(a, b) for a, b in pairs_covisibility(rec, 2) if {a, b} <= keep]
    assert pairs == expect and len(pairs) >= 3
    assert {n for p in pairs for n in p} <= keep


def test_spatial_pairs_from_reference(prior, capsys):
    tmp_path, rec, names = prior
    out = tmp_path / "spatial"
    _reconstruct(
        tmp_path, out, "--pairs", "spatial", "--num-pairs", 1,
        "--reference", tmp_path / "model", "--max-angle", 360,
    )  # fmt: skip
    capsys.readouterr()
    centres, dirs = poses_of_model(rec)
    assert read_pairs(out / "pairs.txt") == pairs_spatial(centres, 1, None, dirs, 360)


def test_image_list_naming_missing_files_says_which(prior, capsys):
    tmp_path, _, names = prior
    (tmp_path / "list.txt").write_text(f"{names[0]}\nnope.jpg\nsub/gone.png\n")
    rc = _reconstruct(tmp_path, tmp_path / "x", "--image-list", tmp_path / "list.txt")
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "names 2 files missing" in err and "nope.jpg, sub/gone.png" in err
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(DataError, match="names no image"):
        read_image_list(tmp_path / "empty.txt", tmp_path / "images")


def test_reconstruct_pair_options_reach_the_config():
    argv = [
        "reconstruct", "--pairs", "sequential", "--window", "4",
        "--loop-closures", "3", "--retrieval", "gist", "--retrieval-resize", "512",
    ]  # fmt: skip
    args = build_parser().parse_args(argv)
    conf = config_from_args(args, reconstruct_options(), ReconstructConfig()).pairs
    assert (conf.method, conf.window, conf.loop_closures) == ("sequential", 4, 3)
    assert conf.retrieval.method == "gist" and conf.retrieval.resize_max == 512


def test_loop_closures_reach_the_pairs_file(prior, capsys):
    tmp_path, _, names = prior
    out = tmp_path / "loops"
    _reconstruct(
        tmp_path, out, "--pairs", "sequential", "--window", 1,
        "--loop-closures", 1, "--retrieval", "gist",
    )  # fmt: skip
    capsys.readouterr()
    pairs = read_pairs(out / "pairs.txt")
    sequential = list(zip(names, names[1:], strict=False))
    assert pairs[: len(sequential)] == sequential
    far = pairs[len(sequential) :]  # one retrieved image per image, > 1 frame away
    index = {n: i for i, n in enumerate(names)}
    assert far and all(abs(index[a] - index[b]) > 1 for a, b in far)
