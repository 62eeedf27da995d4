"""Detector-free keypoints merged across pairs into one keypoint set per image.

A dense matcher returns new keypoints for every pair: the same scene point seen in
image B is found at slightly different sub-pixel positions in pairs (A, B) and
(C, B). COLMAP needs one keypoint list per image so that matches chain into tracks.

Method (hloc's cell quantisation with score voting is the floor):
1. every observation of an image, from all its pairs, falls into a cell of
   `cell_size` pixels; each cell's keypoint is the score-weighted mean of its
   observations, so sub-pixel positions survive;
2. neighbouring cells whose keypoints are closer than `cell_size` are joined (a
   point split by a cell border) and their keypoint recomputed from all the
   observations;
3. per pair, matches between merged keypoints are made one-to-one by score;
4. tracks (connected components over all pairs) are counted: their length
   distribution and the inconsistent ones (two keypoints of one image in a track).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

RawPair = tuple[str, str, np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class MergeConfig:
    """cell_size: merge radius in pixels of the matching resolution (multiplied by
    each image's stored/matching scale); min_score: raw matches below it are
    dropped before merging."""

    cell_size: float = 2.0
    min_score: float = 0.0


@dataclass
class Merged:
    """Merged keypoints and matches, all in the stored frame, OpenCV convention.

    keypoints / scores: `{name: (N, 2) float64 / (N,) float32}` (score = vote sum).
    matches: `{(name0, name1): ((K, 2) int64 indices, (K,) float32 scores)}`.
    """

    keypoints: dict[str, np.ndarray] = field(default_factory=dict)
    scores: dict[str, np.ndarray] = field(default_factory=dict)
    matches: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict
    )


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
    comp = _components(len(uniq), np.concatenate(edges))
    _, comp = np.unique(comp, return_inverse=True)
    labels = comp.reshape(-1)[labels]
    return _weighted_means(points, w, labels, int(labels.max()) + 1), labels


def _components(n: int, edges: np.ndarray) -> np.ndarray:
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
    """Keep, by decreasing score, each index of i and of j at most once."""
    order = np.argsort(-s, kind="stable")
    i, j, s = i[order], j[order], s[order]
    _, first = np.unique(i, return_index=True)
    keep = np.zeros(len(i), bool)
    keep[first] = True
    i, j, s = i[keep], j[keep], s[keep]
    order = np.argsort(-s, kind="stable")
    i, j, s = i[order], j[order], s[order]
    _, first = np.unique(j, return_index=True)
    first = np.sort(first)
    return i[first], j[first], s[first]


def merge_matches(
    raw: Iterable[RawPair],
    conf: MergeConfig = MergeConfig(),
    scales: Mapping[str, float] | None = None,
) -> Merged:
    """Merge raw per-pair dense matches into per-image keypoints and index matches.

    `raw` yields `(name0, name1, keypoints0 (M, 2), keypoints1 (M, 2), scores (M,))`
    in the stored frame; `scales` gives stored pixels per matching pixel of each
    image (default 1). The result depends only on the pairs and their order.
    """
    scales = scales or {}
    obs_pts: dict[str, list[np.ndarray]] = {}
    obs_w: dict[str, list[np.ndarray]] = {}
    counts: dict[str, int] = {}
    pairs = []
    for name0, name1, k0, k1, s in raw:
        keep = s >= conf.min_score
        k0, k1, s = k0[keep], k1[keep], s[keep].astype(np.float32)
        offsets = []
        for name, k in ((name0, k0), (name1, k1)):
            obs_pts.setdefault(name, []).append(np.asarray(k, np.float64))
            obs_w.setdefault(name, []).append(s)
            offsets.append(counts.get(name, 0))
            counts[name] = offsets[-1] + len(k)
        pairs.append((name0, name1, offsets[0], offsets[1], s))
    out = Merged()
    labels = {}
    for name in obs_pts:
        pts, w = np.concatenate(obs_pts[name]), np.concatenate(obs_w[name])
        cell = conf.cell_size * scales.get(name, 1.0)
        centres, labels[name] = _cluster(pts, w, cell)
        out.keypoints[name] = centres
        out.scores[name] = np.bincount(labels[name], w, minlength=len(centres)).astype(
            np.float32
        )
    for name0, name1, off0, off1, s in pairs:
        i = labels[name0][off0 : off0 + len(s)]
        j = labels[name1][off1 : off1 + len(s)]
        i, j, s1 = _one_to_one(i, j, s)
        out.matches[(name0, name1)] = (np.stack([i, j], 1).astype(np.int64), s1)
    return out


def track_statistics(merged: Merged) -> dict:
    """Tracks as connected components of the match graph over all pairs.

    Returns `num_tracks`, `mean_length`, `histogram` ({length: count}, length = the
    number of images in the track) and `inconsistent` (tracks holding two keypoints
    of one image, which COLMAP has to split).
    """
    names = sorted(merged.keypoints)
    offset, start = {}, 0
    for name in names:
        offset[name] = start
        start += len(merged.keypoints[name])
    image_of = np.concatenate(
        [np.full(len(merged.keypoints[n]), k) for k, n in enumerate(names)]
        or [np.zeros(0, np.int64)]
    )
    edges = [
        np.stack([m[:, 0] + offset[a], m[:, 1] + offset[b]], 1)
        for (a, b), (m, _) in merged.matches.items()
        if len(m)
    ]
    if not edges:
        return {"num_tracks": 0, "mean_length": 0.0, "histogram": {}, "inconsistent": 0}
    e = np.concatenate(edges)
    label = _components(start, e)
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
