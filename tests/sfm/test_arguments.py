"""The SfM option tables: every flag sets one config field, defaults from it."""

import argparse

import pytest

from oamatcher_sfm import options as O
from oamatcher_sfm.sfm import arguments as A
from oamatcher_sfm.sfm.export import ExportConfig
from oamatcher_sfm.sfm.localize import LocalizeRunConfig
from oamatcher_sfm.sfm.match import MatchRunConfig
from oamatcher_sfm.sfm.pairs import PairsConfig
from oamatcher_sfm.sfm.reconstruct import ReconstructConfig
from oamatcher_sfm.sfm.triangulate import TriangulateConfig

TABLES = [
    (A.reconstruct_options, ReconstructConfig),
    (A.match_options, MatchRunConfig),
    (A.triangulate_options, TriangulateConfig),
    (A.pairs_command_options, PairsConfig),
    (A.localize_options, LocalizeRunConfig),
    (A.export_options, ExportConfig),
]


@pytest.mark.parametrize(("table", "config"), TABLES)
def test_no_flags_give_the_config_defaults(table, config):
    p = argparse.ArgumentParser()
    O.add_options(p, table())
    assert O.config_from_args(p.parse_args([]), table(), config()) == config()


def test_flags_set_their_fields():
    p = argparse.ArgumentParser()
    table = A.reconstruct_options()
    O.add_options(p, table)
    argv = ["--matcher", "sift", "--resize", "640", "--pairs", "sequential",
            "--window", "3", "--min-model-size", "2", "--camera-model", "PINHOLE",
            "--camera-params", "1,2,3,4", "--overwrite", "--no-progress"]  # fmt: skip
    conf = O.config_from_args(p.parse_args(argv), table, ReconstructConfig())
    assert (conf.matcher, conf.resize_max, conf.overwrite, conf.progress) == (
        "sift", 640, True, False,
    )  # fmt: skip
    assert (conf.pairs.method, conf.pairs.window) == ("sequential", 3)
    assert conf.mapper.min_model_size == 2 and conf.camera.model == "PINHOLE"
    assert conf.camera.params == "1,2,3,4"
    assert conf.max_matches == ReconstructConfig().max_matches
    for flag, value in (("500", 500), ("all", None)):
        args = p.parse_args(["--max-matches", flag])
        assert O.config_from_args(args, table, ReconstructConfig()).max_matches == value
    assert conf.pairs.num_pairs == ReconstructConfig().pairs.num_pairs


def test_every_key_is_a_config_field():
    for table, config in TABLES:
        for flag, (key, _) in table().items():
            obj = config()
            for part in key.split("__"):
                assert hasattr(obj, part), (flag, key)
                obj = getattr(obj, part)


def test_localize_options_reach_the_localization_config():
    p = argparse.ArgumentParser()
    table = A.localize_options()
    O.add_options(p, table)
    argv = ["--num-db", "3", "--retrieval", "vocab_tree", "--upright", "search"]
    argv += ["--query-masks", "qm", "--max-matches", "500", "--no-progress"]
    conf = O.config_from_args(p.parse_args(argv), table, LocalizeRunConfig())
    assert conf.localize.num_db == 3 and conf.localize.retrieval.method == "vocab_tree"
    assert conf.localize.upright.mode == "search" and conf.max_matches == 500
    assert str(conf.localize.query_masks) == "qm" and not conf.localize.progress
    assert conf.localize.masks is None


def test_turns_are_searched_by_default_except_for_queries():
    for config in (ReconstructConfig(), MatchRunConfig(), TriangulateConfig()):
        assert config.match.upright.mode == "search"
    assert LocalizeRunConfig().localize.upright.mode == "exif"
    p = argparse.ArgumentParser()
    table = A.triangulate_options()
    O.add_options(p, table)
    args = p.parse_args(["--upright", "exif", "--upright-min-inliers", "80"])
    conf = O.config_from_args(args, table, TriangulateConfig()).match.upright
    assert (conf.mode, conf.min_inliers) == ("exif", 80)


@pytest.mark.parametrize(("table", "config"), TABLES[:3] + TABLES[4:5])
def test_precision_reaches_the_matcher(table, config):
    from oamatcher_sfm.errors import DataError
    from oamatcher_sfm.matcher import make_matcher_for

    p = argparse.ArgumentParser()
    O.add_options(p, table())
    for flag in ("fp32", "bf16"):
        args = p.parse_args(["--precision", flag, "--weights", "random"])
        conf = O.config_from_args(args, table(), config())
        assert make_matcher_for(conf).precision == flag
    with pytest.raises(SystemExit):
        p.parse_args(["--precision", "fp16"])
    if hasattr(config(), "matcher"):
        args = p.parse_args(["--precision", "bf16", "--matcher", "sift"])
        conf = O.config_from_args(args, table(), config())
        with pytest.raises(DataError, match="--precision is for the oamatcher"):
            make_matcher_for(conf)


def test_export_max_image_size_is_a_side_or_as_is(capsys):
    p = argparse.ArgumentParser()
    table = A.export_options()
    O.add_options(p, table)
    for flag, value in (("1000", 1000), ("1", 1), ("-1", -1)):
        args = p.parse_args(["--max-image-size", flag])
        assert O.config_from_args(args, table, ExportConfig()).max_image_size == value
    for flag in ("0", "-5", "big"):  # COLMAP's undistorter aborts on 0
        with pytest.raises(SystemExit):
            p.parse_args(["--max-image-size", flag])
        err = capsys.readouterr().err
        assert f"'{flag}': use 1 pixel or more, or -1 to keep the size" in err


def test_localize_radius_is_a_positive_number(capsys):
    p = argparse.ArgumentParser()
    table = A.localize_options()
    O.add_options(p, table)
    args = p.parse_args(["--radius", "3.5"])
    assert O.config_from_args(args, table, LocalizeRunConfig()).localize.radius == 3.5
    for flag in ("0", "-2", "nan"):  # no match snaps: every query fails
        with pytest.raises(SystemExit):
            p.parse_args(["--radius", flag])
        assert f"must be a number above 0, got {flag}" in capsys.readouterr().err
