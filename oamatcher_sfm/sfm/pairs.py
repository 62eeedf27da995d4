"""Image pairs to match: selection strategies and the hloc pairs-file format.

A pair is a tuple `(name0, name1)` of image names relative to the image root, with
`/` as separator. Files hold one pair per line, `name0 name1`, as hloc writes them
(names quoted as `io/lists.py` says). `main` is `oamatcher-sfm pairs`.
"""

from __future__ import annotations

import logging
import re
from collections import Counter
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import DataError
from ..io.lists import (
    check_new,
    check_one_line,
    quote_name,
    read_lines,
    split_line,
    write_lines,
)
from .retrieval import ImageSet, RetrievalConfig, rank_images

logger = logging.getLogger(__name__)

Pair = tuple[str, str]


def pairs_exhaustive(names: Sequence[str]) -> list[Pair]:
    """All unordered pairs `(names[i], names[j])`, i < j, in the order of `names`."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def pairs_sequential(names: Sequence[str], window: int) -> list[Pair]:
    """Each image with the next `window` images in the order of `names` (videos)."""
    if window < 1:
        raise ValueError(f"sequential pairs need a window of at least 1, got {window}")
    return [
        (a, names[j])
        for i, a in enumerate(names)
        for j in range(i + 1, min(i + 1 + window, len(names)))
    ]


def sequence_order(names: Sequence[str]) -> list[str]:
    """`names` in frame order: numbers by value, so `frame2.jpg` comes before
    `frame10.jpg` (ffmpeg's `frame%d.jpg` is not zero-padded; sorted as text, its
    frame 1 was paired with frame 10). Zero-padded names keep their order."""
    return sorted(names, key=lambda n: ([_number_runs(p) for p in n.split("/")], n))


def _number_runs(part: str) -> list[tuple[str, int]]:
    """A folder or file name as (text, number) runs: 'frame10.jpg' ->
    [('frame', 10), ('.jpg', -1)]."""
    parts = re.split(r"(\d+)", part)
    return [
        (text, int(number) if number else -1)
        for text, number in zip(parts[::2], [*parts[1::2], ""], strict=True)
    ]


def write_pairs(path: Path, pairs: Sequence[Pair]) -> Path:
    """Write `pairs` to `path`, one `name0 name1` line each (whole or not at all)."""
    return write_lines(path, (f"{quote_name(a)} {quote_name(b)}\n" for a, b in pairs))


def read_pairs(path: Path) -> list[Pair]:
    """Read a pairs file; blank lines and `#` comments are ignored.

    Raises:
        DataError: the file is missing or not text, or a line does not hold two
            names.
    """
    path = Path(path)
    if not path.is_file():
        what = "is a folder" if path.is_dir() else "does not exist"
        raise DataError(
            f"pairs file {path} {what}; write one `name0 name1` line per pair in "
            "a file or use `oamatcher-sfm pairs`"
        )
    pairs = []
    for num, line in enumerate(read_lines(path, "pairs file"), 1):
        parts = split_line(line, path, num)
        if not parts:
            continue
        if len(parts) != 2:
            # hloc writes names with spaces bare, which no reader can split
            hint = " with a name holding a space in quotes, as 'a b.jpg' c.jpg"
            fields = "1 field" if len(parts) == 1 else f"{len(parts)} fields"
            raise DataError(
                f"line {num} of pairs file {path} has {fields}; each line must be "
                f"`name0 name1`{hint * (len(parts) > 2)}"
            )
        pairs.append((parts[0], parts[1]))
    return pairs


# ---- pairs from retrieval, a model or known poses ------------------------------------


def dedupe_pairs(pairs: Iterable[Pair]) -> list[Pair]:
    """Drop self-pairs and repeats of an unordered pair; first occurrence wins."""
    seen: set[frozenset[str]] = set()
    out = []
    for a, b in pairs:
        key = frozenset((a, b))
        if a != b and key not in seen:
            seen.add(key)
            out.append((a, b))
    return out


def pairs_from_ranking(ranking: Mapping[str, Sequence[str]], k: int) -> list[Pair]:
    """Each query with its top-`k` retrieved images, `(query, db)`, deduplicated."""
    if k < 1:
        raise ValueError(f"retrieval pairs need at least 1 image per query, got {k}")
    return dedupe_pairs((q, d) for q, ranked in ranking.items() for d in ranked[:k])


def pairs_loop_closures(
    names: Sequence[str], ranking: Mapping[str, Sequence[str]], k: int, window: int
) -> list[Pair]:
    """Loop closures for a sequence: each image's top-`k` retrieved images that lie
    more than `window` frames away (the sequential pairs cover the nearer ones)."""
    index = {n: i for i, n in enumerate(names)}
    out = []
    for q in names:
        far = [d for d in ranking.get(q, ()) if abs(index[d] - index[q]) > window]
        out.extend((q, d) for d in far[:k])
    return dedupe_pairs(out)


def pairs_covisibility(
    reconstruction: pycolmap.Reconstruction, k: int, min_shared: int = 1
) -> list[Pair]:
    """Each registered image with the `k` images sharing the most 3D points with it.

    Ties are broken by name so the file is deterministic; pairs with fewer than
    `min_shared` common points are left out.
    """
    rec = reconstruction
    shared: dict[int, Counter] = {i: Counter() for i in rec.reg_image_ids()}
    for point in rec.points3D.values():
        ids = sorted({el.image_id for el in point.track.elements})
        for a in ids:
            shared[a].update(b for b in ids if b != a)
    names = {i: rec.images[i].name for i in shared}
    out = []
    for i in sorted(shared, key=names.get):
        best = sorted(shared[i].items(), key=lambda t: (-t[1], names[t[0]]))
        out.extend((names[i], names[j]) for j, n in best[:k] if n >= min_shared)
    return dedupe_pairs(out)


def pairs_spatial(
    centres: Mapping[str, np.ndarray],
    k: int,
    max_distance: float | None = None,
    directions: Mapping[str, np.ndarray] | None = None,
    max_angle: float | None = None,
) -> list[Pair]:
    """Each image with its `k` nearest images by camera centre (known poses).

    `max_distance` (in the poses' unit) and, with viewing `directions`,
    `max_angle` (degrees between optical axes) drop neighbours that are near
    but cannot see the same thing.
    """
    names = sorted(centres)
    if not names:
        return []
    pos = np.stack([np.asarray(centres[n], np.float64) for n in names])
    d = None
    if directions is not None and max_angle is not None:
        d = np.stack([np.asarray(directions[n], np.float64) for n in names])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
    out, depth = [], min(k, len(names))
    # SPATIAL_ROWS images at a time: (rows, N) distances, not N x N at once
    for start in range(0, len(names), SPATIAL_ROWS):
        rows = np.arange(start, min(start + SPATIAL_ROWS, len(names)))
        dist = np.linalg.norm(pos[rows, None] - pos[None], axis=-1)
        dist[np.arange(len(rows)), rows] = np.inf
        if max_distance is not None:
            dist[dist > max_distance] = np.inf
        if d is not None:
            cos = np.clip(d[rows] @ d.T, -1.0, 1.0)
            dist[np.degrees(np.arccos(cos)) > max_angle] = np.inf
        kth = np.partition(dist, depth - 1, axis=1)[:, depth - 1]
        for r, i in enumerate(rows):
            # the k nearest, ties to the lower index (a stable sort's first k)
            near = np.flatnonzero(dist[r] <= kth[r])
            order = near[np.lexsort((near, dist[r, near]))][:k]
            out.extend((names[i], names[j]) for j in order if np.isfinite(dist[r, j]))
    return dedupe_pairs(out)


SPATIAL_ROWS = 256  # rows of the distance matrix `pairs_spatial` holds at once


def poses_of_model(
    reconstruction: pycolmap.Reconstruction,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Camera centres and viewing directions (world frame) of the registered images."""
    rec = reconstruction
    centres, dirs = {}, {}
    for i in rec.reg_image_ids():
        image = rec.images[i]
        centres[image.name] = np.asarray(image.projection_center())
        dirs[image.name] = np.asarray(image.viewing_direction())
    return centres, dirs


@dataclass(frozen=True)
class PairsConfig:
    """Which pairs to match. `num_pairs` is k for retrieval / covisibility / spatial."""

    method: str = "exhaustive"  # one of PAIR_METHODS
    num_pairs: int = 10
    window: int = 5  # sequential
    loop_closures: int = 0  # sequential: retrieved pairs beyond the window, per image
    max_distance: float | None = None  # spatial
    max_angle: float | None = None  # spatial, degrees between optical axes
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)


PAIR_METHODS = ("exhaustive", "sequential", "retrieval", "covisibility", "spatial")


@dataclass(frozen=True)
class PairSources:
    """What pairs are chosen from besides the names: the image folder (retrieval,
    loop closures), a model (covisibility; spatial) or known camera centres
    (spatial), and the backbone matcher of `--retrieval backbone`."""

    root: Path | None = None
    model: pycolmap.Reconstruction | None = None
    centres: Mapping[str, np.ndarray] | None = None
    matcher: object | None = None
    directions: Mapping[str, np.ndarray] | None = None  # viewing, with `centres`


def make_pairs(
    conf: PairsConfig,
    names: Sequence[str],
    sources: PairSources = PairSources(),
    progress: bool = False,
) -> list[Pair]:
    """The pairs of `names` by `conf.method`: the one entry point the CLI uses.

    Retrieval and loop closures need `sources.root`, covisibility
    `sources.model`, spatial `sources.model` or `sources.centres`.

    Raises:
        DataError: a method without what it needs, or an unknown method.
    """
    if conf.method not in PAIR_METHODS:
        raise DataError(f"unknown pairs method {conf.method!r}; use {PAIR_METHODS}")
    names = list(names)
    if conf.method == "exhaustive":
        return pairs_exhaustive(names)
    if conf.method == "sequential":
        names = sequence_order(names)
    if conf.method == "retrieval" or (
        conf.method == "sequential" and conf.loop_closures > 0
    ):
        return _retrieved_pairs(conf, names, sources, progress)
    if conf.method == "sequential":
        return pairs_sequential(names, conf.window)
    return _pairs_from_poses(conf, names, sources)


def _retrieved_pairs(
    conf: PairsConfig, names: list[str], sources: PairSources, progress: bool
) -> list[Pair]:
    """Retrieval pairs, or sequential pairs with retrieved loop closures."""
    if sources.root is None:
        raise DataError("retrieval pairs need the image folder (--images)")
    images = ImageSet(sources.root, names)
    # How deep the pairs read: a sequence's nearer frames, at most 2 x window,
    # come before its loop closures.
    if conf.method == "retrieval":
        depth = conf.num_pairs
    else:
        depth = conf.loop_closures + 2 * conf.window
    retrieval = replace(conf.retrieval, depth=depth)
    ranking = rank_images(images, None, retrieval, sources.matcher, progress)
    if conf.method == "retrieval":
        return pairs_from_ranking(ranking, conf.num_pairs)
    loops = pairs_loop_closures(names, ranking, conf.loop_closures, conf.window)
    return dedupe_pairs(pairs_sequential(names, conf.window) + loops)


def _pairs_from_poses(
    conf: PairsConfig, names: list[str], sources: PairSources
) -> list[Pair]:
    """Covisibility pairs of a model, or spatial pairs of a model or known centres
    (and viewing directions, for `max_angle`)."""
    model, centres = sources.model, sources.centres
    if conf.method == "covisibility":
        if model is None:
            raise DataError(
                "covisibility pairs need an existing model (--model DIR for "
                "`pairs`, --reference MODEL for `reconstruct`)"
            )
        return _keep(pairs_covisibility(model, conf.num_pairs), names)
    directions = sources.directions
    if centres is None:
        if model is None:
            raise DataError(
                "spatial pairs need known poses (--model DIR or --poses for "
                "`pairs`, --reference MODEL for `reconstruct`)"
            )
        centres, directions = poses_of_model(model)
    centres = {n: c for n, c in centres.items() if n in set(names)}
    return pairs_spatial(
        centres, conf.num_pairs, conf.max_distance, directions, conf.max_angle
    )


def reference_model(path: Path | None) -> pycolmap.Reconstruction | None:
    """The prior model at `path` (a model folder or a `reconstruct` run), or None.

    Raises:
        DataError: no model there, or one pycolmap cannot read.
    """
    if path is None:
        return None
    from ..io.colmap_model import read_model, resolve_model, run_models

    model_dir = resolve_model(path)[0]
    others = run_models(path)[1:]
    if others:  # the pairs of the images in the others would be missing unsaid
        logger.warning(
            "%s holds %d models: pairs from the largest, %s (pass %s for another)",
            *(path, len(others) + 1, model_dir, others[0]),
        )
    return read_model(model_dir)


def check_reference(
    method: str,
    names: Sequence[str],
    known: Collection[str],
    source: str,
    num_points: int | None = None,
) -> None:
    """That the `method` pairs (covisibility, spatial) of `names` can come from a
    model or poses file (`source`, its name for the messages) that holds the
    images `known` and, for a model, `num_points` 3D points; warns when some of
    `names` are not in it, as those get no pairs.

    Raises:
        DataError: none of `names` is in it, or covisibility pairs from a model
            without 3D points.
    """
    if method not in ("covisibility", "spatial"):
        return
    known = set(known)
    outside = [n for n in names if n not in known]
    if len(outside) == len(names):
        example = f" (such as {min(known)!r})" if known else ""
        raise DataError(
            f"none of the {len(names)} images is in {source}, which holds "
            f"{len(known)} images{example}; {method} pairs join the images it "
            "holds: check that it belongs to these images"
        )
    if method == "covisibility" and num_points == 0:
        raise DataError(
            f"{source} has no 3D points, so no two images share one; covisibility "
            "pairs need a reconstruction with points (--pairs spatial takes the "
            "camera poses alone)"
        )
    if outside:
        counts = len(outside), len(names)
        msg = "%d of %d images are not in %s (such as %r) and get no %s pairs"
        logger.warning(msg, *counts, source, outside[0], method)


def check_model(
    method: str, names: Sequence[str], model: pycolmap.Reconstruction, path: Path
) -> None:
    """`check_reference` for the model read from `path`."""
    known = [model.images[i].name for i in model.reg_image_ids()]
    check_reference(method, names, known, f"model {path}", model.num_points3D())


def _keep(pairs: list[Pair], names: Sequence[str]) -> list[Pair]:
    keep = set(names)
    return [(a, b) for a, b in pairs if a in keep and b in keep]


# ---- the command ---------------------------------------------------------------------


@dataclass(frozen=True)
class PairsJob:
    """What `oamatcher-sfm pairs` reads and writes."""

    output: Path  # the pairs file
    images: Path | None = None  # the image folder (names are relative to it)
    model: Path | None = None  # covisibility / spatial: a COLMAP model (or run)
    poses: Path | None = None  # spatial: known poses (`sfm/poses.py`)
    weights: str | None = None  # --retrieval backbone: the checkpoint
    overwrite: bool = False  # replace an existing pairs file


def job_images(job: PairsJob) -> tuple[list[str], PairSources]:
    """The names to pair (the folder's images that `reconstruct` would use, the
    others named in a warning, `scan_images`; else the poses', else the model's
    registered ones) and what they are paired from: the folder, the model, the
    camera centres of the poses.

    Raises:
        DataError: fewer than two images to pair.
    """
    from .images import scan_images
    from .poses import read_poses

    model = reference_model(job.model)
    names = centres = directions = None
    if model is not None:
        names = sorted(model.images[i].name for i in model.reg_image_ids())
    if job.poses is not None:
        poses = read_poses(job.poses)
        centres = {
            n: -p.rotation.matrix().T @ np.asarray(p.translation)
            for n, p in poses.items()
        }
        # the optical axis in the world: the third row of R (cam_from_world)
        directions = {n: p.rotation.matrix()[2] for n, p in poses.items()}
        names = sorted(poses)
    if job.images is not None:  # the images `reconstruct` uses, the others named
        names = [i.name for i in scan_images(job.images, progress=False)[0]]
    if names is None:
        raise DataError("no images to pair: pass --images DIR (or --model / --poses)")
    if len(names) < 2:
        where = job.images or job.poses or job.model
        which = f"only one image ({names[0]})" if names else "no image"
        raise DataError(
            f"{which} to pair in {where}; pairs need two images or more (JPEG, "
            "PNG, TIFF...)"
        )
    return names, PairSources(job.images, model, centres, directions=directions)


def check_job_sources(
    conf: PairsConfig, job: PairsJob, names: list[str], sources: PairSources
) -> None:
    """`check_reference` for what the pairs of `job` come from: the poses file
    for spatial pairs when there is one, else the model."""
    if conf.method == "spatial" and sources.centres is not None:
        where = f"poses file {job.poses}"
        check_reference(conf.method, names, sources.centres.keys(), where)
    elif sources.model is not None:
        check_model(conf.method, names, sources.model, job.model)


# The `PairsConfig` fields each method reads (sequential also `retrieval` with
# loop closures).
METHOD_FIELDS = {
    "exhaustive": (),
    "sequential": ("window", "loop_closures"),
    "retrieval": ("num_pairs", "retrieval"),
    "covisibility": ("num_pairs",),
    "spatial": ("num_pairs", "max_distance", "max_angle"),
}


def unused_options(conf: PairsConfig, given: Collection[str]) -> list[str]:
    """The flags of `oamatcher-sfm pairs` typed (`given`, also those typed with
    their default value) that `conf.method` does not read, in the order of
    --help, --weights last."""
    from .arguments import pairs_command_options

    used = {"method", *METHOD_FIELDS.get(conf.method, ())}
    if conf.method == "sequential" and conf.loop_closures > 0:
        used.add("retrieval")
    unused = [
        flag
        for flag, (key, _) in pairs_command_options().items()
        if flag in given and key.split("__")[0] not in used
    ]
    if "--weights" in given and not (
        "retrieval" in used and conf.retrieval.method == "backbone"
    ):
        unused.append("--weights")
    return unused


def warn_unused_options(conf: PairsConfig, given: frozenset[str]) -> None:
    """`Command.check_given` of `pairs`: one warning that names the options typed
    that `conf.method` does not read."""
    unused = unused_options(conf, given)
    if unused:
        verb = "is" if len(unused) == 1 else "are"
        logger.warning(
            "%s %s not used by --method %s", ", ".join(unused), verb, conf.method
        )


def main(conf: PairsConfig, job: PairsJob) -> int:
    """Select the pairs of `job` by `conf`, write them and say how many."""
    check_new(job.output, job.overwrite, "pairs file")
    names, sources = job_images(job)
    check_one_line(names)  # write_pairs would refuse it after the retrieval
    check_job_sources(conf, job, names, sources)
    if conf.retrieval.method == "backbone" and conf.method != "exhaustive":
        from ..matcher import make_matcher

        sources = replace(sources, matcher=make_matcher("oamatcher", job.weights))
    pairs = make_pairs(conf, names, sources, progress=True)
    write_pairs(job.output, pairs)
    print(f"{len(pairs)} pairs of {len(names)} images -> {job.output}")
    return 0
