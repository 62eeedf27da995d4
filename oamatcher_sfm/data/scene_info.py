"""The one loader of LoFTR / MegaDepth scene-info files (``*.npz``).

Despite the suffix, a scene-info file is a pickled dict (``np.load(...,
allow_pickle=True)`` returns it) with the keys ``image_paths``, ``depth_paths``,
``intrinsics`` (3x3 K per image), ``poses`` (4x4 world-to-camera per image) and
``pair_infos`` (tuples ``(array([i, j]), overlap, central_matches)``). Entries of
images used by no pair may be ``None``.

>>> info = load_scene_info("scene_info.npz")
>>> for pair in info.pairs(min_overlap=0.1):
...     pair.image0, pair.K0, pair.T_0to1
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError

REQUIRED_KEYS = ("image_paths", "intrinsics", "poses", "pair_infos")


@dataclass(frozen=True, eq=False)
class ScenePair:
    """One pair of a scene-info file, with everything the pose protocol needs.

    ``image0``/``image1`` (and the depths) are the paths as stored, relative to
    the dataset root (MegaDepth) or to the folder of the file (staged data).
    """

    index0: int
    index1: int
    overlap: float
    image0: str
    image1: str
    depth0: str | None
    depth1: str | None
    K0: np.ndarray  # (3, 3) float64, for the stored image size
    K1: np.ndarray
    T0: np.ndarray  # (4, 4) float64 world-to-camera of image0
    T1: np.ndarray
    central_matches: np.ndarray  # (4,) as stored (LoFTR; zeros in staged data)

    @property
    def T_0to1(self) -> np.ndarray:
        """Relative pose mapping camera-0 to camera-1 coordinates: T1 inv(T0)."""
        return self.T1 @ np.linalg.inv(self.T0)

    @property
    def T_1to0(self) -> np.ndarray:
        return self.T0 @ np.linalg.inv(self.T1)


@dataclass(frozen=True, eq=False)
class SceneInfo:
    """The content of one scene-info file; arrays are indexed by image index."""

    path: Path
    image_paths: tuple[str | None, ...]
    depth_paths: tuple[str | None, ...]
    intrinsics: tuple[np.ndarray | None, ...]
    poses: tuple[np.ndarray | None, ...]
    pair_infos: tuple[tuple[int, int, float, np.ndarray], ...]

    @property
    def name(self) -> str:
        """A readable scene name: the file stem, or the folder for scene_info.npz."""
        return (
            self.path.parent.name if self.path.stem == "scene_info" else self.path.stem
        )

    def __len__(self) -> int:
        return len(self.pair_infos)

    def pair(self, k: int) -> ScenePair:
        """The k-th entry of ``pair_infos``, resolved."""
        i, j, overlap, central = self.pair_infos[k]
        return ScenePair(
            index0=i,
            index1=j,
            overlap=overlap,
            image0=self._get(self.image_paths, i, "image_paths"),
            image1=self._get(self.image_paths, j, "image_paths"),
            depth0=self.depth_paths[i] if self.depth_paths else None,
            depth1=self.depth_paths[j] if self.depth_paths else None,
            K0=self._get(self.intrinsics, i, "intrinsics"),
            K1=self._get(self.intrinsics, j, "intrinsics"),
            T0=self._get(self.poses, i, "poses"),
            T1=self._get(self.poses, j, "poses"),
            central_matches=central,
        )

    def pairs(
        self, min_overlap: float = -np.inf, max_overlap: float = np.inf
    ) -> list[ScenePair]:
        """Pairs whose overlap lies in ``(min_overlap, max_overlap]``, in file order.

        LoFTR's MegaDepth loader keeps ``overlap > min_overlap_score``; the default
        keeps everything.
        """
        return list(self.iter_pairs(min_overlap, max_overlap))

    def iter_pairs(
        self, min_overlap: float = -np.inf, max_overlap: float = np.inf
    ) -> Iterator[ScenePair]:
        for k, (_, _, overlap, _) in enumerate(self.pair_infos):
            if min_overlap < overlap <= max_overlap:
                yield self.pair(k)

    def _get(self, values: tuple, index: int, key: str):
        if index >= len(values) or values[index] is None:
            raise DataError(
                f"{self.path}: pair_infos refers to image {index} but {key}[{index}] "
                "is missing; the scene-info file is inconsistent, regenerate it."
            )
        return values[index]


def load_scene_info(path: str | Path) -> SceneInfo:
    """Read one scene-info file; raise `DataError` if missing or malformed."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"scene-info file {path} does not exist; check the path.")
    try:
        raw = np.load(path, allow_pickle=True)
    except (OSError, ValueError, pickle.UnpicklingError, EOFError) as err:
        raise DataError(
            f"cannot read scene-info file {path} ({err}); it must be a LoFTR "
            "scene_info .npz (a pickled dict, NumPy >= 2 for the staged files)."
        ) from err
    if isinstance(raw, np.lib.npyio.NpzFile):
        raw = {k: raw[k] for k in raw.files}
    elif isinstance(raw, np.ndarray) and raw.dtype == object and raw.shape == ():
        raw = raw.item()
    if not isinstance(raw, dict) or any(k not in raw for k in REQUIRED_KEYS):
        raise DataError(_not_scene_info(path, raw))
    try:
        return _scene_info(path, raw)
    except (TypeError, ValueError) as err:  # a value of the wrong kind
        raise DataError(
            f"scene-info file {path} is malformed ({err}); it is not a LoFTR "
            "scene_info file, regenerate it."
        ) from err


# LoFTR's ScanNet-1500 test list (assets/scannet_test_1500/test.npz): pairs by
# frame number with their relative poses, the intrinsics in another file
SCANNET_INDEX_KEYS = {"name", "rel_pose"}


def _not_scene_info(path: Path, raw: object) -> str:
    """Why `raw`, read from `path`, is not a scene-info file, and what to do."""
    keys = sorted(map(str, raw)) if isinstance(raw, dict) else []
    held = f"it holds {', '.join(keys)}" if keys else "it holds no keys"
    text = f"scene-info file {path} lacks the keys {', '.join(REQUIRED_KEYS)} ({held})"
    if SCANNET_INDEX_KEYS <= set(keys):
        return (
            f"{text}: it is LoFTR's ScanNet-1500 pair list, not a scene-info file; "
            "write the pairs as one (image_paths, intrinsics, poses with "
            "T_0to1 = poses[j] inv(poses[i]), pair_infos), as "
            "../shared/data/pose/scannet_sample/scene_info.npz is."
        )
    return f"{text}; it is not a LoFTR scene_info file."


def _scene_info(path: Path, raw: dict) -> SceneInfo:
    n = len(raw["image_paths"])
    depths = raw.get("depth_paths")
    return SceneInfo(
        path=path,
        image_paths=tuple(_opt_str(p) for p in raw["image_paths"]),
        depth_paths=tuple(_opt_str(p) for p in depths) if depths is not None else (),
        intrinsics=tuple(_opt_array(k, (3, 3), path) for k in raw["intrinsics"]),
        poses=tuple(_opt_array(t, (4, 4), path) for t in raw["poses"]),
        pair_infos=tuple(_pair_info(p, n, path) for p in raw["pair_infos"]),
    )


def load_scene_infos(path: str | Path) -> list[SceneInfo]:
    """One file, or every ``*.npz`` of a folder (sorted by name)."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.npz"))
        if not files:
            raise DataError(f"no scene-info *.npz file in folder {path}.")
        return [load_scene_info(f) for f in files]
    return [load_scene_info(path)]


def _opt_str(value) -> str | None:
    """A path as text: bytes (a file written under Python 2, or by np.savez of a
    bytes array) decoded as file names are (`os.fsdecode`), not "b'...'"."""
    if isinstance(value, bytes):  # np.bytes_ too
        return os.fsdecode(value)
    return None if value is None else str(value)


def _opt_array(value, shape: tuple[int, int], path: Path) -> np.ndarray | None:
    if value is None:
        return None
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise DataError(f"{path}: expected a {shape} matrix, found {array.shape}.")
    if not np.isfinite(array).all():  # else every pose of its pairs fails, silently
        raise DataError(
            f"{path}: a {shape} matrix holds NaN or infinity; regenerate the file."
        )
    return array


def _pair_info(entry, n_images: int, path: Path) -> tuple[int, int, float, np.ndarray]:
    try:
        ij, overlap = entry[0], entry[1]
        central = np.asarray(entry[2], dtype=np.float64) if len(entry) > 2 else None
        i, j = (int(x) for x in np.asarray(ij).reshape(2))
    except (TypeError, ValueError, IndexError) as err:
        raise DataError(
            f"{path}: malformed pair_infos entry {entry!r}; expected "
            "(array([i, j]), overlap, central_matches)."
        ) from err
    if not (0 <= i < n_images and 0 <= j < n_images):
        raise DataError(f"{path}: pair ({i}, {j}) out of range for {n_images} images.")
    central = np.zeros(4) if central is None else central
    return i, j, float(overlap), central
