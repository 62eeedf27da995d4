"""Matching one pair the way `--masks`, `--upright` and `--scale-search` ask, for
`match_pairs` and `localize`: pixels in the frame the mode matches, the images'
masks, backbone features computed once per image (and per turn), image 1 turned
by k quarter turns (`turned`), one image shrunk by a relative scale of the
matcher's `scale_search` (`scaled`) and image 1 warped into image 0's frame by the
homography of their matches (`rectified`, the matcher's `rectify`) when the
searches of `sfm/match.py` try them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..io.geometry import f_inliers, scale_points, turn, unturn_points, warp_image
from ..io.images import shrink
from ..io.masks import read_mask, read_upright_mask
from ..matcher import (
    matcher_resize_max,
    matching_scale,
    rectifying_homography,
    unwarped,
)
from .lru import LRU
from .upright import check_mode, image_reader, upright_size


def reuses_features(matcher: Any) -> bool:
    """Whether `matcher` matches stored features (`extract` / `match_features`),
    so an image's features can serve all its pairs."""
    return hasattr(matcher, "extract") and hasattr(matcher, "match_features")


def scale_search(matcher: Any) -> tuple[float, ...]:
    """The relative scales `PairRun` tries for `matcher`: its `scale_search` when
    it `reuses_features`, else none."""
    if not reuses_features(matcher):
        return ()
    return tuple(getattr(getattr(matcher, "conf", None), "scale_search", ()))


def rectifies(matcher: Any) -> bool:
    """Whether `PairRun` tries `rectified` for `matcher`: its `rectify` when it
    `reuses_features`."""
    conf = getattr(matcher, "conf", None)
    return reuses_features(matcher) and bool(getattr(conf, "rectify", False))


def mask_of(masks: Path | None, info: Any) -> Callable[[], np.ndarray] | None:
    """None without masks, else a loader of the image's mask in its matching frame."""
    if masks is None:
        return None
    size = (info.width, info.height)
    return lambda: read_upright_mask(masks, info.name, size, info.orientation)


def mask_loader(
    masks: Path | None, images: Mapping[str, Any], names: Sequence[str], size: int
) -> Callable[[str], np.ndarray] | None:
    """None without masks; else checks the mask of every name now (one clear error
    before any matching) and returns name -> mask, the last `size` cached."""
    if masks is None:
        return None
    for n in sorted(set(names)):
        read_mask(masks, n, (images[n].width, images[n].height))
    return LRU(lambda n: mask_of(masks, images[n])(), size)


class PairRun:
    """Matches pairs of `images` (name -> ImageInfo, already in the matching
    frame) with `conf` (a `MatchConfig`: masks, upright, cache_size)."""

    def __init__(self, matcher: Any, images: Mapping, conf: Any, names: Sequence):
        check_mode(conf.upright)
        self.matcher, self.images = matcher, images
        read = image_reader(conf.upright.mode)
        self.reuse = reuses_features(matcher)
        # with feature reuse the pixels are read once per extraction: keep two
        size, limit = conf.cache_size, conf.cache_mb << 20
        pixels = 2 if self.reuse else size
        self.pixels = LRU(lambda n: read(images[n]), pixels, limit)
        self.mask = mask_loader(conf.masks, images, names, pixels)
        self.feats = LRU(lambda key: self.extract(*key), size, limit)
        self.scales = scale_search(matcher)
        self.rectify = rectifies(matcher)

    def size(self, n: str) -> tuple[int, int]:
        """(w, h) of image n in the frame it is matched in (EXIF applied)."""
        return upright_size(self.images[n])

    def _turned(self, n: str, k: int) -> tuple[np.ndarray, np.ndarray | None]:
        mask = None if self.mask is None else turn(self.mask(n), k)
        return turn(self.pixels(n), k), mask

    def extract(self, n: str, k: int) -> Any:
        image, mask = self._turned(n, k)
        return self.matcher.extract(image, **({} if mask is None else {"mask": mask}))

    def __call__(self, a: str, b: str, k: int = 0) -> dict:
        """Matches of a and b turned by k (keypoints1 in the turned frame)."""
        if self.reuse:
            return self.matcher.match_features(self.feats((a, 0)), self.feats((b, k)))
        (ia, ma), (ib, mb) = self._turned(a, 0), self._turned(b, k)
        kw = {} if ma is None else {"mask0": ma, "mask1": mb}
        return self.matcher.match(ia, ib, **kw)

    def inliers(self, b: str, out: dict, px: float) -> int:
        """F-RANSAC inliers of a pair's matches, the threshold `px` in matching
        pixels of b."""
        scale = matching_scale(self.size(b), matcher_resize_max(self.matcher))
        return f_inliers(out["keypoints0"], out["keypoints1"], px * scale)

    def scaled(self, a: str, b: str, r: float) -> dict:
        """Matches of a and b with a shrunk by r (r < 1) or b by 1 / r, relative to
        the size the matcher matches them at; keypoints in the images' pixels. The
        shrunk image's features are kept with the others (a photo is often tried
        shrunk against several)."""
        name, factor = (a, r) if r < 1 else (b, 1 / r)
        fs, (sx, sy) = self.feats.get(
            (name, 0, factor), lambda: self._extract_shrunk(name, factor)
        )
        f0, f1 = (fs, self.feats((b, 0))) if r < 1 else (self.feats((a, 0)), fs)
        out = dict(self.matcher.match_features(f0, f1))
        key = "keypoints0" if r < 1 else "keypoints1"
        out[key] = scale_points(np.asarray(out[key]), (1 / sx, 1 / sy))
        return out

    def _extract_shrunk(self, name: str, factor: float) -> tuple[Any, tuple]:
        """(features, (sx, sy)) of image `name` shrunk by `factor` relative to its
        matching size; (sx, sy) maps its stored pixels to the shrunk ones."""
        image, mask = self._turned(name, 0)
        h, w = image.shape[:2]
        factor /= matching_scale((w, h), matcher_resize_max(self.matcher))
        small, (sx, sy) = shrink(image, factor)
        if mask is not None:
            size = (small.shape[1], small.shape[0])
            small_mask = cv2.resize(
                mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST
            )
            mask = small_mask > 0
        fs = self.matcher.extract(small, **({} if mask is None else {"mask": mask}))
        return fs, (sx, sy)

    def homography(self, b: str, matches: dict) -> np.ndarray | None:
        """The homography (pixels of a -> of b) that a pair's matches fit for
        `rectified`, or None (`matcher.rectifying_homography`)."""
        scale = matching_scale(self.size(b), matcher_resize_max(self.matcher))
        return rectifying_homography(matches, scale)

    def rectified(self, a: str, b: str, H: np.ndarray | None) -> dict | None:
        """Matches of a and b with b warped into a's frame by ``H`` (`homography`
        of their best matches so far; `MatcherConfig.rectify`), keypoints in the
        images' pixels; None without H. The warped image is this pair's alone:
        its features are not kept."""
        if H is None:
            return None
        image, mask = self._turned(b, 0)
        warped, outside = warp_image(image, H, self.size(a), mask)
        fw = self.matcher.extract(warped, mask=outside)
        out = self.matcher.match_features(self.feats((a, 0)), fw)
        return unwarped(out, H, self.size(b))

    def turned(self, a: str, b: str, k: int) -> dict:
        """The matches of a and b turned by k quarter turns, keypoints1 mapped back
        into b's unturned frame (no scale search)."""
        out = dict(self(a, b, k))
        kp1 = np.asarray(out["keypoints1"])
        out["keypoints1"] = unturn_points(kp1, k, self.size(b))
        return out


def db_matcher(feats: Any, fq: Any, dinfo: Any, masks: Path | None, mode: str):
    """Localization: k -> the query's features `fq` matched against database
    image `dinfo` turned by k quarter turns (keypoints1 in the turned frame),
    through `feats` (localize's feature cache), with the database masks."""
    mask = mask_of(masks, dinfo)
    read = image_reader(mode)

    def turned(k: int) -> dict:
        m = None if mask is None else (lambda: turn(mask(), k))
        fd = feats.get(("db", dinfo.name, k), lambda: turn(read(dinfo), k), m)
        return feats.match(fq, fd)

    return turned
