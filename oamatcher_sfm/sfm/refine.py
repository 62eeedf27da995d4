"""The refinement stage of the SfM commands: the raw pairs of a collection refined
in the stored photos (`io/align.py`: each image-1 keypoint aligned by
Lucas-Kanade under the local affine map), the photos' pyramids kept in an LRU.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ImageError
from ..io.align import Pyramid, RefineConfig, kept_matches, read_gray, refine_pair
from ..io.geometry import ImagePoints

logger = logging.getLogger(__name__)

RawPair = tuple[str, str, np.ndarray, np.ndarray, np.ndarray]


@dataclass
class RefineStats:
    """pairs / matches seen, matches refined, median shift (px), seconds, pairs
    that failed (passed unrefined), matches dropped (not refined), pairs kept
    unrefined for having fewer than `min_refined` refined matches."""

    pairs: int = 0
    matches: int = 0
    refined: int = 0
    shift_median: float = 0.0
    time_s: float = 0.0
    failed_pairs: int = 0
    dropped: int = 0
    unrefined_pairs: int = 0


class PyramidCache:
    """The last `size` pyramids, built on demand from image paths."""

    def __init__(self, paths: Mapping[str, Path], conf: RefineConfig):
        from .lru import LRU

        def build(name: str) -> Pyramid:
            gray = read_gray(paths[name])
            return Pyramid(gray, conf.levels, conf.blur_sigma)

        self.cache = LRU(build, max(2, conf.cache_size))

    def __getitem__(self, name: str) -> Pyramid:
        return self.cache(name)


def refine_pairs(
    raw: Iterable[RawPair],
    paths: Mapping[str, Path],
    conf: RefineConfig = RefineConfig(),
    scales: Mapping[str, float] | None = None,
    stats: RefineStats | None = None,
) -> Iterator[tuple[str, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Refine raw pairs in the stored photos `paths[name]`.

    Yields `(name0, name1, k0, k1, scores, affine)` with k1 refined where the
    alignment was accepted, the others dropped (or kept as given with
    `keep_unrefined`), and the local affine maps; a pair whose photos cannot be
    read, or that fails otherwise, or that has fewer than `min_refined` refined
    matches, passes unrefined with a log line. `stats`, when given, is filled in.
    """
    scales = scales or {}
    stats = stats if stats is not None else RefineStats()
    cache = PyramidCache(paths, conf)
    shifts = []
    for name0, name1, k0, k1, s in raw:
        start = time.perf_counter()
        stats.pairs += 1
        stats.matches += len(k0)
        try:
            views = ImagePoints(cache[name0], k0), ImagePoints(cache[name1], k1)
            align, affine = refine_pair(*views, conf, scales.get(name1, 1.0))
        except (ImageError, cv2.error, np.linalg.LinAlgError, ValueError) as err:
            logger.warning(
                "refinement of %s %s failed (%s): unrefined", name0, name1, err
            )
            stats.failed_pairs += 1
            affine = np.broadcast_to(np.eye(2), (len(k0), 2, 2))
            stats.time_s += time.perf_counter() - start
            yield name0, name1, k0, k1, s, affine
            continue
        stats.refined += int(align.accepted.sum())
        shifts.append(np.linalg.norm(align.points - k1, axis=1)[align.accepted])
        stats.time_s += time.perf_counter() - start
        keep, points = kept_matches(align, k1, conf)
        if points is k1:  # too few refined: the whole pair as given
            msg = "%s %s: only %d of %d matches refined, all kept unrefined"
            logger.info(msg, name0, name1, align.accepted.sum(), len(k0))
            stats.unrefined_pairs += 1
        stats.dropped += int((~keep).sum())
        yield name0, name1, k0[keep], points[keep], s[keep], affine[keep]
    moved = np.concatenate(shifts) if shifts else np.zeros(0)
    if len(moved):
        stats.shift_median = float(np.median(moved))
