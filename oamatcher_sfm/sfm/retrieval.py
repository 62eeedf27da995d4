"""Image retrieval without downloaded weights: rank database images for each query.

Three descriptors, all computed offline on CPU from the collection itself:

- ``vocab_tree``: pycolmap's `VisualIndex` (a vocabulary tree with Hamming
  embedding) trained on the SIFT descriptors of the database images, queried
  through COLMAP's `VocabTreePairGenerator`. It only ranks, it gives no scores.
- ``gist``: a handcrafted global descriptor (gradient-orientation histograms on a
  4x4 and a 2x2 grid plus a coarse colour layout of a thumbnail).
- ``backbone``: GeM-pooled coarse features of the OAMatcher backbone
  (`Matcher.extract`); only as good as the weights it is given.

Global descriptors are centred on the database mean and compared by cosine.
A ranking holds as many images as its reader asks for (`RetrievalConfig.depth`),
so neither method holds a collection's square; the vocabulary is seeded, so a
rerun ranks the same.
`benchmark_localization.py` measures the three against ground-truth overlap on
the Strecha scenes; the default is the best of that measurement (`vocab_tree`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import tempfile
from collections.abc import Callable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import DataError, ImageError
from ..io.stderr import without_stderr_lines

logger = logging.getLogger(__name__)

METHODS = ("vocab_tree", "gist", "backbone")
Ranking = dict[str, list[str]]  # query name -> database names, best first


@dataclass(frozen=True)
class RetrievalConfig:
    """How images are described and ranked."""

    method: str = "vocab_tree"  # one of METHODS
    resize_max: int = 1024  # longer image side the descriptors are computed at
    max_features: int = 2048  # SIFT features per image (vocab_tree)
    # words = min(num_visual_words, descriptors / descriptors_per_word); measured
    # on Strecha + Sacre-Coeur (29 images); raise it for thousands of images.
    num_visual_words: int = 2048
    descriptors_per_word: int = 10
    num_iterations: int = 10  # k-means iterations of the vocabulary
    # database images each query's ranking holds, best first (None: all of them,
    # a collection's square); the pair and localization steps set how deep they read
    depth: int | None = None


@dataclass(frozen=True)
class ImageSet:
    """Images by name (relative paths with `/`) under a root folder."""

    root: Path
    names: Sequence[str]


# ---- image loading -------------------------------------------------------------------


def _load(root: Path, name: str, resize_max: int) -> np.ndarray:
    from ..io.images import read_image, resize_max_side

    image, _ = resize_max_side(read_image(Path(root) / name), resize_max)
    return image


def _readable(images: ImageSet, conf: RetrievalConfig, desc: str, progress: bool):
    """`(name, image)` for each image of the set that can be read, at the
    descriptor size; the others are skipped with a warning (they retrieve, and
    are retrieved by, nothing)."""
    from tqdm import tqdm

    for name in tqdm(images.names, desc=desc, disable=not progress):
        try:
            yield name, _load(images.root, name, conf.resize_max)
        except ImageError as err:
            logger.warning("retrieval skips %s: %s", name, err)


# ---- handcrafted global descriptor ---------------------------------------------------


def gist_descriptor(image: np.ndarray) -> np.ndarray:
    """A handcrafted global descriptor of an (H, W, 3) uint8 RGB image, (D,) float32.

    Gradient-orientation histograms (8 unsigned bins, magnitude-weighted) on a 4x4
    and a 2x2 grid of a 160x120 grey thumbnail, plus the 4x4 mean colour in Lab;
    square-rooted and L2-normalised, so it is a Hellinger-style similarity.
    """
    small = cv2.resize(image, (160, 120), interpolation=cv2.INTER_AREA)
    gray = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    ang = np.mod(np.arctan2(gy, gx), np.pi)
    bins = np.minimum((ang / np.pi * 8).astype(int), 7)
    parts = []
    for grid in (4, 2):
        hs, ws = 120 // grid, 160 // grid
        for i in range(grid):
            for j in range(grid):
                sl = np.s_[i * hs : (i + 1) * hs, j * ws : (j + 1) * ws]
                hist = np.bincount(bins[sl].ravel(), mag[sl].ravel(), minlength=8)
                parts.append(hist / (hist.sum() + 1e-6))
    lab = cv2.cvtColor(small, cv2.COLOR_RGB2LAB).astype(np.float32) / 255.0
    colour = cv2.resize(lab, (4, 4), interpolation=cv2.INTER_AREA).ravel()
    desc = np.sqrt(np.concatenate(parts + [0.5 * colour]))
    return (desc / (np.linalg.norm(desc) + 1e-12)).astype(np.float32)


# ---- backbone descriptor -------------------------------------------------------------


def backbone_descriptor(features: Mapping[str, Any], p: float = 3.0) -> np.ndarray:
    """GeM-pool (power `p`) backbone features into one L2-normalised (2C,) vector.

    `features` is what `Matcher.extract` returns: `coarse` (1, h, w, C) 1/8
    features and `mask` (1, h, w), True on the cells of the image (not padding).
    """
    if not isinstance(features, Mapping) or "coarse" not in features:
        keys = sorted(features) if isinstance(features, Mapping) else type(features)
        raise DataError(
            f"backbone features have keys {keys}; expected Matcher.extract's "
            "`coarse` (1, h, w, C) and `mask`"
        )

    def numpy(x: Any) -> np.ndarray:
        return x.detach().float().cpu().numpy() if hasattr(x, "detach") else x

    coarse = np.asarray(numpy(features["coarse"]), np.float64)
    cells = coarse.reshape(-1, coarse.shape[-1])  # (h*w, C)
    if features.get("mask") is not None:
        cells = cells[np.asarray(numpy(features["mask"]), bool).reshape(-1)]
    # Activations can be negative (no final ReLU): GeM on |x| keeps the
    # magnitude statistics, the signed mean the rest.
    gem = np.mean(np.abs(cells) ** p, axis=0) ** (1.0 / p)
    desc = np.concatenate([gem, cells.mean(axis=0)])
    return (desc / (np.linalg.norm(desc) + 1e-12)).astype(np.float32)


def global_descriptors(
    images: ImageSet,
    conf: RetrievalConfig,
    describe: Callable[[np.ndarray], np.ndarray] | None = None,
    progress: bool = False,
) -> tuple[np.ndarray, list[str]]:
    """(N, D) descriptors of the N readable images, and their names; `describe`
    defaults to GIST."""
    describe = describe or gist_descriptor
    names, out = [], []
    for name, image in _readable(images, conf, "global descriptors", progress):
        names.append(name)
        out.append(describe(image))
    if not out:
        return np.zeros((0, 0), np.float32), names
    return np.stack(out).astype(np.float32), names


def rank_by_descriptors(  # noqa: PLR0913 (two named sets, and how deep)
    db_desc: np.ndarray,
    db_names: Sequence[str],
    q_desc: np.ndarray,
    q_names: Sequence[str],
    exclude_self: bool = True,
    depth: int | None = None,
) -> Ranking:
    """Rank database images by cosine similarity after centring on the db mean.

    Centring removes what every image of the collection shares (sky, the same
    facade colour), which otherwise dominates small, homogeneous collections.
    With `exclude_self` (queries are database images) a query never retrieves
    the image of its own name. Each ranking holds the best `depth` images (all
    when None), ties in database order; the similarities are taken a block of
    queries at a time, so with a `depth` memory grows with the database, not
    its square.
    """
    mean = db_desc.mean(axis=0, keepdims=True)

    def norm(x: np.ndarray) -> np.ndarray:
        x = x - mean
        return x / (np.linalg.norm(x, axis=1, keepdims=True) + 1e-12)

    db_unit = norm(db_desc).astype(np.float32)
    own = {n: j for j, n in enumerate(db_names)} if exclude_self else {}
    keep = len(db_names) if depth is None else min(depth, len(db_names))
    ranking = {}
    for start in range(0, len(q_names), RANK_BLOCK):
        block = q_names[start : start + RANK_BLOCK]
        sim = norm(q_desc[start : start + len(block)]).astype(np.float32) @ db_unit.T
        for row, q in zip(sim, block, strict=True):
            self_j = own.get(q, -1)
            if self_j >= 0:
                row[self_j] = -np.inf
            order = _best_first(row, keep)
            ranking[q] = [db_names[j] for j in order[order != self_j].tolist()]
    return ranking


RANK_BLOCK = 256  # query rows whose similarities are held at once


def _best_first(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the `k` highest scores, best first, ties by index: the head of
    a stable descending sort, without sorting the whole row."""
    if k <= 0:
        return np.zeros(0, np.int64)
    if k >= len(scores):
        return np.argsort(-scores, kind="stable")
    kth = np.partition(scores, len(scores) - k)[len(scores) - k]
    candidates = np.flatnonzero(scores >= kth)  # every tie of the k-th score
    order = np.argsort(-scores[candidates], kind="stable")
    return candidates[order[:k]]


# ---- vocabulary tree (pycolmap) ------------------------------------------------------


@contextmanager
def quiet_colmap(level: int = 1):
    """Raise COLMAP's glog threshold (1 = warnings) inside the block, then restore.

    The pair generator logs one INFO line per image; our own progress bars and
    log say the same once.
    """
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(old, level)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _sift_extractor(max_features: int) -> Callable[[np.ndarray], tuple]:
    """RGB image -> pycolmap SIFT (keypoints, descriptors)."""
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = max_features
    opts.num_threads = 1
    extractor = pycolmap.FeatureExtractor.create(opts)

    def extract(image: np.ndarray) -> tuple:
        gray = np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
        return extractor.extract_from_uint8_array(gray)

    return extract


VOCAB_TRAINING = 500_000  # descriptors the vocabulary is trained on, at most


def _training_rows(total: int) -> np.ndarray | None:
    """Which of the database's `total` descriptors (in image order) the vocabulary
    is trained on: all of them (None) up to `VOCAB_TRAINING`, about 250 images
    of 2048 features, else a seeded random subset of that size, so that a large
    collection's k-means keeps to a few hundred MB and minutes; every
    descriptor is still indexed."""
    if total <= VOCAB_TRAINING:
        return None
    return np.sort(np.random.default_rng(0).choice(total, VOCAB_TRAINING, False))


def _training_set(database: Any, counts: Mapping[int, int]) -> np.ndarray:
    """The training descriptors (`_training_rows`), read back from `database`
    image by image; `counts` gives each database image's descriptors, in order."""
    rows = _training_rows(sum(counts.values()))
    parts, start = [], 0
    for image_id, n in counts.items():
        if rows is None:
            take = slice(None)
        else:
            lo, hi = np.searchsorted(rows, [start, start + n])
            take = rows[lo:hi] - start
        start += n
        if n and (rows is None or len(take)):
            parts.append(database.read_descriptors(image_id).data[take])
    return np.concatenate(parts) if parts else np.zeros((0, 128), np.uint8)


MIN_WORDS = 16  # the smallest vocabulary; faiss needs a descriptor per word
FAISS_WARNINGS = ("WARNING clustering",)  # faiss k-means: "... please provide at least"


def _build_vocab_tree(descriptors: np.ndarray, conf: RetrievalConfig, path: Path):
    import pycolmap

    # faiss asks for >= 39 training descriptors per word, but that few words rank
    # poorly on small collections (Strecha fountain, 7 database images, 4
    # queries: angle<20 recall@1 0.25 with n/39 words, 1.0 with n/10), and too
    # many hurt with distractors (29 images: mAP 0.85 with 4096 words, 0.98
    # with 2048); see `benchmark_localization.py`.
    per_word = conf.descriptors_per_word
    words = int(
        max(MIN_WORDS, min(conf.num_visual_words, len(descriptors) // per_word))
    )
    # The vocabulary's k-means draws from COLMAP's process-wide generator (it
    # has no seed option): seeded, and on one thread (on two, its sums change
    # with the threads' timing, and so the words), a rerun ranks, and so
    # pairs, the same.
    pycolmap.set_random_seed(0)
    index = pycolmap.VisualIndex.create(128, 64)
    opts = pycolmap.VisualIndex.BuildOptions()
    opts.num_visual_words = words
    opts.num_iterations = conf.num_iterations
    opts.num_rounds = 1
    opts.num_threads = 1
    data = pycolmap.FeatureDescriptorsFloat(
        pycolmap.FeatureExtractorType.SIFT, descriptors.astype(np.float32)
    )
    # faiss warns on fd 2 when k-means has fewer than 39 descriptors a word,
    # which `per_word` allows on purpose; users read the lines as errors.
    without_stderr_lines(lambda: index.build(opts, data), FAISS_WARNINGS)
    index.write(str(path))
    return words


def rank_vocab_tree(
    db: ImageSet,
    queries: ImageSet | None = None,
    conf: RetrievalConfig = RetrievalConfig(),
    progress: bool = False,
) -> Ranking:
    """Rank the `db` images for each query (default: each of them) with a
    vocabulary tree built on the database; each ranking holds the best
    `conf.depth` database images (all when None).

    The tree is trained on the database images' SIFT descriptors only, so it is
    valid for queries that were never seen. Each image's features go to a
    scratch COLMAP database as soon as they are extracted, so memory does not
    grow with the collection; COLMAP scores every indexed image and returns
    the best `num_images` in order of score.
    """
    import pycolmap

    self_query = queries is None
    sets = [("db", db, "retrieval: database")]
    if queries is not None:
        sets.append(("q", queries, "retrieval: queries"))
    kind, depth = ("db" if self_query else "q"), conf.depth
    with quiet_colmap(), tempfile.TemporaryDirectory(prefix="oamatcher_vt_") as tmp:
        database = pycolmap.Database.open(str(Path(tmp) / "retrieval.db"))
        try:
            ids = _write_features(database, sets, conf, progress)
            counts = {
                i: database.num_descriptors_for_image(i)
                for i, key in ids.items()
                if key[0] == "db"
            }
            if not counts:
                raise DataError(f"no readable database images under {db.root}")
            training = _training_set(database, counts)
            if len(training) < MIN_WORDS:  # faiss cannot cluster them into words
                raise DataError(
                    f"the database images under {db.root} hold {len(training)} "
                    "SIFT features, too few for a vocabulary tree (blank or "
                    "featureless photos?); use --retrieval gist or backbone"
                )
            tree = Path(tmp) / "tree.bin"
            words = _build_vocab_tree(training, conf, tree)
            # Query images are indexed too and may take places in a query's
            # list; `depth` database images survive the filter below.
            num_images = len(ids)
            if depth is not None:
                extra = 1 if self_query else len(ids) - len(counts)
                num_images = min(num_images, depth + extra)
            qids = [i for i, key in ids.items() if key[0] == kind]
            pairs = _query_tree(database, tree, num_images, qids)
        finally:
            database.close()
    logger.debug(
        "vocabulary tree with %d words on %d descriptors", words, len(training)
    )
    ranking: dict[str, dict[str, None]] = {n: {} for n in sets[-1][1].names}
    for a, b in pairs:
        (qkind, q), (dkind, d) = ids[a], ids[b]
        if qkind == kind and dkind == "db" and not (self_query and d == q):
            ranking[q][d] = None  # an ordered set: the first place counts
    return {q: list(r)[:depth] for q, r in ranking.items()}


def _write_features(database: Any, sets: list, conf: RetrievalConfig, progress: bool):
    """Extract each readable image's SIFT features into `database`; image id ->
    (kind, name)."""
    import pycolmap

    camera = pycolmap.Camera.create_from_model_id(
        0, pycolmap.CameraModelId.PINHOLE, 1.0, 1, 1
    )
    cam_id = database.write_camera(camera)
    extract = _sift_extractor(conf.max_features)
    ids: dict[int, tuple[str, str]] = {}
    for kind, images, desc in sets:
        for n, image in _readable(images, conf, desc, progress):
            kps, descriptors = extract(image)
            image = pycolmap.Image(name=f"{kind}:{n}", camera_id=cam_id)
            image_id = database.write_image(image)
            kp = np.array([[k.x, k.y, k.a11, k.a12, k.a21, k.a22] for k in kps])
            database.write_keypoints(image_id, kp.reshape(-1, 6).astype(np.float32))
            database.write_descriptors(image_id, descriptors)
            ids[image_id] = (kind, n)
    return ids


def _query_tree(database: Any, tree: Path, num_images: int, qids: list[int]) -> list:
    """COLMAP's vocabulary-tree pairs of the query ids, best first per query.

    On one thread: on two, images of near-equal scores swap places from one
    run to the next."""
    import pycolmap

    opts = pycolmap.VocabTreePairingOptions()
    opts.vocab_tree_path = str(tree)
    opts.num_images = num_images
    opts.num_threads = 1
    return pycolmap.VocabTreePairGenerator(opts, database, qids).all_pairs()


# ---- one entry point -----------------------------------------------------------------


def rank_images(
    db: ImageSet,
    queries: ImageSet | None = None,
    conf: RetrievalConfig = RetrievalConfig(),
    matcher: object | None = None,
    progress: bool = False,
) -> Ranking:
    """For each query (default: each database image) the database names, best first:
    the best `conf.depth` of them, or all when None (a collection's square:
    callers say how deep they read).

    `matcher` (with `.extract(image)`) is needed for ``method="backbone"`` only.

    Raises:
        DataError: unknown method, no database images, or backbone without matcher.
    """
    if conf.method not in METHODS:
        raise DataError(
            f"unknown retrieval method {conf.method!r}; use one of {METHODS}"
        )
    if not db.names:
        raise DataError(f"no database images to retrieve from under {db.root}")
    if conf.method == "vocab_tree":
        return rank_vocab_tree(db, queries, conf, progress)
    describe = None
    if conf.method == "backbone":
        if matcher is None:
            raise DataError("retrieval method 'backbone' needs a Matcher")

        def describe(image: np.ndarray) -> np.ndarray:
            return backbone_descriptor(matcher.extract(image))

    db_desc, db_names = global_descriptors(db, conf, describe, progress)
    if not db_names:
        raise DataError(f"no readable database images under {db.root}")
    if queries is None:
        ranking = rank_by_descriptors(
            db_desc, db_names, db_desc, db_names, depth=conf.depth
        )
    else:
        q_desc, q_names = global_descriptors(queries, conf, describe)
        ranking = rank_by_descriptors(
            db_desc, db_names, q_desc, q_names, exclude_self=False, depth=conf.depth
        )
    asked = db if queries is None else queries
    return {q: ranking.get(q, []) for q in asked.names}


RANKING_FORMAT = 1  # of the files `stored_ranking` writes


def stored_ranking(  # noqa: PLR0913 (rank_images' arguments, and where it is kept)
    path: Path,
    db: ImageSet,
    queries: ImageSet | None = None,
    conf: RetrievalConfig = RetrievalConfig(),
    matcher: object | None = None,
    progress: bool = False,
) -> Ranking:
    """`rank_images`, kept in the JSON file at `path` with the key of what it
    ranked (`ranking_key`): a rerun of the same images and options reads it
    back; another key, or a file that does not read (cut short), is ranked
    again and replaces it whole (`io/lists.write_text`)."""
    from ..io.lists import write_text

    key = ranking_key(db, queries, conf, matcher)
    try:
        stored = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        stored = None
    if isinstance(stored, dict) and stored.get("key") == key:
        logger.info("retrieval: the ranking stored in %s is reused", path)
        return {q: list(r) for q, r in stored["ranking"].items()}
    ranking = rank_images(db, queries, conf, matcher, progress)
    write_text(Path(path), json.dumps({"key": key, "ranking": ranking}) + "\n")
    return ranking


def ranking_key(
    db: ImageSet,
    queries: ImageSet | None,
    conf: RetrievalConfig,
    matcher: object | None = None,
) -> str:
    """sha256 of what a ranking depends on: the names and file contents of the
    database images and of the queries (each query's place depends on the
    others too, which the vocabulary tree indexes), the options, and for
    ``backbone`` the matcher's signature."""
    from ..io.images import file_digest

    def contents(images: ImageSet | None) -> list | None:
        if images is None:
            return None
        out = []
        for name in images.names:
            try:
                out.append([name, file_digest(Path(images.root) / name)])
            except OSError:
                out.append([name, None])  # skipped by the ranking, as it is now
        return out

    signature = getattr(matcher, "signature", None)
    identity = {
        "format": RANKING_FORMAT,
        "db": contents(db),
        "queries": contents(queries),
        "conf": asdict(conf),
        "matcher": signature() if conf.method == "backbone" and signature else None,
    }
    text = json.dumps(identity, sort_keys=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def recall_at_k(
    ranking: Mapping[str, Sequence[str]],
    relevant: Mapping[str, set[str]],
    ks: Sequence[int] = (1, 3, 5),
) -> dict[str, float]:
    """Mean over queries of |top-k ∩ relevant| / min(k, |relevant|), and mAP.

    Queries without any relevant image are left out (they cannot be scored).
    """
    scored = [q for q in ranking if relevant.get(q)]
    out: dict[str, float] = {"num_queries": float(len(scored))}
    for k in ks:
        vals = [
            len(set(ranking[q][:k]) & relevant[q]) / min(k, len(relevant[q]))
            for q in scored
        ]
        out[f"recall@{k}"] = float(np.mean(vals)) if vals else float("nan")
    aps = []
    for q in scored:
        hits, precisions = 0, []
        for rank, name in enumerate(ranking[q], 1):
            if name in relevant[q]:
                hits += 1
                precisions.append(hits / rank)
        aps.append(sum(precisions) / len(relevant[q]))
    out["mAP"] = float(np.mean(aps)) if aps else float("nan")
    return out
