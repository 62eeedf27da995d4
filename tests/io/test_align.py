"""io/align.py: the neighbour search of the 2D-3D lift (the alignment itself is
tested with the SfM stage in tests/sfm/test_refine.py)."""

import numpy as np

from oamatcher_sfm.io.align import nearest_within


def _brute_force(points, reference, radius):
    d = np.sqrt(((points[:, None] - reference[None]) ** 2).sum(-1))
    arg, best = d.argmin(1), d.min(1)
    arg[best > radius], best[best > radius] = -1, np.inf
    return arg, best


def test_nearest_within_is_the_brute_force_nearest():
    # integer coordinates: many ties (the lower index wins) and points on the
    # borders of the hash cells, which are `radius` wide
    rng = np.random.default_rng(1)
    for _ in range(100):
        reference = rng.integers(0, 40, (rng.integers(1, 300), 2)).astype(float)
        points = rng.integers(-5, 45, (rng.integers(1, 300), 2)).astype(float)
        points += rng.choice([0.0, 0.5], points.shape)
        radius = float(rng.choice([0.5, 1.0, 2.0, 3.5]))
        arg, best = nearest_within(points, reference, radius)
        want_arg, want_best = _brute_force(points, reference, radius)
        np.testing.assert_array_equal(arg, want_arg)
        np.testing.assert_array_equal(np.isinf(best), np.isinf(want_best))
        np.testing.assert_allclose(best[arg >= 0], want_best[want_arg >= 0])


def test_nearest_within_empty_inputs():
    arg, best = nearest_within(np.zeros((3, 2)), np.zeros((0, 2)), 2.0)
    assert arg.tolist() == [-1, -1, -1] and np.isinf(best).all()
    arg, best = nearest_within(np.zeros((0, 2)), np.ones((4, 2)), 2.0)
    assert len(arg) == 0 and len(best) == 0
