"""The people-facing matcher: image paths or arrays in, numpy matches out.

>>> m = Matcher(weights="random", conf=MatcherConfig(resize_max=640))
>>> out = m.match("a.jpg", "b.jpg")
>>> out["keypoints0"], out["keypoints1"], out["confidence"], out["overlap_mask0"]

Images are resized so the longer side is at most ``resize_max`` (never
upscaled), padded at the bottom/right to a multiple of 8 and the padded 1/8
cells masked out. Keypoints come back in the original image's pixels (centre of
the top-left pixel at (0, 0), DESIGN.md), refined there by patch alignment
(``photo_refine``). ``extract`` runs the backbone once per image so one image
can be matched against many (``match_features`` gives the network's matches).
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from operator import itemgetter
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import torch

from .errors import CheckpointError, DataError
from .eval import metrics
from .hardware import native_bf16
from .io.align import RefineConfig, kept_matches, refine_images
from .io.geometry import (
    ImagePoints,
    f_inliers,
    fit_homography,
    scale_points,
    turn,
    unturn_points,
    warp_image,
)
from .io.images import read_image, resize_max_side, shrink, to_gray_float
from .io.masks import ignored_cells, ignored_pixels
from .model.checkpoint import load_checkpoint, tensor_digest
from .model.config import PRESETS, preset
from .model.oamatcher import MatchOptions, OAMatcher

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "oamatcher_default.pt"
ImageInput = str | Path | np.ndarray
PRECISIONS = ("auto", "fp32", "bf16")  # MatcherConfig.precision


@dataclass(frozen=True)
class MatcherConfig:
    """How images are prepared and matched; the architecture is the checkpoint's."""

    resize_max: int | None = (
        840  # longer side after resizing (never upscaled); None: as is
    )
    pad_multiple: int = 8  # pad H and W up to a multiple of this (a multiple of 8)
    # auto (bf16 where the device computes it natively, `hardware.native_bf16`;
    # else fp32), fp32 or bf16
    precision: str = "auto"
    threshold: float | None = None  # overrides the checkpoint's coarse threshold rho
    device: str = "auto"  # auto (cuda if available, else cpu) | cpu | cuda[:i]
    preset: str = "paper"  # architecture of weights="random"
    batch_size: int = 4  # pairs per forward in match_pairs
    refine: bool = True  # run the refinement block (MRB); False: coarse matches
    max_matches: int | None = None  # most confident coarse matches kept per pair
    # Relative scales also tried per pair by match / match_pairs (not by extract /
    # match_features), for pairs whose scene scale differs: r < 1 (image 1 shows
    # the scene at r times image 0's scale) matches image 0 shrunk by r, r > 1
    # matches image 1 shrunk by 1 / r; of these tries and the images as given,
    # the one with the most F-RANSAC inliers is kept. Only a pair fewer than half
    # of whose matches are inliers as given is tried (`needs_search`). (): off.
    scale_search: tuple[float, ...] = ()
    # Also tried by match / match_pairs (not by extract / match_features), for the
    # pairs the scale search would try, after its tries:
    # image 1 warped into image 0's frame by the homography its matches fit best
    # (`RECTIFY_PX`, at least `RECTIFY_MIN_INLIERS` inliers) and matched again,
    # the try kept when it has more F-RANSAC inliers; for views of one plane
    # (facades, documents, aerial views) seen from far apart. False: off.
    rectify: bool = False
    # Also tried by match / match_pairs (not by extract / match_features), for the
    # pairs the scale search would try and those with fewer F-RANSAC inliers as
    # given than `TURN_MIN_INLIERS` (`needs_turns`), after the other tries: image 1
    # turned clockwise by 90, 180 and 270 degrees (`TURNS`, `io.geometry.turn`,
    # as `--upright search` turns it), its keypoints turned back, the try kept
    # when it has more F-RANSAC inliers; for photos taken sideways or upside
    # down, which the network does not match (it is not rotation invariant).
    # False: off.
    turn_search: bool = False
    # match / match_pairs (not match_features, which has no photos): each match
    # then refined in the images as given, at their full resolution
    # (`io/align.py`: image 1's keypoint aligned to image 0's patch under the
    # local affine map; the matches not aligned dropped, unless fewer than
    # `RefineConfig.min_refined` align), as the SfM commands and the benchmarks
    # refine them in the stored photos. False: the network's matches, which the
    # pipelines take (`make_matcher`), since they refine in the stored photos.
    photo_refine: bool = True

    def __post_init__(self) -> None:
        # Refused here, where the bad value is typed, not deep inside a match.
        check_config(self)
        scales = tuple(float(r) for r in self.scale_search)
        object.__setattr__(self, "scale_search", scales)  # a list keys caches alike


def grey_levels(array: np.ndarray) -> np.ndarray:
    """The pixels of an image array (of numbers, `image_array`) as `to_gray_float`
    reads them: bool, uint8, uint16 and floats as given; other integers (lists,
    int64 tensors) as the grey levels they hold, uint8 for 0..255, else uint16.

    Raises ValueError, in one sentence naming the values: integers outside
    0..65535, floats outside [0, 1] (as 0..255 floats are, which the network was
    not trained on) or NaN or infinite pixels, which leave no match."""
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise ValueError(
            "the image has NaN or infinite pixels; replace them (e.g. np.nan_to_num)"
        )
    if array.dtype.kind == "b" or array.dtype in (np.uint8, np.uint16):
        return array
    low, high = array.min().item(), array.max().item()
    if array.dtype.kind == "f":
        if low < -INTENSITY_SLACK or high > 1 + INTENSITY_SLACK:
            raise ValueError(
                f"the {array.dtype} image has values from {low:g} to {high:g}; "
                "give floats in [0, 1] (divide 0..255 floats by 255) or integers"
            )
        return array
    if low < 0 or high > np.iinfo(np.uint16).max:
        raise ValueError(
            f"the {array.dtype} image has values from {low} to {high}; give grey "
            "levels of 8 bits (0..255) or 16 bits (0..65535), or floats in [0, 1]"
        )
    return array.astype(np.uint8 if high <= np.iinfo(np.uint8).max else np.uint16)


def image_array(image: object) -> np.ndarray:
    """The pixels of a `Matcher` input: a path's (`read_image`), an array's (or
    a tensor's, a list's), as `grey_levels`. Raises ValueError, in one sentence,
    for anything else: no numbers, or not (H, W), (H, W, 1), RGB (H, W, 3) or
    RGBA (H, W, 4) with H, W >= 8 (torch's layouts named, `torch_layout`)."""
    if isinstance(image, str | Path):
        return read_image(image)
    array = np.asarray(numpy_of(image))
    if array.dtype.kind not in "biuf":  # bool, int, unsigned, float
        raise ValueError(
            f"image of type {type(image).__name__} ({array.dtype}): give a path or "
            "an array of numbers"
        )
    shape = array.shape
    layout = torch_layout(shape, isinstance(image, torch.Tensor))
    if layout:
        raise ValueError(f"image of shape {shape} is {layout}")
    if array.ndim not in (2, 3) or min(shape[:2]) < 8 or shape[2:3] not in SIDES:
        raise ValueError(
            f"image of shape {shape}: give (H, W), (H, W, 1), RGB (H, W, 3) or "
            "RGBA (H, W, 4), with H and W at least 8"
        )
    return grey_levels(array)


CHANNELS = (1, 3, 4)  # gray, RGB, RGBA
SIDES = ((), *((c,) for c in CHANNELS))  # shape[2:3] of the images taken


def numpy_of(value: object) -> object:
    """A tensor's values as numpy, on the CPU, floats numpy lacks (bfloat16) as
    float32; any other value as given."""
    if not isinstance(value, torch.Tensor):
        return value
    value = value.detach().cpu()
    if value.is_floating_point() and value.dtype not in NUMPY_FLOATS:
        value = value.float()
    return value.numpy()


NUMPY_FLOATS = (torch.float16, torch.float32, torch.float64)


def torch_layout(shape: tuple[int, ...], tensor: bool) -> str:
    """What is wrong with an image of ``shape`` in torch's layouts, channels-first
    (C, H, W) or a batch of one (1, C, H, W), and how to give it as (H, W, C)
    (for a tensor or, ``tensor`` False, an array); "" for other shapes."""
    what, fix = [], "image"
    if len(shape) == 4 and shape[0] == 1:
        what, fix, shape = ["a batch of one image"], "image[0]", shape[1:]
    if len(shape) == 3 and shape[2] not in CHANNELS and shape[0] in CHANNELS:
        what.append("channels-first")
        fix = f"{fix}.permute(1, 2, 0)" if tensor else f"np.moveaxis({fix}, 0, -1)"
    if not what:
        return ""
    return f"{' and '.join(what)}; give (H, W) or (H, W, C), e.g. {fix}"


def mask_array(mask: object, shape: tuple[int, int]) -> np.ndarray | None:
    """A `Matcher` mask (an array, tensor or list of (H, W) or (H, W, C); True or
    nonzero in any channel = ignore, as mask files, `io.masks.ignored_pixels`) as
    (H, W) bool, None for None. Raises ValueError, in one sentence, for a mask
    that is a path, not of the image's ``shape`` (H, W), not of numbers, or with
    NaN values. One that ignores every pixel leaves the image no match: the
    matching runs shrink and warp masks (`sfm/pair_run.py`), which may leave
    every pixel ignored; mask files that do are refused when read (`read_mask`).

    Nonzero, not the values: a 0 / 255 mask (as read from a mask file) would
    otherwise weigh each masked pixel 255 times and ignore every cell it touches.
    """
    if mask is None:
        return None
    if isinstance(mask, str | Path):
        raise ValueError(
            f"mask {mask} is a path; give its pixels, e.g. "
            "cv2.imread(path, cv2.IMREAD_UNCHANGED), nonzero = ignore"
        )
    array = np.asarray(numpy_of(mask))
    if array.shape[:2] != shape or array.ndim > 3 or array.dtype.kind not in "biuf":
        h, w = shape
        raise ValueError(
            f"mask of shape {array.shape} ({array.dtype}) for an image {h}x{w}: "
            "give an (H, W) array of the image's size, True or nonzero = ignore"
        )
    if array.dtype.kind == "f" and np.isnan(array).any():
        raise ValueError("the mask has NaN values; give True or nonzero = ignore")
    return ignored_pixels(array)


def is_blank(gray: np.ndarray) -> bool:
    """Whether an image (gray, in [0, 1]) has no texture at all: all its pixels
    within `BLANK_RANGE`. The network still finds a few matches in such an image,
    near its borders (from where the padding is), which nothing in it supports:
    a blank image gets none."""
    return float(gray.max() - gray.min()) < BLANK_RANGE


BLANK_RANGE = 0.5 / 255  # under half a grey level of 8 bits


# float pixels that resampling (area, linear) put just outside [0, 1] by rounding
INTENSITY_SLACK = 1e-3


def check_config(conf: MatcherConfig) -> None:
    """Raises ValueError, in one sentence naming the option, for a `MatcherConfig`
    value of the wrong type or one with which matching would find nothing (a
    longer side under 8 pixels: one padded cell; a threshold outside [0, 1]) or
    not run (a batch size under 1, an unknown precision, preset or device)."""
    _check_types(conf)
    if conf.resize_max is not None and conf.resize_max < 8:
        raise ValueError(
            f"resize_max {conf.resize_max}: give None (as given) or at least 8"
        )
    if conf.pad_multiple < 8 or conf.pad_multiple % 8:
        raise ValueError(f"pad_multiple {conf.pad_multiple}: give a multiple of 8")
    if conf.threshold is not None and not 0 <= conf.threshold <= 1:
        raise ValueError(
            f"threshold {conf.threshold}: give None (the checkpoint's) or a "
            "confidence between 0 and 1"
        )
    if conf.batch_size < 1:
        raise ValueError(f"batch_size {conf.batch_size}: give at least 1")
    if conf.max_matches is not None and conf.max_matches < 1:
        raise ValueError(f"max_matches {conf.max_matches}: give None or at least 1")
    bad = bad_scales(conf.scale_search)
    if bad:
        raise ValueError(
            f"scale_search {bad}: give relative scales in [1/8, 8] other than 1"
        )
    if conf.precision not in PRECISIONS:
        raise ValueError(f"precision {conf.precision!r}: use {', '.join(PRECISIONS)}")
    if conf.preset not in PRESETS:
        raise ValueError(f"preset {conf.preset!r}: use {', '.join(PRESETS)}")
    check_device_name(conf.device)


# the MatcherConfig fields of whole numbers -> whether they also take None
WHOLE_NUMBERS = {
    "resize_max": True,
    "pad_multiple": False,
    "batch_size": False,
    "max_matches": True,
}
# the fields of True / False
SWITCHES = ("refine", "rectify", "turn_search", "photo_refine")


def _check_types(conf: MatcherConfig) -> None:
    """Raises ValueError for a `MatcherConfig` field of the wrong type (a float or
    a string where a whole number goes, a string threshold, a lone scale)."""
    for name, none_ok in WHOLE_NUMBERS.items():
        value = getattr(conf, name)
        if not (_is_int(value) or (none_ok and value is None)):
            also = " or None" if none_ok else ""
            raise ValueError(f"{name} {value!r}: give a whole number{also}")
    if conf.threshold is not None and not _is_real(conf.threshold):
        raise ValueError(f"threshold {conf.threshold!r}: give a number or None")
    scales = conf.scale_search
    if not isinstance(scales, tuple | list) or not all(map(_is_real, scales)):
        raise ValueError(
            f"scale_search {scales!r}: give a tuple of relative scales, e.g. (0.5, 2)"
        )
    for name in SWITCHES:
        if not isinstance(getattr(conf, name), bool):
            raise ValueError(f"{name} {getattr(conf, name)!r}: give True or False")


def _is_int(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _is_real(value: object) -> bool:
    return _is_int(value) or isinstance(value, float | np.floating)


def check_device_name(name: object) -> None:
    """Raises ValueError, in one sentence, for a device that is not auto, cpu or
    cuda[:i] (the devices the matcher runs on)."""
    kind, _, index = name.partition(":") if isinstance(name, str) else ("", "", "")
    if name in ("auto", "cpu") or (kind == "cuda" and (not index or index.isdigit())):
        return
    raise ValueError(f"device {name!r}: use auto, cpu or cuda[:i]")


def _pick_device(name: str) -> torch.device:
    """The torch device of `MatcherConfig.device`; ValueError, in one sentence, for
    a name torch does not know or a GPU this machine does not have."""
    check_device_name(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"device {name!r}: this machine has no CUDA GPU that torch can use; "
            "use device='cpu' or 'auto'"
        )
    return device


def _valid_cells(h: int, w: int, hp: int, wp: int) -> torch.Tensor:
    """(hp/8, wp/8) bool: cells whose centre pixel (8i + 3.5) lies in the image."""
    rows = torch.arange(hp // 8) * 8 + 4 < h
    cols = torch.arange(wp // 8) * 8 + 4 < w
    return rows[:, None] & cols[None, :]


def check_arguments(weights: object, conf: object, model: object) -> None:
    """Raises ValueError, in one sentence, for `Matcher` arguments of the wrong
    type: a ``conf`` that is no `MatcherConfig` (a dict, as hloc's confs are),
    ``weights`` that are no path, None or "random", a ``model`` no OAMatcher."""
    if conf is not None and not isinstance(conf, MatcherConfig):
        hint = ", e.g. MatcherConfig(**conf)" if isinstance(conf, Mapping) else ""
        raise ValueError(
            f"conf of type {type(conf).__name__}: give a MatcherConfig{hint}"
        )
    empty = isinstance(weights, str) and not weights.strip()
    if empty or not (weights is None or isinstance(weights, str | Path)):
        raise ValueError(
            f"weights {weights!r}: give None (the shipped checkpoint), the path of "
            "a checkpoint or 'random'"
        )
    if model is not None and not isinstance(model, OAMatcher):
        raise ValueError(
            f"model of type {type(model).__name__}: give an OAMatcher, or leave it "
            "out and give weights"
        )


FEATURES = ("coarse", "fine", "mask")  # the `Matcher.extract` keys matching takes


def check_features(name: str, feats: object) -> None:
    """Raises ValueError, in one sentence, for ``feats`` (named ``name``) that are
    not `Matcher.extract` output, as images are."""
    if not isinstance(feats, Mapping) or not all(k in feats for k in FEATURES):
        raise ValueError(
            f"{name} of type {type(feats).__name__} is no extract() output: give "
            "matcher.extract(image), or match images with matcher.match"
        )


class Matcher:
    """OAMatcher for people: ``match``, ``extract`` + ``match_features``, batches.

    ``weights``: None (the shipped default checkpoint), a checkpoint path, or
    ``"random"`` (untrained ``conf.preset`` from seed 0, for tests and benchmarks);
    ``model``: an :class:`OAMatcher` to use instead. ``device`` "auto" defers
    to ``conf.device``.
    """

    def __init__(
        self,
        weights: str | Path | None = None,
        conf: MatcherConfig | None = None,
        device: str = "auto",
        model: OAMatcher | None = None,
    ):
        check_arguments(weights, conf, model)
        self.conf = conf if conf is not None else MatcherConfig()
        self.device = _pick_device(device if device != "auto" else self.conf.device)
        if model is None:
            model = self._load(weights)
        else:
            model = copy.deepcopy(model)
        self.weights_digest = tensor_digest(model.state_dict())
        precision = self.conf.precision
        if precision == "auto":
            precision = "bf16" if native_bf16(self.device) else "fp32"
        self.precision = precision
        self.model = prepare_for_inference(model, self.device, precision)

    def _load(self, weights: str | Path | None) -> OAMatcher:
        if weights == "random":
            # Seeded, so that two runs with random weights share one identity.
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)
                return OAMatcher(preset(self.conf.preset))
        path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
        if weights is None and not path.is_file():
            raise CheckpointError(
                f"the default checkpoint {path} is missing (reinstall "
                "oamatcher-sfm); or pass weights='path/to/checkpoint.pt'"
            )
        return load_checkpoint(path, "cpu")[0]

    def signature(self) -> str:
        """The matcher's identity, stored with every cached pair: the sha256 of
        its tensors and the settings that change the matches."""
        conf = self.conf
        return (
            (
                f"oamatcher sha256={self.weights_digest} resize_max={conf.resize_max} "
                f"pad_multiple={conf.pad_multiple} threshold={conf.threshold} "
                f"refine={conf.refine} max_matches={conf.max_matches} "
                f"precision={self.precision}"
            )
            + (f" scale_search={conf.scale_search}" if conf.scale_search else "")
            + (" rectify" if conf.rectify else "")
            + (" turn_search" if conf.turn_search else "")
            + (" photo_refine" if conf.photo_refine else "")
        )

    def _options(self) -> MatchOptions:
        """The `OAMatcher.match_features` options from `conf`."""
        conf = self.conf
        return MatchOptions(conf.threshold, conf.refine, conf.max_matches)

    # -- images -> tensors ------------------------------------------------
    def _prepare(
        self, image: ImageInput, mask: np.ndarray | None = None
    ) -> dict[str, Any]:
        photo = to_gray_float(image_array(image))
        h0, w0 = photo.shape
        gray, scale = resize_max_side(photo, self.conf.resize_max)
        mask = mask_array(mask, (h0, w0))
        # base_scale: the scale of the first try of a scale search (`_shrunk`);
        # photo: the image as given, gray, for `photo_refine`
        return {
            "gray": gray,
            "size": (w0, h0),
            "scale": scale,
            "base_scale": scale,
            "blank": is_blank(photo),
            "ignore": mask,
            "photo": photo if self.conf.photo_refine else None,
        }

    def _batch(
        self, prepared: list[dict[str, Any]]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        m = self.conf.pad_multiple
        hp = max(-(-p["gray"].shape[0] // m) * m for p in prepared)
        wp = max(-(-p["gray"].shape[1] // m) * m for p in prepared)
        images = torch.zeros(len(prepared), 1, hp, wp)
        masks = torch.zeros(len(prepared), hp // 8, wp // 8, dtype=torch.bool)
        for k, p in enumerate(prepared):
            h, w = p["gray"].shape
            images[k, 0, :h, :w] = torch.from_numpy(np.ascontiguousarray(p["gray"]))
            masks[k] = _valid_cells(h, w, hp, wp)
            if p.get("ignore") is not None:
                cells = ignored_cells(p["ignore"], (h, w), (hp // 8, wp // 8))
                masks[k] &= ~torch.from_numpy(cells)
        return images.to(self.device), masks.to(self.device)

    # -- public API -------------------------------------------------------
    @torch.inference_mode()
    def extract(
        self, image: ImageInput, mask: np.ndarray | None = None
    ) -> dict[str, Any]:
        """Backbone features of one image, reusable against many partners.

        ``mask`` (H, W) bool of the image, True = ignore (``io/masks.py``): its
        1/8 cells are left out of matching.

        Returns ``coarse`` (1, h, w, C), ``fine`` (1, C_f, 4h, 4w) tensors,
        ``mask`` (1, h, w) bool (unpadded cells), ``size`` (W, H) of the
        original image, ``scale`` (sx, sy) of the resize, ``blank`` (`is_blank`:
        no matches) and ``features_of``, the weights and precision that computed
        them (:meth:`match_features` takes only its own).
        """
        p = self._prepare(image, mask)
        images, masks = self._batch([p])
        feats = self.model.extract(images)
        return {
            **feats,
            "mask": masks,
            "size": p["size"],
            "scale": p["scale"],
            "blank": p["blank"],
            "features_of": self._features_of,
        }

    @property
    def _features_of(self) -> str:
        """What makes this matcher's features its own: its weights and precision."""
        return f"sha256={self.weights_digest} precision={self.precision}"

    @torch.inference_mode()
    def match_features(
        self, feats0: dict[str, Any], feats1: dict[str, Any]
    ) -> dict[str, np.ndarray]:
        """Match two :meth:`extract` outputs; same keys as :meth:`match`.

        Raises ValueError for features another matcher extracted (other weights
        or precision), whose matches would mean nothing.
        """
        for name, feats in (("feats0", feats0), ("feats1", feats1)):
            check_features(name, feats)
            theirs = feats.get("features_of", self._features_of)
            if theirs != self._features_of:
                raise ValueError(
                    f"{name} were extracted by another matcher ({theirs}), not this "
                    f"one ({self._features_of}); extract them with this matcher"
                )
        out = self.model.match_features(
            {k: feats0[k] for k in FEATURES},
            {k: feats1[k] for k in FEATURES},
            self._options(),
        )
        return self._to_numpy(out, 0, feats0, feats1)

    def match(
        self,
        image0: ImageInput,
        image1: ImageInput,
        mask0: np.ndarray | None = None,
        mask1: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Match two images (paths or arrays, `image_array`: uint8, uint16, bool,
        float in [0, 1] or other integers of 0..65535, `grey_levels`; colour as
        RGB, so cv2.imread's BGR is converted first, cv2.COLOR_BGR2RGB);
        ``mask0``, ``mask1`` as in :meth:`extract`.

        Returns ``keypoints0``, ``keypoints1`` (M, 2) float32 in original
        pixels (``keypoints1`` refined in the images with ``photo_refine``),
        ``confidence`` (M,) float32, ``overlap_mask0`` (h0, w0) and
        ``overlap_mask1`` bool (the 1/8 grid of the resized, padded image).
        """
        return self.match_pairs([(image0, image1)], [(mask0, mask1)])[0]

    @torch.inference_mode()
    def match_pairs(
        self,
        pairs: Iterable[tuple[ImageInput, ImageInput]],
        masks: Iterable[tuple[np.ndarray | None, np.ndarray | None]] | None = None,
    ) -> list[dict[str, np.ndarray]]:
        """Match many pairs of any sizes, in order, as :meth:`match` matches each
        (within float noise): of each ``conf.batch_size`` pairs, those whose
        images are of one padded size share a forward; ``masks``: per pair, the
        two images' masks (or None), as in :meth:`extract`. Both are lists or
        other iterables (a generator, a zip) of 2-tuples.
        """
        results = []
        pairs = two_each(pairs, "pair", "(image0, image1) per pair")
        if masks is None:
            masks = [(None, None)] * len(pairs)
        masks = two_each(masks, "mask pair", MASK_PAIRS)
        if len(masks) != len(pairs):
            raise ValueError(
                f"{len(masks)} mask pairs for {len(pairs)} image pairs: give one "
                f"{MASK_PAIRS}"
            )
        both = list(zip(pairs, masks, strict=True))
        for start in range(0, len(pairs), self.conf.batch_size):
            chunk = both[start : start + self.conf.batch_size]
            p0 = [self._prepare(a, m) for (a, _), (m, _) in chunk]
            p1 = [self._prepare(b, m) for (_, b), (_, m) in chunk]
            out: list[dict[str, np.ndarray]] = [{}] * len(chunk)
            # Padding changes the backbone's cells next to it: a pair is batched
            # only with pairs padded as it is alone, so that it matches as alone.
            sizes = [
                (self._padded(a), self._padded(b)) for a, b in zip(p0, p1, strict=True)
            ]
            for group in same_size_groups(sizes):
                ours = [p0[k] for k in group], [p1[k] for k in group]
                for k, res in zip(group, self._match_group(*ours), strict=True):
                    out[k] = res
            results.extend(out)
        return results

    def _padded(self, prepared: dict[str, Any]) -> tuple[int, int]:
        """(H, W) of a prepared image padded alone to `MatcherConfig.pad_multiple`."""
        m = self.conf.pad_multiple
        return tuple(-(-n // m) * m for n in prepared["gray"].shape)

    def _match_group(
        self, p0: list[dict[str, Any]], p1: list[dict[str, Any]]
    ) -> list[dict[str, np.ndarray]]:
        """The results of pairs (``p0[k]``, ``p1[k]``) whose images 0, and whose
        images 1, are of one padded size (`same_size_groups`), in one forward."""
        im0, m0 = self._batch(p0)
        im1, m1 = self._batch(p1)
        f0, f1 = self.model.extract_pair(im0, im1)
        f0, f1 = {**f0, "mask": m0}, {**f1, "mask": m1}
        best = self._match_batch(f0, f1, p0, p1)
        todo, turns = [], []
        if self._searching:
            todo = [k for k, (res, n) in enumerate(best) if needs_search(res, n)]
        if self.conf.turn_search:
            turns = [k for k, (res, n) in enumerate(best) if needs_turns(res, n)]
        if todo and self.conf.scale_search:
            self._search_scales(best, todo, (f0, f1), (p0, p1))
        for k in todo if self.conf.rectify else ():
            tried = self._rectified(best[k][0], f0, k, p0[k], p1[k])
            best[k] = max(best[k], tried, key=itemgetter(1))  # ties: as given
        if turns:
            self._search_turns(best, turns, f0, (p0, p1))
        results = []
        for k, (res, _) in enumerate(best):
            photos = p0[k]["photo"], p1[k]["photo"]
            results.append(
                in_photos(res, *photos, p1[k]) if photos[0] is not None else res
            )
        return results

    @property
    def _searching(self) -> bool:
        """Whether match_pairs compares tries of a pair (scale search, rectify,
        turn search)."""
        conf = self.conf
        return bool(conf.scale_search) or conf.rectify or conf.turn_search

    def _rectified(
        self, given: dict, f0: dict, k: int, p0: dict, p1: dict
    ) -> tuple[dict[str, np.ndarray], int]:
        """The try of `MatcherConfig.rectify` for pair ``k`` of the batch (its best
        matches so far ``given``; features ``f0`` of image 0 as given) and its
        inliers; (given, -1) when its matches fit no homography."""
        H = rectifying_homography(given, 2 / sum(p1["base_scale"]))
        if H is None:
            return given, -1
        q1 = _warped(p1, H, p0)
        g1 = self._extract_batch([q1])
        out = self.model.match_features(_select(f0, [k]), g1, self._options())
        res = unwarped(self._to_numpy(out, 0, p0, q1), H, p1["size"])
        # the try's grid of image 1 is image 0's frame: keep the prediction on 1's
        res["overlap_mask1"] = given["overlap_mask1"]
        return res, self._inliers(res, p0, p1)

    def _search_scales(self, best: list, todo: list[int], feats, prepared) -> None:
        """Replace ``best[k]`` for k in ``todo`` by the try of the scale search
        with more inliers (the side shrunk is extracted again, in batches of one
        padded size, as `match_pairs` batches)."""
        for r in self.conf.scale_search:
            side = 0 if r < 1 else 1  # the image shrunk
            shrunk = [_shrunk(prepared[side][k], min(r, 1 / r)) for k in todo]
            for group in same_size_groups([self._padded(q) for q in shrunk]):
                rows = [todo[i] for i in group]
                q = [[p[k] for k in rows] for p in prepared]
                q[side] = [shrunk[i] for i in group]
                g = [_select(f, rows) for f in feats]
                g[side] = self._extract_batch(q[side])
                for k, tried in zip(rows, self._match_batch(*g, *q), strict=True):
                    best[k] = max(best[k], tried, key=itemgetter(1))  # ties: as given

    def _search_turns(self, best: list, todo: list[int], f0: dict, prepared) -> None:
        """Replace ``best[k]`` for k in ``todo`` by the try of the turn search
        (image 1 turned, extracted in batches of one padded size) with more
        inliers, its keypoints1 turned back (`turned_back`)."""
        p0, p1 = prepared
        for t in TURNS:
            turned = [_turned(p1[k], t) for k in todo]
            for group in same_size_groups([self._padded(q) for q in turned]):
                rows, q1 = [todo[i] for i in group], [turned[i] for i in group]
                g1 = self._extract_batch(q1)
                q0 = [p0[k] for k in rows]
                tries = self._match_batch(_select(f0, rows), g1, q0, q1)
                for k, (res, inliers) in zip(rows, tries, strict=True):
                    back = turned_back(res, t, p1[k]["size"], best[k][0])
                    best[k] = max(best[k], (back, inliers), key=itemgetter(1))

    def _extract_batch(self, prepared: list[dict[str, Any]]) -> dict[str, Any]:
        images, masks = self._batch(prepared)
        return {**self.model.extract(images), "mask": masks}

    def _match_batch(
        self,
        f0: dict[str, Any],
        f1: dict[str, Any],
        p0: list[dict[str, Any]],
        p1: list[dict[str, Any]],
    ) -> list[tuple[dict[str, np.ndarray], int]]:
        """Each pair's results and, when a scale search compares tries, its
        F-RANSAC inliers (pixels of the images as given to the search's first
        try, so that tries at other scales are judged alike)."""
        out = self.model.match_features(f0, f1, self._options())
        results = []
        for k in range(len(p0)):
            res = self._to_numpy(out, k, p0[k], p1[k])
            inliers = self._inliers(res, p0[k], p1[k]) if self._searching else 0
            results.append((res, inliers))
        return results

    @staticmethod
    def _inliers(res: dict[str, np.ndarray], p0: dict, p1: dict) -> int:
        """F-RANSAC inliers of a try, in pixels of the images as given to the
        first try, so that tries at other scales or warps are judged alike."""
        k0, k1 = (
            scale_points(res[f"keypoints{i}"], p["base_scale"])
            for i, p in ((0, p0), (1, p1))
        )
        return f_inliers(k0, k1, SEARCH_INLIER_PX)

    @staticmethod
    def _to_numpy(out, k: int, p0: dict[str, Any], p1: dict[str, Any]):
        sel = out["batch_indexes"] == k
        if p0.get("blank") or p1.get("blank"):
            sel = torch.zeros_like(sel)  # the network's guesses from padding alone
        res = {}
        for name, p in (("0", p0), ("1", p1)):
            kp = out["keypoints" + name][sel].float().cpu().numpy()
            kp = scale_points(kp, (1.0 / p["scale"][0], 1.0 / p["scale"][1]))
            w, h = p["size"]
            kp[:, 0] = kp[:, 0].clip(-0.5, w - 0.5)
            kp[:, 1] = kp[:, 1].clip(-0.5, h - 0.5)
            res["keypoints" + name] = kp.astype(np.float32)
            res["overlap_mask" + name] = out["overlap_mask" + name][k].cpu().numpy()
        res["confidence"] = out["confidence"][sel].float().cpu().numpy()
        return res


PHOTO_REFINE = RefineConfig()  # `MatcherConfig.photo_refine`: the SfM default


def in_photos(
    matches: dict[str, np.ndarray], photo0: np.ndarray, photo1: np.ndarray, p1: dict
) -> dict[str, np.ndarray]:
    """``matches`` with image 1's keypoints refined in the gray images as given
    (`MatcherConfig.photo_refine`); ``p1``: image 1 as prepared (its scale)."""
    k0, k1 = matches["keypoints0"], matches["keypoints1"]
    scale = 2 / sum(p1["base_scale"])  # pixels of image 1 per matching pixel
    views = ImagePoints(photo0, k0), ImagePoints(photo1, k1)
    align = refine_images(*views, PHOTO_REFINE, scale)
    keep, points = kept_matches(align, k1, PHOTO_REFINE)
    out = dict(matches)
    out["keypoints0"], out["confidence"] = k0[keep], matches["confidence"][keep]
    out["keypoints1"] = points[keep].astype(np.float32)
    return out


SEARCH_INLIER_PX = 2.0  # F-RANSAC threshold of the scale search, matching pixels (as
# the turn search's, `sfm/upright.py`)
SEARCH_BELOW = 0.5  # a pair is searched when fewer of its matches than this are inliers


def needs_search(matches: dict[str, np.ndarray], inliers: int) -> bool:
    """Whether the scale search tries a pair matched as given: when fewer than
    half of its matches (or than 8) are F-RANSAC inliers. A pair most of whose
    matches fit one geometry is matched already; the others cost the tries."""
    return inliers < max(8.0, SEARCH_BELOW * len(matches["keypoints0"]))


# `turn_search` tries the pairs with fewer inliers as given, as `--upright search`
# does (its `UprightConfig.min_inliers`): the junk matches of a turned photo are
# few, and half of them may fit a fundamental matrix at `SEARCH_INLIER_PX`
TURN_MIN_INLIERS = 50


def needs_turns(matches: dict[str, np.ndarray], inliers: int) -> bool:
    """Whether the turn search tries a pair matched as given: when the scale
    search would (`needs_search`) or its inliers are under `TURN_MIN_INLIERS`."""
    return needs_search(matches, inliers) or inliers < TURN_MIN_INLIERS


RECTIFY_PX = 3.0  # homography RANSAC threshold of `rectify`, matching pixels
RECTIFY_MIN_INLIERS = 12  # fewer homography inliers: no rectified try


def rectifying_homography(matches: dict, scale1: float) -> np.ndarray | None:
    """The homography (stored pixels of image 0 -> of image 1) that ``matches`` fit,
    or None (`io.geometry.fit_homography`); ``scale1``: stored pixels of image 1
    per matching pixel."""
    k0, k1 = matches["keypoints0"], matches["keypoints1"]
    return fit_homography(k0, k1, RECTIFY_PX * scale1, RECTIFY_MIN_INLIERS)


def _warped(p1: dict, H: np.ndarray, p0: dict) -> dict[str, Any]:
    """Prepared image 1 (as given) resampled by H (stored pixels 0 -> 1) onto the
    frame image 0 is matched in: its pixels, size and scale are image 0's, its
    mask the pixels that show no part of image 1 or that image 1's mask hides."""
    s0, s1 = _scaling(p0["base_scale"]), _scaling(p1["base_scale"])
    # frame pixel -> stored pixel of 0 -> stored of 1 -> matched pixel of 1
    to1 = s1 @ H @ np.linalg.inv(s0)
    h0, w0 = p0["gray"].shape
    mask = p1.get("ignore")
    if mask is not None:  # in stored pixels: onto the matched ones
        size = p1["gray"].shape[::-1]
        mask = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)
        mask = mask > 0
    gray, outside = warp_image(p1["gray"], to1, (w0, h0), mask)
    scale = p0["base_scale"]
    return {**p0, "gray": gray, "scale": scale, "base_scale": scale, "ignore": outside}


def unwarped(
    matches: dict[str, np.ndarray], H: np.ndarray, size1: tuple[int, int]
) -> dict[str, np.ndarray]:
    """The matches of a rectified try, keypoints1 mapped by H from image 0's frame
    into image 1 (of (w, h) ``size1``), those that leave it dropped."""
    kp1 = metrics.warp_points(matches["keypoints1"], H)
    w, h = size1
    keep = (kp1 >= -0.5).all(1) & (kp1[:, 0] <= w - 0.5) & (kp1[:, 1] <= h - 0.5)
    out = dict(matches)
    out["keypoints1"] = kp1[keep].astype(np.float32)
    for key in ("keypoints0", "confidence"):
        out[key] = np.asarray(matches[key])[keep]
    return out


TURNS = (1, 2, 3)  # the clockwise quarter turns of image 1 `turn_search` tries


def _turned(prepared: dict[str, Any], t: int) -> dict[str, Any]:
    """A prepared image (`Matcher._prepare`) turned clockwise by ``t`` quarter
    turns for a try of the turn search: its pixels, mask, size and scales."""
    ignore = prepared.get("ignore")
    swap = (lambda pair: pair[::-1]) if t % 2 else (lambda pair: pair)
    return {
        **prepared,
        "gray": turn(prepared["gray"], t),
        "ignore": None if ignore is None else turn(ignore, t),
        "size": swap(prepared["size"]),
        "scale": swap(prepared["scale"]),
        "base_scale": swap(prepared["base_scale"]),
    }


def turned_back(
    matches: dict[str, np.ndarray], t: int, size1: tuple[int, int], given: dict
) -> dict[str, np.ndarray]:
    """The matches of a try with image 1 (of (w, h) ``size1``) turned by ``t``,
    keypoints1 turned back into image 1 as given; the overlap mask of image 1
    that of the matches ``given`` (the try's is on the turned grid)."""
    out = dict(matches)
    out["keypoints1"] = unturn_points(matches["keypoints1"], t, size1)
    out["overlap_mask1"] = given["overlap_mask1"]
    return out


def _scaling(scale: tuple[float, float]) -> np.ndarray:
    """The 3x3 map of `scale_points` (pixel centres onto pixel centres)."""
    sx, sy = scale
    return np.array([[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1.0]])


MASK_PAIRS = "(mask0, mask1) per pair, (None, None) for a pair without masks"


def two_each(items: Iterable[Any], item: str, form: str) -> list[Any]:
    """``items`` as a list of pairs. Raises ValueError, in one sentence, for items
    that are no iterable or the first ``item`` that is not a tuple or list of two,
    as a flat list of images is (the pairs' ``form`` named)."""
    try:
        listed = list(items)
    except TypeError:
        raise ValueError(
            f"{type(items).__name__} for the {item}s: give a list of one {form}"
        ) from None
    for k, pair in enumerate(listed):
        if not isinstance(pair, tuple | list) or len(pair) != 2:
            kind = repr(pair) if isinstance(pair, str | Path) else type(pair).__name__
            size = f" of {len(pair)}" if isinstance(pair, tuple | list) else ""
            raise ValueError(f"{item} {k} is {kind}{size}: give one {form}")
    return listed


def same_size_groups(sizes: list[Any]) -> list[list[int]]:
    """The indices of ``sizes`` grouped by equal size, each group in order, the
    groups in the order of their first index: ``[a, b, a] -> [[0, 2], [1]]``."""
    groups: dict[Any, list[int]] = {}
    for k, size in enumerate(sizes):
        groups.setdefault(size, []).append(k)
    return list(groups.values())


def _select(feats: dict[str, Any], rows: list[int]) -> dict[str, Any]:
    """The batch rows ``rows`` of a features dict (tensors with a batch axis)."""
    index = torch.tensor(rows, device=feats["coarse"].device)
    return {k: v.index_select(0, index) for k, v in feats.items()}


def _shrunk(prepared: dict[str, Any], factor: float) -> dict[str, Any]:
    """A prepared image (`Matcher._prepare`) shrunk by ``factor`` < 1 for a try of
    the scale search; its ``base_scale`` stays that of the first try."""
    gray, (sx, sy) = shrink(prepared["gray"], factor)
    scale = (prepared["scale"][0] * sx, prepared["scale"][1] * sy)
    return {**prepared, "gray": gray, "scale": scale}


def prepare_for_inference(
    model: OAMatcher, device: torch.device, precision: str
) -> OAMatcher:
    """``model`` in eval mode, batch norms folded into the convs, on ``device``.

    The backbone runs channels-last on CPUs and with bf16 (the oneDNN kernels'
    layout); ``bf16``: weights in bfloat16; the dual-softmaxes, OAPM thresholds,
    linear-attention sums and the refinement outputs stay float32 inside the model.
    """
    model.eval()
    model.backbone = model.backbone.fused()
    model.to(device)
    if precision == "bf16":
        model.to(torch.bfloat16)
    if precision == "bf16" or device.type == "cpu":
        model.backbone.to(memory_format=torch.channels_last)
    return model


MATCHERS = ("oamatcher", "sift")


class PairMatcher(Protocol):
    """What matching needs: `Matcher` (and anything with its `match` signature)."""

    def match(self, image0: Any, image1: Any) -> dict[str, np.ndarray]: ...


def matcher_signature(matcher: object) -> str:
    """The identity a matcher's outputs are cached under: its `signature()`, else
    its type and settings."""
    sig = getattr(matcher, "signature", None)
    if callable(sig):
        sig = sig()
    return (
        str(sig) if sig else f"{type(matcher).__name__} {getattr(matcher, 'conf', '')}"
    )


AS_GIVEN = 0  # `make_matcher(resize_max=AS_GIVEN)`: images are matched unresized


def make_matcher(
    kind: str = "oamatcher",
    weights: str | Path | None = None,
    device: str = "auto",
    resize_max: int | None = None,
    settings: Mapping[str, Any] | None = None,
):
    """The one factory of the matchers the pipelines run: `Matcher` or `SiftMatcher`.

    weights: None (the shipped checkpoint), a .pt path, or "random" (plumbing only);
    resize_max: longer side images are matched at (None: the matcher's default;
    `AS_GIVEN`: as given, for callers that resize them first);
    settings: other `MatcherConfig` fields of oamatcher, `max_matches` (most
    confident coarse matches kept per pair; None: all), `scale_search`, `rectify`
    and `precision`.
    Every returned matcher has `signature()`, its identity in match caches.

    Raises:
        DataError: an unknown `kind`, a scale search or precision that `kind`
            does not have, a setting `MatcherConfig` refuses or a device this
            machine lacks (`matcher_config`).
        CheckpointError: the weights file is missing, corrupt or does not fit.
    """
    conf = matcher_config(kind, weights, device, resize_max, settings)
    if conf is None:
        from .baselines import SiftConfig, SiftMatcher

        return SiftMatcher(SiftConfig(resize_max=resize_max or None))
    return Matcher(weights=weights, device=device, conf=conf)


def matcher_config(  # noqa: PLR0913 (make_matcher's arguments, checked alone)
    kind: str,
    weights: str | Path | None,
    device: str,
    resize_max: int | None,
    settings: Mapping[str, Any] | None,
) -> MatcherConfig | None:
    """The `MatcherConfig` `make_matcher` builds for oamatcher (None for sift),
    every setting and the weights path checked, the weights not loaded: what a
    run checks before it makes its output (`check_matcher_for`).

    Raises:
        DataError, CheckpointError: as `make_matcher`, in one sentence.
    """
    from .errors import DataError

    settings = dict(settings or {})
    scale_search = check_scale_search(kind, settings.pop("scale_search", ()))
    check_rectify(kind, settings.get("rectify", False))
    if kind != "oamatcher":
        settings.pop("rectify", None)
    precision = settings.pop("precision", "auto")
    if precision not in PRECISIONS:
        raise DataError(f"--precision {precision}: use {', '.join(PRECISIONS)}")
    if precision != "auto" and kind != "oamatcher":
        raise oamatcher_only("--precision", kind)
    if kind == "sift":
        return None
    if kind != "oamatcher":
        raise DataError(f"unknown matcher {kind!r}; use one of {', '.join(MATCHERS)}")
    check_weights_path(weights)
    try:
        conf = MatcherConfig(photo_refine=False)  # the pipelines refine in the photos
        if resize_max is not None:
            conf = replace(conf, resize_max=resize_max or None)
        conf = replace(conf, **settings, scale_search=scale_search, precision=precision)
        _pick_device(device if device != "auto" else conf.device)
    except ValueError as err:
        raise DataError(str(err)) from None
    return conf


def check_weights_path(weights: str | Path | None) -> None:
    """Raises CheckpointError when the checkpoint `make_matcher` would load is
    not there (the shipped one, or a path given)."""
    if weights is None and not DEFAULT_WEIGHTS.is_file():
        raise CheckpointError(
            f"the default checkpoint {DEFAULT_WEIGHTS} is missing (reinstall "
            "oamatcher-sfm); or pass --weights PATH.pt, or --matcher sift for "
            "the SIFT baseline"
        )
    if weights not in (None, "random") and not Path(weights).is_file():
        raise CheckpointError(
            f"weights file {weights} does not exist; pass a checkpoint .pt "
            "(or --weights random to test the plumbing)"
        )


def bad_scales(scales: tuple[float, ...]) -> list[float]:
    """The relative scales a scale search cannot try: outside [1/8, 8], or 1."""
    return [r for r in scales if not 1 / 8 <= r <= 8 or r == 1]


def check_scale_search(kind: str, scales: Any) -> tuple[float, ...]:
    """`scales` as the tuple `MatcherConfig.scale_search` takes.

    Raises:
        DataError: a search for another matcher than oamatcher, or a scale
            outside [1/8, 8] or of 1, in one sentence.
    """
    from .errors import DataError

    try:
        scales = tuple(float(r) for r in scales or ())
    except (TypeError, ValueError):
        raise DataError(
            f"scale_search {scales!r}: give relative scales, e.g. (0.5, 2)"
        ) from None
    if scales and kind != "oamatcher":
        raise oamatcher_only("--scale-search", kind)
    bad = bad_scales(scales)
    if bad:
        raise DataError(
            f"--scale-search {' '.join(f'{r:g}' for r in bad)}: give relative "
            "scales between 0.125 and 8 other than 1, e.g. 0.5 2"
        )
    return scales


def check_rectify(kind: str, rectify: bool) -> None:
    """Raises DataError when `rectify` is asked of another matcher than oamatcher."""
    if rectify and kind != "oamatcher":
        raise oamatcher_only("--rectify", kind)


def check_max_matches(kind: str, max_matches: int | None, default: int | None):
    """Raises DataError when a cap of matches other than the command's `default`
    (or `all`, None) is asked of another matcher than oamatcher: the cap is of the
    network's matches, which the refinement costs time in proportion to; SIFT keeps
    every match its ratio test passes, as COLMAP does, so that it stays the
    baseline the figures compare with. (From the command line, where a default
    typed can be told from one left out: `check_given_matcher_options`.)"""
    if kind != "oamatcher" and max_matches not in (None, default):
        raise oamatcher_only("--max-matches", kind, max_matches)


# The flags of the oamatcher matcher only, and why the others have no use for them.
OAMATCHER_ONLY = {
    "--precision": "SIFT runs in float32",
    "--max-matches": "SIFT keeps every match its ratio test passes, as COLMAP does",
    "--scale-search": "SIFT detects its keypoints across scales already",
    "--rectify": "SIFT describes its keypoints in their own affine frames already",
}


def oamatcher_only(flag: str, kind: str, value: object = None) -> DataError:
    """The DataError for `flag` (typed `value`, None: not shown) asked of the
    matcher `kind`, which has no use for it."""
    typed = flag if value is None else f"{flag} {value}"
    return DataError(
        f"{typed} is for the oamatcher matcher, not {kind} ({OAMATCHER_ONLY[flag]}); "
        f"leave it out with --matcher {kind}"
    )


def check_given_matcher_options(conf: Any, given: frozenset[str]) -> None:
    """`Command.check_given` of the commands with --matcher: an option of
    oamatcher's typed with another matcher is refused, also when typed with its
    default value (--max-matches all excepted: SIFT keeps all its matches).

    Raises:
        DataError: the first such option, in one sentence.
    """
    kind = getattr(conf, "matcher", "oamatcher")
    if kind == "oamatcher":
        return
    for flag in OAMATCHER_ONLY:
        if flag not in given or (flag == "--max-matches" and conf.max_matches is None):
            continue
        value = conf.max_matches if flag == "--max-matches" else None
        raise oamatcher_only(flag, kind, value)


def make_matcher_for(conf: Any):
    """`make_matcher` from the matcher fields of an SfM config (`matcher` if it has
    one, else oamatcher; `weights`, `device`, `precision`, `resize_max`,
    `max_matches`, `scale_search` and `rectify` if it has them)."""
    return make_matcher(*_matcher_arguments(conf))


def check_matcher_for(conf: Any) -> None:
    """The checks of `make_matcher_for` (`matcher_config`), without loading the
    weights: for runs to call before they make their output, so that a bad
    setting of the Python API (ReconstructConfig(max_matches=2.5), device='mps')
    leaves no folder behind.

    Raises:
        DataError, CheckpointError: the first setting that cannot work.
    """
    matcher_config(*_matcher_arguments(conf))


def _matcher_arguments(conf: Any) -> tuple:
    """The arguments of `make_matcher` from an SfM config (`make_matcher_for`)."""
    return (
        getattr(conf, "matcher", "oamatcher"),
        conf.weights,
        conf.device,
        conf.resize_max,
        {
            "max_matches": conf.max_matches,
            "scale_search": getattr(conf, "scale_search", ()),
            "rectify": getattr(conf, "rectify", False),
            "precision": conf.precision,
        },
    )


def matcher_resize_max(matcher: object, default: int | None = None) -> int | None:
    """The longer side a matcher resizes to (`default` when it does not say)."""
    conf = getattr(matcher, "conf", None)
    return getattr(conf, "resize_max", default)


def matching_scale(size: tuple[int, int], resize_max: int | None) -> float:
    """Stored pixels per matching pixel (>= 1) of an image of stored `size` (w, h)
    matched with its longer side at most `resize_max` (None: as stored)."""
    return max(1.0, max(size) / resize_max) if resize_max else 1.0


def matching_scales(
    sizes: dict[str, tuple[int, int]], resize_max: int | None
) -> dict[str, float]:
    """`matching_scale` of each image, `{name: s}` (empty when not resized)."""
    if not resize_max:
        return {}
    return {n: matching_scale(size, resize_max) for n, size in sizes.items()}
