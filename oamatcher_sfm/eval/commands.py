"""The eval subcommands: each one's inputs (flag -> field of its job), its options
(flag -> field of its config, defaults from it) and the `main` it runs."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..options import (
    Command,
    Option,
    device,
    fraction,
    image_output,
    pixels,
    positive,
    positive_number,
)


def matcher_inputs() -> dict[str, Option]:
    """--matcher, --weights, --device, --precision, --scale-search, --rectify: the
    matcher evaluated (`EvalJob`)."""
    from ..matcher import MATCHERS
    from ..sfm.arguments import RECTIFY, SCALE_SEARCH, precision_option

    return {
        "--matcher": ("matcher", {"choices": MATCHERS}),
        "--weights": (
            "weights",
            {
                "help": "checkpoint .pt (default: the shipped one; 'random' for "
                "plumbing only)"
            },
        ),
        "--device": ("device", {"type": device, "help": "auto, cpu, cuda, cuda:1"}),
        "--precision": precision_option(),
        "--scale-search": SCALE_SEARCH,
        "--rectify": RECTIFY,
    }


def run_inputs(kind: str) -> dict[str, Option]:
    """--output, the matcher, --save-figures, --overwrite, --compare (`EvalJob`)."""
    return {
        "--output": ("output", {"type": Path}),
        **matcher_inputs(),
        "--save-figures": (
            "save_figures",
            {"action": "store_true", "help": "PNGs in OUTPUT/figures"},
        ),
        "--overwrite": (
            "overwrite",
            {
                "action": "store_true",
                "help": "rematch: drop OUTPUT/matches.h5 and the results made from "
                "it (needed after changing the matcher)",
            },
        ),
        "--compare": (
            "compare",
            {
                "type": Path,
                "nargs": "*",
                "metavar": "RUN",
                "help": f"earlier {kind} output folders drawn in the same curve",
            },
        ),
    }


def eval_pose() -> Command:
    from ..matcher import check_given_matcher_options
    from .pose import ESTIMATORS, PRESETS, PoseEvalConfig, PoseEvalJob, main

    inputs: dict[str, Option] = {
        "--scene-info": (
            "scene_info",
            {
                "type": Path,
                "nargs": "+",
                "help": "scene-info npz file(s) or folder(s) of them",
            },
        ),
        "--images": (
            "images",
            {
                "type": Path,
                "help": "root of the image paths (default: the folder of each "
                "scene-info file)",
            },
        ),
        **run_inputs("eval-pose"),
        "--resize": (
            "resize",
            {"type": pixels, "metavar": "PX", "help": "longer side override"},
        ),
    }
    options: dict[str, Option] = {
        "--estimator": ("estimator", {"choices": sorted(ESTIMATORS)}),
        "--refine": (
            "refine__enabled",
            {
                "action": argparse.BooleanOptionalAction,
                "help": "refine the matches in the full-resolution photos before "
                "the pose",
            },
        ),
        "--max-pairs": (
            "max_pairs",
            {"type": positive, "help": "first N pairs of each scene"},
        ),
        "--min-overlap": (
            "min_overlap",
            {"type": fraction, "help": "keep pairs above this overlap (0 to 1)"},
        ),
    }
    return Command(
        name="eval-pose",
        help="relative-pose AUC@5/10/20 on LoFTR scene-info pairs",
        description="MegaDepth-1500 / ScanNet-1500 protocol (LoFTR): match once "
        "(cached in OUTPUT/matches.h5), essential matrix RANSAC, AUC of the pose "
        "error; writes OUTPUT/summary.json and OUTPUT/pairs.csv.",
        main=main,
        job=PoseEvalJob,
        inputs=inputs,
        config=PoseEvalConfig,
        options=options,
        check_given=check_given_matcher_options,
        check_job=True,
        presets=PRESETS,
        preset_help="megadepth: longer side 840, epipolar 1e-4; scannet: 640x480, "
        "5e-4 (options left out keep the preset's values)",
    )


def eval_homography() -> Command:
    from ..matcher import check_given_matcher_options
    from .homography import HomographyEvalConfig, HomographyEvalJob, main

    options: dict[str, Option] = {
        "--short-side": (
            "resize__short_side",
            {
                "type": pixels,
                "metavar": "PX",
                "help": "shorter side images are matched at",
            },
        ),
        "--ransac-px": (
            "ransac_px",
            {
                "type": positive_number,
                "metavar": "PX",
                "help": "RANSAC threshold, pixels of the matching resolution",
            },
        ),
        "--refine": (
            "refine__enabled",
            {
                "action": argparse.BooleanOptionalAction,
                "help": "refine the matches in the stored photos before the "
                "homography, as eval-pose and reconstruct do",
            },
        ),
    }
    return Command(
        name="eval-homography",
        help="homography corner error on folders of 'imgA imgB H_file' pairs",
        description="HPatches protocol: match once (cached), refine in the photos, "
        "findHomography RANSAC, mean corner error and co-visible error, proportions "
        "under 1/3/5 px overall and per sequence, mean matching accuracy; writes "
        "OUTPUT/summary.json and OUTPUT/pairs.csv.",
        main=main,
        job=HomographyEvalJob,
        inputs={
            "--data": (
                "data",
                {
                    "type": Path,
                    "help": "a folder with pairs.txt, a parent of several, or a "
                    "pairs file",
                },
            ),
            **run_inputs("eval-homography"),
        },
        config=HomographyEvalConfig,
        options=options,
        check_given=check_given_matcher_options,
        check_job=True,
    )


def show_matches() -> Command:
    from ..matcher import check_given_matcher_options
    from .figures import ShowMatchesConfig, ShowMatchesJob, main

    inputs: dict[str, Option] = {
        "image0": ("image0", {"type": Path}),
        "image1": ("image1", {"type": Path}),
        "--output": ("output", {"type": image_output, "help": "PNG file"}),
        **matcher_inputs(),
        "--overwrite": (
            "overwrite",
            {"action": "store_true", "help": "replace existing pictures"},
        ),
    }
    options: dict[str, Option] = {
        "--resize": ("resize__max_side", {"type": pixels, "metavar": "PX"}),
        "--ransac-px": (
            "ransac_px",
            {
                "type": positive_number,
                "metavar": "PX",
                "help": "RANSAC threshold, pixels of the matching resolution",
            },
        ),
        "--refine": (
            "refine__enabled",
            {
                "action": argparse.BooleanOptionalAction,
                "help": "refine the matches in the stored photos before drawing "
                "them, as the benchmarks do",
            },
        ),
    }
    return Command(
        name="show-matches",
        help="draw the matches of two images (inliers green, outliers red)",
        description="Match two images and draw them side by side; inliers of a "
        "fundamental-matrix RANSAC in green, outliers in red; the predicted overlap "
        "masks (OAMatcher) in OUTPUT with _overlap before the suffix.",
        main=main,
        job=ShowMatchesJob,
        inputs=inputs,
        config=ShowMatchesConfig,
        options=options,
        check_given=check_given_matcher_options,
        check_job=True,
    )


def commands() -> list[Command]:
    """Every eval subcommand."""
    return [eval_pose(), eval_homography(), show_matches()]
