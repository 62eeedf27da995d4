"""Pictures of matches, overlap masks and pose-error curves, drawn with OpenCV.

Images passed in and returned are RGB uint8 (the project's `read_image` layout);
`save_png` converts to BGR for `io/images.write_image`. `main` is `oamatcher-sfm
show-matches`.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import DataError
from ..io.align import RefineConfig
from ..io.geometry import ImagePoints, scale_points
from ..io.images import check_image_file, read_image, resize_max_side, write_image
from ..io.lists import check_new
from . import metrics
from .export import (
    EvalJob,
    PairMatcher,
    ResizeConfig,
    drop_figures,
    job_matcher,
    match_pair,
    protocol_scale,
    refined,
)


@dataclass(frozen=True)
class ShowMatchesConfig:
    """`show-matches`: matching size and the RANSAC that splits inliers/outliers."""

    resize: ResizeConfig = field(
        default_factory=lambda: ResizeConfig(max_side=840, divisor=8)
    )
    ransac_px: float = 1.5  # fundamental-matrix threshold, pixels at matching size
    max_lines: int = 2000
    # longer side of each photo in the picture: larger ones are drawn shrunk, so
    # that the lines stay visible and the file small
    picture_side: int = 2000
    # the matches refined in the stored photos before drawing, as the benchmarks
    # evaluate them (`export.refined`)
    refine: RefineConfig = field(default_factory=RefineConfig)


GREEN, RED, BLUE = (40, 200, 40), (230, 40, 40), (40, 90, 230)
PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
]


def save_png(path: Path, image: np.ndarray) -> Path:
    """Write an RGB image as PNG, creating the folder; `DataError` if it fails."""
    return write_image(path, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def fresh_figures_folder(output: Path) -> Path:
    """``output/figures``, emptied of the PNGs of an earlier run."""
    drop_figures(output)
    folder = Path(output) / "figures"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def draw_matches(
    view0: ImagePoints,
    view1: ImagePoints,
    correct: np.ndarray | None = None,
    text: Sequence[str] = (),
    max_lines: int = 2000,
) -> np.ndarray:
    """The two RGB images side by side, the matches between their points (M, 2)
    as lines: green correct, red wrong.

    ``correct`` (M,) bool; None draws every match green. At most ``max_lines``
    matches are drawn (an even subsample), wrong ones on top.
    """
    image0, image1 = view0.image, view1.image
    h = max(image0.shape[0], image1.shape[0])
    gap = 10
    canvas = np.full((h, image0.shape[1] + gap + image1.shape[1], 3), 255, np.uint8)
    canvas[: image0.shape[0], : image0.shape[1]] = image0
    canvas[: image1.shape[0], image0.shape[1] + gap :] = image1
    kpts0 = np.asarray(view0.points, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(view1.points, np.float64).reshape(-1, 2)
    correct = np.ones(len(kpts0), bool) if correct is None else np.asarray(correct)
    if correct.shape != (len(kpts0),) or len(kpts1) != len(kpts0):
        raise ValueError(
            f"{len(kpts0)} / {len(kpts1)} points and {correct.size} correctness "
            "flags: draw the matches the flags were computed on"
        )
    order = np.argsort(~correct, kind="stable")  # correct first, wrong on top
    if len(order) > max_lines:
        order = order[np.linspace(0, len(order) - 1, max_lines).astype(int)]
    offset = np.array([image0.shape[1] + gap, 0.0])
    for i in order:
        colour = GREEN if correct[i] else RED
        p0 = tuple(np.round(kpts0[i]).astype(int))
        p1 = tuple(np.round(kpts1[i] + offset).astype(int))
        cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, p0, 2, colour, -1, cv2.LINE_AA)
        cv2.circle(canvas, p1, 2, colour, -1, cv2.LINE_AA)
    return _caption(canvas, text)


def draw_overlap(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The predicted overlap mask (h/8, w/8 of the network input) over the image.

    Cells outside the mask are darkened, the mask's border drawn in blue.
    """
    h, w = image.shape[:2]
    full = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
    out = image.astype(np.float32)
    out[full == 0] *= 0.35
    out = out.astype(np.uint8)
    contours, _ = cv2.findContours(full, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, BLUE, max(2, w // 300), cv2.LINE_AA)
    return out


def draw_overlap_pair(
    image0: np.ndarray, image1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray
) -> np.ndarray:
    """Both images with their overlap masks, side by side."""
    none = np.zeros((0, 2))
    text = [f"predicted overlap: {mask0.mean():.0%} / {mask1.mean():.0%} of cells"]
    view0 = ImagePoints(draw_overlap(image0, mask0), none)
    view1 = ImagePoints(draw_overlap(image1, mask1), none)
    return draw_matches(view0, view1, text=text)


def plot_cumulative_errors(
    curves: Mapping[str, Sequence[float]],
    max_error: float = 20.0,
    xlabel: str = "pose error (deg)",
    size: tuple[int, int] = (900, 480),
) -> np.ndarray:
    """Fraction of pairs with error below x, one curve per matcher, AUC in legend."""
    w, h = size
    left, right, top, bottom = 60, 300, 20, 50  # legend in the right margin
    canvas = np.full((h, w, 3), 255, np.uint8)
    pw, ph = w - left - right, h - top - bottom

    def to_px(x: float, y: float) -> tuple[int, int]:
        return int(left + x / max_error * pw), int(top + (1 - y) * ph)

    font = cv2.FONT_HERSHEY_SIMPLEX
    for k in range(6):
        x = max_error * k / 5
        cv2.line(canvas, to_px(x, 0), to_px(x, 1), (225, 225, 225), 1)
        cv2.putText(
            canvas,
            f"{x:g}",
            (to_px(x, 0)[0] - 6, h - bottom + 18),
            font,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        y = k / 5
        cv2.line(canvas, to_px(0, y), to_px(max_error, y), (225, 225, 225), 1)
        cv2.putText(
            canvas,
            f"{y:.1f}",
            (left - 32, to_px(0, y)[1] + 4),
            font,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    cv2.rectangle(canvas, to_px(0, 1), to_px(max_error, 0), (0, 0, 0), 1)
    cv2.putText(
        canvas,
        xlabel,
        (left + pw // 2 - 60, h - 12),
        font,
        0.5,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    xs = np.linspace(0, max_error, 201)
    for k, (name, errors) in enumerate(curves.items()):
        errors = np.asarray(errors, np.float64)
        ys = [(errors < x).mean() if errors.size else 0.0 for x in xs]
        pts = np.array([to_px(x, y) for x, y in zip(xs, ys, strict=True)], np.int32)
        colour = PALETTE[k % len(PALETTE)]
        cv2.polylines(canvas, [pts], False, colour, 2, cv2.LINE_AA)
        auc = metrics.pose_auc(errors, [max_error])[0]
        label = f"{name}: AUC@{max_error:g} {100 * auc:.1f} (n={errors.size})"
        cv2.putText(
            canvas,
            label,
            (left + pw + 12, top + 20 + 24 * k),
            font,
            0.5,
            colour,
            1,
            cv2.LINE_AA,
        )
    return canvas


def _caption(image: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    if not lines:
        return image
    bar = np.full((22 * len(lines) + 6, image.shape[1], 3), 255, np.uint8)
    for k, line in enumerate(lines):
        cv2.putText(
            bar,
            line,
            (6, 20 + 22 * k),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    return np.concatenate([bar, image], 0)


def save_pair_figures(
    prefix: Path,
    paths: tuple[Path, Path],
    matches: dict[str, Any],
    correct: np.ndarray,
    text: Sequence[str],
) -> list[Path]:
    """`prefix`_matches.png (and `prefix`_overlap.png when the matcher predicted
    masks) of the pair of images at `paths`."""
    image0, image1 = (read_image(p) for p in paths)
    view0 = ImagePoints(image0, matches["keypoints0"])
    view1 = ImagePoints(image1, matches["keypoints1"])
    drawing = draw_matches(view0, view1, correct, text)
    out = [save_png(prefix.with_name(f"{prefix.name}_matches.png"), drawing)]
    if "overlap_mask0" in matches and "overlap_mask1" in matches:
        masks = matches["overlap_mask0"], matches["overlap_mask1"]
        pair = draw_overlap_pair(image0, image1, *masks)
        out.append(save_png(prefix.with_name(f"{prefix.name}_overlap.png"), pair))
    return out


def save_pose_figures(
    job: EvalJob,
    items: list,
    rows: list[dict[str, Any]],
    matches: Callable[[int], dict[str, Any]],
    count: int,
) -> list[Path]:
    """Figures of a pose run: ``count`` of its pairs (`items`: scene, pair, image
    root, cache key) and the cumulative error curve, with the runs it compares.
    ``matches(k)``: the matches of item k as they were evaluated (refined), which
    the row's ``_correct`` flags describe one by one."""
    folder = fresh_figures_folder(job.output)
    written = []
    step = max(1, len(items) // max(1, count))
    for k in range(0, len(items), step)[:count]:
        scene, pair, root, key = items[k]
        row = rows[k]
        text = [
            f"{scene}: {pair.image0} - {pair.image1}",
            f"{row['num_matches']} matches, {100 * row['precision']:.0f}% under the "
            f"epipolar threshold, pose error {row['pose_err']:.1f} deg",
        ]
        stem = f"{k:04d}_{scene}_{Path(pair.image0).stem}_{Path(pair.image1).stem}"
        paths = root / pair.image0, root / pair.image1
        written += save_pair_figures(
            folder / stem, paths, matches(k), row["_correct"], text
        )
    curves = {job.matcher: [r["pose_err"] for r in rows]}
    for run in job.compare:
        other, errors = read_run_errors(run, "pose_err")
        curves[other if other not in curves else f"{other} ({Path(run).name})"] = errors
    written.append(
        save_png(folder / "pose_error_curve.png", plot_cumulative_errors(curves))
    )
    return written


def check_compare(job: EvalJob, column: str) -> None:
    """The runs of `job.compare`, checked before any matching: each one an earlier
    eval run with the error `column` (read as `save_*_figures` will), not
    `job.output` (replaced by this run before it is drawn), and only with
    `job.save_figures` (the curve they are drawn in).

    Raises:
        DataError: one of these does not hold.
    """
    if job.compare and not job.save_figures:
        raise DataError(
            "--compare draws earlier runs in the error curve of --save-figures; "
            "add --save-figures"
        )
    output = Path(job.output).resolve()
    for run in job.compare:
        if Path(run).resolve() == output:
            raise DataError(
                f"--compare {run} is the --output of this run, whose results are "
                "replaced before the curve is drawn; copy it elsewhere first"
            )
        read_run_errors(run, column)


def read_run_errors(run: Path, column: str) -> tuple[str, list[float]]:
    """(matcher name, one error column of pairs.csv) of an earlier eval run folder."""
    run = Path(run)
    try:
        summary = json.loads((run / "summary.json").read_text())
        name = summary["matcher"] if isinstance(summary, dict) else None
        with open(run / "pairs.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        if rows and column not in rows[0]:
            raise ValueError(f"its pairs.csv has no column {column}")
        errors = [float(r[column]) for r in rows]
        if not isinstance(name, str):
            raise ValueError("its summary.json names no matcher")
    except (OSError, KeyError, ValueError) as err:
        raise DataError(
            f"cannot read the eval run {run} ({err}); --compare takes output "
            "folders of earlier eval runs of the same kind."
        ) from err
    return name, errors


def show_matches(
    path0: Path,
    path1: Path,
    output: Path,
    matcher: PairMatcher,
    conf: ShowMatchesConfig | None = None,
) -> list[Path]:
    """Match two images, draw RANSAC inliers green and outliers red; write PNG(s).

    Without ground truth, "inlier" means consistent with the fundamental matrix
    that RANSAC finds. Returns the written files (matches, then overlap if any).
    """
    conf = conf or ShowMatchesConfig()
    output = Path(output)
    paths = Path(path0), Path(path1)
    result = refined(
        match_pair(matcher, *paths, conf.resize), paths, conf.resize, conf.refine
    )
    k0, k1 = result["keypoints0"], result["keypoints1"]
    inliers = fundamental_inliers(
        k0, k1, conf.ransac_px / protocol_scale(result["size1"], conf.resize)
    )
    text = [
        f"{Path(path0).name} - {Path(path1).name}",
        f"{len(k0)} matches, {int(inliers.sum())} fundamental-matrix inliers "
        f"({result['time_s']:.2f} s)",
    ]
    view0 = _shrunk(ImagePoints(read_image(path0), k0), conf.picture_side)
    view1 = _shrunk(ImagePoints(read_image(path1), k1), conf.picture_side)
    drawing = draw_matches(view0, view1, inliers, text, conf.max_lines)
    image0, image1 = view0.image, view1.image
    written = [save_png(output, drawing)]
    if "overlap_mask0" in result and "overlap_mask1" in result:
        masks = draw_overlap_pair(
            image0, image1, result["overlap_mask0"], result["overlap_mask1"]
        )
        written.append(save_png(overlap_picture(output), masks))
    return written


def _shrunk(view: ImagePoints, side: int) -> ImagePoints:
    """`view` with its image shrunk to a longer side of at most `side` pixels."""
    image, scale = resize_max_side(view.image, side)
    return ImagePoints(image, scale_points(view.points, scale))


def overlap_picture(output: Path) -> Path:
    """Where `show_matches` draws the overlap masks beside `output`."""
    return Path(output).with_name(f"{Path(output).stem}_overlap.png")


def fundamental_inliers(
    kpts0: np.ndarray, kpts1: np.ndarray, threshold: float
) -> np.ndarray:
    """(M,) bool inliers of a fundamental-matrix RANSAC; all False if it fails."""
    inliers = np.zeros(len(kpts0), bool)
    if len(kpts0) < 8:
        return inliers
    x0, x1 = kpts0.astype(np.float64), kpts1.astype(np.float64)
    try:
        F, mask = cv2.findFundamentalMat(x0, x1, cv2.FM_RANSAC, threshold, 0.9999)
    except cv2.error:
        return inliers
    return inliers if F is None or mask is None else mask.ravel() > 0


@dataclass(frozen=True)
class ShowMatchesJob:
    """What `oamatcher-sfm show-matches` draws: two images, the matcher (as
    `make_matcher` takes it) and the PNG / JPEG file to write."""

    image0: Path
    image1: Path
    output: Path
    matcher: str = "oamatcher"
    weights: str | None = None
    device: str = "auto"
    precision: str = "auto"  # MatcherConfig.precision: auto | fp32 | bf16
    scale_search: tuple[float, ...] = ()
    rectify: bool = False
    overwrite: bool = False  # replace pictures of an earlier run


def check_pictures(job: ShowMatchesJob) -> None:
    """Before any matching: both images are files, and the pictures `job` writes
    are new (or `job.overwrite`) and neither of them.

    Raises:
        ImageError: an image is missing or a folder.
        DataError: a picture exists without `job.overwrite`, or is an image.
    """
    images = [check_image_file(job.image0), check_image_file(job.image1)]
    pictures = [job.output]
    if job.matcher == "oamatcher":  # the only matcher that predicts overlaps
        pictures.append(overlap_picture(job.output))
    for picture in pictures:
        check_new(picture, job.overwrite, "picture")
        same = [i for i in images if picture.resolve() == i.resolve()]
        if same:
            raise DataError(
                f"the picture {picture} would replace the image {same[0]} it "
                "draws; choose another --output"
            )


def main(conf: ShowMatchesConfig, job: ShowMatchesJob) -> int:
    """Draw the matches of the two images of `job`; list the files written.

    Raises:
        DataError: a picture it would write exists and `job.overwrite` is False,
            or is one of the images; `ImageError`: an image is missing (all
            checked before matching).
    """
    check_pictures(job)
    matcher = job_matcher(job)
    for path in show_matches(job.image0, job.image1, job.output, matcher, conf):
        print(path)
    return 0
