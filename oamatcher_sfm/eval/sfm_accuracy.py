"""Accuracy of a reconstruction against a ground-truth model (e.g. Strecha's).

Images are paired by name (by file name when the full names share nothing). The
reconstruction is brought into the GT frame by the similarity (Umeyama) that best
maps its camera centres onto the GT ones, found robustly: every 3-centre sample (or
``max_samples`` random ones) proposes a similarity, the one with the most centres
within ``inlier_fraction`` of the GT extent wins, and it is refitted on those.
Then, per image: camera-centre error (GT units, and relative to the GT extent) and
rotation error (degrees). Registered fraction: GT images with a pose in ``rec``.

>>> compare_to_ground_truth(pycolmap.Reconstruction("sparse/0"), "strecha/x/sparse_gt")

Script: ``python -m oamatcher_sfm.eval.sfm_accuracy REC GT [--output FILE.json]``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..errors import DataError
from .metrics import rotation_angle


@dataclass(frozen=True)
class SfmAccuracyConfig:
    """Robust alignment and report thresholds."""

    inlier_fraction: float = 0.05  # alignment inlier: centre error < this x extent
    max_samples: int = 2000  # random 3-centre samples when there are more triplets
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


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |dst - (s R src + t)|^2 (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def robust_umeyama(
    src: np.ndarray, dst: np.ndarray, threshold: float, conf: SfmAccuracyConfig
) -> tuple[tuple[float, np.ndarray, np.ndarray], np.ndarray]:
    """Best similarity over 3-point samples, refitted on its inliers; and the mask."""
    n = len(src)
    triplets = itertools.combinations(range(n), 3)
    if n * (n - 1) * (n - 2) / 6 > conf.max_samples:
        rng = np.random.default_rng(conf.seed)
        triplets = (rng.choice(n, 3, replace=False) for _ in range(conf.max_samples))
    best = np.zeros(n, bool)
    best_err = np.inf
    for idx in triplets:
        idx = list(idx)
        s, R, t = umeyama(src[idx], dst[idx])
        err = np.linalg.norm(dst - (s * src @ R.T + t), axis=1)
        inliers = err < threshold
        score = (inliers.sum(), -err[inliers].sum())
        if score > (best.sum(), -best_err):
            best, best_err = inliers, err[inliers].sum()
    if best.sum() < 3:
        best = np.ones(n, bool)  # no consensus: plain least squares on everything
    return umeyama(src[best], dst[best]), best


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
    (s, R_a, t_a), inliers = robust_umeyama(
        src, dst, conf.inlier_fraction * extent, conf
    )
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
    if isinstance(model, pycolmap.Reconstruction):
        return model
    path = Path(model)
    if not path.is_dir():
        raise DataError(f"model folder {path} does not exist; check the path.")
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises plain RuntimeError / ValueError
        raise DataError(
            f"cannot read the COLMAP model in {path} ({err}); it needs "
            "cameras, images and points3D (.bin or .txt)."
        ) from err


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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("rec", type=Path, help="reconstruction folder (COLMAP model)")
    parser.add_argument("gt", type=Path, help="ground-truth COLMAP model folder")
    parser.add_argument("--output", type=Path, help="write the result as JSON here")
    args = parser.parse_args(argv)
    try:
        result = compare_to_ground_truth(args.rec, args.gt)
    except DataError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    text = json.dumps(result, indent=2)
    if args.output:
        args.output.write_text(text + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "per_image"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
