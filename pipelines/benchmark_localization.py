"""Localization benchmark on the Strecha scenes: hold out, reconstruct, localize.

For each scene of ``../shared/data/strecha``: every third image (1, 4, 7, ... by
default) is held out as a query; the rest are reconstructed with
`sfm.reconstruct` (OAMatcher and SIFT, each with its own model); the model is
aligned to the ground truth by the robust similarity of
`eval.sfm_accuracy.compare_to_ground_truth` (computed on the database images
only); the queries are localized with the same matcher (known GT intrinsics,
as hloc's benchmarks give them) and their rotation / position errors against the
ground truth give recall at (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg).
Strecha's ground truth is metric.

Retrieval is measured beside it, with the GT pairs of `pair_overlaps.txt`:
recall@k and mAP of each descriptor (vocab_tree, gist, backbone) for queries
against the database, and over one collection of all scenes plus Sacre-Coeur as
distractors. Relevant = the data's selected pairs (angle < 60 deg, overlap
proxy >= 0.3) and, stricter, angle < 20 deg.

The report (--output) is written after each scene too, with `finished` false
until the end, so an interrupted benchmark keeps the scenes it ran. A rerun with
the same --work reuses each scene's retrieval figures and each matcher's results
that were made from the same scene files, queries, weights and options
(`<work>/<scene>/<part>.result.json`, `eval/scene_results.py`; a failed run is
tried again); the collection is ranked again. A matcher's `sfm.time_s` is null,
with `sfm.time_error`, where its pairs were read from the raw_matches.h5 of an
earlier run (a rerun with other options or code, or after a failure): that time
is not the matcher's.

    python pipelines/benchmark_localization.py --output outputs/bench_loc.json
    python pipelines/benchmark_localization.py --query-crop 0.4 \
        --scale-search 0.5 0.25        # queries zoomed in 2.5x, scale search on
"""

from __future__ import annotations

import argparse
import logging
import os
import time
import zlib  # noqa: F401  (before pycolmap: see oamatcher_sfm.ZLIB_SAFE)
from dataclasses import asdict, dataclass, fields, replace
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from oamatcher_sfm.cli import run_script
from oamatcher_sfm.errors import DataError, OAMatcherError
from oamatcher_sfm.eval.export import to_json
from oamatcher_sfm.eval.scene_results import (
    cached_matching,
    files_identity,
    result_key,
    reuse_or_run,
    weights_identity,
    write_report,
)
from oamatcher_sfm.eval.sfm_accuracy import compare_to_ground_truth
from oamatcher_sfm.io.lists import check_new
from oamatcher_sfm.matcher import make_matcher
from oamatcher_sfm.options import pixels, positive
from oamatcher_sfm.sfm.localize import LocalizeConfig, Queries, localize
from oamatcher_sfm.sfm.output import OutputLock
from oamatcher_sfm.sfm.reconstruct import ReconstructConfig, reconstruct
from oamatcher_sfm.sfm.retrieval import (
    ImageSet,
    RetrievalConfig,
    rank_images,
    recall_at_k,
)

logger = logging.getLogger("benchmark_localization")
ROOT = Path(__file__).resolve().parents[1]
THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))  # metres, degrees
RETRIEVAL = ("vocab_tree", "gist", "backbone")
# what the report keeps of each reconstruction's summary and of its alignment
SFM_KEYS = (
    "registered",
    "points3D",
    "mean_track_length",
    "mean_reprojection_error",
    "unregistered",
)
ALIGNMENT_KEYS = (
    "aligned",
    "num_aligned_inliers",
    "scale",
    "center_error_median",
    "rotation_error_median",
)


@dataclass(frozen=True)
class BenchConfig:
    """What the benchmark runs."""

    data: Path = ROOT.parent / "shared" / "data"
    scenes: tuple[str, ...] = ("fountain-P11", "Herz-Jesus-P8")
    holdout_every: int = 3  # images i with i % holdout_every == holdout_offset
    holdout_offset: int = 1
    matchers: tuple[str, ...] = ("oamatcher", "sift")
    weights: str | None = None  # None: the shipped checkpoint, else "random"
    resize: int = 640  # OAMatcher matching size (CPU)
    num_db: int = 5
    retrieval: tuple[str, ...] = RETRIEVAL
    work: Path = ROOT / "outputs" / "bench_localization"
    # < 1: each query replaced by its centre cut to this fraction of each side
    # (the camera's principal point moved with it): a view zoomed in 1/crop times
    query_crop: float = 1.0
    scale_search: tuple[float, ...] = ()  # oamatcher's, when localizing
    output: Path | None = None  # the report, after each scene (None: not written)


def relevant_pairs(scene: Path, prefix: str = "", max_angle: float | None = None):
    """{name: set of overlapping names} from pair_overlaps.txt (both directions)."""
    rel: dict[str, set[str]] = {}
    for line in (scene / "pair_overlaps.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        _, _, a, b, angle, overlap, selected = line.split()
        if max_angle is None:
            ok = selected == "1"
        else:
            ok = float(angle) < max_angle and float(overlap) >= 0.3
        if ok:
            rel.setdefault(prefix + a, set()).add(prefix + b)
            rel.setdefault(prefix + b, set()).add(prefix + a)
    return rel


def _link(names: list[str], src: Path, dest: Path) -> Path:
    """`dest` holding a link to each of `names` in `src`, and nothing else.

    Targets are absolute (a relative --data would make links relative to `dest`),
    and a link left by a run on other data or other images is replaced or removed.

    Raises:
        DataError: `dest` holds a file that is not a link (not this script's).
    """
    dest.mkdir(parents=True, exist_ok=True)
    for entry in dest.iterdir():
        if not entry.is_symlink():
            raise DataError(
                f"{entry} is not a link this benchmark made; remove it or pass "
                "another --work"
            )
        if entry.name not in names or entry.readlink() != (src / entry.name).absolute():
            entry.unlink()
    for n in names:
        if not (dest / n).is_symlink():
            os.symlink((src / n).absolute(), dest / n)
    return dest


def _restrict(rel: dict[str, set[str]], keep: set[str]) -> dict[str, set[str]]:
    return {q: r & keep for q, r in rel.items()}


def _recalls(ranking, scene: Path, keep: set[str], prefix: str = "") -> dict:
    return {
        "selected": recall_at_k(
            ranking, _restrict(relevant_pairs(scene, prefix), keep)
        ),
        "angle<20": recall_at_k(
            ranking, _restrict(relevant_pairs(scene, prefix, 20.0), keep)
        ),
    }


def bench_retrieval(conf: BenchConfig, scene: Path, db, queries, matcher) -> dict:
    """Queries against the database, per descriptor."""
    out = {}
    for method in conf.retrieval:
        if method == "backbone" and matcher is None:
            continue
        start = time.perf_counter()
        images = ImageSet(scene / "images", db), ImageSet(scene / "images", queries)
        ranking = rank_images(*images, RetrievalConfig(method=method), matcher)
        out[method] = _recalls(ranking, scene, set(db))
        out[method]["time_s"] = round(time.perf_counter() - start, 2)
    return out


def bench_collection(conf: BenchConfig, matcher) -> dict:
    """All scenes and Sacre-Coeur in one collection: every image a query."""
    root = conf.work / "collection"
    names, rel_sel, rel_close = [], {}, {}
    for s in conf.scenes:
        scene = conf.data / "strecha" / s
        imgs = sorted(p.name for p in (scene / "images").iterdir())
        _link(imgs, scene / "images", root / s)
        names += [f"{s}/{n}" for n in imgs]
        rel_sel.update(relevant_pairs(scene, f"{s}/"))
        rel_close.update(relevant_pairs(scene, f"{s}/", 20.0))
    sacre = conf.data / "sfm" / "sacre_coeur" / "images"
    if sacre.is_dir():
        imgs = sorted(p.name for p in sacre.iterdir())
        _link(imgs, sacre, root / "sacre_coeur")
        names += [f"sacre_coeur/{n}" for n in imgs]
    out = {"images": len(names)}
    for method in conf.retrieval:
        if method == "backbone" and matcher is None:
            continue
        start = time.perf_counter()
        images = ImageSet(root, names)
        ranking = rank_images(images, None, RetrievalConfig(method=method), matcher)
        out[method] = {
            "selected": recall_at_k(ranking, rel_sel),
            "angle<20": recall_at_k(ranking, rel_close),
            "time_s": round(time.perf_counter() - start, 2),
        }
    return out


def _pose_errors(found: pycolmap.Rigid3d, gt: pycolmap.Rigid3d, align: dict):
    """Rotation (deg) and position (GT units) errors after the model-to-GT
    similarity x_gt = s R x + t."""
    s, R_a = align["scale"], np.asarray(align["rotation"])
    t_a = np.asarray(align["translation"])
    R = np.asarray(found.rotation.matrix())
    centre = -R.T @ np.asarray(found.translation)
    centre_gt_frame = s * R_a @ centre + t_a
    R_gt = np.asarray(gt.rotation.matrix())
    centre_gt = -R_gt.T @ np.asarray(gt.translation)
    dR = R @ R_a.T @ R_gt.T
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))
    return float(angle), float(np.linalg.norm(centre_gt_frame - centre_gt))


def recall_table(errors: list[tuple[float, float] | None]) -> dict:
    """Fraction of queries within each (m, deg) threshold; failures count as out."""
    n = max(1, len(errors))
    out = {}
    for m, deg in THRESHOLDS:
        ok = sum(1 for e in errors if e is not None and e[1] < m and e[0] < deg)
        out[f"{m}m,{deg:g}deg"] = ok / n
    return out


def _make_matcher(name: str, conf: BenchConfig):
    if name == "sift":
        return make_matcher("sift")
    settings = {"scale_search": conf.scale_search}
    return make_matcher("oamatcher", conf.weights, "auto", conf.resize, settings)


def _cropped_queries(
    queries: list[str], src: Path, dest: Path, cameras: dict, fraction: float
) -> dict:
    """The centre `fraction` of each query written into `dest` (JPEG quality 95)
    and its camera with the principal point moved by the cut."""
    dest.mkdir(parents=True, exist_ok=True)
    out = {}
    for q in queries:
        image = cv2.imread(str(src / q))
        h, w = image.shape[:2]
        cw, ch = round(w * fraction), round(h * fraction)
        x0, y0 = (w - cw) // 2, (h - ch) // 2
        crop = image[y0 : y0 + ch, x0 : x0 + cw]
        cv2.imwrite(str(dest / q), crop, [cv2.IMWRITE_JPEG_QUALITY, 95])
        fx, fy, cx, cy = cameras[q].params  # PINHOLE (Strecha)
        camera = pycolmap.Camera.create_from_model_name(0, "PINHOLE", fx, cw, ch)
        camera.params = [fx, fy, cx - x0, cy - y0]
        out[q] = camera
    return out


def bench_matcher(
    name: str, conf: BenchConfig, queries: list[str], gt, work: Path
) -> dict:
    """Reconstruct the database (`work`/db) with one matcher, align it to the
    ground truth `gt`, localize the queries (`work`/queries)."""
    out: dict = {}
    matcher = _make_matcher(name, conf)
    rconf = ReconstructConfig(
        matcher=name,
        weights=conf.weights,
        overwrite=True,
        progress=False,
        resize_max=conf.resize if name == "oamatcher" else None,
    )
    start = time.perf_counter()
    try:
        summary = reconstruct(work / "db", work / name, rconf, matcher=None)
    except OAMatcherError as err:
        out["sfm"] = {"error": str(err)}
        out["recall"] = recall_table([None] * len(queries))
        return out
    out["sfm"] = {k: summary.get(k) for k in SFM_KEYS}
    out["sfm"]["time_s"] = round(time.perf_counter() - start, 1)
    reason = cached_matching(summary.get("match"), work / name)
    if reason is not None:  # the time of reading the cache, not of matching
        out["sfm"].update(time_s=None, time_error=reason)
    model = pycolmap.Reconstruction(str(work / name / "sparse" / "0"))
    try:
        align = compare_to_ground_truth(model, gt)
    except OAMatcherError as err:  # collinear centres: the other scenes still run
        align = {"aligned": False, "reason": str(err)}
    out["sfm"]["alignment"] = {k: align.get(k) for k in ALIGNMENT_KEYS}
    if not align.get("aligned"):
        out["recall"] = recall_table([None] * len(queries))
        out["error"] = "model could not be aligned to GT: " + align.get(
            "reason", "< 3 registered images"
        )
        return out
    gt_images = {im.name: im for im in gt.images.values()}
    cameras = {q: gt.cameras[gt_images[q].camera_id] for q in queries}
    folder = work / "queries"
    if conf.query_crop < 1:
        folder = work / f"queries_crop{conf.query_crop:g}"
        cameras = _cropped_queries(
            queries, work / "queries", folder, cameras, conf.query_crop
        )
    start = time.perf_counter()
    todo = Queries(queries, folder, cameras)
    settings = LocalizeConfig(num_db=conf.num_db, progress=False)
    ranking = work / name / f"retrieval.{folder.name}.json"  # reused by a rerun
    results = localize(model, work / "db", todo, matcher, settings, ranking=ranking)
    out["localize_time_s"] = round(time.perf_counter() - start, 1)
    errors, per_query = [], {}
    for r in results:
        e = None
        if r.pose is not None:
            e = _pose_errors(r.pose, gt_images[r.name].cam_from_world(), align)
        errors.append(e)
        per_query[r.name] = {
            **{k: v for k, v in r.to_json().items() if k != "camera"},
            "rotation_error_deg": None if e is None else e[0],
            "position_error_m": None if e is None else e[1],
        }
    out["recall"] = recall_table(errors)
    out["localized"] = sum(e is not None for e in errors)
    out["per_query"] = per_query
    return out


def part_key(conf: BenchConfig, scene: Path, queries: list[str], part: str) -> dict:
    """What one part of a scene's results (`retrieval` or a matcher) is made from:
    the scene's files, its queries, and the options and weights that part uses."""
    fields = ["retrieval"] if part == "retrieval" else ["num_db", "query_crop"]
    backbone = "backbone" in conf.retrieval if part == "retrieval" else part != "sift"
    if backbone:
        fields += ["resize", "scale_search"]
    return result_key(
        benchmark="benchmark_localization",
        part=part,
        scene=files_identity(scene),
        queries=queries,
        options={f: getattr(conf, f) for f in fields},
        weights=weights_identity(conf.weights) if backbone else None,
    )


def bench_scene(conf: BenchConfig, name: str, retrieval_matcher) -> dict:
    """One scene: its queries held out, the retrieval figures and each matcher's
    results, each reused when an earlier run made it from the same files, queries,
    weights and options (`part_key`)."""
    scene, work = conf.data / "strecha" / name, conf.work / name
    names = sorted(p.name for p in (scene / "images").iterdir())
    every, offset = conf.holdout_every, conf.holdout_offset
    queries = [n for i, n in enumerate(names) if i % every == offset]
    db = [n for n in names if n not in queries]
    _link(db, scene / "images", work / "db")
    _link(queries, scene / "images", work / "queries")
    gt = pycolmap.Reconstruction(str(scene / "sparse_gt"))
    logger.info("%s: %d database images, queries %s", name, len(db), queries)
    res: dict = {"queries": queries, "database": db}
    res["retrieval"] = reuse_or_run(
        work / "retrieval.result.json",
        part_key(conf, scene, queries, "retrieval"),
        partial(bench_retrieval, conf, scene, db, queries, retrieval_matcher),
    )
    for m in conf.matchers:
        logger.info("%s: %s", name, m)
        res[m] = reuse_or_run(
            work / f"{m}.result.json",
            part_key(conf, scene, queries, m),
            partial(bench_matcher, m, conf, queries, gt, work),
        )
    return res


def query_errors(scenes: dict, matcher: str) -> list[tuple[float, float] | None]:
    """(rotation deg, position m) of each query of `scenes` that `matcher`
    localized, None for each it did not."""
    errors = []
    for res in scenes.values():
        per_query = res[matcher].get("per_query", {})
        for q in res["queries"]:
            pq = per_query.get(q, {})
            err = pq.get("position_error_m")
            errors.append(None if err is None else (pq["rotation_error_deg"], err))
    return errors


def summary(scenes: dict, matchers: tuple[str, ...]) -> dict:
    """Queries, localized queries and recall of each matcher over `scenes`."""
    out = {}
    for m in matchers:
        errors = query_errors(scenes, m)
        localized = sum(e is not None for e in errors)
        out[m] = {"queries": len(errors), "localized": localized}
        out[m]["recall"] = recall_table(errors)
    return out


def run(conf: BenchConfig) -> dict:
    """The whole benchmark; returns the JSON-ready result, written to
    `conf.output` after each scene too (`finished` false)."""
    report: dict = {"config": {k: str(v) for k, v in asdict(conf).items()}}
    retrieval_matcher = None
    if "backbone" in conf.retrieval:
        try:
            retrieval_matcher = _make_matcher("oamatcher", conf)
        except OAMatcherError as err:
            report["backbone_error"] = str(err)
    report["weights"] = conf.weights or "shipped default"
    report["scenes"] = {}
    for s in conf.scenes:
        report["scenes"][s] = bench_scene(conf, s, retrieval_matcher)
        report["summary"] = summary(report["scenes"], conf.matchers)
        if conf.output is not None:
            write_report(conf.output, report, finished=False)
    report["collection_retrieval"] = bench_collection(conf, retrieval_matcher)
    return report


def crop_fraction(text: str) -> float:
    """An argparse type for --query-crop: a number above 0, up to 1 (no crop)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < value <= 1:  # NaN fails too
        raise argparse.ArgumentTypeError(
            f"must be a fraction above 0 and up to 1 (the whole query), got {text}"
        )
    return value


def config_from(args: argparse.Namespace, base: BenchConfig) -> BenchConfig:
    """`base` with each field that `args` has an option of (lists as tuples)."""
    given = {f.name: getattr(args, f.name) for f in fields(base) if f.name in args}
    lists = {k: tuple(v) for k, v in given.items() if isinstance(v, list)}
    return replace(base, **given | lists)


def main(argv: list[str] | None = None) -> int:
    base = BenchConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=base.data)
    p.add_argument("--scenes", nargs="+", default=list(base.scenes))
    p.add_argument(
        "--matchers",
        nargs="*",
        default=list(base.matchers),
        choices=("oamatcher", "sift"),
        help="none: retrieval only",
    )
    p.add_argument("--weights", default=base.weights, help="None: shipped; 'random'")
    p.add_argument("--resize", type=pixels, default=base.resize)
    p.add_argument("--num-db", type=positive, default=base.num_db)
    p.add_argument(
        "--retrieval", nargs="*", default=list(base.retrieval), choices=RETRIEVAL
    )
    p.add_argument(
        "--query-crop",
        type=crop_fraction,
        default=base.query_crop,
        help="< 1: localize each query's centre cut to this fraction (zoomed views)",
    )
    p.add_argument(
        "--scale-search",
        type=float,
        nargs="+",
        default=list(base.scale_search),
        help="oamatcher's scale search when localizing, e.g. 0.5 0.25",
    )
    p.add_argument("--work", type=Path, default=base.work)
    p.add_argument("--output", type=Path, help="default: results.json in --work")
    args = p.parse_args(argv)
    args.output = args.output or args.work / "results.json"  # one report per --work
    strecha = args.data / "strecha"
    missing = [
        s
        for s in args.scenes
        if not all((strecha / s / d).is_dir() for d in ("images", "sparse_gt"))
    ]
    if missing:  # checked before any scene is reconstructed
        p.error(
            f"no scene {', '.join(missing)} with images/ and sparse_gt/ in {strecha}; "
            "pass --data, the staged data folder, and its Strecha --scenes"
        )
    check_new(args.output, True, "--output")  # before the scenes run
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s] %(message)s")
    conf = config_from(args, base)
    start = time.perf_counter()
    with OutputLock(conf.work, ".benchmark_localization.lock", "--work"):
        report = run(conf)  # one benchmark per --work (its links, its runs)
        report["time_s"] = round(time.perf_counter() - start, 1)
        write_report(args.output, report, finished=True)  # no query's recall: null
    print(to_json(report["summary"]))
    print(f"-> {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_script(main))
