"""Geometric verification, mapping and the written models (through pycolmap).

Shared by `reconstruct` (unknown poses) and `triangulate` (known poses). Models are
written in COLMAP binary, largest first: `sparse/0` is the result, the others are
kept beside it.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from ..errors import DataError
from ..io.colmap_model import check_model_space
from ..io.images import is_deep, read_image
from ..io.lists import write_bytes

logger = logging.getLogger(__name__)

MAPPERS = ("incremental", "global")


@dataclass(frozen=True)
class MapperConfig:
    """mapper: `incremental` (COLMAP) or `global` (GLOMAP in pycolmap);
    min_model_size: smallest model kept (None: 3, or 2 with two usable images);
    min_num_matches: verified matches for an edge of the view graph;
    ransac_max_error: verification threshold in pixels; num_threads:
    verification threads (-1 = all cores; each pair's RANSAC is seeded, so the
    result is the same for any number); mapper_threads: threads of the mapper and
    the triangulator (bundle adjustment): with 1 a run is repeatable, with more
    (-1 = all cores) Ceres sums in the order its threads finish and runs differ
    slightly, which can change which images register; seed: fixed for
    repeatable runs; refine_intrinsics: False keeps the cameras as given (known
    intrinsics)."""

    mapper: str = "incremental"
    min_model_size: int | None = None
    min_num_matches: int = 15
    ransac_max_error: float = 4.0
    num_threads: int = -1
    mapper_threads: int = 1
    seed: int = 0
    refine_intrinsics: bool = True


def min_model_size(conf: MapperConfig, num_images: int) -> int:
    """The smallest model kept: the configured one, else 3 (COLMAP's) capped by
    the number of usable images, so two overlapping photos make a model."""
    if conf.min_model_size is not None:
        return conf.min_model_size
    return max(2, min(3, num_images))


def verify(database: Path, conf: MapperConfig) -> int:
    """Geometric verification of every matched pair of the database (earlier
    results are replaced); returns the pairs with `min_num_matches` inliers.

    The pairs come from the database, not from a pairs file: COLMAP's reader
    splits lines at spaces, which image names may contain.
    """
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.max_error = conf.ransac_max_error
    options.ransac.random_seed = conf.seed
    options.min_num_inliers = conf.min_num_matches
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = conf.num_threads
    with pycolmap.Database.open(str(database)) as db:
        db.clear_two_view_geometries()
    pycolmap.geometric_verification(
        str(database), verifier, pycolmap.ExistingMatchedPairingOptions(), options
    )
    with pycolmap.Database.open(str(database)) as db:
        # num_verified_image_pairs() also counts the pairs that failed (0 inliers)
        _, geometries = db.read_two_view_geometries()
    return sum(len(g.inlier_matches) >= conf.min_num_matches for g in geometries)


def run_mapper(
    database: Path, image_root: Path, conf: MapperConfig, scratch: Path
) -> list[pycolmap.Reconstruction]:
    """Map the database; returns the models of `min_model_size` images or more,
    most registered images first."""
    if conf.mapper not in MAPPERS:
        raise DataError(f"unknown mapper {conf.mapper!r}; use one of {MAPPERS}")
    with pycolmap.Database.open(str(database)) as db:
        num_images = db.num_images()
    smallest = min_model_size(conf, num_images)
    scratch.mkdir(parents=True, exist_ok=True)
    if conf.mapper == "incremental":
        options = pycolmap.IncrementalPipelineOptions()
        options.min_model_size = smallest
        options.min_num_matches = conf.min_num_matches
        options.num_threads = conf.mapper_threads
        options.random_seed = conf.seed
        # Two images have only two-view tracks, which COLMAP skips by default.
        options.triangulation.ignore_two_view_tracks = num_images > 2
        if not conf.refine_intrinsics:
            options.ba_refine_focal_length = False
            options.ba_refine_extra_params = False
            options.ba_refine_principal_point = False
            options.mapper.abs_pose_refine_focal_length = False
            options.mapper.abs_pose_refine_extra_params = False
        models = pycolmap.incremental_mapping(
            str(database), str(image_root), str(scratch), options
        )
    else:
        options = pycolmap.GlobalPipelineOptions()
        options.min_model_size = smallest
        options.min_num_matches = conf.min_num_matches
        options.num_threads = conf.mapper_threads
        options.random_seed = conf.seed
        if not conf.refine_intrinsics:
            ba = options.mapper.bundle_adjustment
            ba.refine_focal_length = ba.refine_extra_params = False
            ba.refine_principal_point = False
        models = pycolmap.global_mapping(
            str(database), str(image_root), str(scratch), options
        )
    shutil.rmtree(scratch, ignore_errors=True)
    # COLMAP keeps its first model whatever its size; the smallest size is ours.
    kept = [m for m in models.values() if m.num_reg_images() >= smallest]
    return sorted(kept, key=lambda r: (-r.num_reg_images(), -r.num_points3D()))


def write_models(
    models: list[pycolmap.Reconstruction], sparse: Path, ply: Path | None = None
) -> list[Path]:
    """Write models to `sparse/0`, `sparse/1`... (binary), model 0's points to `ply`.

    Raises:
        DiskFullError: the disk may not hold them (`check_model_space`).
    """
    check_model_space(Path(sparse) / "0", models)
    paths = []
    for k, model in enumerate(models):
        path = Path(sparse) / str(k)
        path.mkdir(parents=True, exist_ok=True)
        model.write_binary(str(path))
        paths.append(path)
    if models and ply is not None:
        models[0].export_PLY(str(ply))
    return paths


def model_statistics(model: pycolmap.Reconstruction | None) -> dict:
    """Registered images, points, track lengths and reprojection error of a model."""
    if model is None:
        model = pycolmap.Reconstruction()
    lengths = np.array([p.track.length() for p in model.points3D.values()], int)
    hist = dict(zip(*np.unique(lengths, return_counts=True), strict=True))
    return {
        "registered": int(model.num_reg_images()),
        "points3D": int(model.num_points3D()),
        "mean_track_length": float(lengths.mean()) if len(lengths) else 0.0,
        "mean_reprojection_error": (
            float(model.compute_mean_reprojection_error()) if len(lengths) else None
        ),
        "track_length_histogram": {int(k): int(v) for k, v in hist.items()},
    }


def unregistered(model: pycolmap.Reconstruction | None, names: list[str]) -> list[str]:
    """The names not registered in `model` (all of them without a model)."""
    if model is None:
        return sorted(names)
    done = {im.name for im in model.images.values() if im.has_pose}
    return sorted(set(names) - done)


def recolor_deep(
    models: list[pycolmap.Reconstruction], images: Path, scratch: Path
) -> int:
    """The point colours of the models that register an image file of more than
    8 bits per sample (`io/images.is_deep`), extracted again by COLMAP
    (`extract_colors_for_all_images`: each point the mean of its observations)
    from the photos as `read_image` reads them, in the stored frame: COLMAP's
    reader, which colours points while mapping, keeps the high byte of such
    files (12-bit data in a 16-bit file nearly black). The photos are given to it
    in `scratch` (removed after), 8-bit PNGs of the deep files under their names
    (COLMAP tells a format by its bytes) and links to the others. Models of 8-bit
    files keep the mapper's colours (each point's from the first image that
    registered with it). Returns the models recoloured."""
    names = {im.name for m in models for im in m.images.values() if im.has_pose}
    names = {n for n in names if (Path(images) / n).is_file()}
    deep = {n for n in names if is_deep(Path(images) / n)}
    if not deep:
        return 0
    shutil.rmtree(scratch, ignore_errors=True)  # left by a run that was killed
    try:
        for name in names:
            target = Path(scratch) / name
            target.parent.mkdir(parents=True, exist_ok=True)
            source = (Path(images) / name).resolve()
            if name in deep:
                rgb = read_image(source, upright=False)
                write_bytes(target, cv2.imencode(".png", rgb[..., ::-1])[1].tobytes())
            else:
                target.symlink_to(source)
        recolored = 0
        for model in models:
            if any(im.name in deep for im in model.images.values() if im.has_pose):
                model.extract_colors_for_all_images(str(scratch))
                recolored += 1
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return recolored
