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

from ..errors import DataError
from ..io import colmap_db, h5
from ..io.align import RefineConfig
from ..io.colmap_model import read_model, resolve_model, run_models
from ..matcher import check_max_matches, make_matcher_for, matcher_resize_max
from . import mapping
from .images import ImageInfo, scan_images
from .mapping import MapperConfig
from .match import (
    SFM_MAX_MATCHES,
    MatchConfig,
    PairMatcher,
    image_sizes,
)
from .merge import MergeConfig, Merged, track_statistics
from .output import OutputLock, Run, Staging, check_output, recorded
from .pairs import PairsConfig, PairSources, make_pairs, write_pairs
from .poses import image_folder
from .reconstruct import match_and_refine
from .tracks import TrackConfig

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TriangulateConfig:
    """matcher: `oamatcher`, or `sift` (baselines.SiftMatcher in the same path)."""

    matcher: str = "oamatcher"
    weights: str | None = None
    device: str = "auto"
    precision: str = "auto"  # MatcherConfig.precision: auto | fp32 | bf16
    resize_max: int | None = None
    max_matches: int | None = SFM_MAX_MATCHES
    scale_search: tuple[float, ...] = ()  # MatcherConfig.scale_search
    rectify: bool = False  # MatcherConfig.rectify
    pairs: PairsConfig = field(default_factory=PairsConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    tracks: TrackConfig = field(default_factory=TrackConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    overwrite: bool = False
    progress: bool = True


def read_reference(path: Path) -> tuple[pycolmap.Reconstruction, Path, Path | None]:
    """The reference model, read from a COLMAP model folder (binary or text) or
    from a `reconstruct` / `triangulate` output (its `sparse/0`), as `export` and
    `localize` read theirs (`io/colmap_model.resolve_model`): (model, its folder,
    the run's image folder or None).

    Raises:
        DataError: missing or unreadable.
    """
    model_dir, images = resolve_model(Path(path))
    models = run_models(Path(path))
    if len(models) > 1:
        logger.warning(
            "--reference %s holds %d models: the poses of the largest, %s, are kept",
            path,
            len(models),
            model_dir,
        )
    return read_model(model_dir), model_dir, images


def triangulate(
    reference: Path,
    images: Path | None,
    output: Path,
    conf: TriangulateConfig = TriangulateConfig(),
    matcher: PairMatcher | None = None,
) -> dict:
    """Match the reference's images and triangulate with its poses fixed.

    `reference`: a model folder or a run's output, whose image folder is then
    the default `images`. Returns the summary (also in output/summary.json).

    Raises:
        DataError: bad reference, no images, images that do not fit its cameras,
            no matches.
    """
    check_max_matches(conf.matcher, conf.max_matches, SFM_MAX_MATCHES)
    given = Path(reference)
    ref, reference, found = read_reference(given)
    images = image_folder(given, images, found)
    if images is None:
        raise DataError(f"pass --images: the image folder of the model {reference}")
    output = Path(output)
    check_output(output, conf.overwrite, (reference, images))
    if matcher is None:
        matcher = make_matcher_for(conf)
    with OutputLock(output) as lock:
        if lock.taken_over:
            logger.warning(lock.taken_over)
        summary = {"config": asdict(conf), "reference": str(reference)}
        # what `resolve_model` reads back, from wherever it runs
        summary["images_dir"] = str(images.absolute())
        with recorded(output, summary, Staging(output)) as run:
            _triangulate(ref, images, conf, matcher, run)
        return run.summary


def _triangulate(
    ref: pycolmap.Reconstruction,
    images: Path,
    conf: TriangulateConfig,
    matcher: PairMatcher,
    run: Run,
) -> None:
    """The stages of `triangulate`, each timed, their figures in `run.summary`."""
    infos = reference_images(ref, images, conf, run, matcher_resize_max(matcher))
    with run.timer.stage("pairs"):
        sources = PairSources(images, ref, matcher=matcher)
        pairs = make_pairs(conf.pairs, [i.name for i in infos], sources)
        h5.check_pair_keys(pairs)
        write_pairs(run.stage / "pairs.txt", pairs)
    run.summary["pairs"] = len(pairs)
    merged = match_and_merge(matcher, infos, pairs, conf, run)
    database = run.stage / "database.db"
    with run.timer.stage("database"):
        ids = colmap_db.create_database_from_model(database, ref)
        colmap_db.write_keypoints(database, ids, merged.keypoints)
        matches = ((a, b, m) for (a, b), (m, _) in merged.matches.items())
        colmap_db.write_matches(database, ids, matches)
    with run.timer.stage("verify"):
        run.summary["verified_pairs"] = mapping.verify(database, conf.mapper)
    if run.summary["verified_pairs"] == 0:
        raise DataError(
            f"no pair of the {len(infos)} images has verified matches; nothing to "
            "triangulate (do the images overlap?)"
        )
    with run.timer.stage("triangulate"):
        model = triangulate_points(ref, images, conf.mapper, run.stage)
    run.summary.update(mapping.model_statistics(model))
    msg = "triangulated %d points from %d images (poses fixed)"
    logger.info(msg, run.summary["points3D"], len(infos))


def reference_images(
    ref: pycolmap.Reconstruction,
    images: Path,
    conf: TriangulateConfig,
    run: Run,
    resize_max: int | None = None,
) -> list[ImageInfo]:
    """The usable images of the reference's posed ones, as they are matched with
    their longer side at most `resize_max`.

    Raises:
        DataError: an image does not fit its camera, or fewer than two are found.
    """
    names = sorted(im.name for im in ref.images.values() if im.has_pose)
    with run.timer.stage("read_images"):
        infos, skipped = scan_images(images, names, conf.progress, resize_max)
    counts = {"images_found": len(names), "images_usable": len(infos)}
    run.summary.update(counts, skipped=skipped)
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
    return infos


def match_and_merge(
    matcher: PairMatcher,
    infos: list[ImageInfo],
    pairs: list[tuple[str, str]],
    conf: TriangulateConfig,
    run: Run,
) -> Merged:
    """`reconstruct.match_and_refine`; the hloc files go into the staging folder."""
    merged = match_and_refine(matcher, infos, pairs, conf, run)
    with run.timer.stage("hloc_files"):
        h5.write_hloc(run.stage.dir, merged, image_sizes(infos))
    run.summary["merged_tracks"] = track_statistics(merged)
    return merged


def triangulate_points(
    ref: pycolmap.Reconstruction, images: Path, conf: MapperConfig, stage: Staging
) -> pycolmap.Reconstruction:
    """COLMAP's point triangulator on the staged database, poses of `ref` fixed;
    the model is written into the staging folder."""
    scratch = stage / "sparse" / "0"
    scratch.mkdir(parents=True, exist_ok=True)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = conf.mapper_threads
    database = str(stage / "database.db")
    model = pycolmap.triangulate_points(
        ref, database, str(images), str(scratch), options=options
    )
    mapping.recolor_deep([model], images, stage / "colors.tmp")
    mapping.write_models([model], stage / "sparse", stage / "points.ply")
    return model


@dataclass(frozen=True)
class TriangulateJob:
    """What `oamatcher-sfm triangulate` reads and writes."""

    reference: Path  # the COLMAP model whose poses are kept, or a run's output
    output: Path
    images: Path | None = None  # default: the reference run's image folder


def main(conf: TriangulateConfig, job: TriangulateJob) -> int:
    """Triangulate the photos of `job` with the poses of its reference; print the
    main counts."""
    summary = triangulate(job.reference, job.images, job.output, conf)
    keys = ("registered", "points3D", "mean_track_length", "mean_reprojection_error")
    print(json.dumps({k: summary.get(k) for k in keys}))
    return 0
