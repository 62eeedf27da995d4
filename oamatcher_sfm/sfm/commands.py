"""The SfM subcommands: each one's inputs (flag -> field of its job), its options
(the tables of `sfm/arguments.py`) and the `main` it runs."""

from __future__ import annotations

from pathlib import Path

from ..options import Command, Option, file_output, positive
from . import arguments


def _path(help: str | None = None, **kwargs) -> dict:
    """argparse settings of a path flag."""
    return {"type": Path, "help": help, **kwargs}


def reconstruct() -> Command:
    from ..matcher import check_given_matcher_options
    from .reconstruct import ReconstructConfig, ReconstructJob, main

    return Command(
        name="reconstruct",
        help="photos -> matches -> COLMAP database -> sparse model",
        description="Reconstruct a folder of photos (default: the embedded sample).",
        main=main,
        job=ReconstructJob,
        inputs={
            "--images": ("images", _path("image folder (default: the sample)")),
            "--output": ("output", _path()),
        },
        config=ReconstructConfig,
        check_given=check_given_matcher_options,
        options=arguments.reconstruct_options(),
        quiet_colmap=True,
    )


def match() -> Command:
    from .match import MatchJob, MatchRunConfig, main, warn_unused_by_merge

    inputs: dict[str, Option] = {
        "--images": ("images", _path()),
        "--pairs-file": ("pairs_file", _path("name0 name1 lines")),
        "--output": ("output", _path()),
        "--shard": (
            "shard",
            {
                "metavar": "I/N",
                "help": "match only block I of N (default under torchrun: "
                "RANK/WORLD_SIZE)",
            },
        ),
        "--merge-shards": (
            "merge_shards",
            {"type": positive, "metavar": "N", "help": "merge N shards"},
        ),
    }
    return Command(
        name="match",
        help="match a pairs file into hloc features.h5 / matches.h5",
        description="Dense matching of a pairs file, for people who run COLMAP "
        "themselves; resumable, shardable (--shard i/n, then --merge-shards n).",
        main=main,
        job=MatchJob,
        inputs=inputs,
        config=MatchRunConfig,
        check_given=warn_unused_by_merge,
        options=arguments.match_options(),
        quiet_colmap=True,
    )


def triangulate() -> Command:
    from ..matcher import check_given_matcher_options
    from .triangulate import TriangulateConfig, TriangulateJob, main

    return Command(
        name="triangulate",
        help="known poses (--reference MODEL), new points from the matches",
        main=main,
        job=TriangulateJob,
        inputs={
            "--reference": (
                "reference",
                _path("COLMAP model folder, or a reconstruct output (its sparse/0)"),
            ),
            "--images": ("images", _path("the photos (default: the run's)")),
            "--output": ("output", _path()),
        },
        config=TriangulateConfig,
        check_given=check_given_matcher_options,
        options=arguments.triangulate_options(),
        quiet_colmap=True,
    )


def pairs() -> Command:
    from .pairs import PairsConfig, PairsJob, main, warn_unused_options

    inputs: dict[str, Option] = {
        "--images": ("images", _path("image folder (names relative to it)")),
        "--output": (
            "output",
            _path("pairs file to write", type=file_output("pairs.txt")),
        ),
        "--model": (  # --reference: reconstruct's name for it
            "model",
            _path("covisibility / spatial: COLMAP model", aliases=("--reference",)),
        ),
        "--poses": (
            "poses",
            _path("spatial: known poses, `name qw qx qy qz tx ty tz` (cam_from_world)"),
        ),
        "--weights": ("weights", {"help": "--retrieval backbone: the checkpoint"}),
        "--overwrite": (
            "overwrite",
            {"action": "store_true", "help": "replace an existing pairs file"},
        ),
    }
    return Command(
        name="pairs",
        help="write an hloc pairs file (exhaustive, sequential, retrieval, ...)",
        description="Select image pairs to match and write them, one `a b` a line.",
        main=main,
        job=PairsJob,
        inputs=inputs,
        config=PairsConfig,
        check_given=warn_unused_options,
        options=arguments.pairs_command_options(),
    )


def localize() -> Command:
    from ..matcher import check_given_matcher_options
    from .localize import LocalizeJob, LocalizeRunConfig, main

    inputs: dict[str, Option] = {
        "--model": (
            "model",
            _path("COLMAP model folder, or the --output of `reconstruct`"),
        ),
        "--queries": (
            "queries",
            _path(
                "folder of query images, or a list (`name` or `name MODEL W H PARAMS`)"
            ),
        ),
        "--output": (
            "output",
            _path("poses file to write", type=file_output("poses.txt")),
        ),
        "--images": ("images", _path("the model's image folder")),
        "--query-images": ("query_images", _path("root of the names in a list")),
        "--intrinsics": (
            "intrinsics",
            _path(
                "query list with cameras (`name MODEL W H PARAMS`); else EXIF or prior"
            ),
        ),
        "--db-pairs": (
            "db_pairs",
            _path("pairs file `query db` to use instead of retrieval"),
        ),
        "--log": ("log", _path("JSON log (default: OUTPUT.json)")),
        "--overwrite": (
            "overwrite",
            {"action": "store_true", "help": "replace an existing poses file and log"},
        ),
    }
    return Command(
        name="localize",
        help="localize query images against a model (retrieval, matching, PnP)",
        description="Estimate the pose of each query image in a COLMAP model.",
        main=main,
        job=LocalizeJob,
        inputs=inputs,
        config=LocalizeRunConfig,
        check_given=check_given_matcher_options,
        options=arguments.localize_options(),
    )


def export() -> Command:
    from .export import ExportConfig, ExportJob, check_given_options, main

    return Command(
        name="export",
        help="a model as COLMAP text/binary, PLY, nerfstudio, or undistorted for MVS",
        description="Write a COLMAP model (or a `reconstruct` output) in another "
        "format: colmap-text, colmap-bin, ply, nerfstudio (transforms.json), "
        "undistorted (images + PINHOLE model for COLMAP MVS and Gaussian splatting), "
        "or scene-info (the same + LoFTR's scene_info.npz, for eval-pose).",
        main=main,
        job=ExportJob,
        inputs={
            "--model": ("model", _path("model or run folder")),
            "--output": ("output", _path("folder to write")),
            "--images": ("images", _path("image folder (default: the run's)")),
        },
        config=ExportConfig,
        check_given=check_given_options,
        options=arguments.export_options(),
        quiet_colmap=True,
    )


def commands() -> list[Command]:
    """Every SfM subcommand."""
    return [reconstruct(), match(), triangulate(), pairs(), localize(), export()]
