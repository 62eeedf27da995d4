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

All keypoints, cameras and models are in the stored pixel frame of the images (the
one COLMAP reads); see `sfm/images.py` for why.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from ..errors import DataError, OAMatcherError
from ..io import colmap_db
from ..io.colmap_db import CameraConfig
from . import h5, mapping
from .images import ImageInfo, read_image_list, scan_images
from .mapping import MapperConfig
from .match import (
    MatchConfig,
    PairMatcher,
    cache_signature,
    load_matcher,
    match_pairs,
    oamatcher_signature,
    raw_path,
)
from .merge import MergeConfig, Merged, track_statistics
from .pairs import PairsConfig, make_pairs, reference_model, write_pairs
from .plots import write_pictures
from .postmap import PostMapConfig, refine_model
from .refine import RefineConfig
from .tracks import TrackConfig, merge_refined

logger = logging.getLogger(__name__)

MATCHERS = ("oamatcher", "sift")
SAMPLE_PAIRS = PairsConfig(method="sequential", window=3)
DERIVED = (
    "features.h5",
    "matches.h5",
    "database.db",
    "sparse",
    "points.ply",
    "model.png",
    "pairs.png",
)


@dataclass(frozen=True)
class ReconstructConfig:
    """Everything `reconstruct` does; the CLI defaults are these.

    matcher: `oamatcher`, or `sift` (pycolmap SIFT into the same pipeline).
    weights: None (the shipped checkpoint), a .pt path, or "random" (plumbing only).
    resize_max: longer side images are matched at (None: the matcher's default).
    pairs: pair selection (`sfm/pairs.py`).
    image_list: a file of image names (relative to the image folder): only these.
    reference: a prior model (folder or run) for covisibility / spatial pairs.
    """

    matcher: str = "oamatcher"
    weights: str | None = None
    device: str = "auto"
    resize_max: int | None = None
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


class StageTimer:
    """Seconds spent in each named stage, for summary.json."""

    def __init__(self):
        self.times: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str):
        start = time.perf_counter()
        logger.info("stage %s", name)
        try:
            yield
        finally:
            self.times[name] = round(time.perf_counter() - start, 3)


def prepare_output(output: Path, overwrite: bool) -> None:
    """Refuse to replace a finished run (or foreign files) without `overwrite`;
    clear the derived files of an interrupted or replaced run.

    The raw match cache is kept: a rerun (or an --overwrite with the same matcher
    settings) resumes from it.

    Raises:
        DataError: `output` holds a finished run and `overwrite` is False.
    """
    output = Path(output)
    if _finished(output) and not overwrite:
        raise DataError(
            f"{output} already holds a finished run (summary.json); pass --overwrite "
            "to replace it (cached matches are reused) or choose another --output"
        )
    if output.exists() and not output.is_dir():
        raise DataError(f"--output {output} is a file; give a folder")
    ours = any((output / n).exists() for n in ("summary.json", "reconstruct.log"))
    if output.is_dir() and any(output.iterdir()) and not ours and not overwrite:
        raise DataError(
            f"--output {output} is not empty and holds no oamatcher-sfm run; choose "
            "an empty folder or pass --overwrite to write into it"
        )
    output.mkdir(parents=True, exist_ok=True)
    for name in (*DERIVED, "summary.json"):
        path = output / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def _finished(output: Path) -> bool:
    """A summary.json of a run that got to the end (not failed or interrupted)."""
    try:
        return bool(json.loads((output / "summary.json").read_text())["finished"])
    except (OSError, ValueError, KeyError, TypeError):
        return False


def merge_scales(infos: list[ImageInfo], resize_max: int | None) -> dict[str, float]:
    """Stored pixels per matching pixel of each image (the merge radius scale)."""
    if not resize_max:
        return {}
    return {i.name: max(1.0, max(i.width, i.height) / resize_max) for i in infos}


def matcher_resize_max(matcher: object) -> int | None:
    """The longer side a matcher resizes to (None: it does not say)."""
    conf = getattr(matcher, "conf", None)
    return getattr(conf, "resize_max", None)


def image_sizes(infos: list[ImageInfo]) -> dict[str, tuple[int, int]]:
    """Stored (w, h) of each image."""
    return {i.name: (i.width, i.height) for i in infos}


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

    Raises:
        DataError: no or one usable image, no overlap, or a previous run in the way.
        CheckpointError: missing or mismatched weights.
    """
    if conf.matcher not in MATCHERS:
        raise DataError(f"unknown --matcher {conf.matcher!r}; use one of {MATCHERS}")
    output = Path(output)
    prepare_output(output, conf.overwrite)
    log = logging.FileHandler(output / "reconstruct.log", mode="a")
    log.setFormatter(logging.Formatter("[%(asctime)s %(levelname)s] %(message)s"))
    logging.getLogger("oamatcher_sfm").addHandler(log)
    timer, summary = StageTimer(), {"config": asdict(conf)}
    try:
        _reconstruct(images, output, conf, matcher, summary, timer)
        summary["finished"] = True
        return summary
    except OAMatcherError as err:
        summary["error"] = str(err)
        raise
    finally:
        summary["time_s"] = timer.times
        write_summary(output, summary)
        logging.getLogger("oamatcher_sfm").removeHandler(log)
        log.close()


def _reconstruct(
    images: Path | None,
    output: Path,
    conf: ReconstructConfig,
    matcher: PairMatcher | None,
    summary: dict,
    timer: StageTimer,
) -> None:
    ground_truth = None
    if images is None:
        from ..data.sample import ensure_sample

        with timer.stage("sample"):
            sample = ensure_sample()
        images, ground_truth = sample / "images", sample / "sparse_gt"
        logger.info("no --images given: using the embedded sample in %s", images)
        if conf.pairs == PairsConfig():
            # The sample is an ordered orbit: neighbours overlap, so sequential
            # pairs keep it to a few minutes on 2 cores.
            conf = replace(conf, pairs=SAMPLE_PAIRS)
            logger.info("embedded sample: sequential pairs, window %d", 3)
        summary["config"]["pairs"] = asdict(conf.pairs)
    images = Path(images)
    summary["images_dir"] = str(images)
    with timer.stage("read_images"):
        listed = read_image_list(conf.image_list, images) if conf.image_list else None
        infos, skipped = scan_images(images, listed, progress=conf.progress)
    summary.update(images_found=len(infos) + len(skipped), images_usable=len(infos))
    summary["skipped"] = skipped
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
    names = [i.name for i in infos]
    by_name = {i.name: i for i in infos}
    dense = matcher is not None or conf.matcher == "oamatcher"
    signature = None
    if dense and matcher is None:
        with timer.stage("load_matcher"):
            matcher = load_matcher(conf.weights, conf.device, conf.resize_max)
        signature = oamatcher_signature(conf.weights, matcher_resize_max(matcher))
    with timer.stage("pairs"):
        pairs = make_pairs(
            conf.pairs, names, images, reference_model(conf.reference),
            matcher=matcher, progress=conf.progress,
        )  # fmt: skip
        pairs_path = write_pairs(output / "pairs.txt", pairs)
    summary["pairs"] = len(pairs)
    if not pairs:
        raise DataError(f"no pairs to match among the {len(names)} images")
    database = output / "database.db"
    if dense:
        raw = raw_path(output, None)
        old = h5.raw_signature(raw)
        if (
            conf.overwrite
            and old is not None
            and old != cache_signature(matcher, signature, conf.match, by_name)
        ):
            logger.info("--overwrite: the match cache has other settings, removed")
            raw.unlink()
        with timer.stage("match"):
            stats = match_pairs(
                matcher, by_name, pairs, raw_path(output, None), conf.match,
                conf.progress, signature,
            )  # fmt: skip
        summary["match"] = asdict(stats)
        with timer.stage("merge"):
            merged, summary["subpixel"] = merge_refined(
                h5.iter_raw(raw_path(output, None), pairs),
                {i.name: i.path for i in infos},
                conf.merge, conf.refine, conf.tracks,
                merge_scales(infos, matcher_resize_max(matcher)),
            )  # fmt: skip
            h5.write_hloc(output, merged, image_sizes(infos))
        with timer.stage("database"):
            write_database(merged, infos, database, conf.camera)
    else:
        from .sift import sift_database

        with timer.stage("match"):
            merged = sift_database(
                images, infos, pairs_path, database, conf.camera, conf.resize_max,
                conf.match.masks,
            )  # fmt: skip
            h5.write_hloc(output, merged, image_sizes(infos))
    summary["merged_tracks"] = track_statistics(merged)
    summary["keypoints_per_image"] = sum(
        len(k) for k in merged.keypoints.values()
    ) / max(1, len(merged.keypoints))
    with timer.stage("verify"):
        verified = mapping.verify(database, pairs_path, conf.mapper)
    summary["verified_pairs"] = verified
    if verified == 0:
        raise DataError(
            f"no image pair has {conf.mapper.min_num_matches} geometrically "
            f"verified matches ({len(pairs)} pairs tried); the images may not "
            "overlap: add images in between or check --pairs"
        )
    with timer.stage("mapping"):
        models = mapping.run_mapper(
            database, images, conf.mapper, output / "sparse.tmp"
        )
    if conf.postmap.enabled and models:
        with timer.stage("post_mapping"):
            summary["post_mapping"] = refine_model(
                models[0], {i.name: i.path for i in infos}, conf.refine, conf.postmap
            )
    mapping.write_models(models, output / "sparse", output / "points.ply")
    best = models[0] if models else None
    with timer.stage("pictures"):
        write_pictures(output, best, database, names)
    summary["models"] = [int(m.num_reg_images()) for m in models]
    summary.update(mapping.model_statistics(best))
    summary["unregistered"] = mapping.unregistered(best, names)
    if best is None:
        raise DataError(
            f"the mapper made no model of {conf.mapper.min_model_size} or more "
            f"images from {verified} verified pairs; the images may not overlap "
            "enough (or the matcher weights are untrained)"
        )
    logger.info(
        "registered %d of %d images, %d points, mean track length %.2f",
        summary["registered"], len(infos), summary["points3D"],
        summary["mean_track_length"],
    )  # fmt: skip
    if ground_truth is not None:
        summary["ground_truth"] = sample_accuracy(best, ground_truth)


def sample_accuracy(model, ground_truth: Path) -> dict:
    """Camera errors of ``model`` against the sample's known cameras (similarity
    aligned; centre errors in metres and as a fraction of the camera spread)."""
    from ..eval.sfm_accuracy import compare_to_ground_truth

    acc = compare_to_ground_truth(model, ground_truth)
    acc.pop("per_image", None)
    logger.info(
        "against the sample's ground truth: %d of %d cameras, median centre "
        "error %.4f m (%.2f %% of the spread), median rotation error %.3f deg",
        acc["num_registered"], acc["num_gt_images"],
        acc.get("center_error_median", float("nan")),
        100 * acc.get("center_error_rel_median", float("nan")),
        acc.get("rotation_error_median", float("nan")),
    )  # fmt: skip
    return acc


def write_summary(output: Path, summary: dict) -> None:
    """Write output/summary.json atomically (a reader never sees half a file)."""
    path = output / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=2, default=str))
    tmp.replace(path)
