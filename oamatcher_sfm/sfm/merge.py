"""Detector-free keypoints merged across pairs into one keypoint set per image.

A dense matcher returns new keypoints for every pair: the same scene point seen in
image B is found at slightly different sub-pixel positions in pairs (A, B) and
(C, B). COLMAP needs one keypoint list per image so that matches chain into tracks.

Method:
1. the observations of an image, from all its pairs, are clustered: with
   `method="radius"` (default) observations closer than `radius` pixels are joined
   (connected components, no grid, so no point is cut by a cell border); with
   `method="grid"` (hloc's cell quantisation with score voting) they fall into
   cells of `cell_size` pixels and neighbouring cells with close keypoints are
   joined. A cluster's keypoint is the score-weighted mean of its observations;
2. per pair, matches between merged keypoints are made one-to-one by score;
3. tracks (connected components over all pairs) holding two keypoints of one
   image are split (`split_inconsistent`): in such a track each image keeps the
   keypoint with the largest sum of match scores, and the matches between a kept
   and a dropped keypoint are removed, until every track is consistent;
4. tracks are counted: their length distribution and the inconsistent ones.

Radii are in pixels of the matching resolution, multiplied by each image's
stored/matching scale. Observations may carry the local affine map of their
match (`sfm/refine.py`); it is kept with each merged match for track adjustment
(`sfm/tracks.py`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError
from ..io.align import pairs_within

RawPair = tuple[str, str, np.ndarray, np.ndarray, np.ndarray]


METHODS = ("radius", "grid")


@dataclass(frozen=True)
class MergeConfig:
    """method: `radius` or `grid` (see the module docstring); radius: join
    distance of `radius` merging; cell_size: cell of `grid` merging (both in
    pixels of the matching resolution, multiplied by each image's stored/matching
    scale); min_score: raw matches below it are dropped before merging;
    split_inconsistent: split tracks that hold two keypoints of one image."""

    method: str = "radius"
    radius: float = 1.0
    cell_size: float = 2.0
    min_score: float = 0.0
    split_inconsistent: bool = True


@dataclass
class Merged:
    """Merged keypoints and matches, all in the stored frame, OpenCV convention.

    keypoints / scores: `{name: (N, 2) float64 / (N,) float32}` (score = vote sum).
    matches: `{(name0, name1): ((K, 2) int64 indices, (K,) float32 scores)}`.
    affines: `{(name0, name1): (K, 2, 2)}` local affine maps image 0 -> image 1 of
    the kept matches, where the raw pairs carried them.
    """

    keypoints: dict[str, np.ndarray] = field(default_factory=dict)
    scores: dict[str, np.ndarray] = field(default_factory=dict)
    matches: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict
    )
    affines: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)


def _cluster(points: np.ndarray, weights: np.ndarray, cell: float):
    """Assign (M, 2) points to merged keypoints; returns (centres (N, 2), labels)."""
    if len(points) == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    w = np.maximum(weights.astype(np.float64), 1e-6)
    cells = np.floor(points / cell).astype(np.int64)
    uniq, labels = np.unique(cells, axis=0, return_inverse=True)
    labels = labels.reshape(-1)
    centres = _weighted_means(points, w, labels, len(uniq))
    # Join cells whose keypoints are closer than one cell: a point split by a cell
    # border. Looked up among the 8 neighbouring cells through sorted cell keys.
    base = uniq[:, 1].min() - 1
    span = int(uniq[:, 1].max() - base) + 2
    keys = uniq[:, 0] * span + (uniq[:, 1] - base)  # sorted, as uniq is
    edges = []
    for dx, dy in ((0, 1), (1, -1), (1, 0), (1, 1)):
        k = (uniq[:, 0] + dx) * span + (uniq[:, 1] + dy - base)
        pos = np.clip(np.searchsorted(keys, k), 0, len(keys) - 1)
        hit = keys[pos] == k
        near = hit & (np.linalg.norm(centres - centres[pos], axis=1) < cell)
        edges.append(np.stack([np.flatnonzero(near), pos[near]], 1))
    comp = connected_components(len(uniq), np.concatenate(edges))
    _, comp = np.unique(comp, return_inverse=True)
    labels = comp.reshape(-1)[labels]
    return _weighted_means(points, w, labels, int(labels.max()) + 1), labels


def connected_components(n: int, edges: np.ndarray) -> np.ndarray:
    """Smallest node index of the connected component of each of n nodes."""
    label = np.arange(n)
    if len(edges) == 0:
        return label
    while True:  # min-label propagation; converges in about the graph diameter
        low = np.minimum(label[edges[:, 0]], label[edges[:, 1]])
        new = label.copy()
        np.minimum.at(new, edges[:, 0], low)
        np.minimum.at(new, edges[:, 1], low)
        new = new[new]
        if np.array_equal(new, label):
            return label
        label = new


def _weighted_means(points, w, labels, n):
    total = np.bincount(labels, w, minlength=n)
    x = np.bincount(labels, w * points[:, 0], minlength=n) / total
    y = np.bincount(labels, w * points[:, 1], minlength=n) / total
    return np.stack([x, y], 1)


def _one_to_one(i: np.ndarray, j: np.ndarray, s: np.ndarray):
    """Keep, by decreasing score, each index of i and of j at most once; returns
    the kept (i, j, s) and their positions in the input."""
    pos = np.argsort(-s, kind="stable")
    _, first = np.unique(i[pos], return_index=True)
    pos = pos[np.sort(first)]
    pos = pos[np.argsort(-s[pos], kind="stable")]
    _, first = np.unique(j[pos], return_index=True)
    pos = pos[np.sort(first)]
    return i[pos], j[pos], s[pos], pos


def _cluster_radius(points: np.ndarray, weights: np.ndarray, radius: float):
    """Join points closer than `radius` (connected components over the nearest
    neighbours); returns (centres (N, 2), labels (M,))."""
    if len(points) == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    w = np.maximum(weights.astype(np.float64), 1e-6)
    # Dense matchers repeat the same cell centre in every pair: deduplicate first,
    # so that the neighbour search sees distinct positions.
    flat = np.ascontiguousarray(points, np.float64).view(np.complex128).ravel()
    uniq, inverse = np.unique(flat, return_inverse=True)
    uniq = np.stack([uniq.real, uniq.imag], 1)
    inverse = inverse.reshape(-1)
    comp = connected_components(len(uniq), pairs_within(uniq, radius))
    _, comp = np.unique(comp, return_inverse=True)
    labels = comp.reshape(-1)[inverse]
    return _weighted_means(points, w, labels, int(labels.max()) + 1), labels


def merge_matches(
    raw: Iterable[RawPair],
    conf: MergeConfig = MergeConfig(),
    scales: Mapping[str, float] | None = None,
) -> Merged:
    """Merge raw per-pair dense matches into per-image keypoints and index matches.

    `raw` yields `(name0, name1, keypoints0 (M, 2), keypoints1 (M, 2), scores (M,))`
    in the stored frame, optionally followed by the local affine maps (M, 2, 2);
    `scales` gives stored pixels per matching pixel of each image (default 1). The
    result depends only on the pairs and their order.
    """
    if conf.method not in METHODS:
        raise DataError(f"unknown merge method {conf.method!r}; use one of {METHODS}")
    scales = scales or {}
    obs_pts: dict[str, list[np.ndarray]] = {}
    obs_w: dict[str, list[np.ndarray]] = {}
    counts: dict[str, int] = {}
    pairs = []
    for name0, name1, k0, k1, s, *rest in raw:
        keep = s >= conf.min_score
        k0, k1, s = k0[keep], k1[keep], s[keep].astype(np.float32)
        affine = rest[0][keep] if rest else None
        offsets = []
        for name, k in ((name0, k0), (name1, k1)):
            obs_pts.setdefault(name, []).append(np.asarray(k, np.float64))
            obs_w.setdefault(name, []).append(s)
            offsets.append(counts.get(name, 0))
            counts[name] = offsets[-1] + len(k)
        pairs.append((name0, name1, offsets[0], offsets[1], s, affine))
    out = Merged()
    labels = {}
    for name in obs_pts:
        pts, w = np.concatenate(obs_pts[name]), np.concatenate(obs_w[name])
        scale = scales.get(name, 1.0)
        if conf.method == "grid":
            centres, labels[name] = _cluster(pts, w, conf.cell_size * scale)
        else:
            centres, labels[name] = _cluster_radius(pts, w, conf.radius * scale)
        out.keypoints[name] = centres
        out.scores[name] = np.bincount(labels[name], w, minlength=len(centres)).astype(
            np.float32
        )
    for name0, name1, off0, off1, s, affine in pairs:
        i = labels[name0][off0 : off0 + len(s)]
        j = labels[name1][off1 : off1 + len(s)]
        i, j, s1, pos = _one_to_one(i, j, s)
        out.matches[(name0, name1)] = (np.stack([i, j], 1).astype(np.int64), s1)
        if affine is not None:
            out.affines[(name0, name1)] = affine[pos]
    if conf.split_inconsistent:
        split_inconsistent(out)
    return out


def match_graph(merged: Merged):
    """Global node ids of the keypoints: (names, offset per name, image of each
    node, edges (E, 2), edge scores (E,), (pair, row) of each edge)."""
    names = sorted(merged.keypoints)
    offset, start = {}, 0
    for name in names:
        offset[name] = start
        start += len(merged.keypoints[name])
    image_of = np.concatenate(
        [np.full(len(merged.keypoints[n]), k) for k, n in enumerate(names)]
        or [np.zeros(0, np.int64)]
    )
    edges, scores, owner = [], [], []
    for key, (m, s) in merged.matches.items():
        edges.append(np.stack([m[:, 0] + offset[key[0]], m[:, 1] + offset[key[1]]], 1))
        scores.append(np.asarray(s, np.float64))
        owner.append(np.full(len(m), len(owner)))
    if not edges:
        edges, scores, owner = [np.zeros((0, 2), np.int64)], [np.zeros(0)], [[]]
    e = np.concatenate(edges).astype(np.int64)
    return names, offset, image_of, e, np.concatenate(scores), np.concatenate(owner)


def split_inconsistent(merged: Merged, max_rounds: int = 5) -> int:
    """Split, in place, the tracks holding two keypoints of one image; returns the
    number of matches removed (see step 3 of the module docstring)."""
    names, _, image_of, e, s, owner = match_graph(merged)
    n = len(image_of)
    alive = np.ones(len(e), bool)
    for _ in range(max_rounds):
        label = connected_components(n, e[alive])
        key = label * len(names) + image_of
        _, inv, count = np.unique(key, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        clash = count[inv] > 1
        if not clash.any():
            break
        strength = np.bincount(e[alive].ravel(), np.repeat(s[alive], 2), minlength=n)
        # In each clashing (track, image), keep the strongest keypoint.
        order = np.lexsort((-strength, inv))
        first = np.zeros(n, bool)
        first[order[np.r_[True, inv[order][1:] != inv[order][:-1]]]] = True
        dropped = clash & ~first
        cut = dropped[e[:, 0]] != dropped[e[:, 1]]
        alive &= ~cut
    else:
        alive &= ~_clashing_nodes(e, alive, image_of, len(names))[e].any(1)
    removed = int((~alive).sum())
    keys = list(merged.matches)
    for k, key in enumerate(keys):
        keep = alive[owner == k]
        m, sc = merged.matches[key]
        merged.matches[key] = (m[keep], sc[keep])
        if key in merged.affines:
            merged.affines[key] = merged.affines[key][keep]
    return removed


def _clashing_nodes(e, alive, image_of, num_images) -> np.ndarray:
    """Nodes in a track that holds another keypoint of their image."""
    label = connected_components(len(image_of), e[alive])
    _, inv, count = np.unique(
        label * num_images + image_of, return_inverse=True, return_counts=True
    )
    return count[inv.reshape(-1)] > 1


def track_statistics(merged: Merged) -> dict:
    """Tracks as connected components of the match graph over all pairs.

    Returns `num_tracks`, `mean_length`, `histogram` ({length: count}, length = the
    number of images in the track) and `inconsistent` (tracks holding two keypoints
    of one image, which COLMAP has to split).
    """
    _, _, image_of, e, _, _ = match_graph(merged)
    start = len(image_of)
    if not len(e):
        return {"num_tracks": 0, "mean_length": 0.0, "histogram": {}, "inconsistent": 0}
    label = connected_components(start, e)
    in_track = np.zeros(start, bool)
    in_track[e.ravel()] = True
    comp, size = np.unique(label[in_track], return_counts=True)
    pairs_ci = np.unique(np.stack([label[in_track], image_of[in_track]], 1), axis=0)
    comp_img, n_images = np.unique(pairs_ci[:, 0], return_counts=True)
    lengths, hist = np.unique(n_images, return_counts=True)
    return {
        "num_tracks": int(len(comp)),
        "mean_length": float(n_images.mean()),
        "histogram": {int(k): int(v) for k, v in zip(lengths, hist, strict=True)},
        "inconsistent": int(np.sum(size > n_images)),
    }
