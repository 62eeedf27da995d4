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
   The query point is then moved to where that keypoint's scene point is
   (`refine`, on by default for detector-free matchers): by the snap offset,
   carried into the query by the local affine map of the pair's matches, and
   then aligned in the photos to the database patch around the keypoint
   (`refine.refine_pair`, the database image as reference; the reconstruction's
   keep-or-drop rule). Without it the query point is the network's, off the
   3D point's projection by up to `radius` matching pixels.
   A 3D point keeps only its most confident query observation (it projects
   once), so duplicates from several database images do not weigh twice;
4. `pycolmap.estimate_and_refine_absolute_pose` (LO-RANSAC + refinement); with
   intrinsics from a prior (no EXIF, none given) the focal length is refined.

A query that fails at any step is kept in the results with the reason.
Poses are written in hloc's format (`sfm/poses.py`); `main` is `oamatcher-sfm
localize`.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import logging
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from ..baselines import SiftMatcher
from ..errors import DataError, ImageError, OAMatcherError
from ..io.align import (
    Pyramid,
    RefineConfig,
    kept_matches,
    local_affines,
    nearest_within,
    read_gray,
    refine_pair,
)
from ..io.colmap_model import read_model, resolve_model, run_models
from ..io.geometry import ImagePoints, from_colmap, to_colmap
from ..io.lists import check_new, write_text
from .output import OutputLock
from .pair_run import db_matcher, mask_of, rectifies, reuses_features, scale_search
from .poses import image_folder, poses_text, read_query_list
from .refine import PyramidCache
from .retrieval import ImageSet, RetrievalConfig, rank_images, stored_ranking
from .upright import (
    UprightConfig,
    image_reader,
    matching_infos,
    search_query,
    upright_size,
)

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
    # query points moved onto the model keypoints they are snapped to, in the
    # photos (step 3 above; not for SIFT, whose keypoints are detections)
    refine: RefineConfig = field(default_factory=RefineConfig)
    progress: bool = True  # a progress bar over the queries


# ---- the steps -----------------------------------------------------------------------


def lift_matches(
    db_keypoints: np.ndarray, db_image: pycolmap.Image, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Snap (M, 2) database-side match positions to model keypoints with 3D points.

    `db_keypoints` are in the stored frame, project convention (pixel centre at
    0); the model's points2D are in COLMAP's and are shifted once here.
    Returns (indices into the M matches, point3D ids, the keypoints snapped to
    (K, 2), project convention).
    """
    with_3d = [(p.xy, p.point3D_id) for p in db_image.points2D if p.has_point3D()]
    empty = np.zeros(0, np.int64)
    if not with_3d or len(db_keypoints) == 0:
        return empty, empty, np.zeros((0, 2))
    xy = from_colmap(np.array([a for a, _ in with_3d], np.float64))
    ids = np.array([b for _, b in with_3d], np.int64)
    nearest, _ = nearest_within(np.asarray(db_keypoints, np.float64), xy, radius)
    keep = np.flatnonzero(nearest >= 0)
    return keep, ids[nearest[keep]], xy[nearest[keep]]


def points_on_model(
    db: ImagePoints,
    query: Callable[[np.ndarray], ImagePoints],
    matches: tuple[np.ndarray, np.ndarray, np.ndarray],
    conf: RefineConfig,
    scale: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Query points where the model keypoints a query's matches were snapped to
    are (step 3 of the module docstring).

    `db`: the database pyramid and the snapped keypoints (K, 2); `query`: query
    points -> the query pyramid with them; `matches`: (kq, kd, idx), the pair's
    matches (M, 2) in the query and the database image (stored pixels) and the
    indices (K,) of those `lift_matches` snapped. Each snap offset is carried
    into the query by the local affine map the pair's matches fit, then the
    query point is aligned to the database patch around the keypoint
    (`refine_pair`, kept or dropped by `kept_matches`). Returns (kept (K,) bool,
    points (kept, 2)). `scale`: query stored pixels per matching pixel.
    """
    kq, kd, idx = matches
    to_query = local_affines(kd, kq, conf.neighbours, 2.0 * scale)[idx]
    start = kq[idx] + np.einsum("kij,kj->ki", to_query, db.points - kd[idx])
    align, _ = refine_pair(db, query(start), conf, scale)
    keep, points = kept_matches(align, start, conf)
    return keep, points[keep]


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


UNREADABLE = "unreadable query"  # the reason of a query whose image is not read
TOO_NARROW = "query too narrow"  # ... of one with too few pixels a side as matched
NO_DATABASE = "no database image"  # the reason of a query matched with none
# the reason of a query whose database images are in another model of the run
OTHER_MODEL = "in another model"


def other_model(names: Sequence[str], elsewhere: Mapping[str, str]) -> str | None:
    """The other model (`elsewhere`: image name -> model folder) that registers
    more than half of `names`, the database images of a query; None if none."""
    counts = Counter(elsewhere[n] for n in names if n in elsewhere)
    if not counts:
        return None
    folder, count = counts.most_common(1)[0]
    return folder if count > len(names) / 2 else None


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
        # a matcher that searches a pair (`scale_search`, `rectify`) does so in
        # `match`: then each pair is matched whole, its images kept, not features
        searches = scale_search(matcher) or rectifies(matcher)
        self.reuse = reuses_features(matcher) and not searches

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


class _QueryPhoto:
    """The pyramid of a query's stored pixels (`refine.Pyramid`), read when first
    needed; a photo COLMAP cannot read raises `ImageError` there."""

    def __init__(self, info: Any, conf: RefineConfig):
        self.name, self.path, self.conf = info.name, info.path, conf
        self.pyramid: Pyramid | None = None

    def view(self, points: np.ndarray) -> ImagePoints:
        if self.pyramid is None:
            gray = read_gray(self.path)
            self.pyramid = Pyramid(gray, self.conf.levels, self.conf.blur_sigma)
        return ImagePoints(self.pyramid, points)


def _radius_scale(matcher: Any, info: Any) -> float:
    from ..matcher import matcher_resize_max, matching_scale

    return matching_scale((info.width, info.height), matcher_resize_max(matcher))


@dataclass(frozen=True)
class Queries:
    """The images to localize: names under `root`, the cameras known by name (the
    others from EXIF or the prior), and the database images of each query (None:
    retrieval chooses them)."""

    names: Sequence[str]
    root: Path
    cameras: Mapping[str, pycolmap.Camera] = field(default_factory=dict)
    db_images: Mapping[str, Sequence[str]] | None = None


def localize(  # noqa: PLR0913 (the other models of a run, keyword-only)
    model: pycolmap.Reconstruction,
    db_root: Path,
    queries: Queries,
    matcher: Any,
    conf: LocalizeConfig = LocalizeConfig(),
    *,
    elsewhere: Mapping[str, str] | None = None,
    ranking: Path | None = None,
) -> list[QueryResult]:
    """Localize every query against `model`, whose images are in `db_root`;
    failures are in the results, never left out.

    `elsewhere`: the images registered in the other models of the run `model`
    is the largest of (name -> model folder), in `db_root` too. Retrieval then
    ranks them as well, and a query most of whose database images (retrieved or
    given) are in another model is not matched: its reason names that model.

    `ranking`: a JSON file where the retrieval's ranking is kept
    (`retrieval.stored_ranking`): a rerun with the same database images,
    queries and options reads it back instead of ranking again.

    Raises:
        DataError: the model has no registered image, or a database image of the
            model is missing from `db_root`.
    """
    from tqdm import tqdm

    localizer = _Localizer(model, db_root, matcher, conf)
    localizer.elsewhere = {
        n: f for n, f in (elsewhere or {}).items() if n not in localizer.reg
    }
    results = {q: QueryResult(q) for q in queries.names}
    infos = _query_infos(queries, results, conf.upright.mode, localizer.resize_max)
    db_images = queries.db_images
    if db_images is None:
        readable = [q for q in queries.names if q in infos]
        db_images = localizer.retrieve(queries.root, readable, ranking)
    db_images, themselves = _without_themselves(db_images, queries.root, db_root)
    themselves |= localizer.themselves
    if themselves:
        logger.warning(
            "%d queries are photos of the model's image folder (first: %s): each "
            "is matched with the other database images, not with itself (which "
            "gives back the model's pose of it)",
            *(len(themselves), min(themselves)),
        )
    for q in tqdm(list(infos), desc="localizing", disable=not conf.progress):
        localizer(results[q], infos[q], db_images.get(q, []), queries.cameras.get(q))
    return list(results.values())  # one per name, in the order first listed


def same_photo(a: Path, b: Path) -> bool:
    """Whether the files `a` and `b` are one photo: the same file, or the same
    bytes (compared only when their sizes are equal)."""
    try:
        if a.samefile(b):
            return True
        if a.stat().st_size != b.stat().st_size:
            return False
        return a.read_bytes() == b.read_bytes()
    except OSError:  # a file not there: said when it is read
        return False


def _without_themselves(
    db_images: Mapping[str, Sequence[str]], root: Path, db_root: Path
) -> tuple[dict[str, list[str]], set[str]]:
    """`db_images` (query -> database images, under `root` and `db_root`) less
    the database images that are the query's own photo, and the queries that had
    theirs: a photo matched with itself gives back the model's pose of it, which
    says nothing of how it localizes (hloc's retrieval pairs leave it out too)."""
    kept, themselves = {}, set()
    for q, names in db_images.items():
        kept[q] = [n for n in names if not same_photo(root / q, db_root / n)]
        if len(kept[q]) < len(names):
            themselves.add(q)
    return kept, themselves


def _query_infos(
    queries: Queries,
    results: dict[str, QueryResult],
    mode: str,
    resize_max: int | None,
) -> dict[str, Any]:
    """The readable queries' infos in the frame `mode` matches; the others (and
    those too narrow when matched at `resize_max`) get their reason in `results`."""
    from .images import inspect_image

    infos = {}
    for q in queries.names:
        try:
            info = inspect_image(queries.root, q)
        except OAMatcherError as err:
            results[q].reason = f"{UNREADABLE}: {err}"
            continue
        narrow = too_narrow(queries.root / q, info, resize_max)
        if narrow is None:
            infos[q] = info
        else:
            results[q].reason = f"{TOO_NARROW}: {narrow}"
    return matching_infos(infos, mode)


def too_narrow(path: Path, info: Any, resize_max: int | None) -> str | None:
    """Why the image at `path` (of `info`) has too few pixels a side to match with
    its longer side at most `resize_max` (`check_matched_size`), or None."""
    from .images import MIN_SIDE, check_matched_size

    try:
        check_matched_size(path, (info.width, info.height), MIN_SIDE, resize_max)
    except ImageError as err:
        return err.reason
    return None


class _Localizer:
    """What the queries of one run share: the model's registered images, their
    infos and matcher features (computed once), the settings."""

    def __init__(self, model, db_root: Path, matcher: Any, conf: LocalizeConfig):
        from ..matcher import matcher_resize_max

        self.model, self.db_root, self.conf = model, db_root, conf
        registered = (model.images[i] for i in model.reg_image_ids())
        self.reg = {image.name: image for image in registered}
        if not self.reg:
            raise DataError("the model has no registered image to localize against")
        self.feats = _Features(matcher, conf.cache_size)
        self.read_image = image_reader(conf.upright.mode)
        self.db_infos: dict[str, Any] = {}
        self.resize_max = matcher_resize_max(matcher)  # the size images match at
        self.narrow_db: dict[str, str | None] = {}  # see `_matchable`
        self.refines = conf.refine.enabled and not isinstance(matcher, SiftMatcher)
        # the photos of one query's database images stay read for the next query
        photos = replace(
            conf.refine, cache_size=max(conf.refine.cache_size, conf.num_db)
        )
        self.photos = PyramidCache({n: db_root / n for n in self.reg}, photos)
        self.elsewhere: Mapping[str, str] = {}  # see `localize`
        self.themselves: set[str] = set()  # queries retrieved as their own photo

    def retrieve(
        self, root: Path, names: list[str], store: Path | None = None
    ) -> dict[str, list[str]]:
        """The database images of the queries `names` under `root`
        (`select_database` of their retrieval ranking, kept in `store` when
        given)."""
        if not names:
            return {}
        conf, others = self.conf, sorted(self.elsewhere)
        db = ImageSet(self.db_root, sorted(self.reg) + others)
        seeds = conf.db_selection == "covisibility"
        depth = conf.covisibility_seeds if seeds else conf.num_db
        # deep enough that `depth` images of this model follow the others', and
        # the query itself where it is one of them
        retrieval = replace(conf.retrieval, depth=depth + len(others) + 1)
        asked = (db, ImageSet(root, names), retrieval, self.feats.matcher)
        if store is None:
            ranking = rank_images(*asked)
        else:
            ranking = stored_ranking(store, *asked)
        ranking, self.themselves = _without_themselves(ranking, root, self.db_root)
        moved = {}
        for q, ranked in ranking.items():
            if other_model(ranked[:depth], self.elsewhere):
                moved[q] = list(ranked[:depth])  # `_localize` says where they are
            ranking[q] = [n for n in ranked if n in self.reg]
        # one more, and the query's own photo then left out: covisibility grows
        # it back from the seeds (it sees their points)
        wide = replace(conf, num_db=conf.num_db + 1)
        chosen = select_database(ranking, self.model, wide)
        chosen, grown = _without_themselves(chosen, root, self.db_root)
        self.themselves |= grown
        chosen = {q: names[: conf.num_db] for q, names in chosen.items()}
        return {**chosen, **moved}

    def __call__(
        self,
        res: QueryResult,
        info: Any,
        db_list: Sequence[str],
        camera: pycolmap.Camera | None,
    ) -> None:
        """Localize one query into `res` (its pose, or why there is none)."""
        start = time.perf_counter()
        try:
            self._localize(res, info, db_list, camera)
        except OAMatcherError as err:
            res.reason = str(err)
        res.time_s = round(time.perf_counter() - start, 3)
        if res.pose is None:
            logger.warning("query %s not localized: %s", res.name, res.reason)

    def _localize(
        self,
        res: QueryResult,
        info: Any,
        db_list: Sequence[str],
        camera: pycolmap.Camera | None,
    ) -> None:
        other = other_model(db_list, self.elsewhere)
        if other is not None:
            count = sum(self.elsewhere.get(d) == other for d in db_list)
            example = next(d for d in db_list if self.elsewhere.get(d) == other)
            res.reason = (
                f"{OTHER_MODEL}: {count} of its {len(db_list)} database images (such "
                f"as {example!r}) are registered in {other}, not in the model "
                f"localized against; localize it with --model {other}"
            )
            return
        res.db_images = [d for d in db_list if d in self.reg]
        if not res.db_images:
            res.reason = (
                f"{NO_DATABASE} to match: none of the {len(db_list)} named for it "
                f"(such as {db_list[0]!r}) is registered in the model"
                if db_list
                else f"{NO_DATABASE} to match (none retrieved, or none in --db-pairs)"
            )
            return
        matchable = [d for d in res.db_images if self._matchable(d)]
        if not matchable:
            res.reason = (
                f"{NO_DATABASE} to match: its {len(res.db_images)} database images "
                f"are too narrow at the matching size (such as {res.db_images[0]!r}: "
                f"{self.narrow_db[res.db_images[0]]})"
            )
            return
        res.db_images = matchable
        if camera is not None and (camera.width, camera.height) != (
            info.width,
            info.height,
        ):  # its points are in the stored pixels: other intrinsics, a wrong pose
            res.reason = (
                f"its camera in the query list is {camera.width}x{camera.height} but "
                f"the image is stored at {info.width}x{info.height}; give the "
                "intrinsics of the image as stored"
            )
            return
        p2d, pid = self._correspondences(res, info)
        if camera is None:
            camera, prior = query_camera(info, self.conf)
            res.focal_from = "prior" if prior else "exif"
        else:
            prior = False
            res.focal_from = "given"
        if res.num_2d3d < max(4, self.conf.min_inliers):
            res.camera = _camera_json(camera)
            res.reason = (
                f"only {res.num_2d3d} 2D-3D correspondences from {res.num_matches} "
                f"matches with {len(res.db_images)} database images"
            )
            return
        self._pose(res, p2d, pid, camera, prior)

    def _db_info(self, name: str) -> Any:
        from .images import inspect_image

        if name not in self.db_infos:
            found = {name: inspect_image(self.db_root, name)}
            self.db_infos[name] = matching_infos(found, self.conf.upright.mode)[name]
        return self.db_infos[name]

    def _matchable(self, name: str) -> bool:
        """Whether database image `name` keeps `MIN_SIDE` px a side at the size
        queries are matched at (`check_matched_size`); the first time it does
        not, a warning says why and it is left out of each query's matches."""
        if name not in self.narrow_db:
            info = self._db_info(name)
            narrow = too_narrow(self.db_root / name, info, self.resize_max)
            if narrow is not None:
                logger.warning("database image %s is not matched: %s", name, narrow)
            self.narrow_db[name] = narrow
        return self.narrow_db[name] is None

    def _correspondences(
        self, res: QueryResult, info: Any
    ) -> tuple[np.ndarray, np.ndarray]:
        """Query points (M, 2) and the 3D point ids they see: the matches with each
        database image lifted to its model points, one observation per point."""
        conf = self.conf
        load = functools.partial(self.read_image, info)
        fq = self.feats.get(("q", res.name), load, mask_of(conf.query_masks, info))
        infos = {d: self._db_info(d) for d in res.db_images}
        scales = {d: _radius_scale(self.feats.matcher, i) for d, i in infos.items()}
        turned = {
            d: db_matcher(self.feats, fq, i, conf.masks, conf.upright.mode)
            for d, i in infos.items()
        }
        found = {d: turned[d](0) for d in infos}
        if conf.upright.mode == "search":
            sizes = {d: upright_size(i) for d, i in infos.items()}
            again = lambda d, k: turned[d](k)  # noqa: E731
            found = search_query(found, again, sizes, conf.upright, scales)
        pts2d, pids, scores = [], [], []
        photo = _QueryPhoto(info, conf.refine) if self.refines else None
        query_scale = _radius_scale(self.feats.matcher, info)
        for d, out in found.items():
            kq = info.to_raw(np.asarray(out["keypoints0"], np.float64))
            kd = infos[d].to_raw(np.asarray(out["keypoints1"], np.float64))
            res.num_matches += len(kq)
            idx, ids, snapped = lift_matches(kd, self.reg[d], conf.radius * scales[d])
            points = kq[idx]
            if photo is not None and len(idx):
                pair = (kq, kd, idx)
                kept, points = self._aligned(photo, d, pair, snapped, query_scale)
                idx, ids = idx[kept], ids[kept]
            pts2d.append(points)
            pids.append(ids)
            scores.append(np.asarray(out["confidence"], np.float64)[idx])
        p2d, pid, sc = (np.concatenate(x) for x in (pts2d, pids, scores))
        keep = best_per_point(p2d, pid, sc)
        res.num_2d3d = len(keep)
        return p2d[keep], pid[keep]

    def _aligned(
        self,
        photo: _QueryPhoto,
        db_name: str,
        matches: tuple[np.ndarray, np.ndarray, np.ndarray],
        snapped: np.ndarray,
        scale: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """`points_on_model` in the photos of the query and of `db_name`; a photo
        that cannot be read or aligned gives the network's points (logged)."""
        kq, _, idx = matches
        try:
            db = ImagePoints(self.photos[db_name], snapped)
            return points_on_model(db, photo.view, matches, self.conf.refine, scale)
        except (ImageError, cv2.error, np.linalg.LinAlgError, ValueError) as err:
            logger.warning(
                "query %s, %s: points not aligned (%s)", photo.name, db_name, err
            )
            return np.ones(len(idx), bool), kq[idx]

    def _pose(
        self,
        res: QueryResult,
        p2d: np.ndarray,
        pid: np.ndarray,
        camera: pycolmap.Camera,
        prior: bool,
    ) -> None:
        """Absolute pose of the 2D-3D correspondences; the focal refined with a
        prior camera."""
        xyz = np.stack([self.model.points3D[int(i)].xyz for i in pid])
        camera = copy.deepcopy(camera)  # refinement edits it in place
        found = estimate_pose(p2d, xyz, camera, self.conf, refine_focal=prior)
        res.camera = _camera_json(camera)
        if found is None:
            res.reason = f"absolute pose RANSAC found no pose ({res.num_2d3d} 2D-3D)"
            return
        res.num_inliers = int(found["num_inliers"])
        if res.num_inliers < self.conf.min_inliers:
            res.reason = (
                f"only {res.num_inliers} PnP inliers (< {self.conf.min_inliers})"
            )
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
    """Poses of the localized queries, and a JSON log of every query.

    The log is written first and names the poses file and the sha256 of its
    text: a run stopped between the two leaves a log whose poses file is
    missing, which `check_outputs` lets a rerun replace."""
    poses = {r.name: r.pose for r in results if r.pose is not None}
    failed = {r.name: r.reason for r in results if r.pose is None}
    text = poses_text(poses)
    log = {
        "queries": len(results),
        "localized": len(poses),
        "failed": failed,
        "time_s": round(sum(r.time_s for r in results), 3),
        **extra,
        "poses_file": str(poses_path),
        "poses_sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(),
        "per_query": [r.to_json() for r in results],
    }
    write_text(log_path, json.dumps(log, indent=2, default=str))
    write_text(poses_path, text)
    return log


def check_outputs(poses_path: Path, log_path: Path, overwrite: bool) -> bool:
    """Refuse, before any work, a poses file or log that exists, unless
    `overwrite`, or unless the log is the one of a run stopped before it wrote
    its poses (`write_results`): then True (it is replaced).

    Raises:
        DataError: as `check_new`, or the log is the poses file.
    """
    if log_path.resolve() == poses_path.resolve():
        raise DataError(
            f"--log {log_path} is the poses file --output; the log would replace "
            "the poses: give it another name (default: OUTPUT.json)"
        )
    check_new(poses_path, overwrite, "poses file")
    interrupted = not poses_path.exists() and _is_run_log(log_path)
    check_new(log_path, overwrite or interrupted, "log")
    return interrupted and not overwrite


def _is_run_log(path: Path) -> bool:
    """Whether `path` is a log that `write_results` wrote (with its poses' digest)."""
    try:
        log = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(log, dict) and "poses_sha256" in log


# ---- the command ---------------------------------------------------------------------


@dataclass(frozen=True)
class LocalizeJob:
    """What `oamatcher-sfm localize` reads and writes."""

    model: Path  # a COLMAP model folder, or the output of `reconstruct`
    queries: Path  # a folder of query images, or a query list (`sfm/poses.py`)
    output: Path  # the poses file
    images: Path | None = None  # the model's image folder (default: the run's)
    query_images: Path | None = None  # root of the names in a query list
    intrinsics: Path | None = None  # a query list with cameras
    db_pairs: Path | None = None  # `query db` pairs to use instead of retrieval
    log: Path | None = None  # the JSON log (default: OUTPUT.json)
    overwrite: bool = False  # replace an existing poses file and log


@dataclass(frozen=True)
class LocalizeRunConfig:
    """`oamatcher-sfm localize`: the matcher (`make_matcher_for`) and how queries are
    localized. max_matches: the most confident matches kept per pair (None: all);
    scale_search, rectify: a query pair with few epipolar inliers also matched
    with one image shrunk / image 1 warped (`MatcherConfig`), for queries taken
    closer, zoomed or from far to the side; each pair is then matched on its own
    (`Matcher.match`), without features shared between pairs."""

    matcher: str = "oamatcher"
    weights: str | None = None
    device: str = "auto"
    precision: str = "auto"  # MatcherConfig.precision: auto | fp32 | bf16
    resize_max: int | None = None
    max_matches: int | None = None
    scale_search: tuple[float, ...] = ()  # MatcherConfig.scale_search
    rectify: bool = False  # MatcherConfig.rectify
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)


def read_queries(job: LocalizeJob) -> Queries:
    """The queries of `job`: names, the folder they are in, the cameras given and
    the database images of each when `job.db_pairs` names them.

    Raises:
        DataError: `job.queries` is neither a folder nor a list, or holds none.
    """
    from .images import list_image_files

    if job.queries.is_dir():
        names, root, cameras = list_image_files(job.queries)[0], job.queries, {}
    elif job.queries.is_file():
        names, cameras = read_query_list(job.queries)
        root = job.query_images or job.queries.parent
    else:
        raise DataError(f"--queries {job.queries} is neither a folder nor a list")
    if not names:
        raise DataError(f"no query images in {job.queries}")
    if job.intrinsics is not None:
        cameras.update(_given_cameras(job.intrinsics, names, job))
    _warn_cameraless(names, cameras, job)
    repeated = [n for n, count in Counter(names).items() if count > 1]
    if repeated:  # one pose per name: the poses file cannot hold two
        logger.warning(
            "%d queries are listed more than once in %s (first: %s); each is "
            "localized once",
            len(repeated),
            job.queries,
            repeated[0],
        )
    names = list(dict.fromkeys(names))
    db_images = read_db_pairs(job.db_pairs)
    if db_images is not None and not set(db_images) & set(names):
        raise DataError(
            f"--db-pairs {job.db_pairs} names none of the {len(names)} queries (such "
            f"as {names[0]!r}) first on a line; its lines are `query db_image`"
            + ("" if db_images else ", and it holds none")
        )
    return Queries(names, root, cameras, db_images)


def _given_cameras(
    path: Path, names: Sequence[str], job: LocalizeJob
) -> dict[str, pycolmap.Camera]:
    """The cameras of the `--intrinsics` list `path` (hloc's `name MODEL W H
    PARAMS` lines) for the queries `names`.

    Raises:
        DataError: the list holds no camera, or none for a query (its names not
            those of the queries: relative to another folder, say).
    """
    given = read_query_list(path)[1]
    if not given:
        raise DataError(
            f"--intrinsics {path} holds no camera; its lines are `name MODEL W H "
            "PARAMS...`, as hloc's queries_with_intrinsics.txt"
        )
    if given.keys() & set(names):
        return given
    root = job.query_images or job.queries
    raise DataError(
        f"--intrinsics {path} gives a camera to none of the {len(names)} queries "
        f"(its first name {next(iter(given))!r}, the first query {names[0]!r}); "
        f"its names must be the queries' names, relative to {root}"
    )


def _warn_cameraless(
    names: Sequence[str], cameras: Mapping[str, Any], job: LocalizeJob
) -> None:
    """One warning when cameras are given for some queries but not all: the
    others take the EXIF or prior focal length."""
    without = [n for n in names if n not in cameras]
    if cameras.keys() & set(names) and without:
        listed = job.intrinsics or job.queries
        logger.warning(
            "%d of the %d queries have no camera in %s (first: %s): their focal "
            "length comes from EXIF or the prior",
            *(len(without), len(names), listed, without[0]),
        )


def read_db_pairs(path: Path | None) -> dict[str, list[str]] | None:
    """The database images of each query from a `query db` pairs file (None: none)."""
    from .pairs import read_pairs

    if path is None:
        return None
    db_images: dict[str, list[str]] = {}
    for query, db in read_pairs(path):
        db_images.setdefault(query, []).append(db)
    return db_images


def search_hint(conf: LocalizeRunConfig, results: Sequence[QueryResult]) -> str | None:
    """What to try when queries are not localized: the network matches neither
    across turns of the pixels, nor across large zoom changes, nor from far to
    the side unless asked to (the searches not already on). None when every
    query whose image could be read and that had database images to match is
    localized, or for SIFT."""
    failed = [
        r.name
        for r in results
        if r.pose is None
        and not r.reason.startswith((UNREADABLE, TOO_NARROW, NO_DATABASE, OTHER_MODEL))
    ]
    one = len(failed) == 1
    are, see = ("it is", "it sees") if one else ("they are", "they see")
    tries = []
    if conf.localize.upright.mode != "search":
        tries.append(f"if {are} turned in the pixels, rerun with --upright search")
    if not conf.scale_search:
        tries.append(
            f"if {are} zoomed in 2x or more against the model's photos, with "
            "--scale-search 0.5 0.25 (2 4 if zoomed out)"
        )
    if not conf.rectify:
        tries.append(f"if {see} the scene from far to the side, with --rectify")
    if not failed or conf.matcher == "sift" or not tries:
        return None
    return (
        f"{len(failed)} of the queries {'is' if one else 'are'} not localized: "
        + "; ".join(tries)
        + " (each search costs matching time; MODEL_CARD.md has figures)"
    )


def other_models(run: Path, largest: pycolmap.Reconstruction) -> dict[str, str]:
    """The images registered in the models of the `reconstruct` output `run`
    other than `sparse/0` (`largest`, read already): name -> model folder; says,
    when there are some, which model the queries are localized against."""
    models = run_models(run)
    elsewhere: dict[str, str] = {}
    sizes = [f"sparse/0: {largest.num_reg_images()} images"]
    for folder in models[1:]:
        model = read_model(folder)
        sizes.append(f"sparse/{folder.name}: {model.num_reg_images()} images")
        for i in model.reg_image_ids():
            elsewhere.setdefault(model.images[i].name, str(folder))
    if len(models) > 1:
        print(
            f"{run} holds {len(models)} models ({', '.join(sizes)}): the queries are "
            f"localized against the largest, {models[0]}, in its frame; a query "
            "whose database images are in another is reported with the --model "
            "to pass"
        )
    return elsewhere


def ranking_path(poses: Path) -> Path:
    """Where `localize` keeps the retrieval ranking of a run writing `poses`."""
    return poses.with_name(poses.name + ".retrieval.json")


def main(conf: LocalizeRunConfig, job: LocalizeJob) -> int:
    """Localize the queries of `job`, write the poses and the log, say how many were
    localized; 1 when none was.

    Raises:
        DataError: no readable model with a registered image, no image folder
            for it, no queries, or another run writing the same poses file.
    """
    from ..matcher import check_max_matches

    check_max_matches(conf.matcher, conf.max_matches, LocalizeRunConfig.max_matches)
    log_path = job.log or job.output.with_suffix(job.output.suffix + ".json")
    lock = f".{job.output.name}.lock"  # one run at a time writes these poses
    with OutputLock(job.output.parent, lock, "--output") as held:
        if held.taken_over:
            logger.warning(held.taken_over)
        if check_outputs(job.output, log_path, job.overwrite):
            logger.warning(
                "replacing the log %s of a run stopped before it wrote %s",
                log_path,
                job.output,
            )
        return _run(conf, job, log_path)


def _run(conf: LocalizeRunConfig, job: LocalizeJob, log_path: Path) -> int:
    """`main` once the outputs are checked and held."""
    from ..matcher import make_matcher_for

    model_dir, recorded = resolve_model(job.model)
    images = image_folder(job.model, job.images, recorded)
    if images is None:
        raise DataError(f"pass --images: the image folder of the model {model_dir}")
    if job.query_images is not None and not job.query_images.is_dir():
        raise DataError(
            f"--query-images {job.query_images} is not a folder; pass the folder "
            "of the queries"
        )
    queries = read_queries(job)
    model = read_model(model_dir)
    if model.num_reg_images() == 0 or model.num_points3D() == 0:
        raise DataError(
            f"the model in {model_dir} has no registered image or no 3D point to "
            "localize against; pass a reconstruction (`oamatcher-sfm triangulate "
            "--reference MODEL` adds points to known poses)"
        )
    elsewhere = other_models(job.model, model)
    matcher = make_matcher_for(conf)
    start = time.perf_counter()
    results = localize(
        model,
        images,
        queries,
        matcher,
        conf.localize,
        elsewhere=elsewhere,
        ranking=ranking_path(job.output),
    )
    extra = {"model": str(model_dir), "matcher": conf.matcher}
    extra["config"] = asdict(conf.localize)
    extra["total_time_s"] = round(time.perf_counter() - start, 3)  # with retrieval
    hint = search_hint(conf, results)
    if hint:
        extra["hint"] = hint
    log = write_results(results, job.output, log_path, extra)
    print(f"localized {log['localized']} of {log['queries']} queries -> {job.output}")
    for name, reason in log["failed"].items():
        print(f"  not localized: {name}: {reason}")
    if hint:
        print(hint)
    print(f"log: {log_path}")
    return 0 if log["localized"] else 1
