"""Which way up images are matched: `--upright exif|none|search`.

The network, like LoFTR, is not rotation invariant, so the frame images are
matched in matters:

- `exif` (`localize`'s default): the upright image, EXIF orientation applied
  (`read_image`);
- `none`: the stored pixels as they are, EXIF ignored;
- `search` (the SfM commands' default): as `exif`, and pairs with few verified
  matches are matched again with the second image turned by 90, 180 and 270
  degrees: in the SfM commands only the pairs that join images the verified
  pairs leave apart (`sfm/searches.py`, with `TurnGroups`); in `localize` the
  pairs of a query none of whose pairs verifies, until one verifies at a turn
  (`search_query`). A pair verifies when a quick fundamental-matrix RANSAC
  (threshold `ransac_px` matching-frame pixels) keeps at least `min_inliers` of
  its matches; the try with the most RANSAC inliers is kept (the unturned one on
  ties) and its second keypoints are mapped back into the unturned frame, so the
  rest of the pipeline never sees the turn.

Turns are clockwise quarter turns `k` (1, 2, 3), made by `np.rot90(image, -k)`
(`io/geometry.py: turn`, `unturn_points`, at the io layer, which `Matcher`
imports for `MatcherConfig.turn_search`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..errors import DataError
from ..io.geometry import f_inliers, unturn_points
from ..io.images import read_image

UPRIGHT_MODES = ("exif", "none", "search")


@dataclass(frozen=True)
class UprightConfig:
    """mode: one of UPRIGHT_MODES; search: retry a pair with fewer than
    `min_inliers` F-RANSAC inliers (threshold `ransac_px` in matching pixels)."""

    mode: str = "exif"
    min_inliers: int = 50
    ransac_px: float = 2.0


def check_mode(conf: UprightConfig) -> None:
    """Raises DataError for an unknown mode."""
    if conf.mode not in UPRIGHT_MODES:
        raise DataError(f"unknown --upright {conf.mode!r}; use one of {UPRIGHT_MODES}")


def image_reader(mode: str) -> Callable[[Any], np.ndarray]:
    """info -> pixels in the frame `mode` matches (an `ImageInfo`-like object);
    with `none`, the stored pixels whatever orientation `info` carries (the
    infos of `matching_infos` carry 1)."""
    if mode == "none":
        return lambda info: read_image(info.path, upright=False)
    return lambda info: read_image(info.path)


def matching_infos(images: dict, mode: str) -> dict:
    """With `none`, the infos with orientation 1: keypoints are already stored-frame."""
    if mode != "none":
        return images
    return {n: replace(i, orientation=1) for n, i in images.items()}


def upright_size(info: Any) -> tuple[int, int]:
    """(w, h) of an image (an `ImageInfo`) in the frame it is matched in."""
    w, h = info.width, info.height
    return (w, h) if info.orientation <= 4 else (h, w)


@dataclass(frozen=True)
class TurnResult:
    """The kept matches, their turn k of image 1 and the inliers of each try."""

    matches: dict
    turn: int
    inliers: tuple[int, ...]


def search_turns(  # noqa: PLR0913
    first: dict,
    match_turned: Callable[[int], dict],
    size1: tuple[int, int],
    conf: UprightConfig,
    scale: float = 1.0,
    turns: tuple[int, ...] = (1, 2, 3),
) -> TurnResult:
    """`first` (image 1 unturned) or, when it has too few inliers, the best of the
    matches `match_turned(k)` for k in `turns` (image 1 turned by k, keypoints1
    in that frame) with keypoints1 mapped back. `scale`: stored pixels per
    matching pixel."""
    threshold = conf.ransac_px * scale
    best = f_inliers(first["keypoints0"], first["keypoints1"], threshold)
    tries, kept, k_best = [best], first, 0
    if best >= conf.min_inliers:
        return TurnResult(first, 0, tuple(tries))
    for k in turns:
        out = dict(match_turned(k))
        out["keypoints1"] = unturn_points(np.asarray(out["keypoints1"]), k, size1)
        n = f_inliers(out["keypoints0"], out["keypoints1"], threshold)
        tries.append(n)
        if n > best:
            best, kept, k_best = n, out, k
    return TurnResult(kept, k_best, tuple(tries))


class TurnGroups:
    """Images joined by verified pairs, each with its clockwise quarter turn
    relative to its group (a union-find whose links carry turns).

    `join(a, b, k)`: b turned by k matches a. `relative(a, b)`: the turn of b that
    matches a, None while they are in different groups.
    """

    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self.offset: dict[str, int] = {}  # turn of a name relative to its parent

    def find(self, name: str) -> tuple[str, int]:
        """(root of name's group, turn of name relative to the root)."""
        path = []
        while self.parent.get(name, name) != name:
            path.append(name)
            name = self.parent[name]
        total = 0
        for node in reversed(path):  # from the root down: compress the path
            total = (total + self.offset[node]) % 4
            self.parent[node], self.offset[node] = name, total
        return name, self.offset[path[0]] if path else 0

    def relative(self, a: str, b: str) -> int | None:
        (ra, ta), (rb, tb) = self.find(a), self.find(b)
        return (tb - ta) % 4 if ra == rb else None

    def join(self, a: str, b: str, k: int) -> None:
        """Record that b turned by k matches a (kept: an earlier join of theirs)."""
        (ra, ta), (rb, tb) = self.find(a), self.find(b)
        if ra != rb:
            self.parent[rb], self.offset[rb] = ra, (ta + k - tb) % 4


def search_query(
    first: dict[str, dict],
    match_turned: Callable[[str, int], dict],
    sizes: dict[str, tuple[int, int]],
    conf: UprightConfig,
    scales: dict[str, float],
) -> dict[str, dict]:
    """Localization's turn search over one query's database pairs, `first` (db
    name -> matches as given, in retrieval order): as given when any pair
    verifies (the query is upright to the model); else each pair in order is
    searched (`search_turns`) at the three turns until one verifies at a turn,
    and the pairs after it at that turn only. `match_turned(d, k)`: the matches
    with database image d turned by k; `sizes`, `scales`: per database image."""

    def verified(d: str) -> bool:
        k0, k1 = first[d]["keypoints0"], first[d]["keypoints1"]
        return f_inliers(k0, k1, conf.ransac_px * scales[d]) >= conf.min_inliers

    if any(verified(d) for d in first):
        return first
    out, known = {}, None
    for d, matches in first.items():
        turns = (1, 2, 3) if known is None else (known,)
        found = search_turns(
            matches, lambda k, d=d: match_turned(d, k), sizes[d], conf, scales[d], turns
        )
        out[d] = found.matches
        if known is None and found.turn and max(found.inliers) >= conf.min_inliers:
            known = found.turn
    return out
