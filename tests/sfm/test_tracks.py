"""Track adjustment on three warps of a real photo (true correspondences known)."""

import cv2
import numpy as np

from oamatcher_sfm.io.align import RefineConfig, read_gray
from oamatcher_sfm.sfm.merge import MergeConfig, merge_matches, track_statistics
from oamatcher_sfm.sfm.tracks import (
    TrackConfig,
    adjust_tracks,
    merge_refined,
    reference_tree,
)

PHOTO = "strecha/Herz-Jesus-P8/images/0004.jpg"
SIZE = (480, 400)


def _views(shared_data, tmp_path):
    """Photos a, b, c (a crop and two affine warps of it) and the maps a -> x."""
    gray = read_gray(shared_data / PHOTO)[250 : 250 + SIZE[1], 500 : 500 + SIZE[0]]
    maps = {"a": np.array([[1.0, 0, 0], [0, 1.0, 0]])}
    maps["b"] = cv2.getRotationMatrix2D((240, 200), 15, 0.9) + [[0, 0, 5], [0, 0, -3]]
    maps["c"] = cv2.getRotationMatrix2D((240, 200), -20, 1.1) + [[0, 0, -6], [0, 0, 4]]
    paths = {}
    for name, m in maps.items():
        paths[name] = tmp_path / f"{name}.png"
        cv2.imwrite(
            str(paths[name]), cv2.warpAffine(gray, m, SIZE, flags=cv2.INTER_CUBIC)
        )
    return paths, maps


def _apply(m, p):
    return p @ m[:, :2].T + m[:, 2]


def _transfer(maps, src, dst, p):
    """Points of view `src` mapped into view `dst` by the true maps."""
    inv = cv2.invertAffineTransform(maps[src])
    return _apply(maps[dst], _apply(inv, p))


def _dense_raw(maps, noise=0.8, seed=0):
    """Like a detector-free matcher: image0 on its own grid, image1 off by noise."""
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.arange(40, 440, 11.0), np.arange(40, 360, 11.0))
    grid = np.stack([xs.ravel(), ys.ravel()], 1)
    raw = []
    for a, b in (("a", "b"), ("a", "c"), ("b", "c")):
        k1 = _transfer(maps, a, b, grid)
        ok = ((k1 > 40) & (k1 < np.array(SIZE) - 40)).all(1)
        k0, k1 = grid[ok], k1[ok] + rng.normal(0, noise, (ok.sum(), 2))
        raw.append((a, b, k0, k1, rng.uniform(0.5, 1, len(k0)).astype(np.float32)))
    return raw


def _disagreement(merged, maps):
    """Median distance between a matched keypoint and its partner transferred by
    the true maps, over all matches: 0 when every track shows one scene point."""
    errs = []
    for (a, b), (m, _) in merged.matches.items():
        pa, pb = merged.keypoints[a][m[:, 0]], merged.keypoints[b][m[:, 1]]
        errs.append(np.linalg.norm(_transfer(maps, a, b, pa) - pb, axis=1))
    return float(np.median(np.concatenate(errs)))


def test_track_adjustment_makes_observations_agree(shared_data, tmp_path):
    paths, maps = _views(shared_data, tmp_path)
    raw = _dense_raw(maps)
    merge = MergeConfig(radius=2.5)
    merged = merge_matches(raw, merge)
    assert track_statistics(merged)["histogram"].get(3, 0) > 100
    before = _disagreement(merged, maps)
    adjusted, stats = adjust_tracks(
        merged, paths, TrackConfig(min_length=2), RefineConfig()
    )
    after = _disagreement(adjusted, maps)
    assert before > 0.8
    assert after < 0.15
    assert stats.adjusted > 0.8 * stats.observations
    assert adjusted.matches is merged.matches


def test_pair_refinement_then_tracks_agree_best(shared_data, tmp_path):
    paths, maps = _views(shared_data, tmp_path)
    raw = _dense_raw(maps, noise=1.5, seed=1)
    off = RefineConfig(enabled=False)
    plain, _ = merge_refined(raw, paths, MergeConfig(), off, TrackConfig(enabled=False))
    refined, report = merge_refined(
        raw, paths, MergeConfig(), RefineConfig(), TrackConfig(enabled=False)
    )
    full, report = merge_refined(
        raw, paths, MergeConfig(), RefineConfig(), TrackConfig()
    )
    e_plain, e_ref, e_full = (_disagreement(m, maps) for m in (plain, refined, full))
    assert e_plain > 1.5 and e_ref < 0.5 * e_plain and e_full < 0.15
    assert e_full <= e_ref
    assert report["refine"]["refined"] > 0.8 * report["refine"]["matches"]
    assert set(report) == {"refine", "merge", "tracks"}


def test_reference_tree_composes_maps_along_matches():
    # a - b - c chain: c is two matches from the reference a
    edges = np.array([[0, 1], [1, 2]])
    scores = np.array([1.0, 0.5])
    ab = np.array([[2.0, 0.0], [0.0, 2.0]])
    bc = np.array([[0.0, -1.0], [1.0, 0.0]])
    ref, maps, level = reference_tree(3, edges, scores, np.stack([ab, bc]), 3)
    # b has the largest score sum (1.5), so it is the reference
    np.testing.assert_array_equal(ref, [1, 1, 1])
    np.testing.assert_array_equal(level, [1, 0, 1])
    np.testing.assert_allclose(maps[0], np.linalg.inv(ab))
    np.testing.assert_allclose(maps[2], bc)
    ref, maps, level = reference_tree(3, edges, scores, np.stack([ab, bc]), 0)
    np.testing.assert_array_equal(level, [-1, 0, -1])


def test_tracks_of_one_pair_are_left_as_they_are(shared_data, tmp_path):
    paths, maps = _views(shared_data, tmp_path)
    merged = merge_matches(_dense_raw(maps)[:1], MergeConfig(radius=2.5))
    assert set(track_statistics(merged)["histogram"]) == {2}
    adjusted, stats = adjust_tracks(merged, paths, TrackConfig(), RefineConfig())
    assert stats.observations == 0 and stats.adjusted == 0
    for name, points in merged.keypoints.items():
        assert np.array_equal(adjusted.keypoints[name], points)


def test_no_track_long_enough_leaves_the_keypoints_as_they_are(tmp_path):
    from oamatcher_sfm.sfm.merge import Merged

    # Two-view tracks only (a-b, c-d), none of the 3 observations tracks need.
    keypoints = {n: np.array([[10.0, 20.0], [30.0, 40.0]]) for n in "abcd"}
    one = (np.array([[0, 1]]), np.array([0.9], np.float32))
    merged = Merged(
        keypoints,
        {n: np.ones(2, np.float32) for n in "abcd"},
        {("a", "b"): one, ("c", "d"): one},
        {("a", "b"): np.eye(2)[None], ("c", "d"): np.eye(2)[None]},
    )
    paths = {n: tmp_path / f"{n}.png" for n in "abcd"}  # never read
    out, stats = adjust_tracks(merged, paths, TrackConfig(min_length=3))
    assert (stats.observations, stats.adjusted) == (0, 0)
    for name in "abcd":
        np.testing.assert_array_equal(out.keypoints[name], keypoints[name])
