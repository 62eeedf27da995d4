"""MegaDepth pairs from LoFTR scene-info files and MegaDepth's depth h5 files.

Scene-info parsing is :mod:`oamatcher_sfm.data.scene_info` (the project's one
loader); this module reads the images and depths a pair refers to and brings them
into the network input frame the way LoFTR trains: the longer side resized to
``max_side`` (840), zero-padded to ``max_side`` x ``max_side`` (so pairs batch),
intrinsics scaled, a cell mask marking the padding.

Intrinsics are taken to be in the pixel-centre convention of the stored image (as
every point in this project); a resize by s maps x to (x + 0.5) s - 0.5, hence
``f' = s f`` and ``c' = (c + 0.5) s - 0.5``. (If K is in COLMAP's corner convention
the difference is (1 - s) / 2 px, far below a 1/8 cell.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
import torch

from ...data.scene_info import ScenePair, load_scene_infos
from ...errors import DataError
from ...io.images import read_image, to_gray_float


@dataclass(frozen=True)
class MegaDepthConfig:
    """How pairs are read: the longer side of the network input (a multiple of 8),
    the overlap range (min, max] of the pairs kept, the root of the depth files
    (None: the image root), and whether each epoch shuffles the pairs (by the seed)
    or keeps them in file order."""

    max_side: int = 840
    min_overlap: float = 0.0
    max_overlap: float = 1.0
    depth_root: Path | None = None
    shuffle: bool = True


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of the stored image -> K of the image resized by (sx, sy) (centre conv.)."""
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    return S @ K


def read_depth(path: Path) -> np.ndarray:
    """(H, W) float32 depth of a MegaDepth h5 (dataset ``depth``), 0 = unknown.

    Raises:
        DataError: the file is missing, not h5, cut short, or holds no 2-D
            ``depth`` (a user's data: never moved or deleted).
    """
    if not path.is_file():
        raise DataError(
            f"depth file {path} does not exist; point --data at the MegaDepth root "
            "that holds the scene-info depth_paths (phoenix/S6/...)."
        )
    try:
        with h5py.File(path, "r") as f:
            depth = f.get("depth")
            if not isinstance(depth, h5py.Dataset) or depth.ndim != 2:
                raise ValueError("it holds no 2-D dataset `depth`")
            return np.asarray(depth, dtype=np.float32)
    except (OSError, KeyError, RuntimeError, TypeError, ValueError) as err:
        raise DataError(
            f"cannot read depth file {path} ({err}); it is cut short or not a "
            "MegaDepth depth map (an h5 of a 2-D `depth` dataset): fetch it again"
        ) from err


def _fit(size_hw: tuple[int, int], max_side: int) -> tuple[int, int]:
    """New (h, w) with the longer side ``max_side`` and both multiples of 8 at most."""
    h, w = size_hw
    s = max_side / max(h, w)
    return max(8, int(round(h * s)) // 8 * 8), max(8, int(round(w * s)) // 8 * 8)


def load_view(
    image_path: Path, depth_path: Path | None, K: np.ndarray, max_side: int
) -> dict[str, torch.Tensor]:
    """One view in the network frame: ``image`` (1, S, S), ``depth`` (S, S),
    ``K`` (3, 3), ``mask`` (S/8, S/8) bool, ``scale`` (2,) (sx, sy); S = max_side."""
    if not image_path.is_file():
        raise DataError(
            f"image {image_path} does not exist; point --data at the MegaDepth root "
            "that holds the scene-info image_paths (Undistorted_SfM/...)."
        )
    gray = to_gray_float(read_image(image_path))
    h, w = gray.shape
    nh, nw = _fit((h, w), max_side)
    sx, sy = nw / w, nh / h
    img = np.zeros((max_side, max_side), np.float32)
    img[:nh, :nw] = cv2.resize(gray, (nw, nh), interpolation=cv2.INTER_AREA)
    depth = np.zeros((max_side, max_side), np.float32)
    if depth_path is not None:
        d = read_depth(depth_path)
        depth[:nh, :nw] = cv2.resize(d, (nw, nh), interpolation=cv2.INTER_NEAREST)
    mask = np.zeros((max_side // 8, max_side // 8), bool)
    mask[: nh // 8, : nw // 8] = True
    return {
        "image": torch.from_numpy(img)[None],
        "depth": torch.from_numpy(depth),
        "K": torch.from_numpy(scale_intrinsics(K, sx, sy)).float(),
        "mask": torch.from_numpy(mask),
        "scale": torch.tensor([sx, sy], dtype=torch.float32),
    }


class MegaDepthPairs(torch.utils.data.Dataset):
    """Pairs of one or more scene-info files; item ``n`` is pair ``perm_e[n % P]``
    of epoch ``e = n // P`` (a fresh permutation per epoch, seeded).

    Item keys: ``image0/1`` (1, S, S), ``depth0/1`` (S, S), ``K0/1`` (3, 3),
    ``T_0to1``, ``T_1to0`` (4, 4), ``mask0/1`` (S/8, S/8) bool, ``scale0/1`` (2,),
    ``pair`` str ("scene:i-j"), ``index`` int.
    """

    def __init__(
        self,
        scene_info: str | Path | Sequence[str | Path],
        root: str | Path,
        conf: MegaDepthConfig = MegaDepthConfig(),
        seed: int = 0,
    ):
        if conf.max_side % 8:
            raise ValueError("max_side must be a multiple of 8")
        paths = [scene_info] if isinstance(scene_info, str | Path) else scene_info
        overlap = (conf.min_overlap, conf.max_overlap)
        self.pairs: list[tuple[str, ScenePair]] = []
        for p in paths:
            for info in load_scene_infos(p):
                for pair in info.iter_pairs(*overlap):
                    self.pairs.append((info.name, pair))
        if not self.pairs:
            raise DataError(
                f"no pairs with overlap in ({overlap[0]}, {overlap[1]}] in "
                f"{', '.join(str(p) for p in paths)}."
            )
        self.root = Path(root)
        self.depth_root = Path(conf.depth_root) if conf.depth_root else self.root
        self.max_side = conf.max_side
        self.seed = seed
        self.shuffle = conf.shuffle

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_of(self, n: int) -> int:
        """Index into ``self.pairs`` of global sample ``n``."""
        epoch, k = divmod(int(n), len(self.pairs))
        if not self.shuffle:
            return k
        return int(np.random.default_rng([self.seed, epoch]).permutation(len(self))[k])

    def __getitem__(self, n: int) -> dict:
        name, p = self.pairs[self.pair_of(n)]
        out: dict = {}
        for s, img, dep, K in (
            ("0", p.image0, p.depth0, p.K0),
            ("1", p.image1, p.depth1, p.K1),
        ):
            view = load_view(
                self.root / img,
                self.depth_root / dep if dep else None,
                K,
                self.max_side,
            )
            for key, value in view.items():
                out[f"{key}{s}"] = value
        out["T_0to1"] = torch.from_numpy(p.T_0to1).float()
        out["T_1to0"] = torch.from_numpy(p.T_1to0).float()
        out["pair"] = f"{name}:{p.index0}-{p.index1}"
        out["index"] = int(n)
        return out
