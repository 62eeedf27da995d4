"""Baseline matchers with the `Matcher.match` signature, for evaluation and comparison.

`SiftMatcher`: pycolmap SIFT (CPU) + mutual nearest neighbours with Lowe's ratio
test. Keypoints come back in the project's pixel convention (centre of the top-left
pixel at (0, 0)); pycolmap's are corner-origin and are shifted by `from_colmap`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap
import torch

from .io.geometry import from_colmap, scale_points
from .io.images import read_image, resize_max_side, to_gray_float


@dataclass(frozen=True)
class SiftConfig:
    """SIFT extraction and nearest-neighbour matching settings."""

    max_num_features: int = 8192  # pycolmap default
    resize_max: int | None = None  # longer side before extraction; None: as given
    ratio: float = 0.8  # Lowe's ratio on descriptor distances (hloc's NN-ratio)
    mutual: bool = True  # keep only mutual nearest neighbours
    num_threads: int = 1  # SIFT threads; eval runs share a few cores


@dataclass(frozen=True)
class SiftFeatures:
    """Keypoints (N, 2) in the project convention, of the image as given."""

    keypoints: np.ndarray  # (N, 2) float32
    descriptors: np.ndarray  # (N, 128) float32, unit L2 norm
    image_size: tuple[int, int]  # (w, h)


class SiftMatcher:
    """pycolmap SIFT + mutual-NN ratio matching, with the `Matcher.match` signature.

    >>> out = SiftMatcher().match("a.jpg", "b.jpg")
    >>> out["keypoints0"], out["keypoints1"], out["confidence"]
    """

    rotation_invariant = True  # the turn search of `sfm/searches.py` skips it

    def __init__(self, conf: SiftConfig | None = None):
        self.conf = conf or SiftConfig()
        self._extractor = None  # created on first use: no work at construction

    def signature(self) -> str:
        """Names the matcher and its settings (stored in match caches)."""
        return f"sift {asdict(self.conf)}"

    def extract(
        self, image: str | Path | np.ndarray, mask: np.ndarray | None = None
    ) -> SiftFeatures:
        """SIFT of one image (a path or an (H, W, 3) uint8 / (H, W) array);
        keypoints on a True pixel of `mask` (H, W) are dropped."""
        if self._extractor is None:
            options = pycolmap.FeatureExtractionOptions()
            options.sift.max_num_features = self.conf.max_num_features
            options.num_threads = self.conf.num_threads
            self._extractor = pycolmap.FeatureExtractor.create(
                options, device=pycolmap.Device.cpu
            )
        array = read_image(image) if isinstance(image, str | Path) else image
        h, w = array.shape[:2]
        small, scale = resize_max_side(array, self.conf.resize_max)
        gray = np.ascontiguousarray(to_gray_float(small))
        kpts, desc = self._extractor.extract_from_float32_array(gray)
        xy = np.array([[k.x, k.y] for k in kpts], dtype=np.float64).reshape(-1, 2)
        xy = scale_points(from_colmap(xy), (1.0 / scale[0], 1.0 / scale[1]))
        d = np.array(desc.to_float().data, dtype=np.float32).reshape(-1, 128)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        if mask is not None:
            px = np.clip(np.round(xy).astype(int), 0, [w - 1, h - 1])
            keep = ~np.asarray(mask, bool)[px[:, 1], px[:, 0]]
            xy, d = xy[keep], d[keep]
        return SiftFeatures(xy.astype(np.float32), d, (w, h))

    def match_features(
        self, feats0: SiftFeatures, feats1: SiftFeatures
    ) -> dict[str, np.ndarray]:
        """Mutual-NN ratio matches between two extracted feature sets."""
        idx0, idx1, sim = mutual_nn_ratio(
            feats0.descriptors, feats1.descriptors, self.conf.ratio, self.conf.mutual
        )
        return {
            "keypoints0": feats0.keypoints[idx0],
            "keypoints1": feats1.keypoints[idx1],
            "confidence": sim.astype(np.float32),
        }

    def match(
        self,
        image0: str | Path | np.ndarray,
        image1: str | Path | np.ndarray,
        mask0: np.ndarray | None = None,
        mask1: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Match two images: ``keypoints0``, ``keypoints1`` (M, 2), ``confidence``."""
        f0, f1 = self.extract(image0, mask0), self.extract(image1, mask1)
        return self.match_features(f0, f1)


def mutual_nn_ratio(
    desc0: np.ndarray, desc1: np.ndarray, ratio: float = 0.8, mutual: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices (M,), (M,) and cosine similarities (M,) of the kept NN matches.

    Descriptors are unit-norm; the ratio test compares L2 distances of the best
    and second-best neighbour of each descriptor of image 0.
    """
    empty = np.zeros(0, np.int64)
    if len(desc0) == 0 or len(desc1) == 0:
        return empty, empty, np.zeros(0, np.float32)
    sim = torch.from_numpy(desc0) @ torch.from_numpy(desc1).T
    k = min(2, sim.shape[1])
    top, nn01 = sim.topk(k, dim=1)
    dist = torch.sqrt(torch.clamp(2.0 - 2.0 * top, min=0.0))
    keep = torch.ones(len(desc0), dtype=torch.bool)
    if k == 2:
        keep &= dist[:, 0] <= ratio * dist[:, 1]
    if mutual:
        nn10 = sim.argmax(dim=0)
        keep &= nn10[nn01[:, 0]] == torch.arange(len(desc0))
    idx0 = torch.nonzero(keep).squeeze(1)
    idx1 = nn01[idx0, 0]
    return idx0.numpy(), idx1.numpy(), top[idx0, 0].numpy()
