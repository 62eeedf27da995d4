"""After mapping: observations re-aligned to a reference view, then bundle adjustment.

For every 3D point of the model, the observation with the smallest reprojection
error is the reference; each other observation is aligned to the reference's
patch (`refine.align_patches`), the patch warped by the affine map that the
model predicts: the projection, into both views, of a small plane through the
point facing the reference camera. Then pycolmap's bundle adjustment runs again
on the moved observations. Positions whose alignment is not accepted stay.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import OAMatcherError
from ..io.align import RefineConfig, align_patches
from ..io.geometry import ImagePoints
from .refine import PyramidCache

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PostMapConfig:
    """enabled: refine after mapping; rounds: re-alignment + bundle adjustment
    rounds; max_shift: largest move in stored pixels."""

    enabled: bool = False
    rounds: int = 1
    max_shift: float = 3.0


def observations(model: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """Every observation of a 3D point: `point` (point3D id), `image` (image id),
    `index` (point2D index), `xy` (OpenCV pixel frame), `error` (reprojection)."""
    rows = []
    for pid, point in model.points3D.items():
        for el in point.track.elements:
            rows.append((pid, el.image_id, el.point2D_idx))
    rows = np.array(rows, np.int64).reshape(-1, 3)
    xy = np.array(
        [model.images[i].points2D[k].xy for _, i, k in rows], np.float64
    ).reshape(-1, 2)
    xyz = np.array([model.points3D[p].xyz for p in rows[:, 0]]).reshape(-1, 3)
    proj = project(model, rows[:, 1], xyz)
    return {
        "point": rows[:, 0],
        "image": rows[:, 1],
        "index": rows[:, 2],
        "xy": xy - 0.5,
        "xyz": xyz,
        "error": np.linalg.norm(proj - xy, axis=1),
    }


def project(model, image_ids: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """COLMAP pixel coordinates of points xyz (N, 3), each in its image."""
    out = np.zeros((len(xyz), 2))
    for i in np.unique(image_ids):
        sel = image_ids == i
        image = model.images[int(i)]
        cam = model.cameras[image.camera_id]
        out[sel] = cam.img_from_cam(image.cam_from_world() * xyz[sel])
    return out


def predicted_affines(model, obs: dict, ref: np.ndarray) -> np.ndarray:
    """Affine maps (N, 2, 2) from the reference view's offsets to each view's,
    for a plane through each point that faces its reference camera."""
    n = len(obs["xyz"])
    rot = np.stack(
        [model.images[int(i)].cam_from_world().rotation.matrix() for i in obs["image"]]
    )
    axes = rot[ref][:, :2, :]  # camera x, y axes of the reference, in the world
    centres = np.stack([model.images[int(i)].projection_center() for i in obs["image"]])
    # steps of about a thousandth of the distance to the reference camera
    depth = 1e-3 * np.linalg.norm(obs["xyz"] - centres[ref], axis=1)
    jac = np.zeros((n, 2, 2))
    for k in range(2):
        step = axes[:, k, :] * depth[:, None]
        plus = project(model, obs["image"], obs["xyz"] + step)
        minus = project(model, obs["image"], obs["xyz"] - step)
        jac[:, :, k] = (plus - minus) / 2
    return jac @ np.linalg.inv(jac[ref] + 1e-12 * np.eye(2))


def realign(
    model: pycolmap.Reconstruction,
    paths: Mapping[int, Path],
    refine: RefineConfig,
    max_shift: float,
) -> int:
    """Move the model's observations onto their reference views; returns moved."""
    obs = observations(model)
    order = np.lexsort((obs["error"], obs["point"]))
    first = order[np.r_[True, obs["point"][order][1:] != obs["point"][order][:-1]]]
    ref_of = dict(zip(obs["point"][first].tolist(), first.tolist(), strict=True))
    ref = np.array([ref_of[p] for p in obs["point"].tolist()])
    affine = predicted_affines(model, obs, ref)
    todo = np.flatnonzero(ref != np.arange(len(ref)))
    cache = PyramidCache(paths, refine)
    group = obs["image"][ref[todo]] * (max(paths) + 1) + obs["image"][todo]
    todo = todo[np.argsort(group, kind="stable")]
    group = np.sort(group, kind="stable")
    bounds = np.flatnonzero(np.r_[True, group[1:] != group[:-1], True])
    moved = 0
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        idx = todo[a:b]
        ri, ti = int(obs["image"][ref[idx[0]]]), int(obs["image"][idx[0]])
        try:
            reference = ImagePoints(cache[ri], obs["xy"][ref[idx]])
            target = ImagePoints(cache[ti], obs["xy"][idx])
            align = align_patches(reference, target, affine[idx], refine, max_shift)
        except (OAMatcherError, ValueError, np.linalg.LinAlgError) as err:
            logger.warning("post-mapping alignment %d -> %d failed (%s)", ri, ti, err)
            continue
        image = model.images[ti]
        ok = align.accepted
        for k, xy in zip(obs["index"][idx[ok]], align.points[ok] + 0.5, strict=True):
            image.points2D[int(k)].xy = xy
        moved += int(align.accepted.sum())
    return moved


def refine_model(
    model: pycolmap.Reconstruction,
    image_paths: Mapping[str, Path],
    refine: RefineConfig,
    conf: PostMapConfig,
    refine_intrinsics: bool = True,
) -> dict:
    """Re-align the observations of `model` and bundle-adjust it, in place;
    returns the reprojection error before / after, counts and seconds.

    `refine_intrinsics=False` keeps the cameras as they are (known intrinsics,
    as the mapper kept them)."""
    start = time.perf_counter()
    paths = {
        i: image_paths[im.name]
        for i, im in model.images.items()
        if im.name in image_paths
    }
    report = {"error_before": float(model.compute_mean_reprojection_error())}
    options = pycolmap.BundleAdjustmentOptions()
    if not refine_intrinsics:
        options.refine_focal_length = options.refine_extra_params = False
        options.refine_principal_point = False
    moved = []
    for _ in range(conf.rounds):
        moved.append(realign(model, paths, refine, conf.max_shift))
        pycolmap.bundle_adjustment(model, options)
    report["moved"] = moved
    report["error_after"] = float(model.compute_mean_reprojection_error())
    report["time_s"] = time.perf_counter() - start
    errors = report["error_before"], report["error_after"]
    msg = (
        "after mapping: %s observations re-aligned, reprojection error %.3f -> %.3f px"
    )
    logger.info(msg, moved, *errors)
    return report
