"""The searches of the SfM matching: pairs that do not verify as given, tried again
with image 1 turned (`--upright search`, `sfm/upright.py`), with one image
shrunk (`--scale-search`, `MatcherConfig.scale_search`) or with image 1 warped
into image 0's frame by the homography of their matches (`--rectify`).

`match_pairs` matches every pair as given first. A pair verifies when a quick
fundamental-matrix RANSAC keeps at least `UprightConfig.min_inliers` of its matches
(threshold `ransac_px` matching pixels); verified pairs join their images into
groups of one orientation (`TurnGroups`). With the scale search on, a pair is also
weak when fewer than half of its matches (or than 8) are inliers
(`matcher.needs_search`, the two-view rule). Then, in the matching order, each
pair that did not verify or is weak is

- tried once at the turn the groups imply when they imply another;
- tried at each scale when its images are in one group at turn 0 and it is weak
  (the scale of a view is not a property the groups carry: a close-up and a
  distant view of one facade can be joined through the views between them and
  still not match as given), else left as given (the turn search is for images the
  collection cannot connect, not for every weak pair); rectified, after the
  scales, on the same terms, by the homography of its best matches at turn 0 so
  far (as given, fitted when they were made, or of a shrunk try kept over them);
- tried at each of the three turns, each scale and rectified when it joins two
  groups.

A try is kept only when it verifies and has more inliers than the matches as
given, more than `MARGIN` times as many when it joins groups or turns an image
(the try with the most, the first on ties); it joins the groups (at its turn; a
shrunk or rectified try at turn 0). Without the scale search, a collection
whose pairs connect its images as given is never tried again. A pair is written
with a pending identity until it has been searched, so an interrupted run matches
it again; the raw cache keeps each pair's turn and inliers, from which a rerun
rebuilds the groups (`cached_groups`). A shard (`--shard`) groups its own pairs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..io import h5
from .pair_run import PairRun, rectifies, scale_search
from .upright import TurnGroups, UprightConfig

PENDING = " search-pending"  # signature suffix of a pair not yet searched
TURNS = (1, 2, 3)
# A try that joins groups or turns an image replaces a pair's matches as given
# only when it verifies and has more than MARGIN times their inliers: garbage tries
# (dense matches of views that do not overlap keep tens of RANSAC inliers) never
# replace weak real matches, while a turned or zoomed pair found gains tenfold or
# more (EXPERIMENTS.md). A shrunk try inside a group joins nothing; it needs to
# verify and to have more inliers, as in the two-view search.
MARGIN = 2


def turning(matcher: Any, upright: UprightConfig) -> bool:
    """Whether turns are searched: `--upright search`, and a matcher that is not
    rotation invariant (SIFT is: `rotation_invariant`)."""
    return upright.mode == "search" and not getattr(matcher, "rotation_invariant", 0)


def searching(matcher: Any, upright: UprightConfig) -> bool:
    """Whether `match_pairs` runs the searches: a turn or a scale search, or
    rectify, is on."""
    return (
        turning(matcher, upright) or bool(scale_search(matcher)) or rectifies(matcher)
    )


def cached_groups(path: Path, cached: Sequence, conf: UprightConfig) -> TurnGroups:
    """The turn groups the `cached` pairs of the raw cache at `path` make: each one
    that verifies joins its images at the turn it was kept at."""
    groups = TurnGroups()
    found = h5.raw_turns(path, [h5.raw_key(a, b) for a, b in cached])
    for a, b in cached:
        k, n = found.get(h5.raw_key(a, b), (0, -1))
        if n >= conf.min_inliers:
            groups.join(a, b, k)
    return groups


@dataclass(frozen=True)
class Found:
    """What the searches did: pairs matched again, kept turned, kept shrunk, kept
    rectified."""

    retried: int = 0
    turned: int = 0
    scaled: int = 0
    rectified: int = 0


def tries(
    run: PairRun,
    groups: TurnGroups,
    pending: tuple,
    turning: bool,
    homography: Callable[[], Any],
):
    """[(turn, kind, make matches or None)] for a `pending` pair (a, b, inliers as
    given, weak, H) that did not verify or is weak (module doc); kind is
    "turned", "scaled" or "rectified" (by the H that ``homography`` gives when
    the try is made)."""
    a, b, _, weak, _ = pending
    known = groups.relative(a, b)
    if known:
        return [(known, "turned", lambda: run.turned(a, b, known))]
    out: list[tuple[int, str, Callable[[], dict | None]]] = []
    for k in TURNS if turning and known is None else ():
        out.append((k, "turned", lambda k=k: run.turned(a, b, k)))
    for r in run.scales if known is None or weak else ():
        out.append((0, "scaled", lambda r=r: run.scaled(a, b, r)))
    if run.rectify and (known is None or weak):
        out.append((0, "rectified", lambda: run.rectified(a, b, homography())))
    return out


def search_pending(
    run: PairRun,
    groups: TurnGroups,
    pending: Sequence[tuple[str, str, int, bool]],
    conf: Any,
    output: tuple,
) -> Found:
    """Search the `pending` (a, b, inliers as given, weak, homography of the
    matches as given or None) pairs in order, write each final: its best try, or
    its identity made final when the matches as given stay. `conf`: the
    `MatchConfig`; `output` = (open raw cache, writer)."""
    from tqdm import tqdm

    f, writer = output
    upright = conf.upright
    kept = {"turned": 0, "scaled": 0, "rectified": 0}
    retried = 0
    disable = not conf.progress or not pending
    for item in tqdm(pending, desc="searches", disable=disable):
        a, b, given, _, H = item
        basis = [H]  # what rectified warps by: the best matches at turn 0 so far
        turns = turning(run.matcher, upright)
        options = tries(run, groups, item, turns, lambda basis=basis: basis[0])
        # inside a group at turn 0 a try joins nothing: more inliers suffice
        margin = 1 if groups.relative(a, b) == 0 else MARGIN
        best, most = None, max(upright.min_inliers - 1, margin * given)
        for k, kind, make in options:
            out = make()
            n = -1 if out is None else run.inliers(b, out, upright.ransac_px)
            if n > most:
                best, most = (k, kind, out), n
                fit = run.homography(b, out) if kind == "scaled" else None
                basis[0] = basis[0] if fit is None else fit
        retried += bool(options)
        if best is None:  # kept as given: only its identity changes
            h5.set_raw_identity(f, a, b, writer.identity(a, b))
            continue
        k, kind, out = best
        groups.join(a, b, k)
        writer(f, a, b, out, (k, most))
        kept[kind] += 1
    return Found(retried, **kept)
