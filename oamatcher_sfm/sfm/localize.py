"""Localize query images against an SfM model: retrieve, match, lift to 2D-3D, PnP.

For each query:
1. database images: the top `num_db` by retrieval (`sfm/retrieval.py`), or the
   top `covisibility_seeds` retrieved plus the images that share the most 3D
   points with them in the model (`db_selection="covisibility"`), or a given list;
2. query <-> database matches with any matcher of `Matcher.match`'s signature
   (OAMatcher or `SiftMatcher`), keypoints mapped into the stored pixel frame;
3. 2D-3D: a detector-free match lands at a sub-pixel position of the database
   image, not on one of its merged keypoints. It is snapped to the *nearest*
   keypoint that carries a 3D point if that keypoint is within `radius` pixels
   of the matching frame (scaled to stored pixels as the merge radius is);
   matches farther away are dropped (they land where the model has no point).
   A 3D point keeps only its most confident query observation (it projects
   once), so duplicates from several database images do not weigh twice;
4. `pycolmap.estimate_and_refine_absolute_pose` (LO-RANSAC + refinement); with
   intrinsics from a prior (no EXIF, none given) the focal length is refined.

A query that fails at any step is kept in the results with the reason.
Poses are written in hloc's format, `name qw qx qy qz tx ty tz` (cam_from_world).
"""

from __future__ import annotations

import copy
import json
import logging
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..errors import DataError, OAMatcherError
from ..io.geometry import from_colmap, to_colmap
from .pair_run import mask_of, match_db
from .retrieval import RetrievalConfig, rank_images
from .upright import UprightConfig, image_reader, matching_infos

logger = logging.getLogger(__name__)

DB_SELECTIONS = ("retrieval", "covisibility")


@dataclass(frozen=True)
class LocalizeConfig:
    """How queries are localized."""

    num_db: int = 10  # database images matched per query
    db_selection: str = "retrieval"  # one of DB_SELECTIONS
    covisibility_seeds: int = 2  # retrieved images the covisible ones grow from
    radius: float = 2.0  # snap radius, matching-frame pixels (the merge cell size)
    max_error: float = 12.0  # RANSAC reprojection threshold, stored pixels
    min_inliers: int = 12  # fewer PnP inliers: the query is reported as failed
    focal_prior: float = 1.2  # focal = focal_prior * max(w, h) without EXIF
    camera_model: str = "SIMPLE_RADIAL"  # for EXIF / prior cameras
    cache_size: int = 12  # database images whose features stay in memory
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    masks: Path | None = None  # masks of the model's images (io/masks.py)
    query_masks: Path | None = None  # masks of the queries
    upright: UprightConfig = field(default_factory=UprightConfig)  # sfm/upright.py


# ---- model and files -----------------------------------------------------------------


def resolve_model(model: Path) -> tuple[Path, Path | None]:
    """A COLMAP model folder and, for a `reconstruct` output, its image folder.

    Accepts a model folder (cameras.bin / .txt), or a `reconstruct` output with
    `sparse/0` and `summary.json` (whose `images_dir` is returned).

    Raises:
        DataError: no model is found at `model`.
    """
    model = Path(model)

    def is_model(p: Path) -> bool:
        return (p / "cameras.bin").exists() or (p / "cameras.txt").exists()

    if is_model(model):
        return model, None
    if is_model(model / "sparse" / "0"):
        images = None
        try:
            summary = json.loads((model / "summary.json").read_text())
            images = Path(summary["images_dir"])
        except (OSError, ValueError, KeyError, TypeError):
            pass
        return model / "sparse" / "0", images
    raise DataError(
        f"no COLMAP model in {model} (no cameras.bin/.txt there or in sparse/0); "
        "pass a model folder or the --output of `oamatcher-sfm reconstruct`"
    )


def read_query_list(path: Path) -> tuple[list[str], dict[str, pycolmap.Camera]]:
    """Names, and cameras where given, from a query list.

    Lines are `name` or hloc's `name MODEL WIDTH HEIGHT PARAMS...`.

    Raises:
        DataError: a line has a camera that COLMAP does not accept.
    """
    names, cameras = [], {}
    for num, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        names.append(parts[0])
        if len(parts) == 1:
            continue
        try:
            model, w, h = parts[1], int(parts[2]), int(parts[3])
            camera = pycolmap.Camera.create_from_model_name(0, model, 1.0, w, h)
            camera.params = [float(p) for p in parts[4:]]
            if not camera.verify_params():
                raise ValueError("wrong number of parameters")
        except (IndexError, ValueError) as err:
            raise DataError(
                f"line {num} of {path}: `{line.strip()}` is not `name MODEL W H "
                f"PARAMS...` ({err})"
            ) from err
        cameras[parts[0]] = camera
    return names, cameras


def write_poses(path: Path, poses: Mapping[str, pycolmap.Rigid3d]) -> Path:
    """`name qw qx qy qz tx ty tz` per localized query (hloc's format)."""
    lines = []
    for name, pose in poses.items():
        quat = np.asarray(pose.rotation.quat, np.float64)
        x, y, z, w = quat / np.linalg.norm(quat)
        t = pose.translation
        lines.append(f"{name} {w} {x} {y} {z} {t[0]} {t[1]} {t[2]}\n")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(lines))
    return path


def read_poses(path: Path) -> dict[str, pycolmap.Rigid3d]:
    """Read a poses file written by `write_poses` (or hloc)."""
    poses = {}
    for num, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 8:
            raise DataError(f"line {num} of {path} is not `name qw qx qy qz tx ty tz`")
        qw, qx, qy, qz, tx, ty, tz = map(float, parts[1:])
        quat = np.array([qx, qy, qz, qw])
        rot = pycolmap.Rotation3d(quat / np.linalg.norm(quat))
        poses[parts[0]] = pycolmap.Rigid3d(rot, np.array([tx, ty, tz]))
    return poses


# ---- the steps -----------------------------------------------------------------------


def lift_matches(
    db_keypoints: np.ndarray, db_image: pycolmap.Image, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Snap (M, 2) database-side match positions to model keypoints with 3D points.

    `db_keypoints` are in the stored frame, project convention (pixel centre at
    0); the model's points2D are in COLMAP's and are shifted once here.
    Returns (indices into the M matches, point3D ids, snap distances).
    """
    with_3d = [(p.xy, p.point3D_id) for p in db_image.points2D if p.has_point3D()]
    empty = np.zeros(0, np.int64)
    if not with_3d or len(db_keypoints) == 0:
        return empty, empty, np.zeros(0)
    xy = from_colmap(np.array([a for a, _ in with_3d], np.float64))
    ids = np.array([b for _, b in with_3d], np.int64)
    query = np.asarray(db_keypoints, np.float64)
    nearest = np.empty(len(query), np.int64)
    dist = np.empty(len(query))
    for start in range(0, len(query), 2048):  # bounded memory: (2048, N) at a time
        d2 = ((query[start : start + 2048, None] - xy[None]) ** 2).sum(-1)
        nearest[start : start + 2048] = d2.argmin(1)
        dist[start : start + 2048] = np.sqrt(d2.min(1))
    keep = np.flatnonzero(dist <= radius)
    return keep, ids[nearest[keep]], dist[keep]


def best_per_point(
    points2d: np.ndarray, point_ids: np.ndarray, scores: np.ndarray
) -> np.ndarray:
    """Indices keeping, for each 3D point id, its highest-score observation."""
    if len(point_ids) == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort((-scores, point_ids))
    first = np.ones(len(order), bool)
    first[1:] = point_ids[order][1:] != point_ids[order][:-1]
    return np.sort(order[first])


def query_camera(info: Any, conf: LocalizeConfig) -> tuple[pycolmap.Camera, bool]:
    """A camera for a query from its EXIF focal or the prior; True if a prior."""
    prior = info.focal is None
    focal = info.focal or conf.focal_prior * max(info.width, info.height)
    camera = pycolmap.Camera.create_from_model_name(
        0, conf.camera_model, float(focal), int(info.width), int(info.height)
    )
    return camera, prior


def estimate_pose(
    points2d: np.ndarray,
    points3d: np.ndarray,
    camera: pycolmap.Camera,
    conf: LocalizeConfig,
    refine_focal: bool = False,
) -> dict | None:
    """LO-RANSAC absolute pose + refinement; None when it finds no pose.

    `points2d` are in the project convention and are shifted to COLMAP's here.
    """
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = conf.max_error
    est.ransac.random_seed = 0
    est.estimate_focal_length = refine_focal
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = refine_focal
    ref.refine_extra_params = refine_focal
    return pycolmap.estimate_and_refine_absolute_pose(
        to_colmap(np.asarray(points2d, np.float64)),
        np.asarray(points3d, np.float64),
        camera,
        est,
        ref,
    )


def select_database(
    ranking: Mapping[str, Sequence[str]],
    model: pycolmap.Reconstruction,
    conf: LocalizeConfig,
) -> dict[str, list[str]]:
    """The database images each query is matched with (see the module doc)."""
    if conf.db_selection not in DB_SELECTIONS:
        raise DataError(
            f"unknown database selection {conf.db_selection!r}; use {DB_SELECTIONS}"
        )
    if conf.db_selection == "retrieval":
        return {q: list(r[: conf.num_db]) for q, r in ranking.items()}
    ids = {model.images[i].name: i for i in model.reg_image_ids()}
    names = {i: n for n, i in ids.items()}
    out = {}
    for q, ranked in ranking.items():
        seeds = list(ranked[: conf.covisibility_seeds])
        shared: Counter = Counter()
        for s in seeds:
            for p2d in model.images[ids[s]].points2D:
                if p2d.has_point3D():
                    track = model.points3D[p2d.point3D_id].track
                    shared.update({el.image_id for el in track.elements})
        grown = [
            names[i]
            for i, _ in sorted(shared.items(), key=lambda t: (-t[1], names[t[0]]))
        ]
        chosen = list(dict.fromkeys(seeds + grown))
        out[q] = chosen[: conf.num_db]
    return out


# ---- the whole thing -----------------------------------------------------------------


@dataclass
class QueryResult:
    """What happened to one query; `pose` is None when it failed (see `reason`)."""

    name: str
    db_images: list[str] = field(default_factory=list)
    num_matches: int = 0
    num_2d3d: int = 0
    num_inliers: int = 0
    camera: dict = field(default_factory=dict)
    focal_from: str = ""
    time_s: float = 0.0
    reason: str = ""
    pose: pycolmap.Rigid3d | None = None

    def to_json(self) -> dict:
        out = {k: v for k, v in asdict(self).items() if k != "pose"}
        out["status"] = "ok" if self.pose is not None else "failed"
        return out


class _Features:
    """Matcher features of images, computed once and kept while they are reused."""

    def __init__(self, matcher: Any, size: int):
        from .lru import LRU

        self.matcher, self.cache = matcher, LRU(None, size)
        self.reuse = hasattr(matcher, "extract") and hasattr(matcher, "match_features")

    def get(
        self,
        key: tuple,
        load: Callable[[], np.ndarray],
        mask: Callable[[], np.ndarray] | None = None,
    ) -> Any:
        def make() -> Any:
            image = load()
            kw = {} if mask is None else {"mask": mask()}
            return self.matcher.extract(image, **kw) if self.reuse else (image, kw)

        return self.cache.get(key, make)

    def match(self, a: Any, b: Any) -> dict:
        if self.reuse:
            return self.matcher.match_features(a, b)
        kw = {f"mask{k}": x["mask"] for k, x in ((0, a[1]), (1, b[1])) if x}
        return self.matcher.match(a[0], b[0], **kw)


def _radius_scale(matcher: Any, info: Any) -> float:
    from ..matcher import matcher_resize_max, matching_scale

    return matching_scale((info.width, info.height), matcher_resize_max(matcher))


def localize(
    model: pycolmap.Reconstruction,
    db_root: Path,
    queries: Sequence[str],
    q_root: Path,
    matcher: Any,
    conf: LocalizeConfig = LocalizeConfig(),
    cameras: Mapping[str, pycolmap.Camera] | None = None,
    db_images: Mapping[str, Sequence[str]] | None = None,
    progress: bool = True,
) -> list[QueryResult]:
    """Localize every query; failures are in the results, never left out.

    `cameras` give known intrinsics per query (else EXIF, else the prior);
    `db_images` replaces retrieval with given database images per query.

    Raises:
        DataError: the model has no registered image, or a database image of the
            model is missing from `db_root`.
    """
    from tqdm import tqdm

    from .images import inspect_image

    read_image = image_reader(conf.upright.mode)
    cameras = cameras or {}
    reg = {model.images[i].name: model.images[i] for i in model.reg_image_ids()}
    if not reg:
        raise DataError("the model has no registered image to localize against")
    db_names = sorted(reg)
    q_infos, results = {}, {q: QueryResult(q) for q in queries}
    for q in queries:
        try:
            q_infos[q] = inspect_image(q_root, q)
        except OAMatcherError as err:
            results[q].reason = f"unreadable query: {err}"
    q_infos = matching_infos(q_infos, conf.upright.mode)
    if db_images is None:
        ok = [q for q in queries if q in q_infos]
        ranking = (
            rank_images(db_root, db_names, ok, conf.retrieval, q_root, matcher)
            if ok
            else {}
        )
        db_images = select_database(ranking, model, conf)
    db_infos: dict[str, Any] = {}
    feats = _Features(matcher, conf.cache_size)
    for q in tqdm(list(q_infos), desc="localizing", disable=not progress):
        start = time.perf_counter()
        res = results[q]
        try:
            _localize_one(
                res, q_infos[q], list(db_images.get(q, [])), reg, db_root,
                db_infos, feats, model, conf, cameras.get(q), read_image,
            )  # fmt: skip
        except OAMatcherError as err:
            res.reason = str(err)
        res.time_s = round(time.perf_counter() - start, 3)
        if res.pose is None:
            logger.warning("query %s not localized: %s", q, res.reason)
    return [results[q] for q in queries]


def _localize_one(
    res: QueryResult,
    info: Any,
    db_list: list[str],
    reg: Mapping[str, pycolmap.Image],
    db_root: Path,
    db_infos: dict,
    feats: _Features,
    model: pycolmap.Reconstruction,
    conf: LocalizeConfig,
    camera: pycolmap.Camera | None,
    read_image: Callable,
) -> None:
    from .images import inspect_image

    res.db_images = [d for d in db_list if d in reg]
    if not res.db_images:
        res.reason = "no database image selected (retrieval returned none)"
        return
    fq = feats.get(
        ("q", res.name), lambda: read_image(info), mask_of(conf.query_masks, info)
    )
    pts2d, pids, scores = [], [], []
    for d in res.db_images:
        if d not in db_infos:
            found = {d: inspect_image(db_root, d)}
            db_infos[d] = matching_infos(found, conf.upright.mode)[d]
        dinfo = db_infos[d]
        scale = _radius_scale(feats.matcher, dinfo)
        out = match_db(feats, fq, dinfo, (conf.masks, conf.upright), read_image, scale)
        kq = info.to_raw(np.asarray(out["keypoints0"], np.float64))
        kd = dinfo.to_raw(np.asarray(out["keypoints1"], np.float64))
        res.num_matches += len(kq)
        radius = conf.radius * _radius_scale(feats.matcher, dinfo)
        idx, ids, _ = lift_matches(kd, reg[d], radius)
        pts2d.append(kq[idx])
        pids.append(ids)
        scores.append(np.asarray(out["confidence"], np.float64)[idx])
    p2d, pid, sc = (np.concatenate(x) for x in (pts2d, pids, scores))
    keep = best_per_point(p2d, pid, sc)
    p2d, pid = p2d[keep], pid[keep]
    res.num_2d3d = len(pid)
    if camera is None:
        camera, prior = query_camera(info, conf)
        res.focal_from = "prior" if prior else "exif"
    else:
        prior = False
        res.focal_from = "given"
    if res.num_2d3d < max(4, conf.min_inliers):
        res.camera = _camera_json(camera)
        res.reason = (
            f"only {res.num_2d3d} 2D-3D correspondences from {res.num_matches} "
            f"matches with {len(res.db_images)} database images"
        )
        return
    xyz = np.stack([model.points3D[int(i)].xyz for i in pid])
    camera = copy.deepcopy(camera)  # refinement edits it in place
    found = estimate_pose(p2d, xyz, camera, conf, refine_focal=prior)
    res.camera = _camera_json(camera)
    if found is None:
        res.reason = f"absolute pose RANSAC found no pose ({res.num_2d3d} 2D-3D)"
        return
    res.num_inliers = int(found["num_inliers"])
    if res.num_inliers < conf.min_inliers:
        res.reason = f"only {res.num_inliers} PnP inliers (< {conf.min_inliers})"
        return
    res.pose = found["cam_from_world"]


def _camera_json(camera: pycolmap.Camera) -> dict:
    return {
        "model": camera.model.name,
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [float(p) for p in camera.params],
    }


def write_results(
    results: Sequence[QueryResult], poses_path: Path, log_path: Path, extra: dict
) -> dict:
    """Poses of the localized queries, and a JSON log of every query."""
    poses = {r.name: r.pose for r in results if r.pose is not None}
    write_poses(poses_path, poses)
    failed = {r.name: r.reason for r in results if r.pose is None}
    log = {
        "queries": len(results),
        "localized": len(poses),
        "failed": failed,
        "time_s": round(sum(r.time_s for r in results), 3),
        **extra,
        "per_query": [r.to_json() for r in results],
    }
    Path(log_path).write_text(json.dumps(log, indent=2, default=str))
    return log
