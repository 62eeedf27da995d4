import numpy as np

from oamatcher_sfm.sfm.merge import MergeConfig, merge_matches, track_statistics


def _scene(num_images=4, grid=6, seed=0):
    """True positions of grid**2 points in each image, at least 10 px apart."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(grid), np.arange(grid)), -1).reshape(-1, 2)
    return [
        g * 12.0 + 5 + rng.uniform(-2, 2, g.shape) + rng.uniform(0, 50, 2)
        for _ in range(num_images)
    ]


def _dense_pairs(pos, noise=0.15, seed=1):
    """Like a detector-free matcher: image0 points exact, image1 points refined."""
    rng = np.random.default_rng(seed)
    raw = []
    for a in range(len(pos)):
        for b in range(a + 1, len(pos)):
            k1 = pos[b] + rng.normal(0, noise, pos[b].shape)
            scores = rng.uniform(0.5, 1.0, len(pos[a])).astype(np.float32)
            raw.append((f"im{a}.jpg", f"im{b}.jpg", pos[a], k1, scores))
    return raw


def test_merge_gives_one_keypoint_per_point_and_full_tracks():
    pos = _scene()
    merged = merge_matches(_dense_pairs(pos), MergeConfig(cell_size=2.0))
    for k, p in enumerate(pos):
        kp = merged.keypoints[f"im{k}.jpg"]
        assert len(kp) == len(p) == 36
        err = np.linalg.norm(kp[:, None] - p[None], axis=2).min(1)
        # sub-pixel positions survive: far below the 2 px cell quantisation
        assert err.max() < 0.35
    stats = track_statistics(merged)
    assert stats == {
        "num_tracks": 36,
        "mean_length": 4.0,
        "histogram": {4: 36},
        "inconsistent": 0,
    }
    for m, s in merged.matches.values():
        assert len(m) == 36 and len(np.unique(m[:, 0])) == len(np.unique(m[:, 1])) == 36
        assert s.dtype == np.float32


def test_merge_tracks_point_to_the_same_scene_point():
    pos = _scene(seed=3)
    merged = merge_matches(_dense_pairs(pos, seed=4))
    # The keypoint of scene point p in each image, by nearest true position.
    ident = {
        f"im{k}.jpg": np.linalg.norm(
            merged.keypoints[f"im{k}.jpg"][:, None] - p[None], axis=2
        ).argmin(1)
        for k, p in enumerate(pos)
    }
    for (a, b), (m, _) in merged.matches.items():
        np.testing.assert_array_equal(ident[a][m[:, 0]], ident[b][m[:, 1]])


def test_conflicting_matches_resolved_by_score():
    k0 = np.array([[10.0, 10.0], [10.0, 10.2], [40.0, 40.0]])
    k1 = np.array([[20.0, 20.0], [60.0, 60.0], [60.0, 60.1]])
    s = np.array([0.9, 0.3, 0.8], np.float32)
    merged = merge_matches([("a", "b", k0, k1, s)])
    m, scores = merged.matches[("a", "b")]
    # (10, 10) was matched twice: the 0.9 match wins; (60, 60) only once after that.
    assert len(merged.keypoints["a"]) == 2 and len(merged.keypoints["b"]) == 2
    assert len(m) == 2
    np.testing.assert_allclose(sorted(scores), [0.8, 0.9])
    np.testing.assert_allclose(merged.keypoints["a"][0], [10.0, 10.0 + 0.2 * 0.25])


def test_inconsistent_track_is_counted():
    a = np.array([[5.0, 5.0]])
    raw = [
        ("a", "b", a, np.array([[30.0, 30.0]]), np.ones(1, np.float32)),
        ("b", "c", np.array([[30.0, 30.0]]), np.array([[50.0, 50.0]]), np.ones(1)),
        ("a", "c", a, np.array([[80.0, 80.0]]), np.ones(1, np.float32)),
    ]
    stats = track_statistics(merge_matches(raw, MergeConfig(split_inconsistent=False)))
    assert stats["num_tracks"] == 1 and stats["inconsistent"] == 1
    assert stats["histogram"] == {3: 1}


def test_inconsistent_track_is_split_keeping_the_strongest_keypoint():
    a = np.array([[5.0, 5.0]])
    raw = [
        ("a", "b", a, np.array([[30.0, 30.0]]), np.ones(1, np.float32)),
        ("b", "c", np.array([[30.0, 30.0]]), np.array([[50.0, 50.0]]), np.ones(1)),
        ("a", "c", a, np.array([[80.0, 80.0]]), np.full(1, 0.5, np.float32)),
    ]
    merged = merge_matches(raw)
    stats = track_statistics(merged)
    assert stats["inconsistent"] == 0 and stats["histogram"] == {3: 1}
    # the weaker keypoint of c (80, 80) lost its match; (50, 50) stays in the track
    assert len(merged.matches[("a", "c")][0]) == 0
    assert len(merged.matches[("b", "c")][0]) == 1


def test_radius_merge_has_no_cell_border():
    # Two observations 0.4 px apart astride the x = 4 border of a 2 px grid cell
    # (scale 2): the grid keeps them apart only if the join step misses them, the
    # radius merge always joins them; a point 3 px away stays separate.
    k0 = np.array([[3.8, 10.0], [4.2, 10.0], [7.2, 10.0]])
    k1 = np.array([[20.0, 20.0], [40.0, 40.0], [60.0, 60.0]])
    s = np.ones(3, np.float32)
    merged = merge_matches([("a", "b", k0, k1, s)], MergeConfig(radius=1.0))
    np.testing.assert_allclose(merged.keypoints["a"], [[4.0, 10.0], [7.2, 10.0]])
