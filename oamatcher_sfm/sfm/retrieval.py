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
`benchmark_localization.py` measures the three against ground-truth overlap on
the Strecha scenes; the default is the best of that measurement (`vocab_tree`).
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import DataError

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
    max_ranked: int = 1000  # beyond this many images only the top set is ranked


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
) -> np.ndarray:
    """(N, D) descriptors of the images; `describe` defaults to GIST."""
    from tqdm import tqdm

    describe = describe or gist_descriptor
    out = [
        describe(_load(images.root, n, conf.resize_max))
        for n in tqdm(images.names, desc="global descriptors", disable=not progress)
    ]
    return np.stack(out).astype(np.float32)


def rank_by_descriptors(
    db_desc: np.ndarray,
    db_names: Sequence[str],
    q_desc: np.ndarray,
    q_names: Sequence[str],
    exclude_self: bool = True,
) -> Ranking:
    """Rank database images by cosine similarity after centring on the db mean.

    Centring removes what every image of the collection shares (sky, the same
    facade colour), which otherwise dominates small, homogeneous collections.
    With `exclude_self` (queries are database images) a query never retrieves
    the image of its own name.
    """
    mean = db_desc.mean(axis=0, keepdims=True)

    def norm(x: np.ndarray) -> np.ndarray:
        x = x - mean
        return x / (np.linalg.norm(x, axis=1, keepdims=True) + 1e-12)

    sim = norm(q_desc) @ norm(db_desc).T
    ranking = {}
    for qi, q in enumerate(q_names):
        order = np.argsort(-sim[qi], kind="stable")
        ranking[q] = [
            db_names[j] for j in order if not (exclude_self and db_names[j] == q)
        ]
    return ranking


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


def _training_set(descriptors: np.ndarray) -> np.ndarray:
    """The database descriptors the vocabulary is trained on: all of them up to
    `VOCAB_TRAINING` (about 250 images of 2048 features), else a seeded random
    subset of that size, so that a large collection's k-means keeps to a few
    hundred MB and minutes; every descriptor is still indexed."""
    if len(descriptors) <= VOCAB_TRAINING:
        return descriptors
    rows = np.random.default_rng(0).choice(len(descriptors), VOCAB_TRAINING, False)
    return descriptors[np.sort(rows)]


def _build_vocab_tree(descriptors: np.ndarray, conf: RetrievalConfig, path: Path):
    import pycolmap

    # faiss asks for >= 39 training descriptors per word, but that few words rank
    # poorly on small collections (Strecha fountain, 7 database images, 4
    # queries: angle<20 recall@1 0.25 with n/39 words, 1.0 with n/10), and too
    # many hurt with distractors (29 images: mAP 0.85 with 4096 words, 0.98
    # with 2048); see `benchmark_localization.py`.
    per_word = conf.descriptors_per_word
    words = int(max(16, min(conf.num_visual_words, len(descriptors) // per_word)))
    index = pycolmap.VisualIndex.create(128, 64)
    opts = pycolmap.VisualIndex.BuildOptions()
    opts.num_visual_words = words
    opts.num_iterations = conf.num_iterations
    opts.num_rounds = 1
    opts.num_threads = 2
    data = pycolmap.FeatureDescriptorsFloat(
        pycolmap.FeatureExtractorType.SIFT, descriptors.astype(np.float32)
    )
    index.build(opts, data)
    index.write(str(path))
    return words


def rank_vocab_tree(
    db: ImageSet,
    queries: ImageSet | None = None,
    conf: RetrievalConfig = RetrievalConfig(),
    progress: bool = False,
) -> Ranking:
    """Rank the `db` images for each query (default: each of them) with a
    vocabulary tree built on the database.

    The tree is trained on the database images' SIFT descriptors only, so it is
    valid for queries that were never seen. COLMAP returns its top set unordered
    unless it returns every image, so up to `conf.max_ranked` images the full
    ranking is requested; beyond it each query gets an unordered top-100 set.
    """
    from tqdm import tqdm

    self_query = queries is None
    q_names = list(db.names if queries is None else queries.names)
    sets = [("db", db, "retrieval: database")]
    if queries is not None:
        sets.append(("q", queries, "retrieval: queries"))
    with quiet_colmap():
        extract = _sift_extractor(conf.max_features)
        feats = {  # one image in memory at a time: only its features are kept
            (kind, n): extract(_load(images.root, n, conf.resize_max))
            for kind, images, desc in sets
            for n in tqdm(images.names, desc=desc, disable=not progress)
        }
        pairs, words, num_desc = _query_tree(feats, conf, self_query)
    logger.debug("vocabulary tree with %d words on %d descriptors", words, num_desc)
    kind = "db" if self_query else "q"
    ranking: Ranking = {q: [] for q in q_names}
    for (qkind, q), (dkind, d) in pairs:
        if qkind != kind or dkind != "db" or (self_query and d == q):
            continue
        if d not in ranking[q]:
            ranking[q].append(d)
    return ranking


def _query_tree(feats: dict, conf: RetrievalConfig, self_query: bool):
    """Build the tree on the database features, index all, query; key pairs out."""
    import pycolmap

    db_keys = [key for key in feats if key[0] == "db"]
    with tempfile.TemporaryDirectory(prefix="oamatcher_vt_") as tmp:
        tmp = Path(tmp)
        db_desc = np.concatenate([feats[key][1].data for key in db_keys])  # uint8
        words = _build_vocab_tree(_training_set(db_desc), conf, tmp / "tree.bin")
        db = pycolmap.Database.open(str(tmp / "retrieval.db"))
        try:
            camera = pycolmap.Camera.create_from_model_id(
                0, pycolmap.CameraModelId.PINHOLE, 1.0, 1, 1
            )
            cam_id = db.write_camera(camera)
            ids: dict[int, tuple[str, str]] = {}
            for key, (kps, desc) in feats.items():
                name = f"{key[0]}:{key[1]}"
                image_id = db.write_image(pycolmap.Image(name=name, camera_id=cam_id))
                kp = np.array([[k.x, k.y, k.a11, k.a12, k.a21, k.a22] for k in kps])
                db.write_keypoints(image_id, kp.reshape(-1, 6).astype(np.float32))
                db.write_descriptors(image_id, desc)
                ids[image_id] = key
            total = len(ids)
            opts = pycolmap.VocabTreePairingOptions()
            opts.vocab_tree_path = str(tmp / "tree.bin")
            opts.num_images = total if total <= conf.max_ranked else 100
            opts.num_threads = 2
            kind = "db" if self_query else "q"
            qids = [i for i, key in ids.items() if key[0] == kind]
            gen = pycolmap.VocabTreePairGenerator(opts, db, qids)
            pairs = gen.all_pairs()
        finally:
            db.close()
    return [(ids[a], ids[b]) for a, b in pairs], words, len(db_desc)


# ---- one entry point -----------------------------------------------------------------


def rank_images(
    db: ImageSet,
    queries: ImageSet | None = None,
    conf: RetrievalConfig = RetrievalConfig(),
    matcher: object | None = None,
    progress: bool = False,
) -> Ranking:
    """For each query (default: each database image) the database names, best first.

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

    db_desc = global_descriptors(db, conf, describe, progress)
    if queries is None:
        return rank_by_descriptors(db_desc, db.names, db_desc, db.names)
    q_desc = global_descriptors(queries, conf, describe)
    return rank_by_descriptors(
        db_desc, db.names, q_desc, queries.names, exclude_self=False
    )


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
