"""Command-line options of the SfM commands, declared once: flag -> config field.

Each table maps a flag to the field of its command's config dataclass that it sets
(`section__field` for a nested one) and to its argparse settings. Defaults are read
from the dataclass, so the CLI cannot drift from the Python API, and the values
are checked when they are parsed (one sentence each, no traceback).
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

Option = tuple[str, dict[str, Any]]  # (config key, argparse keyword arguments)


# ---- argument types: checked at parse time -------------------------------------------


def at_least(low: int):
    """An argparse type: a whole number `low` or more."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not a whole number"
            ) from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be {low} or more, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


positive = at_least(1)


def positive_or_all(text: str) -> int | None:
    """An argparse type: a whole number 1 or more, or `all` (None: no limit)."""
    return None if text == "all" else positive(text)


pixels = at_least(64)  # a longer side to match at; the 1/8 grid needs cells


def device(text: str) -> str:
    """An argparse type: auto, cpu, cuda or cuda:N, with CUDA present for the last
    two."""
    kind, _, index = text.partition(":")
    if text in ("auto", "cpu"):
        return text
    if kind != "cuda" or (index and not index.isdigit()):
        raise argparse.ArgumentTypeError(f"{text!r}: use auto, cpu, cuda or cuda:N")
    import torch

    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if count == 0:
        raise argparse.ArgumentTypeError(
            f"{text}: no CUDA device on this machine; use --device cpu (or auto)"
        )
    if index and int(index) >= count:
        raise argparse.ArgumentTypeError(
            f"{text}: this machine has CUDA devices cuda:0 to cuda:{count - 1}"
        )
    return text


# ---- the tables ------------------------------------------------------------------


def matcher_options(kinds: bool = True) -> dict[str, Option]:
    """--matcher (with `kinds`), --weights, --device, --resize, --max-matches."""
    from ..matcher import MATCHERS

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
    table["--resize"] = (
        "resize_max",
        {
            "type": pixels,
            "metavar": "PX",
            "help": "longer side images are matched at (keypoints are scaled back)",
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
    return table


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
                "type": float,
                "help": "spatial: farthest neighbour, in the poses' unit",
            },
        ),
        "--max-angle": (
            "pairs__max_angle",
            {
                "type": float,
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
                "type": float,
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
                "also retry a pair with few verified matches with image 2 turned "
                "90/180/270",
            },
        ),
        "--upright-min-inliers": (
            "match__upright__min_inliers",
            {
                "type": at_least(0),
                "metavar": "N",
                "help": "search: retry pairs with fewer F-RANSAC inliers than N",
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
    return {
        **matcher_options(),
        **pairs_options(),
        **subpixel_options(),
        **RUN_OPTIONS,
    }


# ---- table -> argparse -> config ---------------------------------------------------


def add_options(p: argparse.ArgumentParser, table: dict[str, Option], conf) -> None:
    """Declare the flags of `table` on `p`, defaults from the config `conf`."""
    for flag, (key, kwargs) in table.items():
        kwargs = dict(kwargs)
        if kwargs.get("action") not in ("store_true", "store_false"):
            kwargs.setdefault("default", _get(conf, key))
        p.add_argument(flag, dest=key, **kwargs)


def config_from_args(args: argparse.Namespace, table: dict[str, Option], conf):
    """`conf` with every field of `table` set from the parsed `args`."""
    for key, _ in table.values():
        conf = _set(conf, key.split("__"), getattr(args, key))
    return conf


def _set(conf, path: list[str], value):
    """Copy of the frozen dataclass `conf` with the nested field `path` set."""
    head, *rest = path
    if rest:
        value = _set(getattr(conf, head), rest, value)
    return dataclasses.replace(conf, **{head: value})


def _get(conf, key: str):
    for part in key.split("__"):
        conf = getattr(conf, part)
    return conf
