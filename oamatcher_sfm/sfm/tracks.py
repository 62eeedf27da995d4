"""Track adjustment: the observations of each track aligned to one reference.

After merging (`sfm/merge.py`) a track's keypoints come from different pairs and
do not quite show the same scene point: a keypoint of image B may be the mean of a
cell centre of B and of a point refined against image A. Here each track gets one
reference observation (its keypoint with the largest sum of match scores) and every
other observation is aligned to the reference's patch (`refine.align_patches`),
the patch warped by the local affine map composed along the matches from the
reference (breadth first, at most `max_depth` matches away). So all observations
of a track converge on the reference's scene point. An observation whose alignment
is not accepted keeps its merged position; observations farther than `max_depth`
from the reference stay as they are.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import OAMatcherError
from ..io.align import RefineConfig, align_patches, local_affines
from ..io.geometry import ImagePoints
from .merge import (
    MergeConfig,
    Merged,
    RawPair,
    connected_components,
    match_graph,
    merge_matches,
)
from .refine import PyramidCache, RefineStats, refine_pairs

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackConfig:
    """enabled: adjust the tracks before mapping; max_depth: matches between the
    reference and the farthest observation adjusted; max_shift: largest move in
    pixels of the matching resolution; min_length: shortest track adjusted (a
    two-view track is one refined match already when the pairs were refined, and
    `merge_refined` lowers it to 2 when they were not)."""

    enabled: bool = True
    max_depth: int = 3
    max_shift: float = 2.0
    min_length: int = 3


@dataclass
class TrackStats:
    """tracks, observations adjustable (not references, within reach), adjusted
    (alignment accepted), median shift (px), seconds."""

    tracks: int = 0
    observations: int = 0
    adjusted: int = 0
    shift_median: float = 0.0
    time_s: float = 0.0


def edge_affines(merged: Merged) -> np.ndarray:
    """The affine map (E, 2, 2) of every match, in `match_graph`'s edge order; pairs
    without stored maps get them fitted to their merged matches."""
    out = []
    for key, (m, _) in merged.matches.items():
        affine = merged.affines.get(key)
        if affine is None or len(affine) != len(m):
            k0 = merged.keypoints[key[0]][m[:, 0]]
            k1 = merged.keypoints[key[1]][m[:, 1]]
            affine = local_affines(k0, k1, 12, 2.0)
        out.append(np.asarray(affine, np.float64).reshape(-1, 2, 2))
    return np.concatenate(out) if out else np.zeros((0, 2, 2))


def reference_tree(
    n: int, edges: np.ndarray, scores: np.ndarray, affines: np.ndarray, depth: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For n nodes: the reference node of each one's track, the affine map (n, 2, 2)
    from the reference's offsets to the node's, and the depth (-1: not reached)."""
    label = connected_components(n, edges)
    strength = np.bincount(edges.ravel(), np.repeat(scores, 2), minlength=n)
    order = np.lexsort((np.arange(n), -strength, label))
    first = order[np.r_[True, label[order][1:] != label[order][:-1]]]
    ref = np.full(n, -1)
    ref[first] = first
    level = np.full(n, -1)
    level[first] = 0
    maps = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    inv = np.linalg.inv(affines + 1e-12 * np.eye(2)) if len(affines) else affines
    # Both directions of every match: (from, to, map from -> to, score).
    src = np.concatenate([edges[:, 0], edges[:, 1]])
    dst = np.concatenate([edges[:, 1], edges[:, 0]])
    amap = np.concatenate([affines, inv])
    sc = np.concatenate([scores, scores])
    for d in range(1, depth + 1):
        cand = np.flatnonzero((level[src] == d - 1) & (level[dst] < 0))
        if len(cand) == 0:
            break
        cand = cand[np.lexsort((-sc[cand], dst[cand]))]
        cand = cand[np.r_[True, dst[cand][1:] != dst[cand][:-1]]]
        v, u = dst[cand], src[cand]
        maps[v] = amap[cand] @ maps[u]
        ref[v] = ref[u]
        level[v] = d
    return ref, maps, level


def adjust_tracks(
    merged: Merged,
    paths: Mapping[str, Path],
    conf: TrackConfig = TrackConfig(),
    refine: RefineConfig = RefineConfig(),
    scales: Mapping[str, float] | None = None,
) -> tuple[Merged, TrackStats]:
    """`merged` with its keypoints aligned to their tracks' references, and what
    was done.

    `paths[name]` are the stored photos; `scales` gives stored pixels per
    matching pixel of each image. Matches and scores are unchanged.
    """
    start = time.perf_counter()
    scales = scales or {}
    stats = TrackStats()
    names, offset, image_of, edges, scores, _ = match_graph(merged)
    n = len(image_of)
    if not len(edges):
        return merged, stats
    ref, maps, level = reference_tree(
        n, edges, scores, edge_affines(merged), conf.max_depth
    )
    points = np.concatenate([merged.keypoints[name] for name in names])
    new = points.copy()
    size = np.bincount(ref[ref >= 0], minlength=n)
    todo = np.flatnonzero((level > 0) & (size[np.maximum(ref, 0)] >= conf.min_length))
    stats.tracks = int(np.sum(level == 0))
    stats.observations = int(len(todo))
    if not len(todo):  # every track shorter than min_length (few, scattered matches)
        stats.time_s = time.perf_counter() - start
        return merged, stats
    cache = PyramidCache(paths, replace(refine, cache_size=max(refine.cache_size, 4)))
    group = image_of[ref[todo]] * len(names) + image_of[todo]
    order = np.argsort(group, kind="stable")
    todo, group = todo[order], group[order]
    bounds = np.flatnonzero(np.r_[True, group[1:] != group[:-1], True])
    accepted = np.zeros(n, bool)
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        idx = todo[a:b]
        ref_name, name = names[image_of[ref[idx[0]]]], names[image_of[idx[0]]]
        shift = conf.max_shift * scales.get(name, 1.0)
        try:
            reference = ImagePoints(cache[ref_name], points[ref[idx]])
            target = ImagePoints(cache[name], points[idx])
            align = align_patches(reference, target, maps[idx], refine, shift)
        except (OAMatcherError, ValueError, np.linalg.LinAlgError) as err:
            logger.warning("track adjustment %s -> %s failed (%s)", ref_name, name, err)
            continue
        new[idx] = align.points
        accepted[idx] = align.accepted
    stats.adjusted = int(accepted.sum())
    if stats.adjusted:
        stats.shift_median = float(
            np.median(np.linalg.norm(new[accepted] - points[accepted], axis=1))
        )
    keypoints = {}
    for name in names:
        first = offset[name]
        keypoints[name] = new[first : first + len(merged.keypoints[name])]
    out = Merged(keypoints, merged.scores, merged.matches, merged.affines)
    stats.time_s = time.perf_counter() - start
    return out, stats


def merge_refined(  # noqa: PLR0913 (the inputs and the three stage configs)
    raw: Iterable[RawPair],
    paths: Mapping[str, Path],
    merge: MergeConfig,
    refine: RefineConfig,
    tracks: TrackConfig,
    scales: Mapping[str, float] | None = None,
) -> tuple[Merged, dict]:
    """Raw pairs -> pair refinement -> merge -> track adjustment, each stage as
    its config says; returns the merged keypoints and a report of each stage
    (counts and seconds) for summary.json."""
    report: dict = {}
    if refine.enabled:
        rstats = RefineStats()
        raw = list(refine_pairs(raw, paths, refine, scales, rstats))
        report["refine"] = asdict(rstats)
        logger.info(
            "pair refinement: %d of %d matches refined in %.1f s (median shift "
            "%.2f px, %d pairs left unrefined)",
            rstats.refined,
            rstats.matches,
            rstats.time_s,
            rstats.shift_median,
            rstats.failed_pairs,
        )
    start = time.perf_counter()
    merged = merge_matches(raw, merge, scales)
    report["merge"] = {"time_s": time.perf_counter() - start}
    if tracks.enabled:
        if not refine.enabled:
            tracks = replace(tracks, min_length=min(tracks.min_length, 2))
        merged, tstats = adjust_tracks(merged, paths, tracks, refine, scales)
        report["tracks"] = asdict(tstats)
        logger.info(
            "track adjustment: %d of %d observations aligned to their reference in "
            "%.1f s (median shift %.2f px)",
            tstats.adjusted,
            tstats.observations,
            tstats.time_s,
            tstats.shift_median,
        )
    return merged, report
