"""The people-facing matcher: image paths or arrays in, numpy matches out.

>>> m = Matcher(weights="random", conf=MatcherConfig(resize_max=640))
>>> out = m.match("a.jpg", "b.jpg")
>>> out["keypoints0"], out["keypoints1"], out["confidence"], out["overlap_mask0"]

Images are resized so the longer side is at most ``resize_max`` (never
upscaled), padded at the bottom/right to a multiple of 8 and the padded 1/8
cells masked out. Keypoints come back in the original image's pixels (centre of
the top-left pixel at (0, 0), DESIGN.md). ``extract`` runs the backbone once
per image so one image can be matched against many.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from .errors import CheckpointError
from .io.geometry import scale_points
from .io.images import read_image, resize_max_side, to_gray_float
from .io.masks import ignored_cells
from .model.checkpoint import load_checkpoint, tensor_digest
from .model.config import preset
from .model.oamatcher import MatchOptions, OAMatcher

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "oamatcher_default.pt"
ImageInput = str | Path | np.ndarray


@dataclass(frozen=True)
class MatcherConfig:
    """How images are prepared and matched; the architecture is the checkpoint's."""

    resize_max: int | None = (
        840  # longer side after resizing (never upscaled); None: as is
    )
    pad_multiple: int = 8  # pad H and W up to a multiple of this (a multiple of 8)
    precision: str = (
        "auto"  # fp32 | bf16 | auto (bf16 where the CPU has AMX/AVX512-BF16)
    )
    threshold: float | None = None  # overrides the checkpoint's coarse threshold rho
    device: str = "auto"  # auto (cuda if available, else cpu) | cpu | cuda[:i]
    preset: str = "paper"  # architecture of weights="random"
    batch_size: int = 4  # pairs per forward in match_pairs
    refine: bool = True  # run the refinement block (MRB); False: coarse matches
    max_matches: int | None = None  # most confident coarse matches kept per pair


def _pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _bf16_is_fast(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    amx = getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    return bool(amx())


def _valid_cells(h: int, w: int, hp: int, wp: int) -> torch.Tensor:
    """(hp/8, wp/8) bool: cells whose centre pixel (8i + 3.5) lies in the image."""
    rows = torch.arange(hp // 8) * 8 + 4 < h
    cols = torch.arange(wp // 8) * 8 + 4 < w
    return rows[:, None] & cols[None, :]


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
        self.conf = conf if conf is not None else MatcherConfig()
        if self.conf.pad_multiple % 8:
            raise ValueError(
                f"pad_multiple {self.conf.pad_multiple} is not a multiple of 8"
            )
        if self.conf.max_matches is not None and self.conf.max_matches < 1:
            raise ValueError(
                f"max_matches {self.conf.max_matches}: give None or at least 1"
            )
        if self.conf.precision not in ("fp32", "bf16", "auto"):
            raise ValueError(
                f"precision '{self.conf.precision}': use fp32, bf16 or auto"
            )
        self.device = _pick_device(device if device != "auto" else self.conf.device)
        if model is None:
            model = self._load(weights)
        else:
            model = copy.deepcopy(model)
        self.weights_digest = tensor_digest(model.state_dict())
        precision = self.conf.precision
        if precision == "auto":
            precision = "bf16" if _bf16_is_fast(self.device) else "fp32"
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
            f"oamatcher sha256={self.weights_digest} resize_max={conf.resize_max} "
            f"pad_multiple={conf.pad_multiple} threshold={conf.threshold} "
            f"refine={conf.refine} max_matches={conf.max_matches} "
            f"precision={self.precision}"
        )

    def _options(self) -> MatchOptions:
        """The `OAMatcher.match_features` options from `conf`."""
        conf = self.conf
        return MatchOptions(conf.threshold, conf.refine, conf.max_matches)

    # -- images -> tensors ------------------------------------------------
    def _prepare(
        self, image: ImageInput, mask: np.ndarray | None = None
    ) -> dict[str, Any]:
        if isinstance(image, str | Path):
            image = read_image(image)
        image = np.asarray(image)
        if image.ndim not in (2, 3) or min(image.shape[:2]) < 8:
            raise ValueError(
                f"image of shape {image.shape}: need (H, W[, 3]), H, W >= 8"
            )
        gray = to_gray_float(image)
        h0, w0 = gray.shape
        gray, scale = resize_max_side(gray, self.conf.resize_max)
        if mask is not None and np.shape(mask) != (h0, w0):
            raise ValueError(f"mask of shape {np.shape(mask)} for an image {h0}x{w0}")
        return {"gray": gray, "size": (w0, h0), "scale": scale, "ignore": mask}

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
        original image and ``scale`` (sx, sy) of the resize.
        """
        p = self._prepare(image, mask)
        images, masks = self._batch([p])
        feats = self.model.extract(images)
        return {**feats, "mask": masks, "size": p["size"], "scale": p["scale"]}

    @torch.inference_mode()
    def match_features(
        self, feats0: dict[str, Any], feats1: dict[str, Any]
    ) -> dict[str, np.ndarray]:
        """Match two :meth:`extract` outputs; same keys as :meth:`match`."""
        out = self.model.match_features(
            {k: feats0[k] for k in ("coarse", "fine", "mask")},
            {k: feats1[k] for k in ("coarse", "fine", "mask")},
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
        """Match two images (paths or (H, W[, 3]) arrays, uint8 or float in [0, 1]);
        ``mask0``, ``mask1`` as in :meth:`extract`.

        Returns ``keypoints0``, ``keypoints1`` (M, 2) float32 in original
        pixels, ``confidence`` (M,) float32, ``overlap_mask0`` (h0, w0) and
        ``overlap_mask1`` bool (the 1/8 grid of the resized, padded image).
        """
        return self.match_pairs([(image0, image1)], [(mask0, mask1)])[0]

    @torch.inference_mode()
    def match_pairs(
        self,
        pairs: list[tuple[ImageInput, ImageInput]],
        masks: list[tuple[np.ndarray | None, np.ndarray | None]] | None = None,
    ) -> list[dict[str, np.ndarray]]:
        """Match many pairs of any sizes, ``conf.batch_size`` pairs per forward;
        ``masks``: per pair, the two images' masks (or None), as in :meth:`extract`.
        """
        results = []
        masks = masks if masks is not None else [(None, None)] * len(pairs)
        both = list(zip(pairs, masks, strict=True))
        for start in range(0, len(pairs), self.conf.batch_size):
            chunk = both[start : start + self.conf.batch_size]
            p0 = [self._prepare(a, m) for (a, _), (m, _) in chunk]
            p1 = [self._prepare(b, m) for (_, b), (_, m) in chunk]
            im0, m0 = self._batch(p0)
            im1, m1 = self._batch(p1)
            f0, f1 = self.model.extract_pair(im0, im1)
            f0, f1 = {**f0, "mask": m0}, {**f1, "mask": m1}
            out = self.model.match_features(f0, f1, self._options())
            for k in range(len(chunk)):
                results.append(self._to_numpy(out, k, p0[k], p1[k]))
        return results

    @staticmethod
    def _to_numpy(out, k: int, p0: dict[str, Any], p1: dict[str, Any]):
        sel = out["batch_indexes"] == k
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
    max_matches: int | None = None,
):
    """The one factory of the matchers the pipelines run: `Matcher` or `SiftMatcher`.

    weights: None (the shipped checkpoint), a .pt path, or "random" (plumbing only);
    resize_max: longer side images are matched at (None: the matcher's default;
    `AS_GIVEN`: as given, for callers that resize them first);
    max_matches: most confident coarse matches kept per pair (None: all).
    Every returned matcher has `signature()`, its identity in match caches.

    Raises:
        DataError: an unknown `kind`.
        CheckpointError: the weights file is missing, corrupt or does not fit.
    """
    from .errors import DataError

    if kind == "sift":
        from .baselines import SiftConfig, SiftMatcher

        return SiftMatcher(SiftConfig(resize_max=resize_max or None))
    if kind != "oamatcher":
        raise DataError(f"unknown matcher {kind!r}; use one of {', '.join(MATCHERS)}")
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
    conf = MatcherConfig()
    if resize_max is not None:
        conf = replace(conf, resize_max=resize_max or None)
    conf = replace(conf, max_matches=max_matches)
    return Matcher(weights=weights, device=device, conf=conf)


def make_matcher_for(conf: Any):
    """`make_matcher` from the matcher fields of an SfM config (`matcher` if it has
    one, else oamatcher; `weights`, `device`, `resize_max`, `max_matches`)."""
    return make_matcher(
        getattr(conf, "matcher", "oamatcher"),
        conf.weights,
        conf.device,
        conf.resize_max,
        max_matches=conf.max_matches,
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
