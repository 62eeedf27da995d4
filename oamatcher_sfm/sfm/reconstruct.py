"""The SfM pipeline: images -> pairs -> match -> merge -> database -> verify -> map.

`reconstruct(images, output, conf)` writes into `output`:

    pairs.txt            the pairs matched (hloc format)
    raw_matches.h5       dense matches per pair, the resumable cache (oamatcher)
    features.h5          merged keypoints per image (hloc layout)
    matches.h5           matches between merged keypoints (hloc layout)
    database.db          COLMAP database (cameras, keypoints, matches, verification)
    sparse/0, sparse/1   models in COLMAP binary, most registered images first
    points.ply           the points of sparse/0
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
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..errors import DataError
from ..io import colmap_db
from ..io.colmap_db import CameraConfig
from . import h5, mapping
from .images import ImageInfo, scan_images
from .mapping import MapperConfig
from .match import MatchConfig, match_pairs, raw_path
from .merge import MergeConfig, Merged, merge_matches, track_statistics
from .pairs import Pair, pairs_exhaustive, pairs_sequential, write_pairs

logger = logging.getLogger(__name__)

PAIR_MODES = ("exhaustive", "sequential", "retrieval")
MATCHERS = ("oamatcher", "sift")
DERIVED = ("features.h5", "matches.h5", "database.db", "sparse", "points.ply")


@dataclass(frozen=True)
class ReconstructConfig:
    """Everything `reconstruct` does; the CLI defaults are these.

    matcher: `oamatcher`, or `sift` (pycolmap SIFT into the same pipeline).
    weights: None (the shipped checkpoint), a .pt path, or "random" (plumbing only).
    resize_max: longer side images are matched at (None: the matcher's default).
    pairs / num_pairs: pair selection; num_pairs is the window (sequential) or the
      number of retrieved images per image (retrieval).
    """

    matcher: str = "oamatcher"
    weights: str | None = None
    device: str = "auto"
    resize_max: int | None = None
    pairs: str = "exhaustive"
    num_pairs: int = 10
    camera: CameraConfig = field(default_factory=CameraConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    overwrite: bool = False
    progress: bool = True


class _Timer:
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
    """Refuse to replace a finished run without `overwrite`; clear derived files.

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
    output.mkdir(parents=True, exist_ok=True)
    for name in (*DERIVED, "summary.json"):
        path = output / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def _finished(output: Path) -> bool:
    """A summary.json without an error: a run that got to the end."""
    try:
        return "error" not in json.loads((output / "summary.json").read_text())
    except (OSError, ValueError):
        return False


def select_pairs(
    names: list[str], mode: str, num_pairs: int, root: Path, matcher=None
) -> list[Pair]:
    """The pairs to match among `names`."""
    if mode == "exhaustive":
        return pairs_exhaustive(names)
    if mode == "sequential":
        return pairs_sequential(names, num_pairs)
    if mode == "retrieval":
        from .retrieval import rank_images

        ranking = rank_images(root, names, progress=True)
        seen, pairs = set(), []
        for q in names:
            for d in ranking[q][:num_pairs]:
                key = tuple(sorted((q, d)))
                if key not in seen:
                    seen.add(key)
                    pairs.append(key)
        return pairs
    raise DataError(f"unknown --pairs {mode!r}; use one of {', '.join(PAIR_MODES)}")


def load_matcher(conf: ReconstructConfig):
    """The OAMatcher `Matcher` for `conf` (weights checked by `Matcher` itself)."""
    from dataclasses import replace

    from ..errors import CheckpointError
    from ..matcher import Matcher, MatcherConfig

    weights = conf.weights
    if weights not in (None, "random") and not Path(weights).is_file():
        raise CheckpointError(
            f"weights file {weights} does not exist; pass a checkpoint .pt "
            "(or --weights random to test the plumbing)"
        )
    mconf = MatcherConfig()
    if conf.resize_max is not None:
        mconf = replace(mconf, resize_max=conf.resize_max)
    return Matcher(weights=weights, device=conf.device, conf=mconf)


def merge_scales(infos: list[ImageInfo], resize_max: int | None) -> dict[str, float]:
    """Stored pixels per matching pixel of each image (the merge radius scale)."""
    if not resize_max:
        return {}
    return {i.name: max(1.0, max(i.width, i.height) / resize_max) for i in infos}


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


def write_hloc(merged: Merged, infos: list[ImageInfo], output: Path) -> None:
    """features.h5 and matches.h5 in hloc's layout from the merged keypoints."""
    import numpy as np

    size = {i.name: (i.width, i.height) for i in infos}
    h5.write_features(
        output / "features.h5",
        {n: (k, merged.scores[n], size[n]) for n, k in merged.keypoints.items()},
    )
    out = {}
    for (a, b), (m, s) in merged.matches.items():
        m0 = np.full(len(merged.keypoints[a]), -1, np.int32)
        s0 = np.zeros(len(m0), np.float32)
        m0[m[:, 0]], s0[m[:, 0]] = m[:, 1], s
        out[(a, b)] = (m0, s0)
    h5.write_matches(output / "matches.h5", out)


def reconstruct(
    images: Path | None, output: Path, conf: ReconstructConfig = ReconstructConfig()
) -> dict:
    """Run the whole pipeline; returns the summary (also in output/summary.json).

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
    try:
        return _reconstruct(images, output, conf)
    finally:
        logging.getLogger("oamatcher_sfm").removeHandler(log)
        log.close()


def _reconstruct(images: Path | None, output: Path, conf: ReconstructConfig) -> dict:
    timer = _Timer()
    summary: dict = {"config": asdict(conf)}
    if images is None:
        from ..data.sample import ensure_sample

        with timer.stage("sample"):
            images = ensure_sample() / "images"
        logger.info("no --images given: using the embedded sample in %s", images)
    images = Path(images)
    summary["images_dir"] = str(images)
    with timer.stage("read_images"):
        infos, skipped = scan_images(images, progress=conf.progress)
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
    matcher = load_matcher(conf) if conf.matcher == "oamatcher" else None
    with timer.stage("pairs"):
        pairs = select_pairs(names, conf.pairs, conf.num_pairs, images, matcher)
        pairs_path = write_pairs(output / "pairs.txt", pairs)
    summary["pairs"] = len(pairs)
    database = output / "database.db"
    if conf.matcher == "oamatcher":
        with timer.stage("match"):
            stats = match_pairs(
                matcher, by_name, pairs, raw_path(output, None), conf.match,
                conf.progress,
            )  # fmt: skip
        summary["match"] = asdict(stats)
        with timer.stage("merge"):
            merged = merge_matches(
                h5.iter_raw(raw_path(output, None), pairs),
                conf.merge,
                merge_scales(infos, getattr(matcher.conf, "resize_max", None)),
            )
            write_hloc(merged, infos, output)
        with timer.stage("database"):
            write_database(merged, infos, database, conf.camera)
    else:
        from .sift import sift_database

        with timer.stage("match"):
            merged = sift_database(
                images, infos, pairs_path, database, conf.camera, conf.resize_max
            )
            write_hloc(merged, infos, output)
    summary["merged_tracks"] = track_statistics(merged)
    summary["keypoints_per_image"] = sum(
        len(k) for k in merged.keypoints.values()
    ) / max(1, len(merged.keypoints))
    try:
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
            mapping.write_models(models, output / "sparse", output / "points.ply")
        summary["models"] = [int(m.num_reg_images()) for m in models]
        summary.update(mapping.model_statistics(models[0] if models else None))
        summary["unregistered"] = mapping.unregistered(
            models[0] if models else None, names
        )
        if not models:
            raise DataError(
                f"the mapper made no model of {conf.mapper.min_model_size} or more "
                f"images from {verified} verified pairs; the images may not overlap "
                "enough (or the matcher weights are untrained)"
            )
    except DataError as err:
        summary["error"] = str(err)
        raise
    finally:
        summary["time_s"] = timer.times
        _write_summary(output, summary)
    logger.info(
        "registered %d of %d images, %d points, mean track length %.2f",
        summary["registered"], len(infos), summary["points3D"],
        summary["mean_track_length"],
    )  # fmt: skip
    return summary


def _write_summary(output: Path, summary: dict) -> None:
    path = output / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=2, default=str))
    tmp.replace(path)
