"""Export-then-evaluate: match each pair once at the protocol's resolution, cache it.

The cache (``matches.h5`` of an eval output folder) is keyed by pair as the raw match
cache of `sfm/h5.py` (``keypoints0``, ``keypoints1``, ``scores``, in pixels of the
images as stored) and adds what the benchmarks report: ``time_s`` and the image
sizes as attributes, the overlap masks when the matcher predicts them, and the
digests of both image files (`io/images.image_digest`). Its ``matcher`` attribute
records the matcher and the resize protocol; a rerun with the same settings only
recomputes the metrics, and matches again only the pairs whose files (or the
reading of their pixels) changed.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from ..errors import DataError
from ..io.align import RefineConfig, kept_matches, refine_images
from ..io.geometry import ImagePoints, scale_points
from ..io.h5 import check_space, names_to_pair, open_raw, set_aside_unreadable
from ..io.images import image_file_digest, read_image, to_gray_float
from ..io.lists import write_text
from ..matcher import AS_GIVEN, PairMatcher, make_matcher, matcher_signature
from ..sfm.output import OutputLock

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class EvalJob:
    """What an eval run evaluates and where it writes: the matcher (its kind,
    weights and device, as `make_matcher` takes them; the kind names it in the
    summary and the figures) and the output folder, with the figures, the error
    curves of earlier runs, and whether the match cache is dropped first (needed
    after changing the matcher). `signature` names the matcher's settings in the
    cache (None: its `signature()`); `scale_search` and `rectify` as
    `MatcherConfig`'s."""

    output: Path
    matcher: str = "oamatcher"
    weights: str | None = None
    device: str = "auto"
    precision: str = "auto"  # MatcherConfig.precision: auto | fp32 | bf16
    scale_search: tuple[float, ...] = ()
    rectify: bool = False
    signature: str | None = None
    save_figures: bool = False
    compare: tuple[Path, ...] = ()
    overwrite: bool = False


def job_matcher(job: Any) -> PairMatcher:
    """The matcher an eval or figure job names (`matcher`, `weights`, `device`,
    `precision`, `scale_search`, `rectify`), matching the images as the protocol
    gives them."""
    settings = {"scale_search": job.scale_search, "precision": job.precision}
    settings["rectify"] = getattr(job, "rectify", False)
    return make_matcher(job.matcher, job.weights, job.device, AS_GIVEN, settings)


@dataclass(frozen=True)
class ResizeConfig:
    """How a protocol resizes images before matching (LoFTR's test loaders)."""

    max_side: int | None = None  # longer side scaled to this (MegaDepth: 840)
    short_side: int | None = None  # or the shorter side (LoFTR's HPatches: 480)
    size: tuple[int, int] | None = None  # or a fixed (w, h) (ScanNet: 640x480)
    divisor: int = 1  # sides floored to a multiple of this (LoFTR: 8)


def protocol_size(width: int, height: int, conf: ResizeConfig) -> tuple[int, int]:
    """(w, h) an image of ``width`` x ``height`` is matched at (LoFTR's loaders)."""
    if conf.size is not None:
        nw, nh = conf.size
    elif conf.max_side is not None or conf.short_side is not None:
        if conf.max_side is not None:
            s = conf.max_side / max(width, height)
        else:
            s = conf.short_side / min(width, height)
        nw, nh = int(round(width * s)), int(round(height * s))
    else:
        nw, nh = width, height
    d = max(1, conf.divisor)
    return max(d, nw // d * d), max(d, nh // d * d)


def resize_for_protocol(
    image: np.ndarray, conf: ResizeConfig
) -> tuple[np.ndarray, tuple[float, float]]:
    """Resize as LoFTR's loaders do; return the image and (sx, sy) = new / old."""
    h, w = image.shape[:2]
    nw, nh = protocol_size(w, h, conf)
    if (nw, nh) == (w, h):
        return image, (1.0, 1.0)
    return cv2.resize(image, (nw, nh)), (nw / w, nh / h)


def protocol_scale(size: tuple[int, int], conf: ResizeConfig) -> float:
    """Mean of (sx, sy) = matching / stored size for an image of ``size`` (w, h)."""
    nw, nh = protocol_size(*size, conf)
    return (nw / size[0] + nh / size[1]) / 2


def match_pair(
    matcher: PairMatcher, path0: Path, path1: Path, resize: ResizeConfig
) -> dict[str, Any]:
    """Match two image files at the protocol size; keypoints back in stored pixels,
    with the digests of both files (``digests``, what the cache keys them on:
    `io/images.image_digest`)."""
    digests = image_file_digest(path0), image_file_digest(path1)
    image0, image1 = read_image(path0), read_image(path1)
    small0, s0 = resize_for_protocol(image0, resize)
    small1, s1 = resize_for_protocol(image1, resize)
    start = time.perf_counter()
    out = matcher.match(small0, small1)
    elapsed = time.perf_counter() - start
    result = {
        "keypoints0": scale_points(out["keypoints0"], (1 / s0[0], 1 / s0[1])),
        "keypoints1": scale_points(out["keypoints1"], (1 / s1[0], 1 / s1[1])),
        "scores": np.asarray(out["confidence"], np.float32),
        "time_s": elapsed,
        "size0": (image0.shape[1], image0.shape[0]),
        "size1": (image1.shape[1], image1.shape[0]),
        "digests": digests,
    }
    for key in ("overlap_mask0", "overlap_mask1"):
        if out.get(key) is not None:
            result[key] = np.asarray(out[key], bool)
    return result


def refined(
    matches: dict[str, Any],
    paths: tuple[Path, Path],
    resize: ResizeConfig,
    conf: RefineConfig,
) -> dict[str, Any]:
    """The cached ``matches`` of the images at ``paths``, keypoints1 refined in the
    stored photos (`io/align.py`), kept or dropped by the reconstruction's rule
    (`kept_matches`: a pair with fewer than `min_refined` refined matches keeps them
    all, unrefined), as every benchmark evaluates them; the refinement's seconds
    are added to ``time_s``. The matches as given when ``conf`` is disabled."""
    if not conf.enabled:
        return matches
    start = time.perf_counter()
    gray0, gray1 = (to_gray_float(read_image(p)) for p in paths)
    scale = 1.0 / protocol_scale((gray1.shape[1], gray1.shape[0]), resize)
    photo0 = ImagePoints(gray0, matches["keypoints0"])
    photo1 = ImagePoints(gray1, matches["keypoints1"])
    align = refine_images(photo0, photo1, conf, scale)
    keep, points = kept_matches(align, matches["keypoints1"], conf)
    out = {**matches, "keypoints1": points[keep]}
    out.update(keypoints0=matches["keypoints0"][keep], scores=matches["scores"][keep])
    out["time_s"] = matches["time_s"] + time.perf_counter() - start
    return out


def check_images_exist(
    paths: list[Path], named_in: str, fix: str = "check the paths"
) -> None:
    """Every image of the pairs to evaluate is a file, checked before matching.

    Raises:
        DataError: one is not, `named_in` saying where its name comes from and
            `fix` what to do.
    """
    missing = sorted({Path(p) for p in paths if not Path(p).is_file()})
    if missing:
        raise DataError(
            f"{len(missing)} of the images named in {named_in} are not there "
            f"(first: {missing[0]}); {fix}"
        )


def pair_key(name0: str, name1: str) -> str:
    """The key of a pair in an eval's match cache (hloc's flat key: a cache
    made before keeps its pairs)."""
    return names_to_pair(name0, name1, separator="_")


def to_json(data: Any, indent: int | None = 2) -> str:
    """Strict JSON (no Infinity / NaN tokens): non-finite floats become null;
    numpy scalars are written as numbers and paths as text (`indent` None: on
    one line)."""

    def clean(value: Any) -> Any:
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [clean(v) for v in value]
        return value

    return json.dumps(clean(data), indent=indent, allow_nan=False)


RESULTS = ("summary.json", "pairs.csv")  # an eval run's, made from its cache
EVAL_OUTPUTS = ("matches.h5", *RESULTS, "figures")


def drop_figures(output: Path, say: bool = False) -> None:
    """Remove the PNGs of ``output/figures`` (an earlier run's), and the folder
    once empty: what a run leaves there is its own; ``say``: in one warning (a
    run that draws none)."""
    folder = Path(output) / "figures"
    old = sorted(folder.glob("*.png"))
    for png in old:
        png.unlink()
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
    if say and old:
        logger.warning(
            "removed the %d figure(s) of an earlier run from %s, which would not "
            "show these results; rerun with --save-figures to draw them",
            *(len(old), folder),
        )


def output_folder(output: Path) -> Path:
    """The output folder of an eval run, created if needed: a new or empty one, or
    that of an earlier eval run (its cache is reused, its results replaced).

    Raises:
        DataError: `output`, or a folder above it, is a file, or it holds files
            of something else (a reconstruction's matches.h5 and summary.json
            would be written into), even with --overwrite, which deletes
            matches.h5.
    """
    output = Path(output)
    try:
        output.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as err:
        raise DataError(
            f"--output {output} is a file (or inside one); give a folder"
        ) from err
    names = (p.name for p in output.iterdir() if not p.name.startswith("."))
    foreign = sorted(n for n in names if n not in EVAL_OUTPUTS)
    if not foreign and not _is_eval_summary(output / "summary.json"):
        foreign = ["summary.json"]
    if foreign:
        raise DataError(
            f"--output {output} holds files that are not of an eval run (first: "
            f"{foreign[0]}); choose an empty folder or the output of an earlier "
            "eval run"
        )
    return output


def _is_eval_summary(path: Path) -> bool:
    """No file at `path`, or the summary.json of an eval run."""
    try:
        summary = json.loads(path.read_text())
    except FileNotFoundError:
        return True
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and {"matcher", "signature"} <= summary.keys()


def write_json(path: Path, data: Any) -> None:
    """`to_json(data)` written to `path` whole or not at all."""
    write_text(path, to_json(data) + "\n")


def write_csv(path: Path, fields: list[str], rows: list[dict[str, Any]]) -> None:
    """The `fields` of `rows` as CSV (header first), written whole or not at all."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fields, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    write_text(path, text.getvalue())


def cache_signature(
    matcher: object, resize: ResizeConfig, signature: str | None = None
) -> str:
    """What a cache was made with: the matcher's settings and the resize protocol."""
    return f"{signature or matcher_signature(matcher)} | resize {asdict(resize)}"


CACHED_ARRAYS = ("keypoints0", "keypoints1", "scores", "overlap_mask0", "overlap_mask1")


class MatchCache:
    """The h5 match cache of one evaluation run (a context manager), which holds
    the lock of its folder (`OutputLock`) while open: one run at a time writes
    the cache and the results beside it.

    ``signature`` (`cache_signature`) is stored; reopening with another raises
    `DataError`. ``fresh`` drops the cache first (once the folder is ours), and
    the results beside it, made from it (`RESULTS`, the figures). Each
    pair stores the digests of its two image files (`image_digest`): `holds` is
    false for a pair whose files changed since (the same names, other pixels),
    or whose pixels the reader now reads otherwise.

    Raises:
        DataError: another run holds the folder, or the signature differs.
    """

    def __init__(self, path: Path, signature: str, fresh: bool = False):
        self.path = Path(path)
        self.signature = signature
        self.fresh = fresh
        self._file: h5py.File | None = None
        self._held = ExitStack()

    def __enter__(self) -> MatchCache:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with ExitStack() as held:
            lock = held.enter_context(OutputLock(self.path.parent))
            if lock.taken_over:
                logger.warning(lock.taken_over)
            if self.fresh:  # with the results made from it
                self.path.unlink(missing_ok=True)
                for name in RESULTS:
                    (self.path.parent / name).unlink(missing_ok=True)
                drop_figures(self.path.parent)
            set_aside_unreadable(self.path, "its pairs are matched again")
            self._file = open_raw(self.path, self.signature)
            self._held = held.pop_all()
        return self

    def __exit__(self, *exc) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        self._held.close()

    @property
    def file(self) -> h5py.File:
        if self._file is None:
            raise RuntimeError("MatchCache used outside its `with` block")
        return self._file

    def __contains__(self, key: str) -> bool:
        group = self.file.get(key)
        return group is not None and bool(group.attrs.get("complete", False))

    def holds(self, key: str, paths: tuple[Path, Path]) -> bool:
        """Whether pair `key` is cached whole, matched from the files at `paths`
        as they are now."""
        if key not in self:
            return False
        attrs = self.file[key].attrs
        stored = tuple(str(attrs.get(f"sha256_{i}", "")) for i in (0, 1))
        return stored == tuple(image_file_digest(p) for p in paths)

    def write(self, key: str, result: dict[str, Any]) -> None:
        """Write one pair whole (with the digests of its files, ``digests``, when
        given), then flag it complete (safe against interruption)."""
        arrays = [np.asarray(v) for k, v in result.items() if k in CACHED_ARRAYS]
        check_space(self.path, sum(a.nbytes for a in arrays))
        if key in self.file:
            del self.file[key]
        group = self.file.create_group(key)
        for name in ("keypoints0", "keypoints1"):
            group.create_dataset(name, data=np.asarray(result[name], np.float32))
        group.create_dataset("scores", data=np.asarray(result["scores"], np.float32))
        for name in ("overlap_mask0", "overlap_mask1"):
            if name in result:
                group.create_dataset(name, data=result[name])
        group.attrs["time_s"] = float(result["time_s"])
        group.attrs["size0"] = np.asarray(result["size0"], np.int64)
        group.attrs["size1"] = np.asarray(result["size1"], np.int64)
        for i, digest in enumerate(result.get("digests", ())):
            group.attrs[f"sha256_{i}"] = digest
        group.attrs["complete"] = True
        self.file.flush()

    def read(self, key: str) -> dict[str, Any]:
        if key not in self:
            raise DataError(f"pair {key} is not in the match cache {self.path}.")
        group = self.file[key]
        result: dict[str, Any] = {name: group[name][()] for name in group}
        result["time_s"] = float(group.attrs["time_s"])
        result["size0"] = tuple(int(v) for v in group.attrs["size0"])
        result["size1"] = tuple(int(v) for v in group.attrs["size1"])
        return result
