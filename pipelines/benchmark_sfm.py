"""SfM benchmark on the Strecha scenes: OAMatcher and SIFT in the same pipeline.

For every scene folder (`images/`, `sparse_gt/`) and matcher, runs `reconstruct`
(exhaustive pairs, incremental mapper unless told otherwise) and compares
`sparse/0` to the ground truth after a robust similarity alignment of the camera
centres (`eval.sfm_accuracy.compare_to_ground_truth`). A scene named in `--scenes`
without `sparse_gt/` (`sfm/sacre_coeur`, a collection of `train_scenes`) is compared
to SIFT's model of the same run instead when SIFT ran (keys `*_vs_sift`: a pseudo
ground truth, as MegaDepth's are SIFT reconstructions, so it favours SIFT).
Writes one JSON, again after each scene (`finished` false until the last one, so
an interrupted benchmark keeps the scenes it ran). A rerun with the same --work
reuses each scene's figures that were made from the same scene files, weights and
options (`<work>/<scene>/<matcher>.result.json`, `eval/scene_results.py`; a failed
run is tried again), and the oamatcher runs' match caches, raw_matches.h5:

    {"config": {...}, "finished": bool, "scenes": {scene: {matcher: {registered,
     num_images, points3D, mean_track_length, mean_reprojection_error,
     center_error_median, center_error_rel_median, rotation_error_median, time_s,
     error, match_time_error}}}}

`time_s.match` is null, with `match_time_error`, where pairs were read from the
raw_matches.h5 of an earlier run (a rerun after a change of code or options, or
a resumed scene): that time is not the matcher's.

    python pipelines/benchmark_sfm.py --weights random --resize 320   # plumbing
    python pipelines/benchmark_sfm.py                                  # shipped model
    python pipelines/benchmark_sfm.py --data ../shared/data/train_scenes \
        --scenes cyprus tum_indoor --upright exif                       # no search
    python pipelines/benchmark_sfm.py --data ../shared/data/sfm --scenes sacre_coeur
    python pipelines/benchmark_sfm.py --matchers oamatcher-fp32 oamatcher-bf16 sift

A matcher `oamatcher-fp32` / `oamatcher-bf16` is oamatcher with that `--precision`
(plain `oamatcher`: auto), so both arithmetics alternate scene by scene.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import zlib  # noqa: F401  (before pycolmap: see oamatcher_sfm.ZLIB_SAFE)
from dataclasses import asdict, replace
from pathlib import Path

import pycolmap

from oamatcher_sfm.cli import run_script
from oamatcher_sfm.errors import OAMatcherError
from oamatcher_sfm.eval.export import to_json
from oamatcher_sfm.eval.scene_results import (
    cached_matching,
    files_identity,
    result_key,
    reuse_or_run,
    weights_identity,
    write_report,
)
from oamatcher_sfm.eval.sfm_accuracy import compare_to_ground_truth
from oamatcher_sfm.io.lists import check_new
from oamatcher_sfm.options import pixels, positive_or_all
from oamatcher_sfm.sfm.mapping import MAPPERS
from oamatcher_sfm.sfm.output import OutputLock
from oamatcher_sfm.sfm.reconstruct import ReconstructConfig, reconstruct
from oamatcher_sfm.sfm.upright import UPRIGHT_MODES

ROOT = Path(__file__).resolve().parents[1]
MATCHERS = ("oamatcher", "oamatcher-fp32", "oamatcher-bf16", "sift")
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "strecha"
KEYS = ("registered", "points3D", "mean_track_length", "mean_reprojection_error")
ACC = (
    "center_error_median",
    "center_error_rel_median",
    "rotation_error_median",
    "registered_fraction",
)


def run_conf(scene: Path, matcher: str, conf: ReconstructConfig, args):
    """The `ReconstructConfig` of one scene and matcher (`args.sift_resize` for
    SIFT, the ground-truth intrinsics with `args.gt_intrinsics`)."""
    kind, _, precision = matcher.partition("-")
    conf = replace(conf, matcher=kind, precision=precision or "auto")
    if args.gt_intrinsics:
        cam = next(
            iter(pycolmap.Reconstruction(str(scene / "sparse_gt")).cameras.values())
        )
        params = ",".join(f"{v:.6f}" for v in cam.params)
        conf = replace(
            conf,
            camera=replace(conf.camera, model=cam.model_name, params=params),
            mapper=replace(conf.mapper, refine_intrinsics=False),
        )
    if kind == "sift":  # --max-matches is oamatcher's: SIFT keeps all its matches
        conf = replace(conf, resize_max=args.sift_resize, max_matches=None)
    else:
        conf = replace(conf, scale_search=tuple(args.scale_search))
        conf = replace(conf, rectify=args.rectify)
    return conf


def scene_result(scene: Path, matcher: str, output: Path, conf, args) -> dict:
    """`run_one`'s figures, or those an earlier benchmark stored beside `output`
    (`<matcher>.result.json`) when made from the same scene files, weights and
    options (`eval/scene_results.py`)."""
    run = run_conf(scene, matcher, conf, args)
    # SIFT on exhaustive pairs never loads the weights: a new checkpoint keeps it
    uses_weights = run.matcher != "sift" or run.pairs.method != "exhaustive"
    key = result_key(
        benchmark="benchmark_sfm",
        scene=files_identity(scene),
        matcher=matcher,
        config=asdict(run if uses_weights else replace(run, weights=None)),
        weights=weights_identity(run.weights) if uses_weights else None,
    )
    path = output.with_name(f"{output.name}.result.json")
    return reuse_or_run(path, key, lambda: run_one(scene, matcher, output, conf, args))


def run_one(scene: Path, matcher: str, output: Path, conf: ReconstructConfig, args):
    """Reconstruct one scene with one matcher (`run_conf`); its figures, or the
    error met."""
    conf = run_conf(scene, matcher, conf, args)
    result: dict = {"num_images": len(list((scene / "images").iterdir()))}
    before = _summary_stamps(output)
    try:
        summary = reconstruct(scene / "images", output, conf)
    except OAMatcherError as err:
        summary = failed_summary(output, before)
        result["error"] = str(err)
    result.update({k: summary.get(k) for k in KEYS})
    result["time_s"] = summary.get("time_s")
    result["match"] = summary.get("match")  # pairs retried, kept turned, shrunk...
    result.update(untimed_matching(result, output))
    result["merged_tracks"] = summary.get("merged_tracks")
    # a failed run keeps the model of the run it was to replace: not this one's
    model = output / "sparse" / "0"
    if "error" not in result and model.is_dir() and (scene / "sparse_gt").is_dir():
        result.update(accuracy(model, scene / "sparse_gt"))
    return result


def untimed_matching(result: dict, output: Path) -> dict:
    """`result`'s match time as null, with the reason as `match_time_error`,
    where some pairs came from the raw match cache of an earlier run in
    `output` (a rerun under another key, a resumed or a failed scene): that
    time is the cache's, not the matcher's. {} otherwise."""
    times, reason = result.get("time_s"), cached_matching(result.get("match"), output)
    if reason is None or not isinstance(times, dict) or "match" not in times:
        return {}
    return {"time_s": {**times, "match": None}, "match_time_error": reason}


def accuracy(model: Path, gt: Path, suffix: str = "") -> dict:
    """The `ACC` figures of `model` against `gt` (keys + `suffix`), or, where they
    cannot be computed (collinear centres, a GT without poses), `None` for each and
    the reason as `accuracy_error` + `suffix`: the other scenes still run."""
    try:
        acc = compare_to_ground_truth(model, gt)
    except OAMatcherError as err:
        return {f"{k}{suffix}": None for k in ACC} | {
            f"accuracy_error{suffix}": str(err)
        }
    return {f"{k}{suffix}": acc.get(k) for k in ACC}


SUMMARIES = ("summary.failed.json", "summary.json")


def _summary_stamps(output: Path) -> dict[str, tuple[int, int] | None]:
    """(mtime_ns, inode) of each summary file in `output`, None where absent."""
    stamps = {}
    for name in SUMMARIES:
        path = output / name
        stat = path.stat() if path.is_file() else None
        stamps[name] = None if stat is None else (stat.st_mtime_ns, stat.st_ino)
    return stamps


def failed_summary(output: Path, before: dict) -> dict:
    """The summary a failed run wrote (`before`: `_summary_stamps` as it began):
    `summary.failed.json` where it was to replace a finished run (whose
    summary.json stays the earlier run's), else `summary.json`; {} if it wrote
    none (refused before it began, e.g. the folder in use by another run)."""
    now = _summary_stamps(output)
    for name in SUMMARIES:
        if now[name] is not None and now[name] != before[name]:
            try:
                return json.loads((output / name).read_text())
            except ValueError:
                return {}
    return {}


def against_sift(runs: dict, work: Path) -> None:
    """Without a ground truth: each matcher's model against SIFT's of the same
    run, added to its figures as `<key>_vs_sift`."""
    ref = work / "sift" / "sparse" / "0"
    if "sift" not in runs or "error" in runs["sift"] or not ref.is_dir():
        return
    for matcher, result in runs.items():
        model = work / matcher / "sparse" / "0"
        if matcher != "sift" and "error" not in result and model.is_dir():
            result.update(accuracy(model, ref, "_vs_sift"))


def main(argv: list[str] | None = None) -> int:
    base = ReconstructConfig()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--scenes", nargs="*", help="default: every folder in --data")
    parser.add_argument(
        "--matchers",
        nargs="+",
        default=["oamatcher", "sift"],
        choices=MATCHERS,
        help="oamatcher-fp32 / oamatcher-bf16: oamatcher in that precision",
    )
    parser.add_argument("--weights", default=None, help="None: shipped; 'random'")
    parser.add_argument("--resize", type=pixels, default=None, help="oamatcher")
    parser.add_argument(
        "--max-matches",
        type=positive_or_all,
        default=ReconstructConfig().max_matches,
        help="oamatcher: matches refined per pair, or 'all'",
    )
    parser.add_argument("--sift-resize", type=pixels, default=None, help="None: full")
    parser.add_argument(
        "--scale-search",
        type=float,
        nargs="+",
        default=(),
        metavar="R",
        help="oamatcher: relative scales each pair is also matched at",
    )
    parser.add_argument(
        "--rectify",
        action="store_true",
        help="oamatcher: weak pairs also matched with image 1 warped by a homography",
    )
    parser.add_argument(
        "--upright",
        choices=UPRIGHT_MODES,
        default=base.match.upright.mode,
        help="oamatcher: which way up images are matched (sfm/upright.py)",
    )
    parser.add_argument("--device", default="auto")
    parser.add_argument("--mapper", choices=MAPPERS, default="incremental")
    parser.add_argument(
        "--gt-intrinsics",
        action="store_true",
        help="fix the cameras to the GT intrinsics (pose errors from matching only)",
    )
    parser.add_argument("--work", type=Path, default=ROOT / "outputs" / "bench_sfm")
    parser.add_argument("--output", type=Path, default=None, help="the JSON file")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s] %(message)s")
    upright = replace(base.match.upright, mode=args.upright)
    base = replace(base, match=replace(base.match, upright=upright))
    conf = replace(
        base,
        weights=args.weights,
        resize_max=args.resize,
        device=args.device,
        max_matches=args.max_matches,
        mapper=replace(base.mapper, mapper=args.mapper),
        overwrite=True,
        progress=False,
    )
    if not args.data.is_dir():
        parser.error(f"--data {args.data} is not a folder; pass the scenes' folder")
    names = args.scenes or sorted(
        p.name for p in args.data.iterdir() if (p / "sparse_gt").is_dir()
    )
    # checked before any scene runs, not found hours into the benchmark
    missing = [n for n in names if not (args.data / n / "images").is_dir()]
    if missing or not names:
        parser.error(
            f"no scene {', '.join(missing)} with images/ in {args.data}; "
            "check --data and --scenes"
            if missing
            else f"no scene with sparse_gt/ in {args.data}; pass --data or --scenes"
        )
    no_gt = [n for n in names if not (args.data / n / "sparse_gt").is_dir()]
    if args.gt_intrinsics and no_gt:
        parser.error(
            f"--gt-intrinsics needs sparse_gt/, which {', '.join(no_gt)} in "
            f"{args.data} lacks; leave it out or drop those --scenes"
        )
    config = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    out = args.output or args.work / "benchmark_sfm.json"
    check_new(out, True, "--output")  # before the scenes run, not after them
    report = {"config": config, "finished": False, "scenes": {}}
    # one benchmark per --work: a second would fail every scene on the locks of
    # the first one's runs, then replace its report with those errors
    with OutputLock(args.work, ".benchmark_sfm.lock", "--work"):
        for done, name in enumerate(names, 1):
            report["scenes"][name] = {
                m: scene_result(args.data / name, m, args.work / name / m, conf, args)
                for m in args.matchers
            }
            if not (args.data / name / "sparse_gt").is_dir():
                against_sift(report["scenes"][name], args.work / name)
            print(to_json({name: report["scenes"][name]}, indent=None), flush=True)
            write_report(out, report, finished=done == len(names))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
