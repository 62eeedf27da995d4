"""Relative-pose benchmark on LoFTR scene-info files (MegaDepth-1500 / ScanNet-1500).

Protocol (LoFTR's test): images resized as the loaders do (MegaDepth: longer side
840, sides multiple of 8; ScanNet: 640x480), matched once into a cache, keypoints
mapped back to the stored images, whose intrinsics are the scene-info ones (as
LoFTR, which scales its keypoints back to the original resolution). The essential
matrix is estimated on normalised coordinates with RANSAC at 0.5 px over the mean
focal length, confidence 0.99999; the recovered pose with the most inliers is kept.
Error = max(angular rotation error, angular translation error); AUC at 5/10/20
degrees; precision = fraction of matches with a squared symmetric epipolar distance
under 1e-4 (MegaDepth) / 5e-4 (ScanNet) in normalised coordinates. `main` is
`oamatcher-sfm eval-pose`.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from ..data.scene_info import SceneInfo, ScenePair
from ..errors import DataError
from ..io.align import RefineConfig
from ..io.h5 import check_pair_keys
from ..io.images import upright_to_raw
from . import metrics
from .export import (
    EvalJob,
    MatchCache,
    PairMatcher,
    ResizeConfig,
    cache_signature,
    check_images_exist,
    drop_figures,
    job_matcher,
    match_pair,
    output_folder,
    pair_key,
    refined,
    to_json,
    write_csv,
    write_json,
)

logger = logging.getLogger(__name__)

ESTIMATORS = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}


@dataclass(frozen=True)
class PoseEvalConfig:
    """Settings of the pose benchmark; `megadepth()` / `scannet()` are the presets."""

    resize: ResizeConfig = field(
        default_factory=lambda: ResizeConfig(max_side=840, divisor=8)
    )
    ransac_px: float = 0.5  # essential-matrix threshold, pixels / mean focal
    ransac_conf: float = 0.99999
    estimator: str = "ransac"  # "ransac" (cv2.RANSAC, LoFTR) or "magsac"
    epipolar_threshold: float = 1e-4  # LoFTR: 1e-4 MegaDepth, 5e-4 ScanNet
    auc_thresholds: tuple[float, ...] = (5.0, 10.0, 20.0)
    min_overlap: float = 0.0  # keep pairs with overlap > min_overlap (LoFTR)
    max_pairs: int | None = None  # first N pairs of each scene (quick runs)
    seed: int = 0  # cv2.setRNGSeed before each pair: reproducible RANSAC
    figures: int = 6  # pairs drawn with --save-figures
    # matches refined in the stored photos before the pose (io/align.py)
    refine: RefineConfig = field(default_factory=RefineConfig)


def megadepth() -> PoseEvalConfig:
    """LoFTR's MegaDepth-1500 test settings (also used for the Strecha scenes)."""
    return PoseEvalConfig()


def scannet() -> PoseEvalConfig:
    """LoFTR's ScanNet-1500 test settings (640x480)."""
    return PoseEvalConfig(
        resize=ResizeConfig(size=(640, 480), divisor=8), epipolar_threshold=5e-4
    )


PRESETS = {"megadepth": megadepth, "scannet": scannet}

# ScanNet's scene ids (scene0711_00), in the image paths of its scene-info files
_SCANNET_NAME = re.compile(r"(^|/)scene\d{4}_\d{2}[_/]")


def preset_warning(scenes: list[SceneInfo], conf: PoseEvalConfig) -> str | None:
    """A sentence when `scenes` are ScanNet's (their image paths are named after
    its scene ids) but `conf` is not the ScanNet protocol (640x480, epipolar
    5e-4): the AUCs would not be LoFTR's ScanNet ones. None otherwise."""
    reference = scannet()
    if (conf.resize, conf.epipolar_threshold) == (
        reference.resize,
        reference.epipolar_threshold,
    ):
        return None
    for info in scenes:
        paths = [str(p) for p in info.image_paths]
        named = [p for p in paths if _SCANNET_NAME.search(p)]
        if paths and len(named) > len(paths) / 2:
            return (
                f"the images of {info.path} are named as ScanNet's ({named[0]}), but "
                f"they are matched at {_resize_text(conf.resize)} with the epipolar "
                f"threshold {conf.epipolar_threshold:g}; LoFTR's ScanNet protocol is "
                "--preset scannet (640x480, 5e-4)"
            )
    return None


def _resize_text(resize: ResizeConfig) -> str:
    if resize.size is not None:
        return f"{resize.size[0]}x{resize.size[1]}"
    if resize.max_side is not None:
        return f"longer side {resize.max_side}"
    return "their stored size"


@dataclass(frozen=True)
class PoseEstimate:
    """A relative pose; ``failure`` says why there is none (then R, t are None)."""

    R: np.ndarray | None
    t: np.ndarray | None
    inliers: np.ndarray  # (M,) bool, all False on failure
    failure: str = ""


def estimate_relative_pose(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    conf: PoseEvalConfig = PoseEvalConfig(),
) -> PoseEstimate:
    """Essential matrix + cheirality, LoFTR's `estimate_pose`; never raises on data.

    The RANSAC is `conf`'s: `estimator`, `ransac_px` over the mean focal length,
    `ransac_conf`. OpenCV errors (e.g. the 5-point solver's assertion on degenerate
    samples) and too few matches are returned as failures.
    """
    n = len(kpts0)
    none = np.zeros(n, bool)
    if n < 5:
        return PoseEstimate(None, None, none, f"{n} matches (< 5)")
    f_mean = np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    x0 = metrics.normalize_points(kpts0, K0)
    x1 = metrics.normalize_points(kpts1, K1)
    try:
        E, mask = cv2.findEssentialMat(
            x0,
            x1,
            np.eye(3),
            method=ESTIMATORS[conf.estimator],
            prob=conf.ransac_conf,
            threshold=conf.ransac_px / f_mean,
        )
        if E is None or mask is None:
            return PoseEstimate(None, None, none, "no essential matrix")
        best = (0, None, None, none)
        for E_k in np.split(E, len(E) // 3):
            # as LoFTR's: recoverPose narrows `mask` in place to the points in
            # front of both cameras, so each candidate starts from what the one
            # before it kept and the inliers are the best candidate's
            inl, R, t, _ = cv2.recoverPose(E_k, x0, x1, np.eye(3), 1e9, mask=mask)
            if inl > best[0]:
                best = (inl, R, t[:, 0], mask.ravel() > 0)
    except cv2.error as err:
        reason = str(err).strip().splitlines()[-1][:120]
        return PoseEstimate(None, None, none, f"cv2.error: {reason}")
    if best[1] is None:
        return PoseEstimate(None, None, none, "no pose in front of both cameras")
    return PoseEstimate(best[1], best[2], best[3])


def evaluate_pair(
    matches: dict[str, Any], pair: ScenePair, conf: PoseEvalConfig
) -> dict[str, Any]:
    """Metrics of one pair from its cached matches (stored pixels, scene-info K)."""
    k0, k1 = matches["keypoints0"], matches["keypoints1"]
    E_gt = metrics.essential_from_pose(pair.T_0to1)
    epi = metrics.symmetric_epipolar_distance(k0, k1, E_gt, pair.K0, pair.K1)
    cv2.setRNGSeed(conf.seed)
    est = estimate_relative_pose(k0, k1, pair.K0, pair.K1, conf)
    if est.failure:
        t_err = R_err = math.inf
    else:
        t_err, R_err = metrics.relative_pose_error(pair.T_0to1, est.R, est.t)
    return {
        "num_matches": len(k0),
        "num_inliers": int(est.inliers.sum()),
        "precision": metrics.epipolar_precision(epi, conf.epipolar_threshold),
        "R_err": R_err,
        "t_err": t_err,
        "pose_err": max(R_err, t_err),
        "time_s": matches["time_s"],
        "failure": est.failure,
        "_correct": epi < conf.epipolar_threshold,
    }


def summarize(rows: list[dict[str, Any]], conf: PoseEvalConfig) -> dict[str, Any]:
    """AUCs and means over pairs (failures count, with infinite error)."""
    errors = [r["pose_err"] for r in rows]
    aucs = metrics.pose_auc(errors, conf.auc_thresholds)
    n = len(rows)

    def mean(key: str) -> float:
        return float(np.mean([r[key] for r in rows])) if rows else 0.0

    return {
        **{f"auc@{t:g}": a for t, a in zip(conf.auc_thresholds, aucs, strict=True)},
        f"precision@{conf.epipolar_threshold:g}": mean("precision"),
        "pairs": n,
        "failures": sum(bool(r["failure"]) for r in rows),
        "matches_per_pair": mean("num_matches"),
        "median_matches": float(np.median([r["num_matches"] for r in rows]))
        if rows
        else 0.0,
        "inliers_per_pair": mean("num_inliers"),
        "time_per_pair_s": mean("time_s"),
    }


ROOT_HINT = (
    "their paths are relative to the folder of each scene-info file unless "
    "--images names their root (for LoFTR's MegaDepth files, the MegaDepth folder)"
)


def run_pose_eval(
    scenes: list[SceneInfo],
    matcher: PairMatcher,
    job: EvalJob,
    conf: PoseEvalConfig | None = None,
    images: Path | None = None,
) -> dict[str, Any]:
    """Match (cached), evaluate and write ``summary.json`` and ``pairs.csv`` (and
    the figures) into ``job.output``; returns the summary.

    ``images``: root the scene-info image paths are relative to; by default the
    folder holding each scene-info file (the staged layout).
    """
    from .figures import check_compare

    conf = conf or PoseEvalConfig()
    check_compare(job, "pose_err")
    items = _pair_items(scenes, conf, images)
    if not items:
        raise DataError("no pairs to evaluate (check --min-overlap / the scene info).")
    paths = [root / p for _, pair, root, _ in items for p in (pair.image0, pair.image1)]
    if images is None:
        where, fix = "the scene-info files", ROOT_HINT
    else:
        where, fix = "the scene-info files under --images", "check --images"
    check_images_exist(paths, where, fix)
    output = output_folder(job.output)
    signature = cache_signature(matcher, conf.resize, job.signature)
    with MatchCache(output / "matches.h5", signature, job.overwrite) as cache:
        rows = _evaluate(items, matcher, cache, conf)
        summary = {
            "matcher": job.matcher,
            "signature": cache.signature,
            **summarize(rows, conf),
            "per_scene": {
                s: summarize([r for r in rows if r["scene"] == s], conf)
                for s in dict.fromkeys(r["scene"] for r in rows)
            },
            "config": asdict(conf),
        }
        _write_csv(output / "pairs.csv", rows)
        write_json(output / "summary.json", summary)
        if job.save_figures:
            from .figures import save_pose_figures

            def matches(k: int) -> dict[str, Any]:
                return _matches(cache, items[k], conf)

            save_pose_figures(job, items, rows, matches, conf.figures)
        else:  # not the figures of an earlier run beside these results
            drop_figures(output, say=True)
    return summary


def _evaluate(
    items: list, matcher: PairMatcher, cache: MatchCache, conf: PoseEvalConfig
) -> list[dict[str, Any]]:
    """The metrics of each pair (`_pair_items`), matched first unless cached."""
    rows, off_centre = [], {}
    orientations: dict[Path, int] = {}  # each file decoded once for its tag
    for k, (scene, pair, root, key) in enumerate(items):
        paths = (root / pair.image0, root / pair.image1)
        if not cache.holds(key, paths):
            cache.write(key, match_pair(matcher, *paths, conf.resize))
            if (k + 1) % 10 == 0 or k + 1 == len(items):
                logger.info("matched %d / %d pairs", k + 1, len(items))
        matches = stored_frame(_matches(cache, items[k], conf), paths, orientations)
        sizes = matches["size0"], matches["size1"]
        off_centre.update(intrinsics_off_centre(pair, sizes))
        row = evaluate_pair(matches, pair, conf)
        names = {"image0": pair.image0, "image1": pair.image1}
        rows.append({"scene": scene, **names, "overlap": pair.overlap, **row})
    if off_centre:
        logger.warning(intrinsics_warning(off_centre))
    return rows


def exif_orientation(path: Path) -> int:
    """The EXIF orientation of the image file at `path` (1 without the tag), as
    COLMAP reads it."""
    bitmap = pycolmap.Bitmap.read(str(path), False)
    orientation = (bitmap.exif_orientation() if bitmap is not None else None) or 1
    return orientation if 1 <= orientation <= 8 else 1


def stored_frame(
    matches: dict[str, Any],
    paths: tuple[Path, Path],
    orientations: dict[Path, int] | None = None,
) -> dict[str, Any]:
    """`matches` of the upright images (as matched and refined) with the keypoints
    and sizes of each image of `paths` that carries an EXIF orientation moved into
    its stored pixel frame: the frame of a scene-info K (COLMAP's, which the
    scene-info export writes; LoFTR's MegaDepth photos carry no orientation).
    `orientations` keeps each path's tag for the run's other pairs (COLMAP reads
    it by decoding the whole file)."""
    out = dict(matches)
    known = orientations if orientations is not None else {}
    for i, path in enumerate(paths):
        if path not in known:
            known[path] = exif_orientation(path)
        orientation = known[path]
        if orientation == 1:
            continue
        w, h = matches[f"size{i}"]
        raw = (w, h) if orientation <= 4 else (h, w)
        out[f"keypoints{i}"] = upright_to_raw(
            matches[f"keypoints{i}"], orientation, raw
        )
        out[f"size{i}"] = raw
    return out


def intrinsics_warning(off_centre: dict[str, str]) -> str:
    """The sentence for the images of `intrinsics_off_centre`."""
    name, where = next(iter(off_centre.items()))
    return (
        f"the principal point of {len(off_centre)} images lies more than a fifth "
        f"of the image from its centre (first: {name}, {where}): their "
        "scene-info K is likely for another size of them (LoFTR's MegaDepth K are "
        "for the original photos), and their pairs scored with the wrong camera; "
        "give --images the images K was made for"
    )


def intrinsics_off_centre(
    pair: ScenePair, sizes: tuple[tuple[int, int], tuple[int, int]]
) -> dict[str, str]:
    """{image: where} for each image of `pair` whose K puts the principal point
    more than a fifth of the image of `sizes` (w, h), as it was matched, from
    its centre: K made for the image twice or half as large puts it at an edge
    or halfway to one."""
    out = {}
    for name, K, (w, h) in zip(
        (pair.image0, pair.image1), (pair.K0, pair.K1), sizes, strict=True
    ):
        cx, cy = K[0, 2], K[1, 2]
        if abs(cx - (w - 1) / 2) > w / 5 or abs(cy - (h - 1) / 2) > h / 5:
            out[name] = f"({cx:.1f}, {cy:.1f}) in {w}x{h}"
    return out


def _matches(cache: MatchCache, item: tuple, conf: PoseEvalConfig) -> dict[str, Any]:
    """The cached matches of an item of `_pair_items` as they are evaluated
    (refined)."""
    _, pair, root, key = item
    paths = (root / pair.image0, root / pair.image1)
    return refined(cache.read(key), paths, conf.resize, conf.refine)


def _pair_items(
    scenes: list[SceneInfo], conf: PoseEvalConfig, images: Path | None
) -> list[tuple[str, ScenePair, Path, str]]:
    """(scene name, pair, image root, cache key) of every pair evaluated.

    Raises:
        DataError: two scenes have one name, so their pairs would share cache
            keys (and rows of the summary).
    """
    first: dict[str, Path] = {}
    for info in scenes:
        other = first.setdefault(info.name, info.path)
        if other != info.path:
            raise DataError(
                f"the scene-info files {other} and {info.path} both name the scene "
                f"{info.name!r}, and their matches would share one cache; rename a "
                "folder or evaluate them into separate --output folders."
            )
    items, names = [], []
    for info in scenes:
        root = Path(images) if images is not None else info.path.parent
        pairs = info.pairs(min_overlap=conf.min_overlap)[: conf.max_pairs]
        for pair in pairs:
            names.append((f"{info.name}/{pair.image0}", f"{info.name}/{pair.image1}"))
            items.append((info.name, pair, root, pair_key(*names[-1])))
    check_pair_keys(names)  # one cache entry per pair
    return items


CSV_FIELDS = (
    "scene image0 image1 overlap num_matches num_inliers precision R_err t_err "
    "pose_err time_s failure"
).split()


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    write_csv(path, CSV_FIELDS, rows)


# ---- the command ---------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class PoseEvalJob(EvalJob):
    """What `oamatcher-sfm eval-pose` evaluates: scene-info files (or folders of
    them), their image root (default: the folder of each file) and a longer side
    that replaces the preset's resizing."""

    scene_info: tuple[Path, ...]
    images: Path | None = None
    resize: int | None = None


def main(conf: PoseEvalConfig, job: PoseEvalJob) -> int:
    """Evaluate the matcher of `job` on its scenes; print the AUCs and counts."""
    from ..data.scene_info import load_scene_infos

    if job.resize is not None:
        resize = replace(conf.resize, max_side=job.resize, size=None)
        conf = replace(conf, resize=resize)
    scenes = [info for path in job.scene_info for info in load_scene_infos(path)]
    warning = preset_warning(scenes, conf)
    if warning:
        logger.warning(warning)
    matcher = job_matcher(job)
    summary = run_pose_eval(scenes, matcher, job, conf, job.images)
    keys = [k for k in summary if k.startswith(("auc", "precision"))]
    keys += ["pairs", "failures", "matches_per_pair", "time_per_pair_s"]
    print(to_json({k: summary[k] for k in keys}))
    return 0
