"""Pictures of a run, to look at rather than read: `model.png` and `pairs.png`.

`model.png`: the largest model seen from above and from the side. "Up" is where
the cameras' image y axes point against (photos are mostly taken upright); the
horizontal axes are the principal directions of the points on the ground plane.
Points are drawn in the colours the images give them, nearest last; each
registered camera is a frustum (its image rectangle at a fixed depth, the top
edge thicker) with its index in `pairs.png`.

`pairs.png`: every image against every other. Above the diagonal, the verified
inliers of each pair; below it, the tentative matches before verification (the
same colour scale, log); dark grey: not matched, black: none. The diagonal and
the name list say which images registered (light grey) and which did not (red).

Drawn with OpenCV; images are BGR uint8.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from ..errors import DataError, DiskFullError
from ..io import colmap_db
from ..io.images import write_image
from .output import placed

BACKGROUND = (32, 32, 32)
UNMATCHED = (64, 64, 64)
CAMERA = (0, 200, 255)
REGISTERED = (215, 215, 215)
NOT_REGISTERED = (60, 60, 230)
TEXT = (235, 235, 235)
FONT = cv2.FONT_HERSHEY_SIMPLEX

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlotConfig:
    """view_size: pixels of each of the two model views (square);
    frustum: camera depth as a fraction of the scene extent;
    max_labels: cameras / cells with more images than this are not labelled."""

    view_size: int = 720
    frustum: float = 0.06
    max_labels: int = 40


# ---- model.png ---------------------------------------------------------------------


def scene_axes(model: pycolmap.Reconstruction) -> np.ndarray:
    """3x3 rows (right, forward, up) of the world: up from the cameras' image axes,
    right and forward the principal directions of the points around it."""
    up = camera_up(model)
    xyz = np.vstack([_points(model)[0], _centres(model)])
    if np.linalg.norm(up) < 1e-3:  # cameras disagree: the points' flattest axis
        up = np.linalg.svd(xyz - xyz.mean(0), full_matrices=False)[2][2]
    up /= np.linalg.norm(up)
    flat = xyz - np.outer((xyz - xyz.mean(0)) @ up, up)
    right = np.linalg.svd(flat - flat.mean(0), full_matrices=False)[2][0]
    right -= (right @ up) * up
    right /= np.linalg.norm(right)
    pts = _points(model)[0]
    if len(pts) and (_centres(model).mean(0) - pts.mean(0)) @ np.cross(up, right) > 0:
        right = -right  # the cameras below the points in the top view, as if behind
    return np.stack([right, np.cross(up, right), up])


def camera_up(model: pycolmap.Reconstruction, rounds: int = 3) -> np.ndarray:
    """The world direction most cameras' image "up" (-y) points along.

    A photo stored turned by a quarter or half turn votes with the one of its four
    image axes (-y, x, y, -x) nearest the current estimate, so a few turned photos
    do not tilt the picture. Zero when the cameras disagree completely.
    """
    rots = [
        model.images[i].cam_from_world().rotation.matrix()
        for i in model.reg_image_ids()
    ]
    up = -np.mean([r[1] for r in rots], axis=0)
    for _ in range(rounds):
        if np.linalg.norm(up) < 1e-3:
            break
        picks = [max((-r[1], r[0], r[1], -r[0]), key=lambda a: a @ up) for r in rots]
        up = np.mean(picks, axis=0)
    return up


def frustum_lines(
    model: pycolmap.Reconstruction, depth: float
) -> dict[str, np.ndarray]:
    """Per registered image name, (5, 3) world points: the centre and the four
    image corners (top-left, top-right, bottom-right, bottom-left) at `depth`."""
    out = {}
    for i in model.reg_image_ids():
        image = model.images[i]
        cam = model.cameras[image.camera_id]
        w, h = cam.width, cam.height
        corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
        rays = np.asarray(cam.cam_from_img(corners))  # (4, 2) on the z=1 plane
        rays = np.hstack([rays, np.ones((4, 1))]) * depth
        world = image.cam_from_world().inverse()
        out[image.name] = np.vstack([image.projection_center(), world * rays])
    return out


class _View:
    """World -> pixel mapping of one orthographic view of a square canvas that
    holds every camera and the points between their 2nd and 98th percentiles
    (a few far-away points do not shrink the picture)."""

    def __init__(self, axes: np.ndarray, points: np.ndarray, cameras, size: int):
        self.axes, self.size = axes, size
        uv = np.asarray(points).reshape(-1, 3) @ axes[:2].T
        cams = np.asarray(cameras).reshape(-1, 3) @ axes[:2].T
        lo = np.percentile(uv, 2, axis=0) if len(uv) else cams.min(0)
        hi = np.percentile(uv, 98, axis=0) if len(uv) else cams.max(0)
        lo, hi = np.minimum(lo, cams.min(0)), np.maximum(hi, cams.max(0))
        self.centre = (lo + hi) / 2
        self.extent = max(float((hi - lo).max()), 1e-9)
        self.scale = 0.88 * size / self.extent

    def __call__(self, xyz: np.ndarray) -> np.ndarray:
        uv = (np.atleast_2d(xyz) @ self.axes[:2].T - self.centre) * self.scale
        return np.stack([uv[:, 0], -uv[:, 1]], 1) + self.size / 2

    def depth(self, xyz: np.ndarray) -> np.ndarray:
        """Larger is nearer the viewer."""
        return np.atleast_2d(xyz) @ np.cross(self.axes[0], self.axes[1])


def _points(model: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) xyz and (P, 3) RGB uint8 of the 3D points."""
    pts = model.points3D.values()
    xyz = np.array([p.xyz for p in pts], np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
    return xyz, rgb


def _centres(model: pycolmap.Reconstruction) -> np.ndarray:
    ids = model.reg_image_ids()
    return np.array([model.images[i].projection_center() for i in ids]).reshape(-1, 3)


def draw_view(
    model: pycolmap.Reconstruction,
    axes: np.ndarray,
    conf: PlotConfig,
    title: str,
    labels: dict[str, int],
) -> np.ndarray:
    """One orthographic view: screen x = axes[0], screen up = axes[1]; cameras
    named in `labels` carry that number."""
    size = conf.view_size
    canvas = np.full((size, size, 3), BACKGROUND, np.uint8)
    pts, rgb = _points(model)
    view = _View(axes, pts, _centres(model), size)
    if len(pts):
        order = np.argsort(view.depth(pts))
        px = np.round(view(pts[order])).astype(int)
        bgr = rgb[order][:, ::-1]
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
            x, y = px[:, 0] + dx, px[:, 1] + dy
            ok = (x >= 0) & (x < size) & (y >= 0) & (y < size)
            canvas[y[ok], x[ok]] = bgr[ok]
    frusta = frustum_lines(model, conf.frustum * view.extent)
    label = len(frusta) <= conf.max_labels
    for name, f in sorted(frusta.items()):
        p = np.round(view(f)).astype(np.int32)
        for c in range(1, 5):
            cv2.line(canvas, p[0], p[c], CAMERA, 1, cv2.LINE_AA)
        cv2.polylines(canvas, [p[1:]], True, CAMERA, 1, cv2.LINE_AA)
        cv2.line(canvas, p[1], p[2], CAMERA, 3, cv2.LINE_AA)  # the image's top edge
        if label and name in labels:
            at = (int(p[0, 0]) + 4, int(p[0, 1]) - 4)
            cv2.putText(canvas, str(labels[name]), at, FONT, 0.4, TEXT, 1, cv2.LINE_AA)
    cv2.putText(canvas, title, (10, 24), FONT, 0.6, TEXT, 1, cv2.LINE_AA)
    return canvas


def draw_model(
    model: pycolmap.Reconstruction,
    conf: PlotConfig = PlotConfig(),
    labels: dict[str, int] | None = None,
) -> np.ndarray:
    """Top and side views side by side with a header line of counts; cameras are
    numbered by `labels` (default: their rank by name)."""
    if labels is None:
        names = sorted(model.images[i].name for i in model.reg_image_ids())
        labels = {n: k for k, n in enumerate(names)}
    right, forward, up = scene_axes(model)
    top = draw_view(model, np.stack([right, forward]), conf, "from above", labels)
    side = draw_view(model, np.stack([right, up]), conf, "from the side", labels)
    header = np.full((40, 2 * conf.view_size + 2, 3), BACKGROUND, np.uint8)
    text = (
        f"{model.num_reg_images()} of {max(len(labels), model.num_reg_images())} "
        f"images registered, {model.num_points3D()} "
        f"points, mean reprojection error "
        f"{model.compute_mean_reprojection_error():.2f} px"
    )
    cv2.putText(header, text, (10, 27), FONT, 0.65, TEXT, 1, cv2.LINE_AA)
    body = np.hstack([top, np.full((conf.view_size, 2, 3), 90, np.uint8), side])
    return np.vstack([header, body])


# ---- pairs.png ---------------------------------------------------------------------


def pair_counts(database: Path) -> tuple[dict, dict]:
    """`{(name0, name1): n}` of tentative matches and of verified inliers.

    Raises:
        DataError: SQLite cannot read `database` (corrupt, or locked by another
            process), in one sentence (`io/colmap_db.opened`).
    """
    with colmap_db.opened(database) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        ids, matches = db.read_all_matches()
        tentative = {
            _names(p, names): len(m) for p, m in zip(ids, matches, strict=True)
        }
        ids, geoms = db.read_two_view_geometries()
        verified = {
            _names(p, names): len(g.inlier_matches)
            for p, g in zip(ids, geoms, strict=True)
            if g.config > 1  # DEGENERATE (1) and UNDEFINED (0) have no inliers
        }
    return tentative, verified


def _names(pair_id: int, names: dict[int, str]) -> tuple[str, str]:
    a, b = pycolmap.pair_id_to_image_pair(pair_id)
    return names[a], names[b]


def count_scale(counts: list[int]) -> tuple[int, int]:
    """(lo, top) of the colour scale: the smallest and largest nonzero count,
    spread over one decade at least (similar counts stay similar colours)."""
    counts = [c for c in counts if c > 0]
    top = max(counts, default=1)
    return min(min(counts, default=1), max(1, top // 10)), top


def _colour(count: int, lo: int, top: int) -> tuple[int, int, int]:
    """Viridis on a log scale from the smallest (`lo`) to the largest count."""
    span = np.log(max(top, 1)) - np.log(max(lo, 1))
    level = np.log(max(count, 1) / max(lo, 1)) / span if span > 0 else 1.0
    level = int(round(255 * float(np.clip(level, 0.0, 1.0))))
    lut = cv2.applyColorMap(np.array([[level]], np.uint8), cv2.COLORMAP_VIRIDIS)
    return tuple(int(v) for v in lut[0, 0])


def pair_cells(index: dict[str, int], tentative: dict, verified: dict) -> dict:
    """{(row, col): count}: verified inliers above the diagonal (0 for a pair tried
    but not verified), tentative matches below; pairs of names not in `index`
    are left out."""
    cells = {}
    for counts, upper in ((tentative, False), (verified, True)):
        for (a, b), count in counts.items():
            if a in index and b in index:
                i, j = sorted((index[a], index[b]))
                cells[(i, j) if upper else (j, i)] = count
                if not upper:
                    cells.setdefault((i, j), 0)
    return cells


def draw_pairs(
    names: list[str],
    tentative: dict,
    verified: dict,
    registered: set[str],
    conf: PlotConfig = PlotConfig(),
) -> np.ndarray:
    """The pair matrix (inliers above, tentative below), names listed on the right."""
    n = len(names)
    index = {name: k for k, name in enumerate(names)}
    cell = int(np.clip(640 // max(n, 1), 4, 44))
    pad, side = 40, n * cell
    width = pad + side + 20 + max(260, 8 * max((len(s) for s in names), default=0))
    height = pad + max(side, 14 * n) + 70
    canvas = np.full((height, width, 3), BACKGROUND, np.uint8)
    lo, top = count_scale([*tentative.values(), *verified.values()])
    cv2.rectangle(canvas, (pad, pad), (pad + side - 1, pad + side - 1), UNMATCHED, -1)
    for (r, c), count in pair_cells(index, tentative, verified).items():
        x, y = pad + c * cell, pad + r * cell
        colour = _colour(count, lo, top) if count else (0, 0, 0)
        cv2.rectangle(canvas, (x, y), (x + cell - 2, y + cell - 2), colour, -1)
        if cell >= 30:
            ink = (0, 0, 0) if np.mean(colour) > 110 else TEXT
            _text(canvas, str(count), (x + 2, y + cell // 2 + 4), 0.32, ink)
    for k, name in enumerate(names):
        ok = name in registered
        colour = REGISTERED if ok else NOT_REGISTERED
        x = y = pad + k * cell
        cv2.rectangle(canvas, (x, y), (x + cell - 2, y + cell - 2), colour, -1)
        if n <= conf.max_labels:
            mid = pad + k * cell + cell // 2
            cv2.putText(canvas, str(k), (mid - 6, pad - 8), FONT, 0.35, TEXT, 1)
            cv2.putText(canvas, str(k), (6, mid + 4), FONT, 0.35, TEXT, 1)
        line = f"{k} {name}" + ("" if ok else "  (not registered)")
        _text(canvas, line, (pad + side + 20, pad + 12 + 14 * k), 0.4, colour)
    at = (pad, pad + max(side, 14 * n) + 18)
    _legend(canvas, at, (lo, top), len(registered), n)
    return canvas


def _text(canvas, text: str, at, scale: float, colour=TEXT) -> None:
    at = (int(at[0]), int(at[1]))
    cv2.putText(canvas, text, at, FONT, scale, colour, 1, cv2.LINE_AA)


def _legend(canvas, at: tuple[int, int], scale, registered: int, n: int) -> None:
    """The colour scale at `at` (x, y) and what the matrix shows."""
    x, y = at
    lo, top = scale
    for k, count in enumerate(np.geomspace(max(lo, 1), max(top, 1), 200)):
        colour = _colour(int(round(count)), lo, top)
        cv2.line(canvas, (x + k, y), (x + k, y + 12), colour, 1)
    _text(canvas, f"{lo} .. {top} matches (log)", (x + 210, y + 11), 0.4)
    text = (
        f"{registered} of {n} images registered (diagonal light; red: not); above "
        "it verified inliers, below tentative matches; grey: not matched, black: 0"
    )
    cv2.putText(canvas, text, (x, y + 36), FONT, 0.4, TEXT, 1, cv2.LINE_AA)


def write_pictures(
    output: Path,
    model: pycolmap.Reconstruction | None,
    database: Path,
    names: list[str],
    conf: PlotConfig = PlotConfig(),
) -> list[Path]:
    """`output/pairs.png`, `output/model.png` when there is a model, and the
    paths written. The pictures are optional, and the run that draws them goes
    on: none (with a warning) when pycolmap was imported before this package, no
    pairs.png when `database` cannot be read, and none that cannot be written
    (a full disk, no permission), each with one warning naming the files where
    the run puts them (`output.placed`: `output` may be its staging folder)."""
    from .. import ZLIB_SAFE

    if not ZLIB_SAFE:
        logger.warning(
            "model.png and pairs.png not written: pycolmap was imported before "
            "oamatcher_sfm, and its libz would crash PNG writing; import "
            "oamatcher_sfm (or cv2) before pycolmap"
        )
        return []
    output = Path(output)
    registered = set()
    if model is not None:
        registered = {model.images[i].name for i in model.reg_image_ids()}
    names = sorted(names)
    pictures = []
    try:
        tentative, verified = pair_counts(database)
    except (DataError, DiskFullError) as err:  # SQLite's reason, or a full disk
        _left_out("pairs.png not drawn", str(err), output)
    else:
        pairs = draw_pairs(names, tentative, verified, registered, conf)
        pictures.append((output / "pairs.png", pairs))
    if model is not None and model.num_reg_images():
        labels = {n: k for k, n in enumerate(names)}
        pictures.append((output / "model.png", draw_model(model, conf, labels)))
    return [path for path, bgr in pictures if _written(path, bgr, output)]


def _written(path: Path, bgr: np.ndarray, output: Path) -> bool:
    """Whether the picture `bgr` was written to `path` (in `output`); if not,
    one warning says why."""
    try:
        write_image(path, bgr)
    except DiskFullError as err:  # its advice is for runs that stop
        why = f"the disk is full: {err.path} could not be written"
    except DataError as err:
        why = str(err)
    else:
        return True
    _left_out(f"{path.name} not written", why, output)
    return False


def _left_out(what: str, why: str, output: Path) -> None:
    """The warning that a picture is left out, `why` naming the files staged in
    `output` where the run puts them."""
    why = why.replace(f"{output}{os.sep}", f"{placed(output)}{os.sep}")
    logger.warning("%s (the run goes on without it): %s", what, why)
