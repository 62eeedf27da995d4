"""Homography benchmark (HPatches protocol) on folders of ``imgA imgB H_file`` pairs.

Each folder with a ``pairs.txt`` is a sequence (``--data`` may be one such folder or
a parent of several), read as the project's other lists (`io/lists.py`: ``#``
comments, names with spaces in quotes). H maps pixels of A to B. Images are
resized as LoFTR's HPatches test (shorter side 480, sides multiple of 8), matched
once into a cache, keypoints mapped back to the stored images and refined in them
(``refine``, as eval-pose and the reconstruction do; the cache keeps them raw, so
``--no-refine`` needs no rematching); ``cv2.findHomography`` with RANSAC at
``ransac_px`` pixels of the matching resolution (converted to stored pixels of B).
Errors, in stored pixels of B: the mean distance of A's four corners warped by the
estimate and by the GT, and the mean distance over a grid of A's points that the GT
maps inside B (the co-visible part, which matters for partly overlapping pairs).
`main` is `oamatcher-sfm eval-homography`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import DataError
from ..io.align import RefineConfig
from ..io.h5 import check_pair_keys
from ..io.lists import read_lines, split_line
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
    protocol_scale,
    refined,
    to_json,
    write_csv,
    write_json,
)

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class HomographyEvalConfig:
    """Settings of the homography benchmark."""

    resize: ResizeConfig = field(
        default_factory=lambda: ResizeConfig(short_side=480, divisor=8)
    )
    ransac_px: float = 3.0  # RANSAC threshold, pixels of the matching resolution
    ransac_conf: float = 0.99999
    max_iters: int = 10000
    thresholds: tuple[float, ...] = (1.0, 3.0, 5.0)  # px, proportions under
    auc_thresholds: tuple[float, ...] = (3.0, 5.0, 10.0)  # px, corner-error AUC
    grid_step: int = 8  # px of A between the co-visible grid points
    correct_px: float = 3.0  # a match is drawn green under this GT error (figures)
    seed: int = 0  # cv2.setRNGSeed before each pair
    figures: int = 6  # pairs drawn with --save-figures
    # matches refined in the stored photos before the estimate (io/align.py), as
    # eval-pose and the reconstruction do
    refine: RefineConfig = field(default_factory=RefineConfig)


@dataclass(frozen=True)
class HomographyPair:
    sequence: str
    folder: Path
    image0: str
    image1: str
    H: np.ndarray  # (3, 3) A -> B


def load_homography_pairs(data: Path) -> list[HomographyPair]:
    """Pairs of ``data/pairs.txt``, or of every ``data/*/pairs.txt`` (sorted), or
    of ``data`` itself when it is a pairs file.

    Raises:
        DataError: no pairs file, no pair, or an H file that cannot be used.
    """
    data = Path(data)
    files = [data / "pairs.txt"] if (data / "pairs.txt").is_file() else []
    files = [data] if data.is_file() else files or sorted(data.glob("*/pairs.txt"))
    if not files:
        raise DataError(f"no pairs.txt in {data} or its subfolders; check --data.")
    pairs = []
    for file in files:
        for n, line in enumerate(read_lines(file, "homography pairs file"), 1):
            fields = split_line(line, file, n)
            if not fields:
                continue
            if len(fields) != 3:
                raise DataError(f"{file}:{n}: expected 'imgA imgB H_file'.")
            H = read_homography(file.parent / fields[2], f"{file}:{n}")
            pairs.append(HomographyPair(file.parent.name, file.parent, *fields[:2], H))
    if not pairs:  # else a summary of zeros, as if the matcher had failed
        raise DataError(
            f"no pair in {', '.join(map(str, files))}; add lines 'imgA imgB H_file'."
        )
    return pairs


H_LAYOUT = "write three lines of three numbers (spaces or commas between)"


def read_homography(path: Path, named_in: str) -> np.ndarray:
    """The 3x3 matrix of the H file `path` (`named_in`: the pairs line naming it):
    three lines of three numbers separated by whitespace or commas (as
    ``np.savetxt`` writes with either delimiter), ``#`` comments and a byte-order
    mark allowed. Nine numbers on one line are refused, not guessed row-major.

    Raises:
        DataError: it cannot be read, is not 3x3, or is not finite and
            invertible (a NaN or singular ground truth would score every
            estimate as wrong).
    """
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as err:
        raise DataError(
            f"{named_in}: cannot read the H file {path} ({err.strerror}); check "
            "the name"
        ) from err
    except UnicodeDecodeError as err:
        raise DataError(
            f"{named_in}: cannot read the H file {path} (not text); {H_LAYOUT}"
        ) from err
    rows = [line.split("#")[0].replace(",", " ").split() for line in text.splitlines()]
    rows = [row for row in rows if row]
    if [len(row) for row in rows] != [3, 3, 3]:
        counts = "/".join(str(len(row)) for row in rows) or "no"
        raise DataError(
            f"{path}: not a 3x3 matrix ({counts} numbers on {len(rows)} lines); "
            f"{H_LAYOUT}"
        )
    try:
        H = np.array([[float(v) for v in row] for row in rows], dtype=np.float64)
    except ValueError as err:
        raise DataError(
            f"{named_in}: cannot read the H file {path} ({err}); {H_LAYOUT}"
        ) from err
    if not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-12:
        raise DataError(
            f"{path}: not a finite invertible 3x3 matrix; check the H file of this "
            "pair."
        )
    return H


def estimate_homography(
    kpts0: np.ndarray, kpts1: np.ndarray, threshold: float, conf: HomographyEvalConfig
) -> tuple[np.ndarray | None, np.ndarray, str]:
    """(H or None, inlier mask, failure reason); never raises on data."""
    none = np.zeros(len(kpts0), bool)
    if len(kpts0) < 4:
        return None, none, f"{len(kpts0)} matches (< 4)"
    try:
        H, mask = cv2.findHomography(
            kpts0.astype(np.float64),
            kpts1.astype(np.float64),
            cv2.RANSAC,
            threshold,
            maxIters=conf.max_iters,
            confidence=conf.ransac_conf,
        )
    except cv2.error as err:
        return None, none, f"cv2.error: {str(err).strip().splitlines()[-1][:120]}"
    if H is None:
        return None, none, "no homography"
    return H, mask.ravel() > 0, ""


def evaluate_pair(
    matches: dict[str, Any], pair: HomographyPair, conf: HomographyEvalConfig
) -> dict[str, Any]:
    """Errors of one pair from its cached matches."""
    k0, k1 = matches["keypoints0"], matches["keypoints1"]
    size0, size1 = matches["size0"], matches["size1"]
    # RANSAC threshold given at the matching resolution, applied in stored pixels.
    scale = protocol_scale(size1, conf.resize)
    cv2.setRNGSeed(conf.seed)
    H, inliers, failure = estimate_homography(k0, k1, conf.ransac_px / scale, conf)
    grid = metrics.covisible_grid(pair.H, size0, size1, conf.grid_step)
    if H is None:
        corner = covisible = math.inf
    else:
        corner = metrics.corner_error(H, pair.H, *size0)
        covisible = metrics.covisible_error(H, pair.H, grid)
    gt_err = np.linalg.norm(metrics.warp_points(k0, pair.H) - k1, axis=1)
    # Mean matching accuracy (HPatches' per-match figure): the share of this
    # pair's matches within t stored pixels of where H puts them.
    mma = {
        f"mma@{t:g}px": float(np.mean(gt_err < t)) if len(k0) else 0.0
        for t in conf.thresholds
    }
    return {
        "num_matches": len(k0),
        "num_inliers": int(inliers.sum()),
        "match_precision": float(np.mean(gt_err < conf.correct_px)) if len(k0) else 0.0,
        "corner_err": corner,
        "covisible_err": covisible,
        "covisible_points": len(grid),
        "time_s": matches["time_s"],
        "failure": failure,
        **mma,
        "_correct": gt_err < conf.correct_px,
    }


def summarize(rows: list[dict[str, Any]], conf: HomographyEvalConfig) -> dict[str, Any]:
    corner = [r["corner_err"] for r in rows]
    covisible = [r["covisible_err"] for r in rows]
    out: dict[str, Any] = {"pairs": len(rows)}
    out["failures"] = sum(bool(r["failure"]) for r in rows)
    for name, errors in (("corner", corner), ("covisible", covisible)):
        props = metrics.proportions_under(errors, conf.thresholds)
        for t, p in zip(conf.thresholds, props, strict=True):
            out[f"{name}<{t:g}px"] = p
        out[f"{name}_median_px"] = metrics.median_error(errors)
    aucs = metrics.pose_auc(corner, conf.auc_thresholds)
    for t, a in zip(conf.auc_thresholds, aucs, strict=True):
        out[f"corner_auc@{t:g}px"] = a
    mma = [f"mma@{t:g}px" for t in conf.thresholds]  # averaged over pairs
    for key in ("num_matches", "match_precision", "time_s", *mma):
        out[f"mean_{key}"] = float(np.mean([r[key] for r in rows])) if rows else 0.0
    return out


def run_homography_eval(
    data: Path,
    matcher: PairMatcher,
    job: EvalJob,
    conf: HomographyEvalConfig | None = None,
) -> dict[str, Any]:
    """Match (cached), evaluate and write ``summary.json`` and ``pairs.csv`` (and
    the figures) into ``job.output``; returns the summary."""
    from .figures import check_compare

    conf = conf or HomographyEvalConfig()
    check_compare(job, "corner_err")
    pairs = load_homography_pairs(data)
    check_images_exist([p for pair in pairs for p in _paths(pair)], "pairs.txt")
    check_pair_keys(_names(pair) for pair in pairs)  # one cache entry per pair
    output = output_folder(job.output)
    signature = cache_signature(matcher, conf.resize, job.signature)
    with MatchCache(output / "matches.h5", signature, job.overwrite) as cache:
        rows = _evaluate(pairs, matcher, cache, conf)
        sequences = dict.fromkeys(r["sequence"] for r in rows)
        summary = {
            "matcher": job.matcher,
            "signature": cache.signature,
            **summarize(rows, conf),
            "per_sequence": {
                s: summarize([r for r in rows if r["sequence"] == s], conf)
                for s in sequences
            },
            "config": asdict(conf),
        }
        _write_csv(output / "pairs.csv", rows)
        write_json(output / "summary.json", summary)
        if job.save_figures:
            _save_figures(job, pairs, rows, cache, conf)
        else:  # not the figures of an earlier run beside these results
            drop_figures(output, say=True)
    return summary


def _evaluate(
    pairs: list[HomographyPair],
    matcher: PairMatcher,
    cache: MatchCache,
    conf: HomographyEvalConfig,
) -> list[dict[str, Any]]:
    """The errors of each pair, matched first unless cached."""
    rows = []
    for k, pair in enumerate(pairs):
        key = pair_key(*_names(pair))
        if not cache.holds(key, _paths(pair)):
            cache.write(key, match_pair(matcher, *_paths(pair), conf.resize))
            if (k + 1) % 10 == 0 or k + 1 == len(pairs):
                logger.info("matched %d / %d pairs", k + 1, len(pairs))
        row = evaluate_pair(_matches(cache, key, pair, conf), pair, conf)
        names = {"image0": pair.image0, "image1": pair.image1}
        rows.append({"sequence": pair.sequence, **names, "_key": key, **row})
    return rows


def _names(pair: HomographyPair) -> tuple[str, str]:
    """The names of `pair` in the match cache (`pair_key`)."""
    return f"{pair.sequence}/{pair.image0}", f"{pair.sequence}/{pair.image1}"


def _paths(pair: HomographyPair) -> tuple[Path, Path]:
    return pair.folder / pair.image0, pair.folder / pair.image1


def _matches(
    cache: MatchCache, key: str, pair: HomographyPair, conf: HomographyEvalConfig
) -> dict[str, Any]:
    """The cached matches of ``pair`` as they are evaluated (refined)."""
    return refined(cache.read(key), _paths(pair), conf.resize, conf.refine)


CSV_FIELDS = (
    "sequence image0 image1 num_matches num_inliers match_precision corner_err "
    "covisible_err covisible_points time_s failure"
).split()


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    write_csv(path, CSV_FIELDS, rows)


def _save_figures(
    job: EvalJob,
    pairs: list[HomographyPair],
    rows: list[dict[str, Any]],
    cache: MatchCache,
    conf: HomographyEvalConfig,
) -> None:
    from .figures import (
        fresh_figures_folder,
        plot_cumulative_errors,
        read_run_errors,
        save_pair_figures,
        save_png,
    )

    folder = fresh_figures_folder(job.output)
    step = max(1, len(pairs) // max(1, conf.figures))
    for k in range(0, len(pairs), step)[: conf.figures]:
        pair, row = pairs[k], rows[k]
        text = [
            f"{pair.sequence}: {pair.image0} - {pair.image1}",
            f"{row['num_matches']} matches, {100 * row['match_precision']:.0f}% under "
            f"{conf.correct_px:g} px, corner error {row['corner_err']:.2f} px",
        ]
        stem = (
            f"{k:04d}_{pair.sequence}_{Path(pair.image0).stem}_{Path(pair.image1).stem}"
        )
        matches = _matches(cache, row["_key"], pair, conf)
        save_pair_figures(folder / stem, _paths(pair), matches, row["_correct"], text)
    curves = {job.matcher: [r["corner_err"] for r in rows]}
    for run in job.compare:
        name, errors = read_run_errors(run, "corner_err")
        curves[name if name not in curves else f"{name} ({Path(run).name})"] = errors
    curve = plot_cumulative_errors(curves, max_error=10.0, xlabel="corner error (px)")
    save_png(folder / "corner_error_curve.png", curve)


# ---- the command ---------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class HomographyEvalJob(EvalJob):
    """What `oamatcher-sfm eval-homography` evaluates: a folder with a pairs.txt,
    or a parent of several."""

    data: Path


def main(conf: HomographyEvalConfig, job: HomographyEvalJob) -> int:
    """Evaluate the matcher of `job` on its pairs; print the errors and counts."""
    matcher = job_matcher(job)
    summary = run_homography_eval(job.data, matcher, job, conf)
    keys = [k for k in summary if k.startswith(("corner", "covisible"))]
    keys += [k for k in summary if k.startswith("mean_mma@")]
    keys += ["pairs", "failures", "mean_num_matches", "mean_time_s"]
    print(to_json({k: summary[k] for k in keys}))
    return 0
