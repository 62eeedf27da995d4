"""The `oamatcher-sfm` command line. Defaults come from the config dataclasses.

Each subcommand has one `_add_<name>(sub)` that declares its arguments and one
`_run_<name>(args)` that calls the Python API; nothing else lives here.
"""

from __future__ import annotations

import argparse
import logging
import sys

from . import __version__
from .errors import OAMatcherError

# ---- section: reconstruct / match / triangulate (sfm) -------------------------------


def _sfm_matcher_args(p: argparse.ArgumentParser, conf) -> None:
    """--matcher/--weights/--device/--resize, defaults from a config dataclass."""
    p.add_argument(
        "--matcher", choices=("oamatcher", "sift"), default=conf.matcher,
        help="oamatcher, or sift (pycolmap SIFT through the same pipeline)",
    )  # fmt: skip
    p.add_argument(
        "--weights", default=conf.weights,
        help="checkpoint .pt (default: the shipped one; 'random' for plumbing only)",
    )  # fmt: skip
    p.add_argument("--device", default=conf.device, help="auto, cpu, cuda, cuda:1")
    p.add_argument(
        "--resize", type=int, default=conf.resize_max, metavar="PX",
        help="longer side images are matched at (keypoints are scaled back)",
    )  # fmt: skip


def _sfm_pairs_args(p: argparse.ArgumentParser, conf) -> None:
    from .sfm.pairs import PAIR_METHODS

    p.add_argument("--pairs", choices=PAIR_METHODS, default=conf.method)
    p.add_argument(
        "--num-pairs", type=int, default=conf.num_pairs, metavar="K",
        help="pairs per image for retrieval / covisibility / spatial",
    )  # fmt: skip
    p.add_argument(
        "--window", type=int, default=conf.window, help="sequential: next N images"
    )


def _sfm_subpixel_args(p: argparse.ArgumentParser, conf) -> None:
    """Sub-pixel stages (pair refinement, merge, track adjustment) of a config
    with `refine`, `merge` and `tracks` fields."""
    from .sfm.merge import METHODS

    on = argparse.BooleanOptionalAction
    p.add_argument(
        "--refine", action=on, default=conf.refine.enabled,
        help="refine every match in the full-resolution photos (patch alignment)",
    )  # fmt: skip
    p.add_argument(
        "--track-adjust", action=on, default=conf.tracks.enabled,
        help="align the observations of each track to its reference observation",
    )  # fmt: skip
    p.add_argument(
        "--keep-unrefined", action=on, default=conf.refine.keep_unrefined,
        help="keep the matches the refinement did not accept (default: dropped)",
    )  # fmt: skip
    p.add_argument("--merge", choices=METHODS, default=conf.merge.method)
    p.add_argument(
        "--split-tracks", action=on, default=conf.merge.split_inconsistent,
        help="split tracks that hold two keypoints of one image",
    )  # fmt: skip
    p.add_argument(
        "--merge-radius", type=float, default=conf.merge.radius, metavar="PX",
        help="join keypoints closer than this (matching-resolution pixels)",
    )  # fmt: skip


def _subpixel_conf(args, base) -> dict:
    """The `refine`, `merge` and `tracks` fields of `base` as the flags say."""
    from dataclasses import replace

    return {
        "refine": replace(
            base.refine, enabled=args.refine, keep_unrefined=args.keep_unrefined
        ),
        "merge": replace(
            base.merge,
            method=args.merge,
            radius=args.merge_radius,
            split_inconsistent=args.split_tracks,
        ),
        "tracks": replace(base.tracks, enabled=args.track_adjust),
    }


def _add_reconstruct(sub) -> None:
    from pathlib import Path

    from .io.colmap_db import CAMERA_MODES
    from .sfm.mapping import MAPPERS
    from .sfm.reconstruct import ReconstructConfig

    conf = ReconstructConfig()
    p = sub.add_parser(
        "reconstruct",
        help="photos -> matches -> COLMAP database -> sparse model",
        description="Reconstruct a folder of photos (default: the embedded sample).",
    )
    p.add_argument("--images", type=Path, help="image folder (default: the sample)")
    p.add_argument("--output", type=Path, default=Path("outputs/reconstruct"))
    _sfm_matcher_args(p, conf)
    _sfm_pairs_args(p, conf.pairs)
    _sfm_subpixel_args(p, conf)
    p.add_argument(
        "--post-refine", action=argparse.BooleanOptionalAction,
        default=conf.postmap.enabled,
        help="after mapping, re-align observations to a reference view and rerun "
        "bundle adjustment",
    )  # fmt: skip
    p.add_argument("--mapper", choices=MAPPERS, default=conf.mapper.mapper)
    p.add_argument(
        "--camera-mode", choices=CAMERA_MODES, default=conf.camera.mode,
        help="one camera for all, per folder, per image, or auto (size + EXIF)",
    )  # fmt: skip
    p.add_argument("--camera-model", default=conf.camera.model)
    p.add_argument(
        "--camera-params", default=conf.camera.params, metavar="P1,P2,...",
        help="known intrinsics of --camera-model (COLMAP convention), kept fixed",
    )  # fmt: skip
    p.add_argument(
        "--overwrite", action="store_true",
        help="replace a finished run in --output (cached matches are reused)",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_reconstruct)


def _sfm_quiet_colmap(args) -> None:
    """COLMAP's INFO lines only with --verbose (the stage log says what runs)."""
    import pycolmap

    if not getattr(args, "verbose", False):
        pycolmap.logging.minloglevel = 1


def _pairs_conf(args, base):
    from dataclasses import replace

    return replace(
        base, method=args.pairs, num_pairs=args.num_pairs, window=args.window
    )


def _run_reconstruct(args) -> int:
    import json
    from dataclasses import replace

    from .sfm.reconstruct import ReconstructConfig, reconstruct

    _sfm_quiet_colmap(args)
    base = ReconstructConfig()
    conf = replace(
        base,
        matcher=args.matcher,
        weights=args.weights,
        device=args.device,
        resize_max=args.resize,
        pairs=_pairs_conf(args, base.pairs),
        camera=replace(
            base.camera,
            mode=args.camera_mode,
            model=args.camera_model,
            params=args.camera_params,
        ),
        mapper=replace(
            base.mapper,
            mapper=args.mapper,
            refine_intrinsics=args.camera_params is None,
        ),
        overwrite=args.overwrite,
        progress=not args.no_progress,
        postmap=replace(base.postmap, enabled=args.post_refine),
        **_subpixel_conf(args, base),
    )
    s = reconstruct(args.images, args.output, conf)
    keys = ("images_found", "images_usable", "registered", "points3D",
            "mean_track_length", "mean_reprojection_error")  # fmt: skip
    print(json.dumps({k: s.get(k) for k in keys}))
    print(f"model in {args.output / 'sparse' / '0'}, summary in "
          f"{args.output / 'summary.json'}")  # fmt: skip
    return 0


def _add_match(sub) -> None:
    from pathlib import Path

    from .sfm.match import MatchRunConfig

    conf = MatchRunConfig()
    p = sub.add_parser(
        "match",
        help="match a pairs file into hloc features.h5 / matches.h5",
        description="Dense matching of a pairs file, for people who run COLMAP "
        "themselves; resumable, shardable (--shard i/n, then --merge-shards n).",
    )
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--pairs-file", type=Path, required=True, help="name0 name1 lines")
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--weights", default=conf.weights)
    p.add_argument("--device", default=conf.device)
    p.add_argument("--resize", type=int, default=conf.resize_max, metavar="PX")
    p.add_argument(
        "--shard", metavar="I/N",
        help="match only block I of N (default under torchrun: RANK/WORLD_SIZE)",
    )  # fmt: skip
    p.add_argument("--merge-shards", type=int, metavar="N", help="merge N shards")
    _sfm_subpixel_args(p, conf)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_match)


def _run_match(args) -> int:
    import json
    import os
    from dataclasses import replace

    from .sfm.match import MatchRunConfig, match_folder, parse_shard, shard_from_env

    _sfm_quiet_colmap(args)
    shard = parse_shard(args.shard) or (None if args.merge_shards else shard_from_env())
    device = args.device
    if device == "auto" and shard is not None and "LOCAL_RANK" in os.environ:
        import torch

        if torch.cuda.is_available():
            device = f"cuda:{os.environ['LOCAL_RANK']}"
    base = MatchRunConfig()
    conf = replace(
        base,
        weights=args.weights,
        device=device,
        resize_max=args.resize,
        progress=not args.no_progress,
        **_subpixel_conf(args, base),
    )
    result = match_folder(
        args.images, args.pairs_file, args.output, conf, shard, args.merge_shards
    )
    print(json.dumps(result, default=str))
    return 0


def _add_triangulate(sub) -> None:
    from pathlib import Path

    from .sfm.triangulate import TriangulateConfig

    conf = TriangulateConfig()
    p = sub.add_parser(
        "triangulate",
        help="known poses (--reference MODEL), new points from the matches",
    )
    p.add_argument("--reference", type=Path, required=True, help="COLMAP model dir")
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    _sfm_matcher_args(p, conf)
    _sfm_pairs_args(p, conf.pairs)
    _sfm_subpixel_args(p, conf)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_triangulate)


def _run_triangulate(args) -> int:
    import json
    from dataclasses import replace

    from .sfm.triangulate import TriangulateConfig, triangulate

    _sfm_quiet_colmap(args)
    base = TriangulateConfig()
    conf = replace(
        base,
        matcher=args.matcher,
        weights=args.weights,
        device=args.device,
        resize_max=args.resize,
        pairs=_pairs_conf(args, base.pairs),
        overwrite=args.overwrite,
        progress=not args.no_progress,
        **_subpixel_conf(args, base),
    )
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
        "--num-pairs", type=int, default=conf.num_pairs, metavar="K",
        help="retrieval / covisibility / spatial: pairs per image",
    )  # fmt: skip
    p.add_argument("--window", type=int, default=conf.window, help="sequential: N")
    p.add_argument(
        "--loop-closures", type=int, default=conf.loop_closures, metavar="K",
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
        from .sfm.match import load_matcher

        matcher = load_matcher(args.weights)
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
    p.add_argument("--num-db", type=int, default=conf.num_db, metavar="K")
    p.add_argument("--db-selection", choices=DB_SELECTIONS, default=conf.db_selection)
    p.add_argument("--retrieval", choices=METHODS, default=conf.retrieval.method)
    p.add_argument(
        "--radius", type=float, default=conf.radius,
        help="snap radius from a match to a model keypoint, matching-frame px",
    )  # fmt: skip
    p.add_argument("--min-inliers", type=int, default=conf.min_inliers)
    p.add_argument("--log", type=Path, help="JSON log (default: OUTPUT.json)")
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
    )  # fmt: skip
    db_images = None
    if args.db_pairs is not None:
        db_images = {}
        for q, d in read_pairs(args.db_pairs):
            db_images.setdefault(q, []).append(d)
    if args.matcher == "sift":
        from .baselines import SiftConfig, SiftMatcher

        matcher = SiftMatcher(SiftConfig(resize_max=args.resize))
    else:
        from .sfm.match import load_matcher

        matcher = load_matcher(args.weights, args.device, args.resize)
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
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1")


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
    from .eval.export import build_matcher, to_json
    from .eval.pose import PRESETS, run_pose_eval, with_overrides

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
    matcher, signature = build_matcher(args.matcher, args.weights, args.device)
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

    from .eval.export import build_matcher, to_json
    from .eval.homography import HomographyEvalConfig, run_homography_eval

    base = HomographyEvalConfig()
    conf = replace(
        base,
        resize=replace(base.resize, short_side=args.short_side),
        ransac_px=args.ransac_px,
    )
    matcher, signature = build_matcher(args.matcher, args.weights, args.device)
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
    p.add_argument("--output", type=Path, required=True, help="PNG file")
    _eval_matcher_args(p)
    p.add_argument("--resize", type=int, default=conf.resize.max_side, metavar="PX")
    p.add_argument("--ransac-px", type=float, default=conf.ransac_px)
    p.set_defaults(func=_run_show_matches)


def _run_show_matches(args) -> int:
    from dataclasses import replace

    from .eval.export import build_matcher
    from .eval.figures import ShowMatchesConfig, show_matches

    base = ShowMatchesConfig()
    conf = replace(
        base,
        resize=replace(base.resize, max_side=args.resize),
        ransac_px=args.ransac_px,
    )
    matcher, _ = build_matcher(args.matcher, args.weights, args.device)
    for path in show_matches(args.image0, args.image1, args.output, matcher, conf):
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
    except KeyboardInterrupt:
        print("interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
