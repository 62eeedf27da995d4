"""Option tables of the SfM commands, declared once: flag -> config field.

Each table maps a flag to the field of its command's config dataclass that it sets
(`section__field` for a nested one) and to its argparse settings; `options.py`
turns them into flags whose defaults are read from the dataclass, so the CLI
cannot drift from the Python API. The commands are declared in `sfm/commands.py`.
"""

from __future__ import annotations

import argparse

from ..options import (
    Option,
    at_least,
    device,
    pixels,
    positive,
    positive_number,
    positive_or_all,
    side_or_as_is,
    threads,
)


def within(table: dict[str, Option], old: str, new: str = "") -> dict[str, Option]:
    """`table` with the keys under the section `old` moved under `new` (`""`: the
    top level), for a command whose config holds that section elsewhere."""
    prefix = f"{new}__" if new else ""
    return {
        flag: (prefix + key.removeprefix(f"{old}__"), kwargs)
        for flag, (key, kwargs) in table.items()
    }


# ---- the tables ------------------------------------------------------------------


def matcher_options(kinds: bool = True, scales: bool = True) -> dict[str, Option]:
    """--matcher (with `kinds`), --weights, --device, --precision, --resize,
    --max-matches, --scale-search and --rectify (with `scales`)."""
    from ..matcher import MATCHERS, MatcherConfig

    table: dict[str, Option] = {}
    if kinds:
        table["--matcher"] = (
            "matcher",
            {
                "choices": MATCHERS,
                "help": "oamatcher, or sift (pycolmap SIFT through the same pipeline)",
            },
        )
    table["--weights"] = (
        "weights",
        {
            "help": "checkpoint .pt (default: the shipped one; 'random' for plumbing)",
        },
    )
    table["--device"] = ("device", {"type": device, "help": "auto, cpu, cuda, cuda:1"})
    table["--precision"] = precision_option()
    table["--resize"] = (
        "resize_max",
        {
            "type": pixels,
            "metavar": "PX",
            "help": "longer side images are matched at (keypoints are scaled "
            f"back); default: {MatcherConfig.resize_max} for oamatcher"
            + (", the stored size for sift" if kinds else ""),
        },
    )
    table["--max-matches"] = (
        "max_matches",
        {
            "type": positive_or_all,
            "metavar": "N",
            "help": "most confident network matches refined per pair, or 'all'",
        },
    )
    if scales:
        table["--scale-search"] = SCALE_SEARCH
        table["--rectify"] = RECTIFY
    return table


def precision_option() -> Option:
    """--precision, for the SfM commands and the evals."""
    from ..matcher import PRECISIONS

    return (
        "precision",
        {
            "choices": PRECISIONS,
            "help": "oamatcher's arithmetic: auto is bf16 where the device computes "
            "it natively (CPUs with AMX or AVX512-BF16, most CUDA GPUs), else fp32",
        },
    )


SCALE_SEARCH: Option = (  # --scale-search, for the SfM commands and the evals
    "scale_search",
    {
        "type": float,
        "nargs": "+",
        "metavar": "R",
        "help": "oamatcher, for zoom changes: a pair is matched again with one "
        "image shrunk (R < 1: the first by R, R > 1: the second by 1/R), the try "
        "with the most epipolar inliers kept; e.g. 0.5 2. A pair fewer than "
        "half of whose matches are inliers is retried (the SfM commands also a "
        "pair that does not verify and joins images the verified pairs leave "
        "apart; a try kept verifies)",
    },
)


RECTIFY: Option = (  # --rectify, for the SfM commands and the evals
    "rectify",
    {
        "action": "store_true",
        "help": "oamatcher, for views of a plane from far apart: a pair fewer than "
        "half of whose matches are epipolar inliers is matched again with image 1 "
        "warped into image 0's frame by the homography its matches fit, that try "
        "kept when it has more inliers (as --scale-search's tries, after them)",
    },
)


def pairs_options(methods: tuple[str, ...] | None = None) -> dict[str, Option]:
    """The `pairs` section: method, counts, loop closures, retrieval, spatial."""
    from .pairs import PAIR_METHODS
    from .retrieval import METHODS

    return {
        "--pairs": ("pairs__method", {"choices": methods or PAIR_METHODS}),
        "--num-pairs": (
            "pairs__num_pairs",
            {
                "type": positive,
                "metavar": "K",
                "help": "pairs per image for retrieval / covisibility / spatial",
            },
        ),
        "--window": ("pairs__window", {"type": positive, "help": "sequential: next N"}),
        "--loop-closures": (
            "pairs__loop_closures",
            {
                "type": at_least(0),
                "metavar": "K",
                "help": "sequential: add each image's top-K retrieved images beyond "
                "the window",
            },
        ),
        "--retrieval": ("pairs__retrieval__method", {"choices": METHODS}),
        "--retrieval-resize": (
            "pairs__retrieval__resize_max",
            {
                "type": pixels,
                "metavar": "PX",
                "help": "longer side the retrieval descriptors are computed at",
            },
        ),
        "--max-distance": (
            "pairs__max_distance",
            {
                "type": positive_number,
                "help": "spatial: farthest neighbour, in the poses' unit",
            },
        ),
        "--max-angle": (
            "pairs__max_angle",
            {
                "type": positive_number,
                "help": "spatial: degrees between optical axes",
            },
        ),
    }


def subpixel_options() -> dict[str, Option]:
    """Pair refinement, merge and track adjustment (`refine`, `merge`, `tracks`)."""
    from .merge import METHODS

    on = argparse.BooleanOptionalAction
    return {
        "--refine": (
            "refine__enabled",
            {
                "action": on,
                "help": "refine every match in the full-resolution photos (patches)",
            },
        ),
        "--track-adjust": (
            "tracks__enabled",
            {
                "action": on,
                "help": "align the observations of each track to its reference one",
            },
        ),
        "--keep-unrefined": (
            "refine__keep_unrefined",
            {
                "action": on,
                "help": "keep the matches the refinement did not accept",
            },
        ),
        "--merge": ("merge__method", {"choices": METHODS}),
        "--split-tracks": (
            "merge__split_inconsistent",
            {
                "action": on,
                "help": "split tracks that hold two keypoints of one image",
            },
        ),
        "--merge-radius": (
            "merge__radius",
            {
                "type": positive_number,
                "metavar": "PX",
                "help": "join keypoints closer than this (matching-resolution pixels)",
            },
        ),
    }


def image_options() -> dict[str, Option]:
    """Masks and which way up images are matched (the `match` section)."""
    from pathlib import Path

    from .upright import UPRIGHT_MODES

    return {
        "--masks": (
            "match__masks",
            {
                "type": Path,
                "metavar": "DIR",
                "help": "one PNG per image, named like it + .png (a.jpg -> "
                "DIR/a.jpg.png), nonzero = ignore: no match starts there",
            },
        ),
        "--upright": (
            "match__upright__mode",
            {
                "choices": UPRIGHT_MODES,
                "help": "exif: match EXIF-upright images; none: as stored; search: "
                "as exif, and a pair with few verified matches that joins images "
                "not yet joined by verified pairs is matched again with image 2 "
                "turned 90/180/270 (localize: a query none of whose pairs "
                "verifies, until a turn verifies). Default search (localize: exif)",
            },
        ),
        "--upright-min-inliers": (
            "match__upright__min_inliers",
            {
                "type": at_least(0),
                "metavar": "N",
                "help": "search: a pair verifies with N F-RANSAC inliers or more",
            },
        ),
    }


MAPPER_THREADS: dict[str, Option] = {
    "--mapper-threads": (
        "mapper__mapper_threads",
        {
            "type": threads,
            "metavar": "N",
            "help": "threads of the mapper's bundle adjustment: 1 (default) makes "
            "a run repeatable; -1 uses every core, faster on large collections, "
            "but runs then differ slightly",
        },
    ),
}


RUN_OPTIONS: dict[str, Option] = {
    "--overwrite": (
        "overwrite",
        {
            "action": "store_true",
            "help": "replace a finished run in --output (cached matches are reused)",
        },
    ),
    "--no-progress": (
        "progress",
        {"action": "store_false", "help": "no progress bars"},
    ),
}


def reconstruct_options() -> dict[str, Option]:
    """Every option of `oamatcher-sfm reconstruct` (`ReconstructConfig`)."""
    from pathlib import Path

    from ..io.colmap_db import CAMERA_MODELS, CAMERA_MODES
    from .mapping import MAPPERS

    return {
        **matcher_options(),
        **pairs_options(),
        **subpixel_options(),
        "--post-refine": (
            "postmap__enabled",
            {
                "action": argparse.BooleanOptionalAction,
                "help": "after mapping, re-align observations to a reference view and "
                "rerun bundle adjustment",
            },
        ),
        "--mapper": ("mapper__mapper", {"choices": MAPPERS}),
        **MAPPER_THREADS,
        "--min-model-size": (
            "mapper__min_model_size",
            {
                "type": at_least(2),
                "metavar": "N",
                "help": "smallest model kept (default: 3, or 2 with two images)",
            },
        ),
        "--camera-mode": (
            "camera__mode",
            {
                "choices": CAMERA_MODES,
                "help": "one camera, per folder, per image, or auto (size and EXIF)",
            },
        ),
        "--camera-model": (
            "camera__model",
            {
                "choices": CAMERA_MODELS,
                "metavar": "MODEL",
                "help": f"a COLMAP camera model: {', '.join(CAMERA_MODELS)}",
            },
        ),
        "--camera-params": (
            "camera__params",
            {
                "metavar": "P1,P2,...",
                "help": "known intrinsics of --camera-model (COLMAP order), kept fixed",
            },
        ),
        **image_options(),
        "--image-list": (
            "image_list",
            {
                "type": Path,
                "metavar": "FILE",
                "help": "only these images: one name per line, relative to --images",
            },
        ),
        "--reference": (
            "reference",
            {
                "type": Path,
                "metavar": "MODEL",
                "help": "prior model (or run) for --pairs covisibility / spatial",
            },
        ),
        **RUN_OPTIONS,
    }


def match_options() -> dict[str, Option]:
    """The options of `oamatcher-sfm match` (`MatchRunConfig`)."""
    return {
        **matcher_options(kinds=False),
        **image_options(),
        **subpixel_options(),
        "--no-progress": RUN_OPTIONS["--no-progress"],
    }


def triangulate_options() -> dict[str, Option]:
    """Every option of `oamatcher-sfm triangulate` (`TriangulateConfig`)."""
    turns = {k: v for k, v in image_options().items() if k.startswith("--upright")}
    return {
        **matcher_options(),
        **pairs_options(),
        **turns,
        **subpixel_options(),
        **MAPPER_THREADS,
        **RUN_OPTIONS,
    }


def pairs_command_options() -> dict[str, Option]:
    """The options of `oamatcher-sfm pairs` (`PairsConfig`): the pair options of
    `reconstruct`, with --pairs named --method (--pairs still understood, so
    that flags copied from a `reconstruct` command line work)."""
    table = within(pairs_options(), "pairs")
    key, kwargs = table.pop("--pairs")
    table["--method"] = (key, {**kwargs, "aliases": ("--pairs",)})
    return table


def localize_options() -> dict[str, Option]:
    """The options of `oamatcher-sfm localize` (`LocalizeRunConfig`)."""
    from .localize import DB_SELECTIONS
    from .retrieval import METHODS

    return {
        "--num-db": ("localize__num_db", {"type": positive, "metavar": "K"}),
        "--db-selection": ("localize__db_selection", {"choices": DB_SELECTIONS}),
        "--retrieval": ("localize__retrieval__method", {"choices": METHODS}),
        "--radius": (
            "localize__radius",
            {
                "type": positive_number,
                "help": "snap radius from a match to a model keypoint, "
                "matching-frame px",
            },
        ),
        "--min-inliers": ("localize__min_inliers", {"type": at_least(0)}),
        "--refine": (
            "localize__refine__enabled",
            {
                "action": argparse.BooleanOptionalAction,
                "help": "move each query point onto the model keypoint its match "
                "is snapped to, aligned in the photos (not for SIFT)",
            },
        ),
        **within(image_options(), "match", "localize"),
        "--query-masks": (
            "localize__query_masks",
            image_options()["--masks"][1],
        ),
        **matcher_options(),
        "--no-progress": ("localize__progress", RUN_OPTIONS["--no-progress"][1]),
    }


def export_options() -> dict[str, Option]:
    """The options of `oamatcher-sfm export` (`ExportConfig`)."""
    from .export import EXPORT_FORMATS

    return {
        "--format": ("format", {"choices": EXPORT_FORMATS}),
        "--max-image-size": (
            "max_image_size",
            {
                "type": side_or_as_is,
                "metavar": "PX",
                "help": "undistorted, scene-info: longer side at most PX (-1: as is)",
            },
        ),
        "--min-shared": (
            "min_shared",
            {
                "type": at_least(1),
                "metavar": "N",
                "help": "scene-info: a pair is two images that see N 3D points or "
                "more together (default 15)",
            },
        ),
        "--overwrite": (
            "overwrite",
            {"action": "store_true", "help": "replace a non-empty one"},
        ),
    }
