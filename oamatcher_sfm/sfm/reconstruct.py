"""The SfM pipeline: images -> pairs -> match -> merge -> database -> verify -> map.

`reconstruct(images, output, conf)` writes into `output`:

    pairs.txt            the pairs matched (hloc format)
    raw_matches.h5       dense matches per pair, the resumable cache (oamatcher)
    features.h5          merged keypoints per image (hloc layout)
    matches.h5           matches between merged keypoints (hloc layout)
    database.db          COLMAP database (cameras, keypoints, matches, verification)
    sparse/0, sparse/1   models in COLMAP binary, most registered images first
    points.ply           the points of sparse/0
    model.png, pairs.png the model from above and the side; the pairs matrix
    summary.json         counts, track lengths, errors, time of each stage, skips
    reconstruct.log      what was done and skipped, and why

Everything is checked (options, weights, images) before the folder is touched; the
derived files are written beside the old ones (`sfm/output.py`) and replace them
at the end, and the folder is locked while a run writes there.

All keypoints, cameras and models are in the stored pixel frame of the images (the
one COLMAP reads); see `sfm/images.py` for why.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError
from ..io import colmap_db, h5
from ..io.align import RefineConfig
from ..io.colmap_db import CameraConfig
from ..io.geometry import from_colmap
from ..io.images import matched_size
from ..io.lists import check_one_line
from ..io.masks import CELL
from ..matcher import (
    MATCHERS,
    check_matcher_for,
    check_max_matches,
    check_rectify,
    check_scale_search,
    make_matcher_for,
    matcher_resize_max,
)
from . import mapping
from .images import ImageInfo, read_image_list, scan_images
from .mapping import MAPPERS, MapperConfig
from .match import (
    SFM_MAX_MATCHES,
    MatchConfig,
    PairMatcher,
    cache_signature,
    image_sizes,
    match_pairs,
    merge_scales,
    raw_path,
)
from .merge import MergeConfig, Merged, track_statistics
from .output import (
    OutputLock,
    Run,
    StageTimer,
    Staging,
    check_output,
    recorded,
    run_log,
    starting_over,
)
from .pairs import (
    PairsConfig,
    PairSources,
    check_model,
    make_pairs,
    reference_model,
    write_pairs,
)
from .plots import write_pictures
from .postmap import PostMapConfig, refine_model
from .tracks import TrackConfig, merge_refined

logger = logging.getLogger(__name__)

SAMPLE_PAIRS = PairsConfig(method="sequential", window=3)
MODEL_PAIRS = ("covisibility", "spatial")  # need a prior model (--reference)
MIN_RESIZE = 64


@dataclass(frozen=True)
class ReconstructConfig:
    """Everything `reconstruct` does; the CLI defaults are these.

    matcher: `oamatcher`, or `sift` (pycolmap SIFT into the same pipeline).
    weights: None (the shipped checkpoint), a .pt path, or "random" (plumbing only).
    resize_max: longer side images are matched at (None: the matcher's default).
    max_matches: the most confident network matches refined per pair (None: all;
      oamatcher only: SIFT keeps all its matches, as COLMAP does).
    scale_search: relative scales each pair is also matched at (`MatcherConfig`).
    rectify: weak pairs also matched with image 1 warped by their homography
      (`MatcherConfig`).
    pairs: pair selection (`sfm/pairs.py`; covisibility and spatial need a
      `reference`).
    image_list: a file of image names (relative to the image folder): only these.
    reference: a prior model (folder or run) for covisibility / spatial pairs.
    """

    matcher: str = "oamatcher"
    weights: str | None = None
    device: str = "auto"
    precision: str = "auto"  # MatcherConfig.precision: auto | fp32 | bf16
    resize_max: int | None = None
    max_matches: int | None = SFM_MAX_MATCHES
    scale_search: tuple[float, ...] = ()  # MatcherConfig.scale_search
    rectify: bool = False  # MatcherConfig.rectify
    pairs: PairsConfig = field(default_factory=PairsConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    tracks: TrackConfig = field(default_factory=TrackConfig)
    postmap: PostMapConfig = field(default_factory=PostMapConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    overwrite: bool = False
    progress: bool = True
    image_list: Path | None = None
    reference: Path | None = None


def check_config(conf: ReconstructConfig) -> None:
    """Every option checked before anything is read or written.

    Raises:
        DataError: the first option that cannot work, in one sentence.
    """
    if conf.matcher not in MATCHERS:
        raise DataError(f"unknown --matcher {conf.matcher!r}; use one of {MATCHERS}")
    check_scale_search(conf.matcher, conf.scale_search)
    check_rectify(conf.matcher, conf.rectify)
    check_max_matches(conf.matcher, conf.max_matches, SFM_MAX_MATCHES)
    if conf.pairs.method in MODEL_PAIRS and conf.reference is None:
        raise DataError(
            f"--pairs {conf.pairs.method} needs a prior model: pass --reference "
            "MODEL (a COLMAP model folder or an earlier run)"
        )
    for name, value in (
        ("--num-pairs", conf.pairs.num_pairs),
        ("--window", conf.pairs.window),
        ("--max-matches", 1 if conf.max_matches is None else conf.max_matches),
    ):
        if value < 1:
            raise DataError(f"{name} must be 1 or more, got {value}")
    if conf.resize_max is not None and conf.resize_max < MIN_RESIZE:
        raise DataError(
            f"--resize {conf.resize_max} is too small to match; give {MIN_RESIZE} "
            "px or more (the longer side images are matched at)"
        )
    if conf.mapper.mapper not in MAPPERS:
        raise DataError(
            f"unknown --mapper {conf.mapper.mapper!r}; use one of {MAPPERS}"
        )
    if conf.mapper.min_num_matches < 1 or not conf.mapper.ransac_max_error > 0:
        # pycolmap's own check would stop the run only at the mapping, with a
        # traceback
        raise DataError(
            "MapperConfig needs min_num_matches of 1 or more and a ransac_max_error "
            f"above 0, got {conf.mapper.min_num_matches} and "
            f"{conf.mapper.ransac_max_error}"
        )
    if conf.mapper.min_model_size is not None and conf.mapper.min_model_size < 2:
        raise DataError(
            f"--min-model-size must be 2 or more, got {conf.mapper.min_model_size}"
        )
    colmap_db.check_camera_config(conf.camera)


def prepare_output(output: Path, overwrite: bool) -> None:
    """`check_output` (kept for callers of the earlier name): writes nothing."""
    check_output(output, overwrite)


def write_database(
    merged: Merged, infos: list[ImageInfo], path: Path, camera: CameraConfig
) -> dict[str, int]:
    """Database with cameras, merged keypoints and matches; returns name -> id."""
    ids = colmap_db.create_database(path, infos, camera)
    colmap_db.write_keypoints(path, ids, merged.keypoints)
    colmap_db.write_matches(
        path, ids, ((a, b, m) for (a, b), (m, _) in merged.matches.items())
    )
    return ids


def reconstruct(
    images: Path | None,
    output: Path,
    conf: ReconstructConfig = ReconstructConfig(),
    matcher: PairMatcher | None = None,
) -> dict:
    """Run the whole pipeline; returns the summary (also in output/summary.json).

    `images=None` uses the embedded sample. `matcher` replaces the one `conf`
    names (any object with `Matcher.match`'s signature, e.g. `SiftMatcher`) for the
    dense-matching path.

    A run that fails keeps a finished run it was to replace (its summary goes to
    `summary.failed.json`); in a new folder it leaves what it got to.

    Raises:
        DataError: bad options, no or one usable image, no overlap, the folder in
            use by another run, or a previous run in the way.
        CheckpointError: missing or mismatched weights.
    """
    if matcher is None:  # its settings and weights path, before the folder is made
        check_matcher_for(conf)
    check_config(conf)
    output = Path(output)
    check_output(output, conf.overwrite)
    sift = matcher is None and conf.matcher == "sift"  # nothing cached to resume
    with starting_over(sift), OutputLock(output) as lock, run_log(output, lock):
        with recorded(output, {"config": asdict(conf)}, resumes=not sift) as run:
            _pipeline(images, conf, matcher, run)
        return run.summary


def _pipeline(
    images: Path | None, conf: ReconstructConfig, matcher: PairMatcher | None, run: Run
) -> None:
    """The stages of `reconstruct`, each timed, their figures in `run.summary`."""
    if conf.camera.params is not None:  # known intrinsics are kept as given
        conf = replace(conf, mapper=replace(conf.mapper, refine_intrinsics=False))
    images, ground_truth, conf = use_sample(images, conf, run.timer)
    run.summary["config"]["pairs"] = asdict(conf.pairs)
    run.summary["images_dir"] = str(Path(images).absolute())  # read from elsewhere
    dense = matcher is not None or conf.matcher == "oamatcher"
    if dense and matcher is None:
        with run.timer.stage("load_matcher"):
            matcher = make_matcher_for(conf)
    resize = matcher_resize_max(matcher) if dense else conf.resize_max
    infos = read_images(images, conf, run, resize)
    with run.timer.stage("pairs"):
        pairs = select_pairs(conf, infos, images, matcher)
        run.stage = Staging(run.output)
        write_pairs(run.stage / "pairs.txt", pairs)
    run.summary["pairs"] = len(pairs)
    if dense:
        merged = match_dense(matcher, infos, pairs, conf, run)
    else:
        merged = match_sift(images, infos, pairs, conf, run)
    models = map_database(images, infos, merged, conf, run)
    describe(models, [i.name for i in infos], ground_truth, run)
    hint = search_hint(conf, dense, run.summary["unregistered"])
    if hint:
        run.summary["hint"] = hint
        logger.warning(hint)


def use_sample(
    images: Path | None, conf: ReconstructConfig, timer: StageTimer
) -> tuple[Path, Path | None, ReconstructConfig]:
    """`(image folder, ground-truth model or None, conf)`: the embedded sample (with
    its sequential pairs, unless pairs were chosen) when `images` is None."""
    if images is not None:
        return Path(images), None, conf
    from ..data.sample import ensure_sample

    with timer.stage("sample"):
        sample = ensure_sample()
    logger.info("no --images given: using the embedded sample in %s", sample)
    if conf.pairs == PairsConfig():
        # The sample is an ordered orbit: neighbours overlap, so sequential
        # pairs keep it to a few minutes on 2 cores.
        conf = replace(conf, pairs=SAMPLE_PAIRS)
        logger.info("embedded sample: sequential pairs, window %d", SAMPLE_PAIRS.window)
    return sample / "images", sample / "sparse_gt", conf


def check_usable(infos: list[ImageInfo], skipped: dict, images: Path) -> None:
    """Raises DataError unless two images or more are usable."""
    if not infos:
        raise DataError(
            f"no usable image in {images} ({len(skipped)} files skipped, see the "
            "log); give a folder of JPEG/PNG/TIFF photos"
        )
    if len(infos) == 1:
        raise DataError(
            f"only one usable image ({infos[0].name}) in {images}; SfM needs at "
            "least two overlapping images"
        )


def select_pairs(
    conf: ReconstructConfig, infos: list[ImageInfo], images: Path, matcher
) -> list[tuple[str, str]]:
    """The pairs to match; raises DataError when there are none or two of them
    cannot be told apart in hloc's matches.h5."""
    names = [i.name for i in infos]
    reference = reference_model(conf.reference)
    if reference is not None:
        check_model(conf.pairs.method, names, reference, conf.reference)
    sources = PairSources(images, reference, matcher=matcher)
    pairs = make_pairs(conf.pairs, names, sources, conf.progress)
    if not pairs:
        raise DataError(f"no pairs to match among the {len(names)} images")
    h5.check_pair_keys(pairs)
    return pairs


def read_images(
    images: Path, conf: ReconstructConfig, run: Run, resize_max: int | None
) -> list[ImageInfo]:
    """The usable images of the folder (or of `conf.image_list`), as they are
    matched with their longer side at most `resize_max`; raises DataError unless
    there are two or more."""
    with run.timer.stage("read_images"):
        listed = read_image_list(conf.image_list, images) if conf.image_list else None
        infos, skipped = scan_images(images, listed, conf.progress, resize_max)
    min_matches = conf.mapper.min_num_matches
    infos = without_unregistrable(infos, skipped, min_matches, resize_max)
    found = len(infos) + len(skipped)
    run.summary.update(images_found=found, images_usable=len(infos), skipped=skipped)
    check_usable(infos, skipped, images)
    check_one_line(info.name for info in infos)  # pairs.txt could not hold it
    colmap_db.check_sizes(infos, conf.camera)  # before the matching, not after
    check_model_size(conf.mapper, len(infos), images)
    return infos


def check_model_size(conf: MapperConfig, num_images: int, images: Path) -> None:
    """Refuse a smallest model larger than the usable images now: the mapper would
    say so only after all the matching."""
    if conf.min_model_size is not None and conf.min_model_size > num_images:
        raise DataError(
            f"--min-model-size {conf.min_model_size} is more than the {num_images} "
            f"usable images of {images}, so no model could be kept; give "
            f"{num_images} or less, or add images"
        )


def without_unregistrable(
    infos: list[ImageInfo],
    skipped: dict[str, str],
    min_matches: int,
    resize_max: int | None = None,
) -> list[ImageInfo]:
    """`infos` less the images too small to ever register, each added to `skipped`
    with a warning: a match starts in one cell of 8x8 pixels of the matching grid
    (SIFT finds as few keypoints), so an image of fewer cells than the verified
    matches a pair needs, as matched (longer side at most `resize_max`), has no
    pair that verifies (a 20x20 thumbnail among photos), and would be matched for
    nothing and reported only as unregistered."""
    kept = []
    for info in infos:
        w, h = matched_size((info.width, info.height), resize_max)
        cells = -(-w // CELL) * -(-h // CELL)
        if cells >= min_matches:
            kept.append(info)
            continue
        size = f"{info.width}x{info.height}"
        size += "" if (w, h) == (info.width, info.height) else f" matched at {w}x{h}"
        skipped[info.name] = reason = (
            f"it is too small to register ({size}: {cells} "
            f"cells of {CELL}x{CELL} px, so at most {cells} matches, fewer than the "
            f"{min_matches} verified matches a pair needs)"
        )
        logger.warning("skipping %s: %s", info.name, reason)
    return kept


def match_and_refine(
    matcher: PairMatcher,
    infos: list[ImageInfo],
    pairs: list[tuple[str, str]],
    conf: Any,
    run: Run,
) -> Merged:
    """The dense path of `reconstruct` and `triangulate` (`conf` has their `match`,
    `merge`, `refine`, `tracks` and `progress` fields): match the pairs not yet
    cached for these image files and this matcher (stage "match"), then read them
    back with the same cache identity, refine and merge them into one keypoint set
    per image (stage "merge"); returns them."""
    by_name = {i.name: i for i in infos}
    raw = raw_path(run.output, None)
    with run.timer.stage("match"):
        match_conf = replace(conf.match, progress=conf.progress)
        stats = match_pairs(matcher, by_name, pairs, raw, match_conf)
    run.summary["match"] = asdict(stats)
    signature = cache_signature(matcher, None, conf.match, list(by_name))
    digests = {i.name: i.digest for i in infos}
    paths = {i.name: i.path for i in infos}
    scales = merge_scales(infos, matcher_resize_max(matcher))
    with run.timer.stage("merge"):
        raw_pairs = h5.iter_raw(raw, pairs, digests, signature)
        merged, run.summary["subpixel"] = merge_refined(
            raw_pairs, paths, conf.merge, conf.refine, conf.tracks, scales
        )
    return merged


def match_dense(
    matcher: PairMatcher,
    infos: list[ImageInfo],
    pairs: list[tuple[str, str]],
    conf: ReconstructConfig,
    run: Run,
) -> Merged:
    """`match_and_refine`, then the keypoints into the staged database."""
    merged = match_and_refine(matcher, infos, pairs, conf, run)
    with run.timer.stage("database"):
        write_database(merged, infos, run.stage / "database.db", conf.camera)
    return merged


def match_sift(
    images: Path,
    infos: list[ImageInfo],
    pairs: list[tuple[str, str]],
    conf: ReconstructConfig,
    run: Run,
) -> Merged:
    """pycolmap's SIFT keypoints and matches of the pairs in the staged database."""
    from .sift import SiftOptions, sift_database

    options = SiftOptions(conf.camera, conf.resize_max, conf.match.masks)
    with run.timer.stage("match"):
        database = run.stage / "database.db"
        return sift_database(images, infos, pairs, database, options)


def map_database(
    images: Path,
    infos: list[ImageInfo],
    merged: Merged,
    conf: ReconstructConfig,
    run: Run,
) -> list:
    """The hloc files, verification, mapping (and the optional re-alignment after
    it) into the staging folder; returns the models, largest first."""
    stage, summary = run.stage, run.summary
    database = stage / "database.db"
    with run.timer.stage("hloc_files"):
        h5.write_hloc(stage.dir, merged, image_sizes(infos))
    summary.update(merged_statistics(merged))
    with run.timer.stage("verify"):
        summary["verified_pairs"] = verify(database, conf.mapper, summary["pairs"])
    with run.timer.stage("mapping"):
        models = map_images(database, images, conf.mapper, stage, len(infos))
    if conf.postmap.enabled:
        paths = {i.name: i.path for i in infos}
        with run.timer.stage("post_mapping"):
            summary["post_mapping"] = refine_model(
                models[0],
                paths,
                conf.refine,
                conf.postmap,
                conf.mapper.refine_intrinsics,
            )
            keep_refined(models[0], merged, database)
            h5.write_hloc(stage.dir, merged, image_sizes(infos))
    with run.timer.stage("write_models"):
        mapping.recolor_deep(models, images, stage / "colors.tmp")
        mapping.write_models(models, stage / "sparse", stage / "points.ply")
    return models


def keep_refined(model, merged: Merged, database: Path) -> None:
    """The observations `--post-refine` moved in `model`, into the database's
    keypoints and `merged` (for features.h5): COLMAP's point_triangulator given
    sparse/0 and database.db takes the database's positions, not the model's, and
    would otherwise triangulate the unrefined ones."""
    positions = {}
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        xy = np.array([p.xy for p in image.points2D], np.float64).reshape(-1, 2)
        positions[image_id] = xy
        merged.keypoints[image.name] = from_colmap(xy)
    colmap_db.move_keypoints(database, positions)


def describe(
    models: list, names: list[str], ground_truth: Path | None, run: Run
) -> None:
    """The pictures of the largest model, its figures in the summary and the log,
    and its accuracy on the sample."""
    best = models[0]
    with run.timer.stage("pictures"):
        write_pictures(run.stage.dir, best, run.stage / "database.db", names)
    summary = run.summary
    summary["models"] = [int(m.num_reg_images()) for m in models]
    summary.update(mapping.model_statistics(best))
    summary["unregistered"] = mapping.unregistered(best, names)
    counts = summary["registered"], len(names), summary["points3D"]
    msg = "registered %d of %d images, %d points, mean track length %.2f"
    logger.info(msg, *counts, summary["mean_track_length"])
    if ground_truth is not None:
        summary["ground_truth"] = sample_accuracy(best, ground_truth)


def search_hint(conf: ReconstructConfig, dense: bool, left: list[str]) -> str | None:
    """What to try when images stay out of the model: the network matches neither
    across turns of the pixels, nor across large zoom changes, nor from far to the
    side unless asked to (the searches not already on). None when every image is
    in, or for SIFT."""
    one = len(left) == 1
    are, its, see = (
        ("it is", "its", "it sees") if one else ("they are", "their", "they see")
    )
    tries = []
    if conf.match.upright.mode != "search":
        tries.append(f"if {are} turned in the pixels, rerun with --upright search")
    if not conf.scale_search:
        tries.append(f"if {its} zoom differs by 2x or more, with --scale-search 0.5 2")
    if not conf.rectify:
        tries.append(f"if {see} a plane from far to the side, with --rectify")
    if not left or not dense or not tries:
        return None
    few = ", ".join(left[:5]) + (f" and {len(left) - 5} more" if len(left) > 5 else "")
    return (
        f"{len(left)} of the images {'is' if one else 'are'} not "
        f"registered ({few}): "
        + "; ".join(tries)
        + " (each search costs matching time; MODEL_CARD.md has figures)"
    )


def merged_statistics(merged: Merged) -> dict:
    """Track statistics and keypoints per image of the merged keypoints."""
    count = sum(len(k) for k in merged.keypoints.values())
    return {
        "merged_tracks": track_statistics(merged),
        "keypoints_per_image": count / max(1, len(merged.keypoints)),
    }


def verify(database: Path, conf: MapperConfig, num_pairs: int) -> int:
    """Geometric verification; raises DataError when no pair passes."""
    verified = mapping.verify(database, conf)
    if verified == 0:
        raise DataError(
            f"no image pair has {conf.min_num_matches} geometrically "
            f"verified matches ({num_pairs} pairs tried); the images may not "
            "overlap: add images in between or check --pairs"
        )
    return verified


def map_images(
    database: Path, images: Path, conf: MapperConfig, stage: Staging, num_images: int
):
    """The models, largest first (their scratch in the staging folder); raises
    DataError when the mapper makes none."""
    models = mapping.run_mapper(database, images, conf, stage / "sparse.tmp")
    if not models:
        smallest = mapping.min_model_size(conf, num_images)
        raise DataError(
            f"the mapper made no model of {smallest} or more images; the images "
            "may not overlap enough (or the matcher weights are untrained); "
            "--min-model-size sets the smallest model kept"
        )
    return models


def sample_accuracy(model, ground_truth: Path) -> dict:
    """Camera errors of ``model`` against the sample's known cameras (similarity
    aligned; centre errors in metres and as a fraction of the camera spread)."""
    from ..eval.sfm_accuracy import compare_to_ground_truth

    acc = compare_to_ground_truth(model, ground_truth)
    acc.pop("per_image", None)
    logger.info(
        "against the sample's ground truth: %d of %d cameras, median centre "
        "error %.4f m (%.2f %% of the spread), median rotation error %.3f deg",
        acc["num_registered"],
        acc["num_gt_images"],
        acc.get("center_error_median", float("nan")),
        100 * acc.get("center_error_rel_median", float("nan")),
        acc.get("rotation_error_median", float("nan")),
    )
    return acc


# ---- the command ---------------------------------------------------------------------


@dataclass(frozen=True)
class ReconstructJob:
    """What `oamatcher-sfm reconstruct` reads and writes."""

    images: Path | None = None  # the photos (None: the embedded sample)
    output: Path = Path("outputs/reconstruct")


SUMMARY_KEYS = (
    "images_found",
    "images_usable",
    "registered",
    "points3D",
    "mean_track_length",
    "mean_reprojection_error",
)


def main(conf: ReconstructConfig, job: ReconstructJob) -> int:
    """Reconstruct the photos of `job`; print the main counts and where they are."""
    summary = reconstruct(job.images, job.output, conf)
    print(json.dumps({k: summary.get(k) for k in SUMMARY_KEYS}))
    model, path = job.output / "sparse" / "0", job.output / "summary.json"
    print(f"model in {model}, summary in {path}")
    return 0
