"""The `oamatcher-sfm` command line. Defaults come from the config dataclasses.

Each subcommand has one `_add_<name>(sub)` that declares its arguments and one
`_run_<name>(args)` that calls the Python API; nothing else lives here. The SfM
commands (reconstruct, match, triangulate) are declared by the tables of
`sfm/arguments.py`: one flag, one config field.
"""

from __future__ import annotations

import argparse
import logging
import sys

from . import __version__
from .errors import OAMatcherError
from .sfm.arguments import at_least as _at_least
from .sfm.arguments import device as _device
from .sfm.arguments import positive as _positive

# ---- argument types: checked at parse time, one sentence each ------------------------


def _image_output(text: str):
    """A PNG / JPEG file to write (not a folder)."""
    from pathlib import Path

    path = Path(text)
    if text.endswith(("/", "\\")) or path.is_dir():
        raise argparse.ArgumentTypeError(
            f"{text} is a folder; give a file name such as {path / 'matches.png'}"
        )
    if path.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise argparse.ArgumentTypeError(f"{text}: give a .png or .jpg file name")
    return path


# ---- section: reconstruct / match / triangulate (sfm) -------------------------------


def _sfm_matcher_args(p: argparse.ArgumentParser, conf) -> None:
    """--matcher/--weights/--device/--resize of `sfm.arguments.matcher_options`,
    defaults from a config with those fields (args named after the flags)."""
    from .sfm.arguments import matcher_options

    for flag, (key, kwargs) in matcher_options().items():
        p.add_argument(flag, default=getattr(conf, key), **kwargs)


def _add_reconstruct(sub) -> None:
    from pathlib import Path

    from .sfm.arguments import add_options, reconstruct_options
    from .sfm.reconstruct import ReconstructConfig

    p = sub.add_parser(
        "reconstruct",
        help="photos -> matches -> COLMAP database -> sparse model",
        description="Reconstruct a folder of photos (default: the embedded sample).",
    )
    p.add_argument("--images", type=Path, help="image folder (default: the sample)")
    p.add_argument("--output", type=Path, default=Path("outputs/reconstruct"))
    add_options(p, reconstruct_options(), ReconstructConfig())
    p.set_defaults(func=_run_reconstruct)


def _upright_args(p: argparse.ArgumentParser) -> None:
    from .sfm.upright import UPRIGHT_MODES, UprightConfig

    conf = UprightConfig()
    p.add_argument(
        "--upright", choices=UPRIGHT_MODES, default=conf.mode,
        help="exif: match EXIF-upright images; none: as stored; search: also retry "
        "a pair with few verified matches with image 2 turned 90/180/270 degrees",
    )  # fmt: skip
    p.add_argument(
        "--upright-min-inliers", type=int, default=conf.min_inliers, metavar="N",
        help="search: retry pairs with fewer F-RANSAC inliers than N",
    )  # fmt: skip


def _upright_conf(args):
    from .sfm.upright import UprightConfig

    return UprightConfig(mode=args.upright, min_inliers=args.upright_min_inliers)


def _masks_arg(p: argparse.ArgumentParser, flag: str = "--masks") -> None:
    from pathlib import Path

    p.add_argument(
        flag, type=Path, metavar="DIR",
        help="one PNG per image, named like it + .png (a.jpg -> DIR/a.jpg.png), "
        "nonzero = ignore: no match starts there",
    )  # fmt: skip


def _sfm_quiet_colmap(args) -> None:
    """COLMAP's INFO lines only with --verbose (the stage log says what runs)."""
    import pycolmap

    if not getattr(args, "verbose", False):
        pycolmap.logging.minloglevel = 1


def _run_reconstruct(args) -> int:
    import json

    from .sfm.arguments import config_from_args, reconstruct_options
    from .sfm.reconstruct import ReconstructConfig, reconstruct

    _sfm_quiet_colmap(args)
    conf = config_from_args(args, reconstruct_options(), ReconstructConfig())
    s = reconstruct(args.images, args.output, conf)
    keys = ("images_found", "images_usable", "registered", "points3D",
            "mean_track_length", "mean_reprojection_error")  # fmt: skip
    print(json.dumps({k: s.get(k) for k in keys}))
    print(f"model in {args.output / 'sparse' / '0'}, summary in "
          f"{args.output / 'summary.json'}")  # fmt: skip
    return 0


def _add_match(sub) -> None:
    from pathlib import Path

    from .sfm.arguments import add_options, match_options
    from .sfm.match import MatchRunConfig

    p = sub.add_parser(
        "match",
        help="match a pairs file into hloc features.h5 / matches.h5",
        description="Dense matching of a pairs file, for people who run COLMAP "
        "themselves; resumable, shardable (--shard i/n, then --merge-shards n).",
    )
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--pairs-file", type=Path, required=True, help="name0 name1 lines")
    p.add_argument("--output", type=Path, required=True)
    p.add_argument(
        "--shard", metavar="I/N",
        help="match only block I of N (default under torchrun: RANK/WORLD_SIZE)",
    )  # fmt: skip
    p.add_argument("--merge-shards", type=_positive, metavar="N", help="merge N shards")
    add_options(p, match_options(), MatchRunConfig())
    p.set_defaults(func=_run_match)


def _run_match(args) -> int:
    import json

    from .sfm.arguments import config_from_args, match_options
    from .sfm.match import MatchRunConfig, match_folder, run_shard

    _sfm_quiet_colmap(args)
    conf = config_from_args(args, match_options(), MatchRunConfig())
    shard, conf = run_shard(args.shard, args.merge_shards, conf)
    result = match_folder(
        args.images, args.pairs_file, args.output, conf, shard, args.merge_shards
    )
    print(json.dumps(result, default=str))
    return 0


def _add_triangulate(sub) -> None:
    from pathlib import Path

    from .sfm.arguments import add_options, triangulate_options
    from .sfm.triangulate import TriangulateConfig

    p = sub.add_parser(
        "triangulate",
        help="known poses (--reference MODEL), new points from the matches",
    )
    p.add_argument("--reference", type=Path, required=True, help="COLMAP model dir")
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    add_options(p, triangulate_options(), TriangulateConfig())
    p.set_defaults(func=_run_triangulate)


def _run_triangulate(args) -> int:
    import json

    from .sfm.arguments import config_from_args, triangulate_options
    from .sfm.triangulate import TriangulateConfig, triangulate

    _sfm_quiet_colmap(args)
    conf = config_from_args(args, triangulate_options(), TriangulateConfig())
    s = triangulate(args.reference, args.images, args.output, conf)
    keys = ("registered", "points3D", "mean_track_length", "mean_reprojection_error")
    print(json.dumps({k: s.get(k) for k in keys}))
    return 0


# ---- section: pairs / localize -------------------------------------------------------


def _add_pairs(sub) -> None:
    from pathlib import Path

    from .sfm.pairs import PAIR_METHODS, PairsConfig
    from .sfm.retrieval import METHODS

    conf = PairsConfig()
    p = sub.add_parser(
        "pairs",
        help="write an hloc pairs file (exhaustive, sequential, retrieval, ...)",
        description="Select image pairs to match and write them, one `a b` a line.",
    )
    p.add_argument("--images", type=Path, help="image folder (names relative to it)")
    p.add_argument("--output", type=Path, required=True, help="pairs file to write")
    p.add_argument("--method", choices=PAIR_METHODS, default=conf.method)
    p.add_argument(
        "--num-pairs", type=_positive, default=conf.num_pairs, metavar="K",
        help="retrieval / covisibility / spatial: pairs per image",
    )  # fmt: skip
    p.add_argument(
        "--window", type=_positive, default=conf.window, help="sequential: N"
    )
    p.add_argument(
        "--loop-closures", type=_at_least(0), default=conf.loop_closures, metavar="K",
        help="sequential: add each image's top-K retrieved images beyond the window",
    )  # fmt: skip
    p.add_argument("--retrieval", choices=METHODS, default=conf.retrieval.method)
    p.add_argument("--model", type=Path, help="covisibility / spatial: COLMAP model")
    p.add_argument(
        "--poses", type=Path,
        help="spatial: known poses, `name qw qx qy qz tx ty tz` (cam_from_world)",
    )  # fmt: skip
    p.add_argument("--max-distance", type=float, default=conf.max_distance)
    p.add_argument(
        "--max-angle", type=float, default=conf.max_angle,
        help="spatial: degrees between optical axes (with --model)",
    )  # fmt: skip
    p.add_argument("--weights", help="--retrieval backbone: the checkpoint")
    p.set_defaults(func=_run_pairs)


def _run_pairs(args) -> int:
    from dataclasses import replace

    import numpy as np
    import pycolmap

    from .errors import DataError
    from .sfm.images import list_image_files
    from .sfm.localize import read_poses, resolve_model
    from .sfm.pairs import PairsConfig, make_pairs, write_pairs

    base = PairsConfig()
    conf = replace(
        base, method=args.method, num_pairs=args.num_pairs, window=args.window,
        loop_closures=args.loop_closures, max_distance=args.max_distance,
        max_angle=args.max_angle,
        retrieval=replace(base.retrieval, method=args.retrieval),
    )  # fmt: skip
    model = centres = names = None
    if args.model is not None:
        model = pycolmap.Reconstruction(str(resolve_model(args.model)[0]))
        names = sorted(model.images[i].name for i in model.reg_image_ids())
    if args.poses is not None:
        poses = read_poses(args.poses)
        centres = {
            n: -p.rotation.matrix().T @ np.asarray(p.translation)
            for n, p in poses.items()
        }
        names = sorted(poses)
    if args.images is not None:
        names = list_image_files(args.images)[0]
    if not names:
        raise DataError("no images to pair: pass --images DIR (or --model / --poses)")
    matcher = None
    if conf.retrieval.method == "backbone" and conf.method != "exhaustive":
        from .matcher import make_matcher

        matcher = make_matcher("oamatcher", args.weights)
    pairs = make_pairs(conf, names, args.images, model, centres, matcher, True)
    write_pairs(args.output, pairs)
    print(f"{len(pairs)} pairs of {len(names)} images -> {args.output}")
    return 0


def _add_localize(sub) -> None:
    from pathlib import Path

    from .sfm.localize import DB_SELECTIONS, LocalizeConfig
    from .sfm.reconstruct import ReconstructConfig
    from .sfm.retrieval import METHODS

    conf = LocalizeConfig()
    p = sub.add_parser(
        "localize",
        help="localize query images against a model (retrieval, matching, PnP)",
        description="Estimate the pose of each query image in a COLMAP model.",
    )
    p.add_argument(
        "--model", type=Path, required=True,
        help="COLMAP model folder, or the --output of `reconstruct`",
    )  # fmt: skip
    p.add_argument(
        "--queries", type=Path, required=True,
        help="folder of query images, or a list (`name` or `name MODEL W H PARAMS`)",
    )  # fmt: skip
    p.add_argument("--output", type=Path, required=True, help="poses file to write")
    p.add_argument("--images", type=Path, help="the model's image folder")
    p.add_argument("--query-images", type=Path, help="root of the names in a list")
    p.add_argument(
        "--intrinsics", type=Path,
        help="query list with cameras (`name MODEL W H PARAMS`); else EXIF or prior",
    )  # fmt: skip
    p.add_argument(
        "--db-pairs", type=Path,
        help="pairs file `query db` to use instead of retrieval",
    )  # fmt: skip
    p.add_argument("--num-db", type=_positive, default=conf.num_db, metavar="K")
    p.add_argument("--db-selection", choices=DB_SELECTIONS, default=conf.db_selection)
    p.add_argument("--retrieval", choices=METHODS, default=conf.retrieval.method)
    p.add_argument(
        "--radius", type=float, default=conf.radius,
        help="snap radius from a match to a model keypoint, matching-frame px",
    )  # fmt: skip
    p.add_argument("--min-inliers", type=int, default=conf.min_inliers)
    p.add_argument("--log", type=Path, help="JSON log (default: OUTPUT.json)")
    _masks_arg(p)
    _masks_arg(p, "--query-masks")
    _upright_args(p)
    _sfm_matcher_args(p, ReconstructConfig())
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_localize)


def _run_localize(args) -> int:
    import time
    from dataclasses import asdict, replace

    import pycolmap

    from .errors import DataError
    from .sfm.images import list_image_files
    from .sfm.localize import (
        LocalizeConfig,
        localize,
        read_query_list,
        resolve_model,
        write_results,
    )
    from .sfm.pairs import read_pairs

    model_dir, images = resolve_model(args.model)
    images = args.images or images
    if images is None:
        raise DataError(f"pass --images: the image folder of the model {model_dir}")
    if args.queries.is_dir():
        q_root, cameras = args.queries, {}
        queries = list_image_files(args.queries)[0]
    else:
        if not args.queries.is_file():
            raise DataError(f"--queries {args.queries} is neither a folder nor a list")
        queries, cameras = read_query_list(args.queries)
        q_root = args.query_images or args.queries.parent
    if args.intrinsics is not None:
        cameras.update(read_query_list(args.intrinsics)[1])
    if not queries:
        raise DataError(f"no query images in {args.queries}")
    base = LocalizeConfig()
    conf = replace(
        base, num_db=args.num_db, db_selection=args.db_selection,
        radius=args.radius, min_inliers=args.min_inliers,
        retrieval=replace(base.retrieval, method=args.retrieval),
        masks=args.masks, query_masks=args.query_masks,
        upright=_upright_conf(args),
    )  # fmt: skip
    db_images = None
    if args.db_pairs is not None:
        db_images = {}
        for q, d in read_pairs(args.db_pairs):
            db_images.setdefault(q, []).append(d)
    from .matcher import make_matcher

    matcher = make_matcher(args.matcher, args.weights, args.device, args.resize)
    model = pycolmap.Reconstruction(str(model_dir))
    start = time.perf_counter()
    results = localize(
        model, images, queries, q_root, matcher, conf, cameras, db_images,
        progress=not args.no_progress,
    )  # fmt: skip
    log_path = args.log or args.output.with_suffix(args.output.suffix + ".json")
    extra = {"model": str(model_dir), "matcher": args.matcher, "config": asdict(conf)}
    extra["total_time_s"] = round(time.perf_counter() - start, 3)  # with retrieval
    log = write_results(results, args.output, log_path, extra)
    print(f"localized {log['localized']} of {log['queries']} queries -> {args.output}")
    for name, reason in log["failed"].items():
        print(f"  not localized: {name}: {reason}")
    print(f"log: {log_path}")
    return 0 if log["localized"] else 1


# ---- section: train -----------------------------------------------------------------


def _add_train(sub) -> None:
    from .train.arguments import add_arguments

    p = sub.add_parser(
        "train",
        help="train OAMatcher (homography pairs from photos, or MegaDepth)",
        description="Train or resume (OUT/last.pt) OAMatcher; writes OUT/model.pt, "
        "OUT/losses.jsonl and OUT/val.jsonl. Under torchrun it runs DDP.",
    )
    add_arguments(p)
    p.set_defaults(func=_run_train)


def _run_train(args) -> int:
    import torch

    from .train.arguments import config_from_args
    from .train.run import train

    if args.threads:
        torch.set_num_threads(args.threads)
    path = train(config_from_args(args), args.out, args.init, args.device)
    print(f"model checkpoint: {path}")
    return 0


# ---- section: eval-pose / eval-homography / show-matches ---------------------------


def _eval_matcher_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--matcher", choices=("oamatcher", "sift"), default="oamatcher")
    p.add_argument(
        "--weights", default=None,
        help="checkpoint .pt (default: the shipped one; 'random' for plumbing only)",
    )  # fmt: skip
    p.add_argument(
        "--device", type=_device, default="auto", help="auto, cpu, cuda, cuda:1"
    )


def _add_eval_pose(sub) -> None:
    from pathlib import Path

    from .eval.pose import ESTIMATORS, PRESETS, PoseEvalConfig

    conf = PoseEvalConfig()
    p = sub.add_parser(
        "eval-pose",
        help="relative-pose AUC@5/10/20 on LoFTR scene-info pairs",
        description="MegaDepth-1500 / ScanNet-1500 protocol (LoFTR): match once "
        "(cached in OUTPUT/matches.h5), essential matrix RANSAC, AUC of the pose "
        "error; writes OUTPUT/summary.json and OUTPUT/pairs.csv.",
    )
    p.add_argument(
        "--scene-info", type=Path, nargs="+", required=True,
        help="scene-info npz file(s) or folder(s) of them",
    )  # fmt: skip
    p.add_argument(
        "--images", type=Path,
        help="root of the image paths (default: the folder of each scene-info file)",
    )  # fmt: skip
    p.add_argument("--output", type=Path, required=True)
    _eval_matcher_args(p)
    p.add_argument(
        "--preset", choices=sorted(PRESETS), default="megadepth",
        help="megadepth: longer side 840, epipolar 1e-4; scannet: 640x480, 5e-4",
    )  # fmt: skip
    p.add_argument("--resize", type=int, metavar="PX", help="longer side override")
    p.add_argument("--estimator", choices=sorted(ESTIMATORS), default=conf.estimator)
    p.add_argument(
        "--refine", action=argparse.BooleanOptionalAction,
        default=conf.refine.enabled,
        help="refine the matches in the full-resolution photos before the pose",
    )  # fmt: skip
    p.add_argument("--max-pairs", type=int, help="first N pairs of each scene")
    p.add_argument("--min-overlap", type=float, help="keep pairs above this overlap")
    p.add_argument("--save-figures", action="store_true", help="PNGs in OUTPUT/figures")
    p.add_argument(
        "--overwrite", action="store_true",
        help="rematch: drop OUTPUT/matches.h5 (needed after changing the matcher)",
    )  # fmt: skip
    p.add_argument(
        "--compare", type=Path, nargs="*", default=[], metavar="RUN",
        help="earlier eval-pose output folders drawn in the same error curve",
    )  # fmt: skip
    p.set_defaults(func=_run_eval_pose)


def _run_eval_pose(args) -> int:
    from dataclasses import replace

    from .data.scene_info import load_scene_infos
    from .eval.export import to_json
    from .eval.pose import PRESETS, run_pose_eval, with_overrides
    from .matcher import make_matcher

    conf = with_overrides(
        PRESETS[args.preset](),
        estimator=args.estimator,
        max_pairs=args.max_pairs,
        min_overlap=args.min_overlap,
    )
    conf = replace(conf, refine=replace(conf.refine, enabled=args.refine))
    if args.resize is not None:
        conf = replace(
            conf, resize=replace(conf.resize, max_side=args.resize, size=None)
        )
    scenes = [info for path in args.scene_info for info in load_scene_infos(path)]
    matcher = make_matcher(args.matcher, args.weights, args.device, resize=False)
    signature = matcher.signature()
    summary = run_pose_eval(
        scenes, args.output, matcher, args.matcher, conf, args.images,
        args.save_figures, args.compare, signature, args.overwrite,
    )  # fmt: skip
    keys = [k for k in summary if k.startswith(("auc", "precision"))]
    keys += ["pairs", "failures", "matches_per_pair", "time_per_pair_s"]
    print(to_json({k: summary[k] for k in keys}))
    return 0


def _add_eval_homography(sub) -> None:
    from pathlib import Path

    from .eval.homography import HomographyEvalConfig

    conf = HomographyEvalConfig()
    p = sub.add_parser(
        "eval-homography",
        help="homography corner error on folders of 'imgA imgB H_file' pairs",
        description="HPatches protocol: match once (cached), findHomography RANSAC, "
        "mean corner error and co-visible error, proportions under 1/3/5 px overall "
        "and per sequence; writes OUTPUT/summary.json and OUTPUT/pairs.csv.",
    )
    p.add_argument("--data", type=Path, required=True, help="folder(s) with pairs.txt")
    p.add_argument("--output", type=Path, required=True)
    _eval_matcher_args(p)
    p.add_argument(
        "--short-side", type=int, default=conf.resize.short_side, metavar="PX",
        help="shorter side images are matched at",
    )  # fmt: skip
    p.add_argument("--ransac-px", type=float, default=conf.ransac_px)
    p.add_argument("--save-figures", action="store_true", help="PNGs in OUTPUT/figures")
    p.add_argument(
        "--overwrite", action="store_true",
        help="rematch: drop OUTPUT/matches.h5 (needed after changing the matcher)",
    )  # fmt: skip
    p.add_argument(
        "--compare", type=Path, nargs="*", default=[], metavar="RUN",
        help="earlier eval-homography output folders drawn in the same curve",
    )  # fmt: skip
    p.set_defaults(func=_run_eval_homography)


def _run_eval_homography(args) -> int:
    from dataclasses import replace

    from .eval.export import to_json
    from .eval.homography import HomographyEvalConfig, run_homography_eval
    from .matcher import make_matcher

    base = HomographyEvalConfig()
    conf = replace(
        base,
        resize=replace(base.resize, short_side=args.short_side),
        ransac_px=args.ransac_px,
    )
    matcher = make_matcher(args.matcher, args.weights, args.device, resize=False)
    signature = matcher.signature()
    summary = run_homography_eval(
        args.data, args.output, matcher, args.matcher, conf, args.save_figures,
        args.compare, signature, args.overwrite,
    )  # fmt: skip
    keys = [k for k in summary if k.startswith(("corner", "covisible"))]
    keys += ["pairs", "failures", "mean_num_matches", "mean_time_s"]
    print(to_json({k: summary[k] for k in keys}))
    return 0


def _add_show_matches(sub) -> None:
    from pathlib import Path

    from .eval.figures import ShowMatchesConfig

    conf = ShowMatchesConfig()
    p = sub.add_parser(
        "show-matches",
        help="draw the matches of two images (inliers green, outliers red)",
        description="Match two images and draw them side by side; inliers of a "
        "fundamental-matrix RANSAC in green, outliers in red; the predicted overlap "
        "masks (OAMatcher) in OUTPUT with _overlap before the suffix.",
    )
    p.add_argument("image0", type=Path)
    p.add_argument("image1", type=Path)
    p.add_argument("--output", type=_image_output, required=True, help="PNG file")
    _eval_matcher_args(p)
    p.add_argument("--resize", type=int, default=conf.resize.max_side, metavar="PX")
    p.add_argument("--ransac-px", type=float, default=conf.ransac_px)
    p.set_defaults(func=_run_show_matches)


def _run_show_matches(args) -> int:
    from dataclasses import replace

    from .eval.figures import ShowMatchesConfig, show_matches
    from .matcher import make_matcher

    base = ShowMatchesConfig()
    conf = replace(
        base,
        resize=replace(base.resize, max_side=args.resize),
        ransac_px=args.ransac_px,
    )
    matcher = make_matcher(args.matcher, args.weights, args.device, resize=False)
    for path in show_matches(args.image0, args.image1, args.output, matcher, conf):
        print(path)
    return 0


# ---- section: export ---------------------------------------------------------------


def _add_export(sub) -> None:
    from pathlib import Path

    from .sfm.export import EXPORT_FORMATS, ExportConfig

    conf = ExportConfig()
    p = sub.add_parser(
        "export",
        help="a model as COLMAP text/binary, PLY, nerfstudio, or undistorted for MVS",
        description="Write a COLMAP model (or a `reconstruct` output) in another "
        "format: colmap-text, colmap-bin, ply, nerfstudio (transforms.json), or "
        "undistorted (images + PINHOLE model for COLMAP MVS and Gaussian splatting).",
    )
    p.add_argument("--model", type=Path, required=True, help="model or run folder")
    p.add_argument("--output", type=Path, required=True, help="folder to write")
    p.add_argument("--format", choices=EXPORT_FORMATS, default=conf.format)
    p.add_argument("--images", type=Path, help="image folder (default: the run's)")
    p.add_argument(
        "--max-image-size", type=int, default=conf.max_image_size, metavar="PX",
        help="undistorted: longer side at most PX (-1: as is)",
    )  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty one")
    p.set_defaults(func=_run_export)


def _run_export(args) -> int:
    from .sfm.export import ExportConfig, export_model

    _sfm_quiet_colmap(args)
    conf = ExportConfig(
        format=args.format,
        overwrite=args.overwrite,
        max_image_size=args.max_image_size,
    )
    for path in export_model(args.model, args.output, conf, args.images):
        print(path)
    return 0


# ---- end of sections ----------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oamatcher-sfm",
        description="OAMatcher detector-free matching for COLMAP / pycolmap.",
    )
    parser.add_argument("--version", action="version", version=__version__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, value in sorted(globals().items()):
        if name.startswith("_add_") and callable(value):
            value(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="[%(asctime)s %(name)s %(levelname)s] %(message)s",
        datefmt="%H:%M:%S",
    )
    try:
        return int(args.func(args) or 0)
    except OAMatcherError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except PermissionError as err:
        print(
            f"error: permission denied: {err.filename}; choose a folder you can "
            "write to (or fix its permissions)",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print("interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
