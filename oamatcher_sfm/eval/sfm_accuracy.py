"""Accuracy of a reconstruction against a ground-truth model (e.g. Strecha's).

Images are paired by name (by file name when the full names share nothing). The
reconstruction is brought into the GT frame by the similarity that best maps its
camera centres onto the GT ones, found robustly by pycolmap's LO-RANSAC
(`pycolmap.estimate_sim3d_robust`): a centre is an inlier within ``inlier_fraction``
of the GT extent.
Then, per image: camera-centre error (GT units, and relative to the GT extent) and
rotation error (degrees). Registered fraction: GT images with a pose in ``rec``.

>>> compare_to_ground_truth(pycolmap.Reconstruction("sparse/0"), "strecha/x/sparse_gt")

Script: ``python -m oamatcher_sfm.eval.sfm_accuracy REC GT [--output FILE.json]``,
REC and GT each a COLMAP model folder or a `reconstruct` output (its `sparse/0`,
the largest model); ``--output`` is written whole or not at all, and an existing
one is kept unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..errors import DataError
from ..io.colmap_model import read_model, resolve_model, run_models
from ..io.lists import check_new, write_text
from .metrics import rotation_angle


@dataclass(frozen=True)
class SfmAccuracyConfig:
    """Robust alignment and report thresholds."""

    inlier_fraction: float = 0.05  # alignment inlier: centre error < this x extent
    max_samples: int = 2000  # most RANSAC trials of the alignment
    seed: int = 0
    center_thresholds: tuple[float, ...] = (0.01, 0.02, 0.05)  # x GT extent
    rotation_thresholds: tuple[float, ...] = (1.0, 2.0, 5.0)  # degrees


def camera_poses(
    rec: pycolmap.Reconstruction,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (R world-to-camera (3, 3), camera centre (3,)) of posed images."""
    poses = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        R = np.asarray(image.cam_from_world().rotation.matrix(), dtype=np.float64)
        poses[image.name] = (R, np.asarray(image.projection_center(), np.float64))
    return poses


def align_centres(
    src: np.ndarray, dst: np.ndarray, threshold: float, conf: SfmAccuracyConfig
) -> tuple[pycolmap.Sim3d, np.ndarray]:
    """`(dst_from_src, inlier mask)`: pycolmap's robust similarity of the centres,
    or the least-squares one on all of them when there is no consensus."""
    options = pycolmap.RANSACOptions()
    options.max_error = threshold
    options.random_seed = conf.seed
    options.max_num_trials = conf.max_samples
    found = pycolmap.estimate_sim3d_robust(src, dst, options)
    if found is not None and int(found["num_inliers"]) >= 3:
        return found["tgt_from_src"], np.asarray(found["inlier_mask"], bool)
    sim = pycolmap.estimate_sim3d(src, dst)
    if sim is None:
        raise DataError("the camera centres are degenerate (collinear); cannot align")
    return sim, np.ones(len(src), bool)


def compare_to_ground_truth(
    rec: pycolmap.Reconstruction | str | Path,
    gt: pycolmap.Reconstruction | str | Path,
    conf: SfmAccuracyConfig | None = None,
) -> dict[str, Any]:
    """Align ``rec`` to ``gt`` by a robust similarity; errors and registration stats.

    Returns a JSON-friendly dict: ``registered_fraction``, ``num_gt_images``,
    ``num_registered``, ``num_aligned_inliers``, ``aligned`` (False with fewer than
    3 common images), the similarity (``scale``, ``rotation``, ``translation``),
    ``center_error_{median,mean,max}`` (GT units), ``center_error_rel_median``,
    ``rotation_error_{median,mean,max}`` (deg), fractions under the thresholds
    (unregistered images count as above) and ``per_image`` errors.
    """
    conf = conf or SfmAccuracyConfig()
    rec_poses = camera_poses(_load(rec))
    gt_poses = camera_poses(_load(gt))
    if len(gt_poses) == 0:
        raise DataError("the ground-truth model has no posed image.")
    names = _pair_names(rec_poses, gt_poses)
    out: dict[str, Any] = {
        "num_gt_images": len(gt_poses),
        "num_registered": len(names),
        "registered_fraction": len(names) / len(gt_poses),
        "missing": sorted(set(gt_poses) - set(names.values())),
    }
    gt_centers_all = np.stack([c for _, c in gt_poses.values()])
    extent = float(
        np.median(np.linalg.norm(gt_centers_all - gt_centers_all.mean(0), axis=1))
    )
    out["gt_extent"] = extent
    if len(names) < 3 or extent == 0:
        return {**out, "aligned": False, "per_image": {}}
    rec_names = list(names)
    src = np.stack([rec_poses[n][1] for n in rec_names])
    dst = np.stack([gt_poses[names[n]][1] for n in rec_names])
    sim, inliers = align_centres(src, dst, conf.inlier_fraction * extent, conf)
    s = float(sim.scale)
    R_a = np.asarray(sim.rotation.matrix())
    t_a = np.asarray(sim.translation)
    center_err = np.linalg.norm(dst - (s * src @ R_a.T + t_a), axis=1)
    # cam_from_gt_world = cam_from_rec_world @ rec_world_from_gt_world (rotation R_a^T)
    rot_err = np.array(
        [
            rotation_angle(rec_poses[n][0] @ R_a.T @ gt_poses[names[n]][0].T)
            for n in rec_names
        ]
    )
    n_gt = len(gt_poses)
    out.update(
        aligned=True,
        num_aligned_inliers=int(inliers.sum()),
        scale=s,
        rotation=R_a.tolist(),
        translation=t_a.tolist(),
        center_error_median=float(np.median(center_err)),
        center_error_mean=float(np.mean(center_err)),
        center_error_max=float(np.max(center_err)),
        center_error_rel_median=float(np.median(center_err) / extent),
        rotation_error_median=float(np.median(rot_err)),
        rotation_error_mean=float(np.mean(rot_err)),
        rotation_error_max=float(np.max(rot_err)),
    )
    for thr in conf.center_thresholds:
        out[f"center<{thr:g}extent"] = float((center_err < thr * extent).sum() / n_gt)
    for thr in conf.rotation_thresholds:
        out[f"rotation<{thr:g}deg"] = float((rot_err < thr).sum() / n_gt)
    out["per_image"] = {
        names[n]: {
            "center_error": float(c),
            "rotation_error": float(r),
            "alignment_inlier": bool(i),
        }
        for n, c, r, i in zip(rec_names, center_err, rot_err, inliers, strict=True)
    }
    return out


def _load(model: pycolmap.Reconstruction | str | Path) -> pycolmap.Reconstruction:
    """`model`, or the model of a model folder or run output (`resolve_model`)."""
    if isinstance(model, pycolmap.Reconstruction):
        return model
    return read_model(resolve_model(Path(model))[0])


def _pair_names(rec: dict[str, Any], gt: dict[str, Any]) -> dict[str, str]:
    """rec name -> gt name: exact names, else unique file names."""
    common = {n: n for n in rec if n in gt}
    if common:
        return common
    by_file = {}
    for n in gt:
        by_file.setdefault(Path(n).name, []).append(n)
    return {
        n: by_file[Path(n).name][0]
        for n in rec
        if len(by_file.get(Path(n).name, [])) == 1
    }


def _compare_paths(rec: Path, gt: Path) -> dict[str, Any]:
    """`compare_to_ground_truth` of two folders, with the model folders compared
    (`model`, `gt_model`) and, for a run of several models, how many were left."""
    rec_dir, gt_dir = resolve_model(rec)[0], resolve_model(gt)[0]
    result = compare_to_ground_truth(rec_dir, gt_dir)
    others = run_models(rec)[1:]
    head = {"model": str(rec_dir), "gt_model": str(gt_dir)}
    if others:
        head["other_models_not_compared"] = [str(p) for p in others]
    return head | result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "rec", type=Path, help="COLMAP model folder, or a `reconstruct` output"
    )
    parser.add_argument(
        "gt", type=Path, help="ground-truth COLMAP model folder (or a run output)"
    )
    parser.add_argument("--output", type=Path, help="write the result as JSON here")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an existing --output"
    )
    args = parser.parse_args(argv)
    try:
        if args.output:  # before the comparison, not after it
            check_new(args.output, args.overwrite, "--output")
        result = _compare_paths(args.rec, args.gt)
    except DataError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.output:
        write_text(args.output, json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "per_image"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
