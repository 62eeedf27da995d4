"""Synthetic pairs with exact depth and poses, from :mod:`oamatcher_sfm.data.synthetic`.

Item ``n`` renders pair ``n`` of scene ``n // pairs_per_scene`` (scenes take about a
second to build, pairs a tenth of that, so a few scenes are cached). The GT comes
from the depth warp exactly as for MegaDepth (:func:`groundtruth.coarse_gt`), which
makes this the depth/pose counterpart of the homography pairs: parallax, occlusion
and depth discontinuities that no homography has.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from ...io.images import to_gray_float


@dataclass(frozen=True)
class SyntheticConfig:
    """Pairs of `height` x `width` (multiples of 8), `pairs_per_scene` of each
    scene, at least `min_overlap` co-visible; `cached_scenes` scenes are kept built;
    the dataset has `length` items."""

    height: int = 240
    width: int = 320
    pairs_per_scene: int = 50
    min_overlap: float = 0.3
    cached_scenes: int = 4
    length: int = 10**9


class SyntheticDepthPairs(torch.utils.data.Dataset):
    """Item keys: ``image0/1`` (1, H, W) float32 [0, 1], ``depth0/1`` (H, W)
    (0 = sky), ``K0/1`` (3, 3), ``T_0to1``, ``T_1to0`` (4, 4), ``index`` int."""

    def __init__(self, conf: SyntheticConfig = SyntheticConfig(), seed: int = 0):
        if conf.height % 8 or conf.width % 8:
            raise ValueError("height and width must be multiples of 8")
        self.size = (conf.width, conf.height)
        self.pairs_per_scene = conf.pairs_per_scene
        self.seed = seed
        self.min_overlap = conf.min_overlap
        self.cached_scenes = conf.cached_scenes
        self.length = conf.length
        self._scenes: OrderedDict[int, object] = OrderedDict()

    def __len__(self) -> int:
        return self.length

    def _scene(self, k: int):
        from ...data.synthetic import random_scene

        if k not in self._scenes:
            self._scenes[k] = random_scene(
                int(np.random.default_rng([self.seed, k]).integers(2**31))
            )
            while len(self._scenes) > self.cached_scenes:
                self._scenes.popitem(last=False)
        return self._scenes[k]

    def __getitem__(self, n: int) -> dict:
        from ...data.synthetic import random_pair

        n = int(n)
        scene = self._scene(n // self.pairs_per_scene)
        pair_seed = int(np.random.default_rng([self.seed, n, 7]).integers(2**31))
        p = random_pair(pair_seed, scene, self.size, self.min_overlap)
        T_0to1 = p.T1 @ np.linalg.inv(p.T0)
        return {
            "image0": torch.from_numpy(to_gray_float(p.image0))[None],
            "image1": torch.from_numpy(to_gray_float(p.image1))[None],
            "depth0": torch.from_numpy(np.asarray(p.depth0, np.float32)),
            "depth1": torch.from_numpy(np.asarray(p.depth1, np.float32)),
            "K0": torch.from_numpy(p.K0).float(),
            "K1": torch.from_numpy(p.K1).float(),
            "T_0to1": torch.from_numpy(T_0to1).float(),
            "T_1to0": torch.from_numpy(np.linalg.inv(T_0to1)).float(),
            "index": n,
        }


class AlternatingPairs(torch.utils.data.Dataset):
    """Interleaves datasets batch by batch: sample ``n`` comes from dataset
    ``(n // batch_size) % len(datasets)``, so every batch holds one kind of
    geometry (homography and depth items have different keys) and every step of a
    run alternates between them."""

    def __init__(self, datasets: list[torch.utils.data.Dataset], batch_size: int):
        self.datasets = list(datasets)
        self.batch_size = batch_size

    def __len__(self) -> int:
        return min(len(d) for d in self.datasets) * len(self.datasets)

    def __getitem__(self, n: int) -> dict:
        k = len(self.datasets)
        chunk, offset = divmod(int(n), self.batch_size)
        which, inner = chunk % k, chunk // k
        return self.datasets[which][inner * self.batch_size + offset]
