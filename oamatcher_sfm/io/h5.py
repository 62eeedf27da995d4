"""The h5 files of a run: hloc's `features.h5` / `matches.h5` and the raw cache.

Layouts (DESIGN.md):
- `features.h5[name]`: `keypoints` (N, 2) float32, `scores` (N,) float32,
  `image_size` (2,) int (w, h). Names with `/` become nested groups, as in hloc.
- `matches.h5[names_to_pair(name0, name1)]`: `matches0` (N0,) int32 (-1 =
  unmatched), `matching_scores0` (N0,) float16. The key is `name0/name1` (a
  group per first image, one per pair inside it), as hloc writes it; files with
  hloc's older flat keys `name0_name1` are still read.
- `raw_matches.h5[raw_key(name0, name1)]`: `keypoints0`, `keypoints1` (M, 2)
  float32, `scores` (M,) float32; attributes `name0`, `name1`, `hash0`, `hash1`
  (sha256 of the image files) and `matcher` (the matcher's signature): a pair is
  reused only while all three are the same; with a search on, also `turn`
  (quarter turns of image 1 it was matched at) and `inliers` (its F-RANSAC
  inliers), from which a rerun rebuilds the groups of `sfm/searches.py`. A
  group is written whole and then flagged `complete`, so an interrupted run never
  trusts half a pair.

All keypoints are in the OpenCV convention (centre of the top-left pixel at 0, 0)
of the image as stored on disk (the frame COLMAP reads, see `sfm/images.py`).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from urllib.parse import quote

import h5py
import numpy as np

from ..errors import DataError, DiskFullError

logger = logging.getLogger(__name__)

# free space kept on the disk of an h5 file being written: HDF5's own blocks, and
# the summary and lists the run writes after a stop
MIN_FREE_BYTES = 32 * 2**20


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """The h5 key of a pair, as hloc names it (`/` in names replaced by `-`);
    `separator="_"` gives hloc's older flat key."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def check_pair_keys(pairs: Iterable[tuple[str, str]]) -> None:
    """Refuse pairs that hloc's `matches.h5` cannot tell apart.

    Checked on hloc's older flat keys, which the pairs that share a key share
    too, and which hloc's reader also looks up.

    Raises:
        DataError: two pairs share a `names_to_pair` key (`x/y.jpg` and `x-y.jpg`).
    """
    seen: dict[str, tuple[str, str]] = {}
    for pair in pairs:
        key = names_to_pair(*pair, separator="_")
        other = seen.setdefault(key, pair)
        if other != pair:
            raise DataError(
                f"the pairs {other[0]} {other[1]} and {pair[0]} {pair[1]} get the "
                f"same key {key!r} in hloc's matches.h5 ('/' is written '-'); "
                "rename one of the images"
            )


def raw_key(name0: str, name1: str) -> str:
    """The raw cache key of a pair: both names percent-encoded, so no two pairs of
    distinct names share a key."""
    return f"{quote(name0, safe='')} {quote(name1, safe='')}"


def _open(path: Path, mode: str) -> h5py.File:
    try:
        return h5py.File(str(path), mode)
    except OSError as err:
        _refuse_held(path, err)
        raise DataError(
            f"cannot open h5 file {path} ({err}); it may be truncated by an "
            "interrupted run: delete it and run again"
        ) from err


def check_space(path: Path, nbytes: int = 0) -> None:
    """Stop before an h5 write of `nbytes` to `path` that its disk may not hold
    (less than `nbytes + MIN_FREE_BYTES` free): HDF5 that runs out of space
    while writing ends the process (a segfault in `flush`), with no sentence, no
    summary and the lock left; stopped here, the pairs written so far are kept
    for the rerun.

    Raises:
        DiskFullError: less is free.
    """
    folder = Path(path).parent
    while not folder.is_dir() and folder != folder.parent:
        folder = folder.parent  # a cache whose folder is not made yet
    usage = shutil.disk_usage(folder)
    # a file system that reports no size at all (some FUSE mounts) is not judged
    if usage.total and usage.free < nbytes + MIN_FREE_BYTES:
        raise DiskFullError(path)


def _refuse_held(path: Path, err: OSError) -> None:
    """Raise the sentence for a file that another process holds open."""
    if "unable to lock file" in str(err).lower():
        raise DataError(
            f"the h5 file {path} is open in another process ({err}); wait for "
            "it to finish or use another --output"
        ) from err


def set_aside_unreadable(path: Path, then: str | None) -> Path | None:
    """Move a cache at `path` that cannot be read as h5 (cut short when the disk
    filled or the power went, or no h5 file at all) to `NAME.unreadable.h5`
    (`NAME.unreadable-2.h5`, ...: never over another file), and warn, saying
    `then` (what the run does without it; None: no warning, the caller raises);
    returns where it went, None when there is no file or it reads.

    Raises:
        DataError: another process holds the file open, or it may not be read.
    """
    path = Path(path)
    if not path.is_file():
        return None
    if not os.access(path, os.R_OK):
        raise DataError(f"cannot read {path} (permission denied); check its owner")
    reason = _unreadable(path)
    if reason is None:
        return None
    aside = _move_aside(path)
    if then is None:
        return aside
    logger.warning(
        "%s cannot be read (%s): it was cut short or damaged, a run stopped while "
        "writing it? It is moved to %s (delete that when you no longer need it); %s",
        *(path, reason, aside, then),
    )
    return aside


def _unreadable(path: Path) -> str | None:
    """Why the h5 file at `path` cannot be opened, or its groups and attributes
    read (their arrays are read when used); None if it can."""

    def attrs(_name: str, obj: h5py.HLObject) -> None:
        dict(obj.attrs)

    try:
        with h5py.File(str(path), "r") as f:
            dict(f.attrs)
            f.visititems(attrs)
    except OSError as err:
        _refuse_held(path, err)
        return str(err)
    except (KeyError, RuntimeError, ValueError) as err:  # h5py on broken metadata
        return str(err)
    return None


def _move_aside(path: Path) -> Path:
    """Rename `path` to the first free `NAME.unreadable[-k].h5` beside it."""
    for k in range(1, 1000):
        tag = "unreadable" if k == 1 else f"unreadable-{k}"
        aside = path.with_name(f"{path.stem}.{tag}{path.suffix}")
        try:
            os.link(path, aside)  # fails on an existing name, unlike a rename
        except FileExistsError:
            continue
        except OSError:  # a file system without hard links
            if aside.exists():
                continue
            path.rename(aside)
            return aside
        path.unlink()
        return aside
    raise DataError(f"cannot move the unreadable {path} aside; delete it")


# ---- raw dense matches cache --------------------------------------------------------

Identity = tuple[str, str, str]  # (hash0, hash1, matcher signature)


def _identity(g: h5py.Group) -> Identity:
    return tuple(str(g.attrs.get(k, "")) for k in ("hash0", "hash1", "matcher"))


def raw_done(path: Path) -> dict[str, Identity]:
    """`{key: (hash0, hash1, matcher)}` of the complete pairs of the raw cache."""
    if not Path(path).exists():
        return {}
    with _open(path, "r") as f:
        return {k: _identity(g) for k, g in f.items() if g.attrs.get("complete")}


def write_raw(  # noqa: PLR0913 (sfm/match.py passes seven by position)
    f: h5py.File,
    name0: str,
    name1: str,
    keypoints0: np.ndarray,
    keypoints1: np.ndarray,
    scores: np.ndarray,
    identity: Identity = ("", "", ""),
    *,
    turn: tuple[int, int] | None = None,
) -> None:
    """Write one pair's dense matches into the open raw cache `f` and flush it.

    `identity`: the two images' sha256 and the matcher's signature; `turn`: the
    searches' (quarter turns of image 1, F-RANSAC inliers), see `raw_turns`.
    """
    arrays = {
        "keypoints0": np.asarray(keypoints0, np.float32),
        "keypoints1": np.asarray(keypoints1, np.float32),
        "scores": np.asarray(scores, np.float32),
    }
    check_space(Path(f.filename), sum(a.nbytes for a in arrays.values()))
    key = raw_key(name0, name1)
    if key in f:
        del f[key]  # incomplete, or made from other images or another matcher
    g = f.create_group(key)
    for name, array in arrays.items():
        g.create_dataset(name, data=array)
    g.attrs["name0"], g.attrs["name1"] = name0, name1
    g.attrs["hash0"], g.attrs["hash1"], g.attrs["matcher"] = identity
    if turn is not None:
        g.attrs["turn"], g.attrs["inliers"] = turn
    g.attrs["complete"] = True
    f.flush()


def set_raw_identity(f: h5py.File, name0: str, name1: str, identity: Identity):
    """Give the complete pair (name0, name1) of the open raw cache `f` another
    identity (a pair whose search ended keeping the matches it had)."""
    g = f[raw_key(name0, name1)]
    g.attrs["hash0"], g.attrs["hash1"], g.attrs["matcher"] = identity
    f.flush()


def raw_turns(path: Path, keys: Iterable[str]) -> dict[str, tuple[int, int]]:
    """`{key: (turn, inliers)}` of the complete pairs among `keys` written with a
    turn (`write_raw(turn=...)`); the others are left out."""
    if not Path(path).exists():
        return {}
    out = {}
    with _open(path, "r") as f:
        for key in keys:
            g = f.get(key)
            if g is not None and g.attrs.get("complete") and "turn" in g.attrs:
                out[key] = (int(g.attrs["turn"]), int(g.attrs["inliers"]))
    return out


def raw_signature(path: Path) -> str | None:
    """The matcher signature a raw cache was made with (None: no cache)."""
    if not Path(path).exists():
        return None
    with _open(path, "r") as f:
        value = f.attrs.get("matcher")
    return None if value is None else str(value)


RESIZE_ATTR = "resize_max"  # longer side a raw cache was matched at; 0: as stored


def raw_resize(path: Path) -> int | None:
    """The longer side the pairs of a raw cache were matched at (0: as stored;
    None: not recorded, a cache written before it was)."""
    if not Path(path).exists():
        return None
    with _open(path, "r") as f:
        value = f.attrs.get(RESIZE_ATTR)
    return None if value is None else int(value)


def set_raw_resize(path: Path, resize: int) -> None:
    """Record the longer side the pairs of the raw cache at `path` were matched
    at (0: as stored)."""
    check_space(path)
    with _open(path, "a") as f:
        f.attrs[RESIZE_ATTR] = resize


def open_raw(path: Path, signature: str | None = None) -> h5py.File:
    """Open (creating) a raw cache for appending; check the matcher signature.

    Raises:
        DataError: the cache was made by a matcher with other settings.
    """
    check_space(path)
    f = _open(path, "a")
    if signature is not None:
        old = f.attrs.get("matcher")
        if old is None:
            f.attrs["matcher"] = signature
        elif old != signature:
            f.close()
            raise DataError(
                f"the match cache {path} was made with other matcher settings "
                f"({old}, now {signature}); use another --output or --overwrite"
            )
    return f


def iter_raw(
    path: Path,
    pairs: list[tuple[str, str]] | None = None,
    digests: Mapping[str, str] | None = None,
    signature: str | None = None,
) -> Iterator[tuple[str, str, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield `(name0, name1, kpts0, kpts1, scores)` of the complete pairs at `path`.

    With `pairs`, in that order and only those (missing ones skipped); otherwise in
    sorted key order, so that the result never depends on the writing order.
    With `digests` (name -> sha256), only pairs made from those image contents;
    with `signature`, only pairs made by that matcher.
    """
    with _open(path, "r") as f:
        if pairs is None:
            keys = sorted(k for k in f if f[k].attrs.get("complete", False))
        else:
            keys = [raw_key(a, b) for a, b in pairs]
        for key in keys:
            g = f.get(key)
            if g is None or not g.attrs.get("complete", False):
                continue
            hash0, hash1, matcher = _identity(g)
            name0, name1 = str(g.attrs["name0"]), str(g.attrs["name1"])
            if digests is not None and (
                (digests.get(name0), digests.get(name1)) != (hash0, hash1)
            ):
                continue
            if signature is not None and matcher != signature:
                continue
            yield (
                name0,
                name1,
                g["keypoints0"][()],
                g["keypoints1"][()],
                g["scores"][()],
            )


def merge_raw_shards(
    shards: list[Path],
    dest: Path,
    blocks: Mapping[Path, Iterable[str]] | None = None,
) -> Path:
    """Copy the complete pairs of shard caches into `dest`, in sorted key order.

    The same shards give the same file whatever order they finished in. With
    `blocks` (shard -> the raw keys of its block of the pairs file), each pair is
    taken from the shard of its block only: a shard also keeps the pairs of the
    blocks it ran before the pairs file was edited, made from older images or
    with older settings, which are not merged.

    Raises:
        DataError: the pairs merged were made with different matcher settings.
    """
    groups = _shard_groups(shards, blocks)
    by_shard = sorted((shard, key, ident[2]) for key, (shard, ident) in groups.items())
    made = [(shard, sig) for shard, _, sig in by_shard]
    if blocks is None:  # the file-level signature of caches made by `open_raw`
        made += [(shard, _file_signature(shard)) for shard in sorted(shards)]
    made = [(shard, sig) for shard, sig in made if sig]
    signatures = {sig for _, sig in made}
    if len(signatures) > 1:
        raise DataError(_mixed_settings(made))
    check_space(dest, sum(shard.stat().st_size for shard in shards))
    with _open(dest, "a") as out:
        if signatures:
            out.attrs["matcher"] = signatures.pop()
        for key in sorted(groups):
            shard, identity = groups[key]
            old = out.get(key)
            if (
                old is not None
                and old.attrs.get("complete")
                and (_identity(old) == identity)
            ):
                continue
            with _open(shard, "r") as f:
                if key in out:
                    del out[key]
                f.copy(f[key], out, name=key)
    return dest


def _mixed_settings(made: list[tuple[Path, str]]) -> str:
    """The sentence for shards (`made`: (shard, signature) of each pair merged)
    matched with different settings: the first two, and the settings of their
    signatures that differ."""
    (first, a), (other, b) = made[0], next(m for m in made if m[1] != made[0][1])
    only_a, only_b = _differing(a, b), _differing(b, a)
    where = (
        f"{first} holds pairs matched with {only_a} and pairs matched with {only_b}"
        if first == other
        else f"{other} was matched with {only_b}, {first} with {only_a}"
    )
    return (
        f"{where}; match the shards again with the same options (`--shard i/n` "
        "each), then merge"
    )


# a `key=value` or `'key': value` setting of a matcher signature
SETTING = re.compile(r"'?(\w+)'?(?:=|: )([^\s,(){}]+)")


def _differing(sig: str, other: str) -> str:
    """The settings of signature `sig` that `other` does not have (`key=value`,
    space-separated), or 'other settings'."""
    theirs = dict(SETTING.findall(other))
    mine = [f"{k}={v}" for k, v in SETTING.findall(sig) if theirs.get(k) != v]
    mine += [t for t in _flags(sig) if t not in _flags(other)]
    return " ".join(mine) or "other settings"


def _flags(sig: str) -> list[str]:
    """The bare words of a signature that name a rule in effect (`by-groups`)."""
    return [t for t in sig.split() if re.fullmatch(r"[a-z]+(-[a-z]+)+", t)]


def _shard_groups(
    shards: list[Path], blocks: Mapping[Path, Iterable[str]] | None
) -> dict[str, tuple[Path, Identity]]:
    """`{key: (shard, identity)}` of the complete pairs to merge: each from the
    shard of its block (`blocks`), or from the first shard holding it."""
    groups: dict[str, tuple[Path, Identity]] = {}
    for shard in sorted(shards):
        wanted = None if blocks is None else set(blocks.get(shard, ()))
        with _open(shard, "r") as f:
            for key, g in f.items():
                if wanted is not None and key not in wanted:
                    continue
                if g.attrs.get("complete", False):
                    groups.setdefault(key, (shard, _identity(g)))
    return groups


def _file_signature(path: Path) -> str:
    with _open(path, "r") as f:
        return str(f.attrs.get("matcher", ""))


# ---- hloc features.h5 / matches.h5 ---------------------------------------------------


def write_features(
    path: Path, features: Mapping[str, tuple[np.ndarray, np.ndarray, tuple[int, int]]]
) -> Path:
    """Write `{name: (keypoints (N, 2), scores (N,), (w, h))}` to a new features.h5."""
    with _open(path, "w") as f:
        for name, (kpts, scores, size) in features.items():
            g = f.create_group(name)
            g.create_dataset("keypoints", data=np.asarray(kpts, np.float32))
            g.create_dataset("scores", data=np.asarray(scores, np.float32))
            g.create_dataset("image_size", data=np.asarray(size, np.int64))
    return Path(path)


def read_features(path: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """`(keypoints (N, 2), scores (N,))` of image `name` in features.h5."""
    with _open(path, "r") as f:
        if name not in f:
            raise DataError(f"image {name} has no keypoints in {path}")
        return f[name]["keypoints"][()], f[name]["scores"][()]


def write_matches(
    path: Path, matches: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray]]
) -> Path:
    """Write `{(name0, name1): (matches0 (N0,), scores0 (N0,))}` to a new matches.h5.

    Raises:
        DataError: two pairs share an hloc key (`check_pair_keys`).
    """
    check_pair_keys(matches)
    with _open(path, "w") as f:
        for (name0, name1), (m0, s0) in matches.items():
            g = f.create_group(names_to_pair(name0, name1))
            g.create_dataset("matches0", data=np.asarray(m0, np.int32))
            g.create_dataset("matching_scores0", data=np.asarray(s0, np.float16))
    return Path(path)


def read_matches(path: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (K, 2) into the keypoints of name0 / name1, and their scores (K,).

    Finds the pair in either order and under either key, as hloc's `find_pair`
    does.
    """
    orders = ((name0, name1, False), (name1, name0, True))
    with _open(path, "r") as f:
        for sep, (a, b, rev) in ((s, o) for s in ("/", "_") for o in orders):
            key = names_to_pair(a, b, sep)
            if key in f and "matches0" in f[key]:
                m0 = f[key]["matches0"][()]
                s0 = f[key]["matching_scores0"][()].astype(np.float32)
                idx = np.flatnonzero(m0 >= 0)
                pairs = np.stack([idx, m0[idx]], 1)
                return (pairs[:, ::-1] if rev else pairs), s0[idx]
    raise DataError(f"pair ({name0}, {name1}) is not in {path}")


def write_hloc(output: Path, merged, sizes: Mapping[str, tuple[int, int]]) -> None:
    """`output/features.h5` and `output/matches.h5` from merged keypoints.

    `merged` is a `sfm.merge.Merged`; `sizes` maps names to stored (w, h). Both
    are written beside the old ones and then put in their place, so a run
    stopped while writing (Ctrl-C, kill) leaves the previous pair of files whole,
    never a half-written file or a features.h5 whose keypoints the matches.h5
    beside it does not index.
    """
    output = Path(output)
    final = [output / "features.h5", output / "matches.h5"]
    partial = [p.with_name(f".{p.name}.partial") for p in final]
    out = {}
    for (a, b), (m, s) in merged.matches.items():
        m0 = np.full(len(merged.keypoints[a]), -1, np.int32)
        s0 = np.zeros(len(m0), np.float32)
        m0[m[:, 0]], s0[m[:, 0]] = m[:, 1], s
        out[(a, b)] = (m0, s0)
    points = sum(len(k) for k in merged.keypoints.values())
    check_space(final[0], 12 * points + 6 * sum(len(m0) for m0, _ in out.values()))
    try:
        write_features(
            partial[0],
            {n: (k, merged.scores[n], sizes[n]) for n, k in merged.keypoints.items()},
        )
        write_matches(partial[1], out)
        for new, old in zip(partial, final, strict=True):
            new.replace(old)
    finally:
        for path in partial:
            path.unlink(missing_ok=True)
