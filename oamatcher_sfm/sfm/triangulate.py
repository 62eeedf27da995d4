"""Known poses, new points: match images of a reference model and triangulate.

`triangulate(reference, images, output, conf)` keeps the reference's cameras and
poses fixed (COLMAP's point triangulator) and writes the same files as
`reconstruct` (`sparse/0` is the triangulated model). Useful with ground-truth or
external poses, and to compare matchers on fixed geometry.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pycolmap

from ..errors import DataError, OAMatcherError
from ..io import colmap_db, h5
from ..matcher import make_matcher_for, matcher_resize_max
from . import mapping
from .images import scan_images
from .mapping import MapperConfig
from .match import (
    SFM_MAX_MATCHES,
    MatchConfig,
    PairMatcher,
    match_pairs,
    matcher_signature,
    raw_path,
)
from .merge import MergeConfig, track_statistics
from .output import OutputLock, Staging, check_output, finish_run, finished
from .pairs import PairsConfig, make_pairs, write_pairs
from .reconstruct import StageTimer, image_sizes, merge_scales
from .refine import RefineConfig
from .tracks import TrackConfig, merge_refined

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TriangulateConfig:
    """matcher: `oamatcher`, or `sift` (baselines.SiftMatcher in the same path)."""

    matcher: str = "oamatcher"
    weights: str | None = None
    device: str = "auto"
    resize_max: int | None = None
    max_matches: int | None = SFM_MAX_MATCHES
    pairs: PairsConfig = field(default_factory=PairsConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    tracks: TrackConfig = field(default_factory=TrackConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    overwrite: bool = False
    progress: bool = True


def read_reference(path: Path) -> pycolmap.Reconstruction:
    """A COLMAP model folder (binary or text).

    Raises:
        DataError: missing or unreadable.
    """
    path = Path(path)
    if not any((path / f"images.{ext}").exists() for ext in ("bin", "txt")):
        raise DataError(
            f"--reference {path} holds no COLMAP model (images.bin or images.txt)"
        )
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises RuntimeError / ValueError
        raise DataError(f"cannot read the COLMAP model {path}: {err}") from err


def triangulate(
    reference: Path,
    images: Path,
    output: Path,
    conf: TriangulateConfig = TriangulateConfig(),
    matcher: PairMatcher | None = None,
) -> dict:
    """Match the reference's images and triangulate with its poses fixed.

    Returns the summary (also in output/summary.json).

    Raises:
        DataError: bad reference, images that do not fit its cameras, no matches.
    """
    ref = read_reference(reference)
    output = Path(output)
    check_output(output, conf.overwrite)
    if matcher is None:
        matcher = make_matcher_for(conf)
    with OutputLock(output) as lock:
        if lock.taken_over:
            logger.warning(lock.taken_over)
        replacing = finished(output)
        timer = StageTimer()
        summary = {"config": asdict(conf), "reference": str(reference)}
        stage = Staging(output)
        try:
            _triangulate(
                ref, Path(images), output, conf, matcher, summary, timer, stage
            )
            summary["finished"] = True
            return summary
        except OAMatcherError as err:
            summary["error"] = str(err)
            raise
        finally:
            summary["time_s"] = timer.times
            finish_run(output, summary, stage, replacing)


def _triangulate(ref, images, output, conf, matcher, summary, timer, stage) -> None:
    names = sorted(im.name for im in ref.images.values() if im.has_pose)
    with timer.stage("read_images"):
        infos, skipped = scan_images(images, names, progress=conf.progress)
    summary.update(images_found=len(names), images_usable=len(infos), skipped=skipped)
    by_id = {im.name: im for im in ref.images.values()}
    for info in infos:
        cam = ref.cameras[by_id[info.name].camera_id]
        if (cam.width, cam.height) != (info.width, info.height):
            raise DataError(
                f"image {info.name} is {info.width}x{info.height} but its camera in "
                f"the reference is {cam.width}x{cam.height}; give the images the "
                "model was made from"
            )
    if len(infos) < 2:
        raise DataError(f"fewer than two images of the reference found in {images}")
    signature = matcher_signature(matcher)
    usable = [i.name for i in infos]
    with timer.stage("pairs"):
        pairs = make_pairs(conf.pairs, usable, images, model=ref, matcher=matcher)
        h5.check_pair_keys(pairs)
        write_pairs(stage / "pairs.txt", pairs)
    summary["pairs"] = len(pairs)
    raw = raw_path(output, None)
    with timer.stage("match"):
        stats = match_pairs(
            matcher, {i.name: i for i in infos}, pairs, raw, conf.match,
            conf.progress, signature,
        )  # fmt: skip
    summary["match"] = asdict(stats)
    with timer.stage("merge"):
        scales = merge_scales(infos, matcher_resize_max(matcher))
        digests = {i.name: i.digest for i in infos}
        merged, summary["subpixel"] = merge_refined(
            h5.iter_raw(raw, pairs, digests, signature),
            {i.name: i.path for i in infos},
            conf.merge,
            conf.refine,
            conf.tracks,
            scales,
        )
        h5.write_hloc(stage.dir, merged, image_sizes(infos))
    summary["merged_tracks"] = track_statistics(merged)
    database = stage / "database.db"
    with timer.stage("database"):
        ids = colmap_db.create_database_from_model(database, ref)
        colmap_db.write_keypoints(database, ids, merged.keypoints)
        colmap_db.write_matches(
            database, ids, ((a, b, m) for (a, b), (m, _) in merged.matches.items())
        )
    with timer.stage("verify"):
        summary["verified_pairs"] = mapping.verify(database, conf.mapper)
    if summary["verified_pairs"] == 0:
        raise DataError(
            f"no pair of the {len(infos)} images has verified matches; nothing to "
            "triangulate (do the images overlap?)"
        )
    with timer.stage("triangulate"):
        scratch = stage / "sparse" / "0"
        scratch.mkdir(parents=True, exist_ok=True)
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = conf.mapper.num_threads
        model = pycolmap.triangulate_points(
            ref, str(database), str(images), str(scratch), options=options
        )
        mapping.write_models([model], stage / "sparse", stage / "points.ply")
    summary.update(mapping.model_statistics(model))
    logger.info(
        "triangulated %d points from %d images (poses fixed)",
        summary["points3D"], len(infos),
    )  # fmt: skip


@dataclass(frozen=True)
class TriangulateJob:
    """What `oamatcher-sfm triangulate` reads and writes."""

    reference: Path  # the COLMAP model whose poses are kept
    images: Path
    output: Path


def main(conf: TriangulateConfig, job: TriangulateJob) -> int:
    """Triangulate the photos of `job` with the poses of its reference; print the
    main counts."""
    summary = triangulate(job.reference, job.images, job.output, conf)
    keys = ("registered", "points3D", "mean_track_length", "mean_reprojection_error")
    print(json.dumps({k: summary.get(k) for k in keys}))
    return 0
