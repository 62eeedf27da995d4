"""--upright search by groups: the turns a union of verified pairs implies, which
pairs are matched turned (and how often), and a run interrupted inside the search
resuming to the same cache."""

import cv2
import numpy as np
import pytest

from oamatcher_sfm.io.geometry import f_inliers, turn
from oamatcher_sfm.io.images import read_image
from oamatcher_sfm.matcher import make_matcher
from oamatcher_sfm.sfm import h5
from oamatcher_sfm.sfm.images import inspect_image
from oamatcher_sfm.sfm.match import MatchConfig, match_pairs
from oamatcher_sfm.sfm.pair_run import PairRun
from oamatcher_sfm.sfm.searches import PENDING
from oamatcher_sfm.sfm.upright import TurnGroups, UprightConfig


def test_groups_compose_quarter_turns():
    g = TurnGroups()
    g.join("a", "b", 1)  # b turned once clockwise matches a
    g.join("c", "d", 3)
    assert g.relative("a", "b") == 1 and g.relative("b", "a") == 3
    assert g.relative("a", "c") is None and g.relative("x", "a") is None
    g.join("b", "c", 2)  # joins the two groups: c is 1 + 2 from a, d 1 + 2 + 3
    assert [g.relative("a", n) for n in "abcd"] == [0, 1, 3, 2]
    assert g.relative("d", "b") == 3 and g.relative("c", "c") == 0
    g.join("a", "d", 1)  # contradicts the turns already joined: the first is kept
    assert g.relative("a", "d") == 2


def _collection(shared_data, root):
    """Three overlapping crops of one photo, left to right (A and C do not
    overlap), and D: C turned by half a turn. Returns the infos and the pairs."""
    photo = read_image(shared_data / "homography" / "graf" / "img1.png")
    photo = cv2.resize(photo, (640, 320))
    crops = {"A": photo[:, :320], "B": photo[:, 160:480], "C": photo[:, 320:]}
    crops["D"] = turn(crops["C"], 2)
    root.mkdir()
    for n, im in crops.items():
        cv2.imwrite(str(root / f"{n}.png"), im[..., ::-1])
    infos = {f"{n}.png": inspect_image(root, f"{n}.png") for n in crops}
    names = sorted(infos)
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    return infos, pairs


@pytest.fixture(scope="module")
def shipped():
    return make_matcher("oamatcher", None, "cpu", 320)


def test_only_pairs_between_groups_are_searched_and_a_found_turn_is_reused(
    shared_data, tmp_path, shipped, counting
):
    infos, pairs = _collection(shared_data, tmp_path / "im")
    matcher = counting(shipped)
    conf = MatchConfig(upright=UprightConfig(mode="search"), progress=False)
    raw = tmp_path / "raw.h5"
    stats = match_pairs(matcher, infos, pairs, raw, conf)
    turns = h5.raw_turns(raw, [h5.raw_key(a, b) for a, b in pairs])
    got = {(a[0], b[0]): turns[h5.raw_key(a, b)] for a, b in pairs}
    # A-B and B-C verify as given: one group. A-C does not (no overlap) but lies
    # inside it: never matched turned. D (C upside down) joins at half a turn
    # through B-D or C-D, and the other of the two is then tried at that turn
    # only: 6 pairs as given, 3 + 3 + 1 turned at most (the old per-pair rule:
    # every pair short of inliers at all three turns, 12 in all).
    for pair in ("AB", "BC"):
        assert got[tuple(pair)][0] == 0 and got[tuple(pair)][1] >= 50
    assert got["A", "C"][0] == 0 and got["A", "C"][1] < 50
    assert got["B", "D"] == (2, got["B", "D"][1]) and got["B", "D"][1] >= 50
    assert got["C", "D"][0] == 2 and got["C", "D"][1] >= 50
    assert stats.retried == 3 and stats.matched == 6
    # A-D overlap nowhere: their turned tries are garbage, and garbage with more
    # RANSAC inliers than the matches as given does not replace them (a try must
    # verify, with more than twice the inliers as given).
    assert got["A", "D"][0] == 0 and got["A", "D"][1] < 50 and stats.turned == 2
    assert matcher.calls <= 6 + 3 + 3 + 1
    # The kept C-D matches are right: D's keypoints, mapped back into its frame,
    # are C's turned by half a turn.
    _, _, k0, k1, _ = next(h5.iter_raw(raw, [("C.png", "D.png")]))
    truth = np.stack([319 - k0[:, 0], 319 - k0[:, 1]], 1)
    assert np.mean(np.linalg.norm(k1 - truth, axis=1) < 3) > 0.8
    # A rerun finds every pair final: nothing matched again.
    again = match_pairs(matcher, infos, pairs, raw, conf)
    assert again.skipped == 6 and again.matched == 0


def test_a_run_stopped_in_the_turn_search_resumes_to_the_same_cache(
    shared_data, tmp_path, shipped, monkeypatch
):
    infos, pairs = _collection(shared_data, tmp_path / "im")
    conf = MatchConfig(upright=UprightConfig(mode="search"), progress=False)
    whole = tmp_path / "whole.h5"
    match_pairs(shipped, infos, pairs, whole, conf)

    def stop(*args):
        raise KeyboardInterrupt

    stopped = tmp_path / "stopped.h5"
    with monkeypatch.context() as m:
        m.setattr(PairRun, "turned", stop)
        with pytest.raises(KeyboardInterrupt):
            match_pairs(shipped, infos, pairs, stopped, conf)
    done = h5.raw_done(stopped)
    pending = [k for k, (_, _, sig) in done.items() if sig.endswith(PENDING)]
    # Stopped at the first pair to be matched turned: the pairs with D are still
    # pending (A-C, inside the group, may already be final).
    assert len(done) == 6 and {"A.png D.png", "B.png D.png", "C.png D.png"} <= set(
        pending
    )
    resumed = match_pairs(shipped, infos, pairs, stopped, conf)
    assert resumed.matched == len(pending) and resumed.skipped == 6 - len(pending)
    for a, b, k0, k1, s in h5.iter_raw(whole, pairs):
        _, _, r0, r1, rs = next(h5.iter_raw(stopped, [(a, b)]))
        same = [np.array_equal(x, y) for x, y in ((k0, r0), (k1, r1), (s, rs))]
        assert all(same), (a, b)
    signatures = {sig for _, _, sig in h5.raw_done(stopped).values()}
    assert len(signatures) == 1 and not signatures.pop().endswith(PENDING)


def test_search_and_as_given_caches_are_not_mixed(shared_data, tmp_path, shipped):
    infos, pairs = _collection(shared_data, tmp_path / "im")
    raw = tmp_path / "raw.h5"
    plain = MatchConfig(upright=UprightConfig(mode="exif"), progress=False)
    match_pairs(shipped, infos, pairs[:2], raw, plain)
    search = MatchConfig(upright=UprightConfig(mode="search"), progress=False)
    stats = match_pairs(shipped, infos, pairs[:2], raw, search)
    assert stats.skipped == 0 and stats.matched == 2


def test_the_scale_search_joins_a_zoomed_out_copy_to_its_group(
    shared_data, tmp_path, shipped
):
    infos, _ = _collection(shared_data, tmp_path / "im")
    b = read_image(tmp_path / "im" / "B.png")
    zoomed = cv2.resize(b, (144, 144), interpolation=cv2.INTER_AREA)  # 0.45 of B
    cv2.imwrite(str(tmp_path / "im" / "Z.png"), zoomed[..., ::-1])
    infos["Z.png"] = inspect_image(tmp_path / "im", "Z.png")
    pairs = [("A.png", "B.png"), ("A.png", "Z.png"), ("B.png", "Z.png")]
    exif = UprightConfig(mode="exif")
    conf = MatchConfig(upright=exif, progress=False)
    scaled = make_matcher("oamatcher", None, "cpu", 320, {"scale_search": (0.5, 2)})
    found = {}
    for name, matcher in (("plain", shipped), ("search", scaled)):
        raw = tmp_path / f"{name}.h5"
        stats = match_pairs(matcher, infos, pairs, raw, conf)
        if name == "plain":  # no search on: no turns or inliers stored
            assert h5.raw_turns(raw, [h5.raw_key(*p) for p in pairs]) == {}
            continue
        turns = h5.raw_turns(raw, [h5.raw_key(*p) for p in pairs])
        found = {p[1][0] + p[0][0]: turns[h5.raw_key(*p)] for p in pairs}
    # A-B verifies as given; Z (B zoomed out 2.2x) does not, with A or B, until
    # its pair is matched with the larger image shrunk by half. Both of Z's pairs
    # are weak as given, so both are tried shrunk, the second although Z is in the
    # group by then: the groups carry turns, not scales.
    assert found["BA"][1] >= 50
    assert all(found[k][1] >= 50 for k in ("ZA", "ZB"))
    assert stats.scaled == 2 and stats.retried == 2
    assert all(found[k][0] == 0 for k in found)  # no turn searched in exif mode
    # Without the scale search neither pair with Z verifies.
    plain = tmp_path / "plain.h5"
    run = {(a[0], b[0]): (k0, k1) for a, b, k0, k1, _ in h5.iter_raw(plain, pairs)}
    for key in (("B", "Z"), ("A", "Z")):
        assert f_inliers(*run[key], 2.0) < 50


def test_what_is_searched_depends_on_the_matcher(shipped):
    from oamatcher_sfm.baselines import SiftMatcher
    from oamatcher_sfm.sfm.searches import searching, turning

    search, exif = UprightConfig(mode="search"), UprightConfig(mode="exif")
    assert turning(shipped, search) and searching(shipped, search)
    assert not searching(shipped, exif)
    # SIFT is rotation invariant: no turn search even when asked for
    assert not turning(SiftMatcher(), search) and not searching(SiftMatcher(), search)
    scaled = make_matcher("oamatcher", None, "cpu", 320, {"scale_search": (0.5,)})
    assert searching(scaled, exif) and not turning(scaled, exif)


class _Tries:
    """A `PairRun` whose tries are tags: the scaled try keeps `scaled` inliers,
    a try's homography is named after its matches, and the rectified try
    records the homography it was given."""

    matcher, scales, rectify = None, (0.5,), True

    def __init__(self, scaled: int):
        self.counts = {"scaled": scaled, "rectified": 80}
        self.warped_by: list = []

    def scaled(self, a, b, r):
        return {"tag": "scaled"}

    def homography(self, b, out):
        return "H of " + out["tag"]

    def rectified(self, a, b, H):
        self.warped_by.append(H)
        return {"tag": "rectified"}

    def inliers(self, b, out, px):
        return self.counts[out["tag"]]


@pytest.mark.parametrize("scaled, basis", [(100, "H of scaled"), (10, "H as given")])
def test_rectified_warps_by_the_best_matches_at_turn_0_so_far(scaled, basis):
    # A weak pair inside a group (60 inliers as given): the shrunk try is made
    # first; the rectified one (80 inliers) warps by the homography of the shrunk
    # try's matches when that try was kept over the matches as given, else by the
    # one fitted to the matches as given when they were made (they are not matched
    # again); the try with the most inliers is written.
    from oamatcher_sfm.sfm.searches import search_pending

    run, groups = _Tries(scaled), TurnGroups()
    groups.join("a", "b", 0)
    written = []
    pending = [("a", "b", 60, True, "H as given")]
    conf = MatchConfig(progress=False)
    found = search_pending(
        run, groups, pending, conf, (None, lambda *args: written.append(args))
    )
    kept = "scaled" if scaled > 80 else "rectified"  # the try with most inliers
    assert run.warped_by == [basis]
    assert found.retried == 1 and (found.scaled, found.rectified) == (
        int(kept == "scaled"),
        int(kept == "rectified"),
    )
    assert [w[3]["tag"] for w in written] == [kept]


def test_the_raw_cache_key_names_the_searches_and_their_rule():
    # Each combination of the searches gets its own key (their pairs differ),
    # and the scale search with rectify names the rule that picks the homography.
    from oamatcher_sfm.sfm.match import cache_signature

    exif = MatchConfig(upright=UprightConfig(mode="exif"))
    keys = {}
    for opts in ({}, {"scale_search": (0.5, 2)}, {"rectify": True}):
        m = make_matcher("oamatcher", None, "cpu", 320, opts)
        keys[tuple(opts)] = cache_signature(m, None, exif, ["a.png"])
    both = make_matcher(
        "oamatcher", None, "cpu", 320, {"scale_search": (0.5, 2), "rectify": True}
    )
    keys["both"] = cache_signature(both, None, exif, ["a.png"])
    assert len(set(keys.values())) == 4
    assert "by-groups" not in keys[()] and "rectified-by-best" in keys["both"]
    assert all("rectified-by-best" not in keys[k] for k in keys if k != "both")
