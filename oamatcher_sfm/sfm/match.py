"""Dense matching of a pairs list into the raw cache, resumable and shardable.

Each pair is matched on the upright images (`io.images.read_image`), its keypoints
mapped into the stored frame (`ImageInfo.to_raw`) and written to `raw_matches.h5`
at once, so an interrupted run loses at most one pair and a rerun skips the pairs
already there. A matcher with `extract` / `match_features` has each image's
backbone features computed once and kept in a small cache while the pairs that
use it are matched (exhaustive and sequential pairs keep image0 fixed for a run).

Large collections: `--shard i/n` matches the i-th of n contiguous blocks of the
pairs into `raw_matches.shard-i-of-n.h5` (under torchrun, RANK/WORLD_SIZE give the
shard and LOCAL_RANK the GPU); `merge_shards` copies all shards into
`raw_matches.h5` in sorted pair order, the same whatever order they finished in.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from itertools import islice
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..io import h5
from ..io.align import RefineConfig
from ..io.masks import masks_signature
from ..matcher import (
    PairMatcher,
    matcher_resize_max,
    matcher_signature,
    needs_search,
)
from .images import ImageInfo
from .merge import MergeConfig
from .pair_run import LRU as _LRU  # noqa: F401 (tests use the name)
from .pair_run import PairRun, rectifies, scale_search
from .pairs import Pair
from .searches import PENDING, Found, cached_groups, search_pending, searching
from .tracks import TrackConfig
from .upright import UprightConfig, matching_infos

logger = logging.getLogger(__name__)

RAW_NAME = "raw_matches.h5"


@dataclass(frozen=True)
class MatchConfig:
    """cache_size: images whose features (or pixels, for matchers without
    `extract`) are kept in memory, at most `cache_mb` megabytes of them;
    min_score: raw matches below this confidence are not stored;
    masks: folder of per-image masks, nonzero = ignore (`io/masks.py`);
    upright: which way up images are matched (`sfm/upright.py`): EXIF-upright,
        and the turns of images stored turned searched (`localize` matches
        EXIF-upright only, unless asked);
    progress: show a progress bar."""

    cache_size: int = 32
    cache_mb: int = 1024
    min_score: float = 0.0
    masks: Path | None = None
    upright: UprightConfig = UprightConfig(mode="search")
    progress: bool = True


@dataclass(frozen=True)
class MatchStats:
    """pairs: in the list (this shard); skipped: already cached; matched: now;
    missing: naming an unusable image; matches: raw matches written now;
    turned: pairs kept with image 1 turned; retried: pairs matched again (turned,
    shrunk or rectified); scaled: pairs kept with an image shrunk; rectified:
    pairs kept with image 1 warped by their homography (`sfm/searches.py`)."""

    pairs: int
    skipped: int
    matched: int
    missing: int
    matches: int
    turned: int = 0
    retried: int = 0
    scaled: int = 0
    rectified: int = 0


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """`"i/n"` (0 <= i < n) -> (i, n); None stays None.

    Raises:
        DataError: not of the form i/n.
    """
    if text is None:
        return None
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        i, n = -1, 0
    if not 0 <= i < n:
        raise DataError(f"--shard {text!r} must be i/n with 0 <= i < n, e.g. 0/4")
    return i, n


def shard_from_env() -> tuple[int, int] | None:
    """(RANK, WORLD_SIZE) when started by torchrun with more than one process."""
    import os

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return None
    return parse_shard(f"{os.environ.get('RANK', '0')}/{world}")


def run_shard(
    text: str | None, merge_num_shards: int | None, conf: MatchRunConfig
) -> tuple[tuple[int, int] | None, MatchRunConfig]:
    """This process's shard (`--shard i/n`, else torchrun's RANK / WORLD_SIZE unless
    shards are being merged) and `conf` with its GPU (LOCAL_RANK) when the device
    is auto."""
    import os

    shard = parse_shard(text) or (None if merge_num_shards else shard_from_env())
    if conf.device == "auto" and shard is not None and "LOCAL_RANK" in os.environ:
        import torch

        if torch.cuda.is_available():
            conf = replace(conf, device=f"cuda:{os.environ['LOCAL_RANK']}")
    return shard, conf


def shard_pairs(pairs: Sequence[Pair], shard: tuple[int, int] | None) -> list[Pair]:
    """The i-th of n contiguous, near-equal blocks of `pairs` (all without shard)."""
    if shard is None:
        return list(pairs)
    i, n = shard
    bounds = np.linspace(0, len(pairs), n + 1).round().astype(int)
    return list(pairs[bounds[i] : bounds[i + 1]])


def raw_path(output: Path, shard: tuple[int, int] | None) -> Path:
    """Where a run (or one shard of it) writes its raw matches."""
    if shard is None:
        return Path(output) / RAW_NAME
    return Path(output) / f"raw_matches.shard-{shard[0]}-of-{shard[1]}.h5"


def merge_shards(
    output: Path,
    num_shards: int,
    pairs: Sequence[Pair] = (),
    digests: Mapping[str, str] | None = None,
) -> Path:
    """Merge the n shard caches of `output` into `output/raw_matches.h5`; with
    `pairs` (the whole list) and `digests` (sha256 of each usable image), only
    once every shard holds each pair of its block, made from those images.

    Raises:
        DataError: a shard file is missing or cannot be read (it is moved aside),
            or a shard lacks pairs of its block.
    """
    shards = [raw_path(output, (i, num_shards)) for i in range(num_shards)]
    missing = [s.name for s in shards if not s.exists()]
    if missing:
        raise DataError(
            f"shards {', '.join(missing)} are missing in {output}; run "
            "`oamatcher-sfm match --shard i/n` for each before merging"
        )
    _readable_shards(output, num_shards)
    blocks = {}
    for i, shard in enumerate(shards):
        block = shard_pairs(pairs, (i, num_shards))
        _check_shard_done(shard, block, digests or {}, f"{i}/{num_shards}")
        blocks[shard] = [h5.raw_key(a, b) for a, b in block]
    merged = Path(output) / RAW_NAME
    h5.set_aside_unreadable(merged, "the shards are merged into a new one")
    # each pair from the shard of its block: a shard run before the pairs file
    # was edited keeps pairs of its old block, made from older images or settings
    return h5.merge_raw_shards(shards, merged, blocks if pairs else None)


def _readable_shards(output: Path, num_shards: int) -> list[Path]:
    """The shard caches of `output` (those there), each of which reads as h5.

    Raises:
        DataError: a shard cannot be read; it is moved aside
            (`h5.set_aside_unreadable`) and the sentence says which to rerun.
    """
    shards = [raw_path(output, (i, num_shards)) for i in range(num_shards)]
    for i, shard in enumerate(shards):
        aside = h5.set_aside_unreadable(shard, None)
        if aside is not None:
            raise DataError(
                f"{shard} cannot be read (cut short or damaged: a run stopped "
                f"while writing it?) and is moved to {aside.name}; run "
                f"`oamatcher-sfm match --shard {i}/{num_shards}` again with the same "
                "pairs file, then merge"
            )
    return [s for s in shards if s.exists()]


def merge_resize(output: Path, num_shards: int, asked: int | None) -> int | None:
    """The longer side the shards of `output` were matched at, which the merge
    radius follows (0: as stored); `asked`: the merge run's `--resize` (None: not
    given). Shards that do not record it (written before they did) are merged at
    `asked`, or the matcher's default.

    Raises:
        DataError: two shards were matched at different sizes, or `asked` is not
            the size they were matched at.
    """
    from ..matcher import MatcherConfig

    found = {s: h5.raw_resize(s) for s in _readable_shards(output, num_shards)}
    found = {s: v for s, v in found.items() if v is not None}
    if not found:
        return asked or MatcherConfig().resize_max
    first, value = next(iter(found.items()))
    for shard, other in found.items():
        if other != value:
            raise DataError(
                f"{shard} was matched at {_side(other)} and {first} at "
                f"{_side(value)}; match the shards again with one --resize, then "
                "merge"
            )
    if asked is not None and asked != value:
        raise DataError(
            f"{first} was matched at {_side(value)}, not at the --resize {asked} of "
            "this merge; merge without --resize (the shards' size is used) or "
            "match the shards again at it"
        )
    return value


def _side(resize: int) -> str:
    return f"--resize {resize}" if resize else "the stored size (no resizing)"


def _check_shard_done(
    shard: Path, block: Sequence[Pair], digests: Mapping[str, str], text: str
) -> None:
    """Refuse a shard that lacks a usable pair of its block: merged, the pair
    would be left out of the matches without a word."""
    done = h5.raw_done(shard)
    left = []
    for a, b in block:
        if a not in digests or b not in digests:
            continue  # an unusable image: its pairs are never matched
        hash0, hash1, sig = done.get(h5.raw_key(a, b), ("", "", ""))
        if (hash0, hash1) != (digests[a], digests[b]) or sig.endswith(PENDING):
            left.append((a, b))
    if left:
        raise DataError(
            f"{shard} lacks {len(left)} pairs of its block (first: {left[0][0]} "
            f"{left[0][1]}): it was interrupted or an image changed since; run "
            f"`oamatcher-sfm match --shard {text}` again with the same pairs file, "
            "then merge"
        )


def cache_friendly_order(pairs: Sequence[Pair], size: int) -> list[Pair]:
    """The same pairs in an order that extracts few images twice with a cache of
    the `size` most recently used images: next a pair whose two images are both
    cached, else one with the most recently used image that has pairs left (its
    partner: the image with the most pairs left to the cached ones, the first
    in the list on a tie, among its first 256), else the next one in the list.

    Only the matching order changes; the caches are read in the pairs-file order.
    """
    plan = _CacheOrder(pairs, max(2, size))
    return [plan.take(plan.pick()) for _ in pairs]


class _CacheOrder:
    """The state of `cache_friendly_order`: pairs left, the simulated cache."""

    def __init__(self, pairs: Sequence[Pair], size: int):
        self.pairs, self.size = pairs, size
        self.partners: dict[str, dict[int, str]] = {}
        self.index: dict[tuple[str, str], int] = {}
        for k, (a, b) in enumerate(pairs):
            self.partners.setdefault(a, {})[k] = b
            self.partners.setdefault(b, {})[k] = a
            self.index[a, b] = self.index[b, a] = k
        self.left = [True] * len(pairs)
        self.cache: OrderedDict[str, None] = OrderedDict()
        self.ready: list[int] = []  # pairs whose images were both cached when pushed
        self.first = 0

    def readied(self, name: str) -> int:
        """Pairs left between `name` and the cached images."""
        index, left = self.index, self.left
        return sum(left[index[name, c]] for c in self.cache if (name, c) in index)

    def pick(self) -> int:
        while self.ready:
            k = self.ready.pop()
            a, b = self.pairs[k]
            if self.left[k] and a in self.cache and b in self.cache:
                return k
        for name in reversed(self.cache):
            ks = self.partners[name]
            if ks:
                first_few = islice(ks, 256)  # bounds the cost on huge lists
                return max(first_few, key=lambda k: (self.readied(ks[k]), -k))
        while not self.left[self.first]:
            self.first += 1
        return self.first

    def take(self, k: int) -> Pair:
        a, b = self.pairs[k]
        self.left[k] = False
        self.partners[a].pop(k, None)
        self.partners[b].pop(k, None)
        self.use(a)
        self.use(b)
        return self.pairs[k]

    def use(self, name: str) -> None:
        cache = self.cache
        if name in cache:
            cache.move_to_end(name)
            return
        cache[name] = None
        self.ready.extend(k for k, o in self.partners[name].items() if o in cache)
        while len(cache) > self.size:
            cache.popitem(last=False)


def cache_signature(
    matcher: object, signature: str | None, conf: MatchConfig, names: Sequence[str]
) -> str:
    """What the raw cache is keyed on: the matcher's signature and the masks."""
    sig = signature or matcher_signature(matcher)
    if conf.upright != UprightConfig(mode="exif"):
        sig += f" upright={conf.upright}"
    # the rule in effect, whatever the matcher (SIFT is never turned, the label
    # stays: a wrapper of it shares its caches)
    by_groups = conf.upright.mode == "search" or scale_search(matcher)
    by_groups = by_groups or rectifies(matcher)
    sig += " by-groups" if by_groups else ""
    # weak pairs inside a group are tried shrunk too (since 2026-12-20): caches of
    # the rule before are not reused
    sig += " weak-scaled" if scale_search(matcher) else ""
    # rectified after a shrunk try by the homography of the better of the two (since
    # 2026-12-21; before, always by the matches as given)
    sig += " rectified-by-best" if scale_search(matcher) and rectifies(matcher) else ""
    return sig + masks_signature(conf.masks, list(names))


def match_pairs(
    matcher: PairMatcher,
    images: Mapping[str, ImageInfo],
    pairs: Sequence[Pair],
    path: Path,
    conf: MatchConfig = MatchConfig(),
) -> MatchStats:
    """Match every pair not yet in the raw cache at `path`; returns counts.

    The cache is keyed on `matcher_signature(matcher)` with the upright search and
    the masks added (`cache_signature`): a cached pair is reused only when it was
    made from the same two image files (`ImageInfo.digest`) with the same
    signature; the others are matched again. With a turn or scale search on,
    the pairs that do not verify as given are then searched (`sfm/searches.py`).
    """
    from tqdm import tqdm

    sig = cache_signature(matcher, None, conf, list(images))
    h5.set_aside_unreadable(path, "its pairs are matched again")
    todo, cached = _split_cached(pairs, images, h5.raw_done(path), sig)
    skipped, missing = len(cached), len(pairs) - len(cached) - len(todo)
    if skipped:
        logger.info("%d of %d pairs already matched in %s", skipped, len(pairs), path)
    todo = cache_friendly_order(todo, conf.cache_size)
    images = matching_infos(images, conf.upright.mode)
    run = PairRun(matcher, images, conf, [n for p in todo for n in p])
    writer = _RawWriter(images, sig, conf.min_score)
    search = searching(matcher, conf.upright)
    groups = cached_groups(path, cached, conf.upright) if search else None
    # (a, b, inliers as given, weak, homography of the matches as given for
    # rectify or None) of the pairs the searches see
    pending = []
    with h5.open_raw(path) as f:
        # what a merge of shards scales its radius by (merge_resize)
        f.attrs[h5.RESIZE_ATTR] = matcher_resize_max(matcher) or 0
        for a, b in tqdm(todo, desc="matching pairs", disable=not conf.progress):
            out = run(a, b)
            if not search:
                writer(f, a, b, out)
                continue
            n = run.inliers(b, out, conf.upright.ransac_px)
            verified = n >= conf.upright.min_inliers
            weak = (bool(run.scales) or run.rectify) and needs_search(out, n)
            if verified:
                groups.join(a, b, 0)
            if verified and not weak:
                writer(f, a, b, out, (0, n))
            else:  # kept as pending until the searches have seen it
                H = run.homography(b, out) if run.rectify else None
                pending.append((a, b, n, weak, H))
                writer(f, a, b, out, (0, n), final=False)
        found = Found()
        if search:
            found = search_pending(run, groups, pending, conf, (f, writer))
    if found.retried:
        logger.info(
            "searches: %d of %d pairs do not verify as given (or, with the scale "
            "search or rectify, have fewer than half of their matches as "
            "inliers); %d of them were matched again, %d kept turned, %d kept at "
            "another scale, %d kept rectified",
            len(pending),
            len(todo),
            found.retried,
            found.turned,
            found.scaled,
            found.rectified,
        )
    counts = (len(pairs), skipped, len(todo), missing, writer.total)
    searched = (found.turned, found.retried, found.scaled, found.rectified)
    return MatchStats(*counts, *searched)


class _RawWriter:
    """Writes a pair's matches (upright frame, as `PairRun` makes them) into the
    raw cache in the stored frame, above `min_score`; counts what it wrote."""

    def __init__(self, images: Mapping[str, ImageInfo], sig: str, min_score: float):
        self.images, self.sig, self.min_score = images, sig, min_score
        self.counts: dict[tuple[str, str], int] = {}  # the last write of each pair

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def identity(self, a: str, b: str, final: bool = True) -> h5.Identity:
        sig = self.sig if final else self.sig + PENDING
        return (self.images[a].digest, self.images[b].digest, sig)

    def __call__(self, f, a, b, out, turn=None, final=True) -> None:  # noqa: PLR0913
        scores = np.asarray(out["confidence"], np.float32)
        keep = scores >= self.min_score
        k0 = self.images[a].to_raw(np.asarray(out["keypoints0"], np.float64)[keep])
        k1 = self.images[b].to_raw(np.asarray(out["keypoints1"], np.float64)[keep])
        identity = self.identity(a, b, final)
        h5.write_raw(f, a, b, k0, k1, scores[keep], identity, turn=turn)
        self.counts[a, b] = int(keep.sum())


def _split_cached(
    pairs: Sequence[Pair],
    images: Mapping[str, ImageInfo],
    done: Mapping[str, h5.Identity],
    sig: str,
) -> tuple[list[Pair], list[Pair]]:
    """(pairs to match, pairs cached from these image files with `sig`); pairs
    naming an unusable image are in neither."""
    todo, cached, stale = [], [], 0
    for a, b in pairs:
        if a not in images or b not in images:
            logger.info("skipping pair %s %s: an image is not usable", a, b)
            continue
        old = done.get(h5.raw_key(a, b))
        if old == (images[a].digest, images[b].digest, sig):
            cached.append((a, b))
        else:
            todo.append((a, b))
            stale += old is not None
    if stale:
        why = "were made from other image files, by another matcher or before "
        why += "their search ended"
        logger.info("%d cached pairs %s: matched again", stale, why)
    return todo, cached


# Network matches refined per pair in the SfM commands: the most confident ones.
# Dense pairs give 3,000 to 6,000 at 840 px; the refinement stages cost time in
# proportion, while the cameras need far fewer, and the less confident matches
# are the less precise ones (EXPERIMENTS.md has the figures).
SFM_MAX_MATCHES = 1024


@dataclass(frozen=True)
class MatchRunConfig:
    """`oamatcher-sfm match`: matcher settings, matching, sub-pixel refinement
    (`sfm/refine.py`), merging and track adjustment (`sfm/tracks.py`) options."""

    weights: str | None = None
    device: str = "auto"
    precision: str = "auto"  # MatcherConfig.precision: auto | fp32 | bf16
    resize_max: int | None = None
    max_matches: int | None = SFM_MAX_MATCHES
    scale_search: tuple[float, ...] = ()  # MatcherConfig.scale_search
    rectify: bool = False  # MatcherConfig.rectify
    match: MatchConfig = field(default_factory=MatchConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    tracks: TrackConfig = field(default_factory=TrackConfig)
    progress: bool = True


@dataclass(frozen=True)
class MatchJob:
    """What `oamatcher-sfm match` reads and writes."""

    images: Path
    pairs_file: Path  # `name0 name1` lines
    output: Path
    shard: str | tuple[int, int] | None = None  # "I/N" or (I, N): block I of N
    merge_shards: int | None = None  # merge N shards


def main(conf: MatchRunConfig, job: MatchJob) -> int:
    """Match the pairs file of `job` (this shard of it, or merge the shards); print
    the counts. The flags a merge does not use were named when they were read
    (`warn_unused_by_merge`, typed ones), so `match_folder` does not again."""
    import json

    shard, conf = run_shard(job.shard, job.merge_shards, conf)
    result = match_folder(replace(job, shard=shard), conf, warn_unused=False)
    print(json.dumps(result, default=str))
    return 0


def match_folder(
    job: MatchJob,
    conf: MatchRunConfig = MatchRunConfig(),
    matcher: PairMatcher | None = None,
    *,
    warn_unused: bool = True,
) -> dict:
    """Match the pairs file of `job` into its output (raw cache, then hloc
    features/matches.h5); `matcher` replaces the one `conf` names.

    With a shard, only that block of pairs is matched into its own cache and the
    merge is left for later; with `merge_shards`, the shard caches are merged
    first, as the shards matched them: with `warn_unused`, one warning names
    the matching settings of `conf` away from their defaults, and a `matcher`
    given, which it does not use. The folder is locked for the run (a shard
    locks only its own block, so the shards of one pairs file run side by side;
    a merge locks the folder and the blocks it reads, so no shard run writes
    them meanwhile). Returns counts.

    Raises:
        DataError: another live run holds the folder (or this shard of it), or a
            `scale_search` it cannot try.
    """
    from ..matcher import check_scale_search
    from .output import OutputLock

    check_scale_search("oamatcher", conf.scale_search)  # before the folder is made
    shard = job.shard
    if isinstance(shard, str):
        shard = parse_shard(shard)
    if job.merge_shards is not None and (job.merge_shards < 1 or shard is not None):
        # a shard's lock would not keep a whole run out of the merged files
        raise DataError(
            f"--merge-shards {job.merge_shards} must be a count of shards of at least "
            "1, in a run without --shard: match each shard first, then merge them"
        )
    job = replace(job, shard=shard)
    if job.merge_shards and warn_unused:
        _warn_unused_by_merge_call(conf, matcher)
    # a merge reads the shard caches: it also holds their locks, so that no shard
    # run writes them meanwhile (and none starts until it is done)
    shards = [(i, job.merge_shards) for i in range(job.merge_shards or 0)]
    with ExitStack() as locks:
        for name in (shard_lock(shard), *map(shard_lock, shards)):
            lock = locks.enter_context(OutputLock(Path(job.output), name))
            if lock.taken_over:
                logger.warning(lock.taken_over)
        return _match_folder(job, conf, matcher)


def shard_lock(shard: tuple[int, int] | None) -> str:
    """The name of the lock of a run (None) or of one shard of it in its output."""
    from .output import LOCK_NAME

    return (
        LOCK_NAME
        if shard is None
        else f".oamatcher-sfm.shard{shard[0]}of{shard[1]}.lock"
    )


def _match_folder(
    job: MatchJob, conf: MatchRunConfig, matcher: PairMatcher | None
) -> dict:
    from ..matcher import make_matcher_for
    from .images import check_names, scan_images
    from .pairs import read_pairs

    pairs = _without_self_pairs(read_pairs(job.pairs_file), job.pairs_file)
    if not pairs:  # else features.h5 and matches.h5 of nothing
        raise DataError(
            f"pairs file {job.pairs_file} holds no pair of two images; write one "
            "`name0 name1` line per pair or use `oamatcher-sfm pairs`"
        )
    names = sorted({n for p in pairs for n in p})
    check_names(names, job.pairs_file, "pairs file", Path(job.images))
    h5.check_pair_keys(pairs)
    if matcher is None and not job.merge_shards:
        matcher = make_matcher_for(conf)
    matched_at = matcher_resize_max(matcher) if matcher is not None else None
    infos, skipped = scan_images(Path(job.images), names, conf.progress, matched_at)
    by_name = {i.name: i for i in infos}
    _check_usable(pairs, by_name, skipped, job)
    output = Path(job.output)
    if job.shard is None:
        _check_hloc_files(output)
    output.mkdir(parents=True, exist_ok=True)
    result: dict = {"pairs": len(pairs), "skipped_images": skipped}
    signature = None
    if job.merge_shards:
        resize = merge_resize(output, job.merge_shards, conf.resize_max)
        merge_shards(output, job.merge_shards, pairs, {i.name: i.digest for i in infos})
        h5.set_raw_resize(output / RAW_NAME, resize or 0)
    else:
        resize = matcher_resize_max(matcher)
        signature = cache_signature(matcher, None, conf.match, list(by_name))
        mine = shard_pairs(pairs, job.shard)
        match_conf = replace(conf.match, progress=conf.progress)
        raw = raw_path(output, job.shard)
        result["match"] = match_pairs(matcher, by_name, mine, raw, match_conf).__dict__
        if job.shard is not None:
            i, n = job.shard
            logger.info(
                "shard %d/%d done; when all are, run `oamatcher-sfm match "
                "--merge-shards %d` with the same pairs file",
                *(i, n, n),
            )
            return result
    raw = h5.iter_raw(
        output / RAW_NAME, pairs, {i.name: i.digest for i in infos}, signature
    )
    return result | _merge_and_write(raw, infos, output, conf, resize)


# The matching settings of `MatchRunConfig`: a merge of shards does not match, so
# it does not use them (the shards' own are in their matches' signature).
MATCHING_FIELDS = ("weights", "device", "precision", "max_matches", "scale_search")
MATCHING_FIELDS += ("rectify", "match")


def unused_by_merge(given: frozenset[str]) -> list[str]:
    """The flags of `oamatcher-sfm match` typed (`given`, also those typed with
    their default value) that a merge of shards does not use, in `--help` order."""
    from .arguments import match_options

    return [
        flag
        for flag, (key, _) in match_options().items()
        if flag in given and key.split("__")[0] in MATCHING_FIELDS
    ]


def _warn_unused_by_merge_call(conf: MatchRunConfig, matcher: object) -> None:
    """`match_folder`'s warning of a merge: the matching settings of `conf`
    away from the defaults (a config cannot say which were typed), in `--help`
    order, and a `matcher` given."""
    from functools import reduce

    from .arguments import match_options

    default, unused = MatchRunConfig(), []
    for key, _ in match_options().values():
        path = key.split("__")
        if path[0] in MATCHING_FIELDS and (
            reduce(getattr, path, conf) != reduce(getattr, path, default)
        ):
            unused.append(".".join(path))
    said = []
    if unused:
        verb = "is" if len(unused) == 1 else "are"
        said.append(f"{', '.join(unused)} of the MatchRunConfig given {verb} not used")
    if matcher is not None:
        said.append("the matcher given is not used")
    if said:
        logger.warning(
            "a merge of shards merges the matches as the shards made them: %s "
            "(match the shards again to change them)",
            "; ".join(said),
        )


def warn_unused_by_merge(conf: MatchRunConfig, given: frozenset[str]) -> None:
    """`Command.check_given` of `match`: with --merge-shards typed, one warning
    that names the matching options typed, which the merge does not use."""
    unused = unused_by_merge(given) if "--merge-shards" in given else []
    if unused:
        verb, them = ("is", "it") if len(unused) == 1 else ("are", "them")
        logger.warning(
            "--merge-shards merges the matches as the shards made them: %s given "
            "here %s not used (match the shards again to change %s)",
            *(", ".join(unused), verb, them),
        )


def _check_hloc_files(output: Path) -> None:
    """Refuse to replace a features.h5 / matches.h5 that no match run wrote (one
    writes its raw cache first): hloc's outputs of another extractor, say.

    Raises:
        DataError: such files are in `output`.
    """
    if (output / RAW_NAME).exists():
        return
    taken = [n for n in ("features.h5", "matches.h5") if (output / n).exists()]
    if taken:
        raise DataError(
            f"--output {output} holds {' and '.join(taken)} without the "
            f"{RAW_NAME} a match run writes first, so not of this command; "
            "choose another --output or move them away"
        )


def _check_usable(
    pairs: list[Pair],
    usable: Mapping[str, ImageInfo],
    skipped: Mapping[str, str],
    job: MatchJob,
) -> None:
    """Refuse a pairs file none of whose pairs has two usable images (a wrong
    --images, say): the run would write a features.h5 and a matches.h5 of
    nothing, which hloc's import then reads as pairs matched from another list.

    Raises:
        DataError: no pair of `pairs` has both images in `usable`.
    """
    if any(a in usable and b in usable for a, b in pairs):
        return
    name = next(n for p in pairs for n in p if n not in usable)
    raise DataError(
        f"none of the {len(pairs)} pairs of {job.pairs_file} has two usable images "
        f"under --images {job.images} ({name}: {skipped.get(name, 'not usable')}); "
        "the names must be paths relative to --images"
    )


def _without_self_pairs(pairs: list[Pair], path: Path) -> list[Pair]:
    """`pairs` less those of an image with itself, with a warning: matched, they
    become matches of keypoints to themselves, which say nothing of the scene."""
    kept = [(a, b) for a, b in pairs if a != b]
    if len(kept) < len(pairs):
        first = next(a for a, b in pairs if a == b)
        logger.warning(
            "left out %d pairs of an image with itself in %s (first: %s %s)",
            *(len(pairs) - len(kept), path, first, first),
        )
    return _without_repeats(kept, path)


def _without_repeats(pairs: list[Pair], path: Path) -> list[Pair]:
    """`pairs` less the repeats of a pair (in either order), with a warning: kept,
    a pair is matched twice and written to matches.h5 under both keys, which
    COLMAP's database cannot hold."""
    from .pairs import dedupe_pairs

    kept = dedupe_pairs(pairs)
    if len(kept) < len(pairs):
        logger.warning(
            "left out %d repeats of a pair in %s (the first of each is matched)",
            *(len(pairs) - len(kept), path),
        )
    return kept


def merge_scales(
    infos: Sequence[ImageInfo], resize_max: int | None
) -> dict[str, float]:
    """Stored pixels per matching pixel of each image (the merge radius scale)."""
    from ..matcher import matching_scales

    return matching_scales(image_sizes(infos), resize_max)


def image_sizes(infos: Sequence[ImageInfo]) -> dict[str, tuple[int, int]]:
    """Stored (w, h) of each image."""
    return {i.name: (i.width, i.height) for i in infos}


def _merge_and_write(
    raw, infos, output: Path, conf: MatchRunConfig, resize: int | None
) -> dict:
    """Refine and merge the raw matches into the hloc files of `output`; returns
    the sub-pixel and track statistics. `resize`: the longer side the pairs were
    matched at (the merge radius follows it; None or 0: as stored)."""
    from .merge import track_statistics
    from .tracks import merge_refined

    scale = merge_scales(infos, resize) or None
    options = (conf.merge, conf.refine, conf.tracks)
    merged, subpixel = merge_refined(
        raw, {i.name: i.path for i in infos}, *options, scale
    )
    h5.write_hloc(output, merged, image_sizes(infos))
    return {"subpixel": subpixel, "tracks": track_statistics(merged)}
