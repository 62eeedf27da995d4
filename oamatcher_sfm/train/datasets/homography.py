"""Self-supervised pairs from any photo folder: random homographies, exact GT.

Each sample ``n`` is a pure function of ``(seed, n)``: a photo is drawn, image 0 is
a random quadrilateral of it warped to the network input size, image 1 is that
quadrilateral moved by a random similarity (rotation, scale, shift) and perspective
corner jitter. ``H_0to1`` maps image-0 pixels to image-1 pixels exactly (both in the
DESIGN.md convention, which is OpenCV's). Each image then gets its own photometric
changes (gain, bias, gamma, an illumination ramp, blur, noise, JPEG) and, sometimes,
occluders: random blobs filled with another photo's texture or noise. Pixels that
come from outside the photo or lie under an occluder are marked invalid
(``valid0`` / ``valid1``), so the GT never asks for a match there.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ...errors import DataError, ImageError
from ...io.images import is_image_file, read_image, to_gray_float
from ...sfm.lru import LRU

LOG = logging.getLogger(__name__)
MIN_SIDE = 16  # px: a photo under it shows nothing to match (io and sfm skip it too)
# Decoded photos kept per dataset object (each loader worker has its own): a folder
# of 500 phone photos is 6 GB of 8-bit gray; past the budget a photo is read again.
PHOTO_CACHE_BYTES = 1 << 30


@dataclass(frozen=True)
class HomographyConfig:
    """Ranges of the random geometry and photometry."""

    height: int = 240  # network input, multiple of 8
    width: int = 320
    crop_scale: tuple[float, float] = (0.55, 1.0)  # image-0 quad / photo side
    max_rotation: float = 30.0  # degrees, image 1 relative to image 0
    scale: tuple[float, float] = (0.7, 1.4)  # image-1 zoom relative to image 0
    max_shift: float = 0.15  # fraction of the crop
    perspective: float = 0.15  # corner jitter, fraction of the crop side
    gain: tuple[float, float] = (0.6, 1.4)
    bias: float = 0.15
    gamma: tuple[float, float] = (0.6, 1.6)
    ramp: float = 0.4  # max relative strength of the linear illumination ramp
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.5, 2.0)
    noise_std: float = 0.03
    jpeg_prob: float = 0.3
    jpeg_quality: tuple[int, int] = (20, 80)
    occlusion_prob: float = 0.4  # per image
    max_occluders: int = 3


def list_photos(root: str | Path, exclude: str = "", only: str = "") -> list[Path]:
    """Image files below ``root`` (recursive, sorted); ``exclude`` / ``only`` name a
    first-level sub-folder to leave out / keep (the held-out validation split)."""
    root = Path(root)
    if root.is_file():
        raise DataError(
            f"--data {root} is a file; pass the folder of photos (e.g. {root.parent})."
        )
    if not root.is_dir():
        raise DataError(f"photo folder {root} does not exist; pass --data <folder>.")
    files, figures = [], []
    for p in sorted(root.rglob("*")):
        if not is_image_file(p):
            continue
        top = p.relative_to(root).parts[0] if len(p.relative_to(root).parts) > 1 else ""
        if (exclude and top == exclude) or (only and top != only):
            continue
        (figures if _is_run_figure(p) else files).append(p)
    if figures and files:
        LOG.warning(
            "%s: %d figure(s) that `oamatcher-sfm reconstruct` drew into its "
            "output (first: %s) are left out: they are drawings, not photos",
            *(root, len(figures), figures[0]),
        )
    if not files:
        raise DataError(_no_photos(root, exclude, only, figures))
    return files


def _is_run_figure(path: Path) -> bool:
    """Whether ``path`` is a figure of a ``reconstruct`` output folder (the
    model and pairs plots beside its ``sparse/``)."""
    from ...io.colmap_model import run_models
    from ...sfm.output import DERIVED

    return (
        path.suffix == ".png" and path.name in DERIVED and bool(run_models(path.parent))
    )


def _no_photos(root: Path, exclude: str, only: str, figures: list[Path]) -> str:
    """Why ``list_photos`` found nothing, and what to do."""
    if figures:
        return (
            f"{root} holds no photo but the figures of a `oamatcher-sfm "
            f"reconstruct` output ({figures[0]}); pass the folder of its photos "
            f"as --data, or train on the reconstruction with --preset colmap "
            f"--data {figures[0].parent}."
        )
    if only:
        return (
            f"{root / only} holds no photo to validate on; put held-out photos in "
            "it, or remove it (every tenth photo is then held out)."
        )
    if exclude:
        return (
            f"{root} holds photos only in {exclude}/, which is held out for "
            "validation; put the training photos beside it."
        )
    return f"no image files found in {root}; pass a folder of photos as --data."


def _square(w: float, h: float) -> np.ndarray:
    return np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)


def sample_homographies(
    rng: np.random.Generator, photo_hw: tuple[int, int], cfg: HomographyConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(H_photo_to_0, H_photo_to_1), 3x3 float64, for a photo of size (h, w)."""
    ph, pw = photo_hw
    H_out, W_out = cfg.height, cfg.width
    aspect = W_out / H_out
    side = rng.uniform(*cfg.crop_scale)
    cw = min(pw, ph * aspect) * side  # crop with the output's aspect ratio
    ch = cw / aspect
    x0 = rng.uniform(0, pw - cw)
    y0 = rng.uniform(0, ph - ch)
    quad0 = _square(cw, ch) + [x0, y0]
    centre = quad0.mean(0)
    ang = math.radians(rng.uniform(-cfg.max_rotation, cfg.max_rotation))
    s = math.exp(rng.uniform(math.log(cfg.scale[0]), math.log(cfg.scale[1])))
    rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    shift = rng.uniform(-cfg.max_shift, cfg.max_shift, 2) * [cw, ch]
    # Image 1 shows the photo zoomed by s: its quad in the photo shrinks by 1/s.
    quad1 = (quad0 - centre) @ rot.T / s + centre + shift
    quad1 = quad1 + rng.uniform(-cfg.perspective, cfg.perspective, (4, 2)) * [cw, ch]
    jitter0 = rng.uniform(-0.5, 0.5, (4, 2)) * cfg.perspective * [cw, ch]
    quad0 = quad0 + jitter0
    # Photo quads map onto the centres of the output's corner pixels.
    out = _square(W_out - 1, H_out - 1).astype(np.float32)
    H0 = cv2.getPerspectiveTransform(quad0.astype(np.float32), out)
    H1 = cv2.getPerspectiveTransform(quad1.astype(np.float32), out)
    return H0.astype(np.float64), H1.astype(np.float64)


def _photometric(
    rng: np.random.Generator, img: np.ndarray, cfg: HomographyConfig
) -> np.ndarray:
    """Gain/bias/gamma, an illumination ramp, blur, noise and JPEG on (H, W) [0,1]."""
    h, w = img.shape
    img = np.clip(img * rng.uniform(*cfg.gain) + rng.uniform(-cfg.bias, cfg.bias), 0, 1)
    img = img ** rng.uniform(*cfg.gamma)
    ang = rng.uniform(0, 2 * math.pi)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    proj = (xs / w - 0.5) * math.cos(ang) + (ys / h - 0.5) * math.sin(ang)
    img = img * (1 + rng.uniform(-cfg.ramp, cfg.ramp) * proj)
    if rng.random() < cfg.blur_prob:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(*cfg.blur_sigma))
    img = img + rng.normal(0, rng.uniform(0, cfg.noise_std), img.shape)
    img = np.clip(img, 0, 1).astype(np.float32)
    if rng.random() < cfg.jpeg_prob:
        q = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", (img * 255).astype(np.uint8), [1, q])
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255
    return img


def _occlude(
    rng: np.random.Generator,
    img: np.ndarray,
    valid: np.ndarray,
    filler: np.ndarray,
    cfg: HomographyConfig,
) -> None:
    """Paste 1..max_occluders ellipses of ``filler`` texture or noise, in place."""
    h, w = img.shape
    for _ in range(int(rng.integers(1, cfg.max_occluders + 1))):
        mask = np.zeros((h, w), np.uint8)
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.uniform(0.05, 0.25) * w), int(rng.uniform(0.05, 0.25) * h))
        cv2.ellipse(mask, centre, axes, rng.uniform(0, 180), 0, 360, 1, -1)
        m = mask.astype(bool)
        if rng.random() < 0.7:
            img[m] = filler[m]
        else:
            img[m] = rng.uniform(0, 1) + rng.normal(0, 0.1, int(m.sum()))
        valid[m] = False


class HomographyPairs(torch.utils.data.Dataset):
    """Infinite-style map dataset: item ``n`` is a fresh random pair (seeded by n).

    Item keys: ``image0``, ``image1`` (1, H, W) float32 [0, 1]; ``H_0to1``,
    ``H_1to0`` (3, 3) float32; ``valid0``, ``valid1`` (H, W) bool; ``index`` int.
    """

    def __init__(
        self,
        photos: list[Path],
        cfg: HomographyConfig | None = None,
        seed: int = 0,
        length: int = 10**9,
    ):
        self.photos = list(photos)
        self.cfg = cfg or HomographyConfig()
        if self.cfg.height % 8 or self.cfg.width % 8:
            raise ValueError("height and width must be multiples of 8")
        self.seed = seed
        self.length = length
        self._cache = LRU(None, size=len(self.photos), max_bytes=PHOTO_CACHE_BYTES)
        self._unreadable: set[int] = set()  # warned about once, never read again
        # (long side, short side) of the network input; said once per process
        self._input = (
            max(self.cfg.width, self.cfg.height),
            min(self.cfg.width, self.cfg.height),
        )
        self._told_small = False

    def __len__(self) -> int:
        return self.length

    def _photo(self, k: int) -> np.ndarray:
        """(h, w) float32 gray of photo k, landscape (portrait photos rotated); an
        unreadable photo is left out with a warning and the next readable one
        taken, so that one bad file among many does not end a long run."""
        n = len(self.photos)
        for j in ((k + step) % n for step in range(n)):
            if j in self._unreadable:
                continue
            gray = self._cache.get(j, lambda j=j: self._read(self.photos[j]))
            if gray is not None:
                return gray.astype(np.float32) / 255
            self._unreadable.add(j)
        raise DataError(
            f"no photo of the {n} from {self.photos[0].parent} is readable and "
            f"{MIN_SIDE} px a side or more; replace them with readable photos."
        )

    def _read(self, path: Path) -> np.ndarray | None:
        """(h, w) uint8 gray of a photo, landscape; None (with a warning) for one
        that cannot be read or is too small to show anything (a pair of it would
        be a flat, blurred stretch: a thumbnail, an icon)."""
        try:
            rgb = read_image(path)
        except ImageError as err:
            LOG.warning("%s; training goes on without it", err)
            return None
        h, w = rgb.shape[:2]
        if min(h, w) < MIN_SIDE:
            LOG.warning(
                "photo %s is %dx%d pixels, under %d a side: training goes on "
                "without it",
                *(path, w, h, MIN_SIDE),
            )
            return None
        long, short = self._input
        if not self._told_small and (max(h, w) < long or min(h, w) < short):
            self._told_small = True
            LOG.warning(
                "photo %s (%dx%d) is smaller than the %dx%d network input: its "
                "pairs, and those of any photo as small, are upscaled",
                *(path, w, h, self.cfg.width, self.cfg.height),
            )
        g = (to_gray_float(rgb) * 255).astype(np.uint8)
        return np.ascontiguousarray(np.rot90(g)) if g.shape[0] > g.shape[1] else g

    def __getitem__(self, n: int) -> dict:
        cfg = self.cfg
        rng = np.random.default_rng([self.seed, int(n)])
        photo = self._photo(int(rng.integers(len(self.photos))))
        filler = self._photo(int(rng.integers(len(self.photos))))
        H0, H1 = sample_homographies(rng, photo.shape, cfg)
        size = (cfg.width, cfg.height)
        ones = np.ones(photo.shape, np.uint8)
        images, valids = [], []
        for H in (H0, H1):
            img = cv2.warpPerspective(
                photo,
                H,
                size,
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REFLECT_101,
            )
            val = cv2.warpPerspective(ones, H, size, flags=cv2.INTER_NEAREST) > 0
            images.append(img)
            valids.append(val)
        fill = cv2.resize(filler, size, interpolation=cv2.INTER_AREA)
        for img, val in zip(images, valids, strict=True):
            if rng.random() < cfg.occlusion_prob:
                _occlude(rng, img, val, fill, cfg)
        images = [_photometric(rng, img, cfg) for img in images]
        H_0to1 = H1 @ np.linalg.inv(H0)
        H_0to1 /= H_0to1[2, 2]
        H_1to0 = np.linalg.inv(H_0to1)
        return {
            "image0": torch.from_numpy(images[0])[None],
            "image1": torch.from_numpy(images[1])[None],
            "H_0to1": torch.from_numpy(H_0to1).float(),
            "H_1to0": torch.from_numpy(H_1to0 / H_1to0[2, 2]).float(),
            "valid0": torch.from_numpy(valids[0]),
            "valid1": torch.from_numpy(valids[1]),
            "index": int(n),
        }
