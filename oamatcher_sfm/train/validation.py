"""Periodic validation on held-out homography pairs: corner correctness.

For each pair the model's matches (eval mode, as at inference) give a RANSAC
homography; its corner error against the exact GT gives CCM@{1,3,5} (fraction of
pairs under the threshold, the metric of the homography benchmark), and the matches
themselves their precision (reprojection error under 3 px) and count.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import nn

from ..eval.metrics import corner_error, proportions_under, warp_points

THRESHOLDS = (1.0, 3.0, 5.0)


def homography_from_matches(kp0: np.ndarray, kp1: np.ndarray) -> np.ndarray | None:
    """RANSAC (3 px) homography of (M, 2) matches; None with fewer than 4."""
    if len(kp0) < 4:
        return None
    H, _ = cv2.findHomography(
        kp0, kp1, cv2.RANSAC, 3.0, maxIters=2000, confidence=0.999
    )
    return H


@torch.no_grad()
def validate_homography(
    model: nn.Module, pairs: list[dict], device: torch.device, dtype: torch.dtype
) -> dict[str, float | None]:
    """CCM@1/3/5, median corner error of the pairs that gave a homography (None
    where none did) and their count, match precision@3px, matches per pair.

    ``pairs`` are items of :class:`HomographyPairs` (unbatched). ``model`` is put
    in eval mode and restored to its previous mode.
    """
    was_training = model.training
    model.eval()
    errors, precisions, counts = [], [], []
    try:
        for item in pairs:
            data = {
                "image0": item["image0"][None].to(device, dtype),
                "image1": item["image1"][None].to(device, dtype),
            }
            out = model(data)
            kp0 = out["keypoints0"].float().cpu().numpy().astype(np.float64)
            kp1 = out["keypoints1"].float().cpu().numpy().astype(np.float64)
            H_gt = item["H_0to1"].double().numpy()
            h, w = item["image0"].shape[-2:]
            H = homography_from_matches(kp0, kp1)
            errors.append(np.inf if H is None else corner_error(H, H_gt, w, h))
            if len(kp0):
                err = np.linalg.norm(warp_points(kp0, H_gt) - kp1, axis=1)
                precisions.append(float(np.mean(err < 3.0)))
            else:
                precisions.append(0.0)
            counts.append(len(kp0))
    finally:
        model.train(was_training)
    ccm = proportions_under(errors, THRESHOLDS)
    finite = [e for e in errors if np.isfinite(e)]
    return {
        **{f"ccm@{int(t)}": c for t, c in zip(THRESHOLDS, ccm, strict=True)},
        # None (JSON null) where no pair gave a homography, as the next key says
        "corner_err_median": float(np.median(finite)) if finite else None,
        "pairs_with_homography": len(finite),
        "precision@3": float(np.mean(precisions)),
        "matches": float(np.mean(counts)),
    }


@torch.no_grad()
def validate_pose(
    model: nn.Module, pairs: list[dict], device: torch.device, dtype: torch.dtype
) -> dict[str, float]:
    """Pose AUC@5/10/20 (degrees) on held-out depth/pose pairs (network frame).

    ``pairs`` are items of :class:`MegaDepthPairs` (unbatched): matches of the
    network-frame images with the scaled intrinsics, LoFTR's essential-matrix
    protocol (:func:`oamatcher_sfm.eval.pose.estimate_relative_pose`).
    """
    from ..eval.metrics import pose_auc, relative_pose_error
    from ..eval.pose import estimate_relative_pose

    was_training = model.training
    model.eval()
    errors, counts = [], []
    try:
        for item in pairs:
            data = {k: item[k][None].to(device, dtype) for k in ("image0", "image1")}
            for k in ("mask0", "mask1"):
                if k in item:
                    data[k] = item[k][None].to(device)
            out = model(data)
            kp0 = out["keypoints0"].float().cpu().numpy().astype(np.float64)
            kp1 = out["keypoints1"].float().cpu().numpy().astype(np.float64)
            K0 = item["K0"].double().numpy()
            K1 = item["K1"].double().numpy()
            est = estimate_relative_pose(kp0, kp1, K0, K1)
            if est.R is None:
                errors.append(np.inf)
            else:
                t_err, R_err = relative_pose_error(
                    item["T_0to1"].double().numpy(), est.R, est.t
                )
                errors.append(max(t_err, R_err))
            counts.append(len(kp0))
    finally:
        model.train(was_training)
    aucs = pose_auc(errors, (5.0, 10.0, 20.0))
    return {
        "auc@5": aucs[0],
        "auc@10": aucs[1],
        "auc@20": aucs[2],
        "matches": float(np.mean(counts)) if counts else 0.0,
    }
