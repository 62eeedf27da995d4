"""Metric values computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oamatcher_sfm.eval import metrics


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array(
        [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    )


def test_auc_of_a_known_error_list():
    # Sorted with a leading 0: [0, 1, 2, 3, inf], recall [0, .25, .5, .75, 1].
    # thr 2: x = [0, 1, 2], y = [0, .25, .25] -> (0.125 + 0.25) / 2 = 0.1875
    # (an error equal to the threshold does not count, as in LoFTR).
    # thr 5: x = [0, 1, 2, 3, 5], y = [0, .25, .5, .75, .75] -> 2.625 / 5 = 0.525.
    errors = [3.0, math.inf, 1.0, 2.0]
    assert metrics.pose_auc(errors, [2.0, 5.0]) == pytest.approx([0.1875, 0.525])
    assert metrics.pose_auc([0.0, 0.0], [5.0]) == pytest.approx([1.0])
    assert metrics.pose_auc([math.inf] * 3, [5.0]) == [0.0]
    assert metrics.pose_auc([], [5.0]) == [0.0]


def test_pose_error_of_a_known_rotation_and_translation():
    T = np.eye(4)
    T[:3, 3] = [2.0, 0.0, 0.0]
    t_est = -np.array([1.0, 1.0, 0.0])  # 135 deg from the GT: sign-ambiguous -> 45
    t_err, R_err = metrics.relative_pose_error(T, rot_z(10.0), t_est)
    assert R_err == pytest.approx(10.0)
    assert t_err == pytest.approx(45.0)
    # A GT baseline under the threshold is not scored.
    assert metrics.relative_pose_error(T, np.eye(3), t_est, 3.0)[0] == 0.0
    assert metrics.rotation_angle(rot_z(-170.0)) == pytest.approx(170.0)


def test_symmetric_epipolar_distance_by_hand():
    # R = I, t = (1, 0, 0); normalised x0 = (0, 0), x1 = (0.1, 0.05):
    # E x0 = (0, -1, 0), x1^T E x0 = -0.05, E^T x1 = (0, 1, -0.05)
    # -> d = 0.05^2 * (1 / 1 + 1 / 1) = 0.005.
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 0.0]
    E = metrics.essential_from_pose(T)
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    d = metrics.symmetric_epipolar_distance(
        np.array([[50.0, 50.0], [70.0, 30.0]]),
        np.array([[60.0, 55.0], [80.0, 30.0]]),
        E,
        K,
        K,
    )
    assert d == pytest.approx([0.005, 0.0])
    assert metrics.epipolar_precision(d, 1e-3) == 0.5
    assert metrics.epipolar_precision(np.zeros(0), 1e-3) == 0.0


def test_corner_error_of_known_homographies():
    shift = np.array([[1.0, 0, 3], [0, 1, 4], [0, 0, 1]])
    assert metrics.corner_error(shift, np.eye(3), 640, 480) == pytest.approx(5.0)
    # Scale 2 about the origin, 11 x 11 image: corners move by 0, 10, 10, 10 sqrt 2.
    scale = np.diag([2.0, 2.0, 1.0])
    expected = (0 + 10 + 10 + 10 * math.sqrt(2)) / 4
    assert metrics.corner_error(scale, np.eye(3), 11, 11) == pytest.approx(expected)
    # A projective H normalised differently is the same homography.
    H = np.array([[1.1, 0.02, 5], [0.01, 0.95, -3], [1e-4, 2e-5, 1]])
    assert metrics.corner_error(3.0 * H, H, 800, 600) == pytest.approx(0.0, abs=1e-9)


def test_covisible_grid_and_error():
    shift = np.array([[1.0, 0, 50], [0, 1, 0], [0, 0, 1]])
    grid = metrics.covisible_grid(shift, (100, 100), (100, 100), step=10)
    # x + 50 <= 99.5 keeps x in {0, ..., 40}: 5 columns x 10 rows.
    assert len(grid) == 50 and grid[:, 0].max() == 40
    est = np.array([[1.0, 0, 51], [0, 1, 0], [0, 0, 1]])
    assert metrics.covisible_error(est, shift, grid) == pytest.approx(1.0)
    assert math.isnan(metrics.covisible_error(est, shift, np.zeros((0, 2))))


def test_proportions_under():
    errors = [0.5, 2.0, math.nan, math.inf, 4.0]
    assert metrics.proportions_under(errors, [1, 3, 5]) == pytest.approx(
        [0.2, 0.4, 0.6]
    )


def test_median_error_counts_an_error_not_computed_as_infinite():
    # a pair whose ground truth maps no grid point into image B: NaN, a failure
    assert metrics.median_error([0.51, 1.10, math.nan]) == pytest.approx(1.10)
    assert metrics.median_error([0.5, math.nan, math.nan]) == math.inf
    assert metrics.median_error([4.0, 1.0, 2.0, 3.0]) == 2.5
    assert metrics.median_error([]) == math.inf


def test_paired_bootstrap_separates_a_shared_difficulty_from_a_real_gain():
    rng = np.random.default_rng(1)
    hard = rng.exponential(10.0, 60)  # per-pair difficulty, shared by both runs
    better = hard * 0.5

    def mean(e):
        return float(np.mean(e))

    diff, se = metrics.paired_bootstrap(better, hard, mean)
    assert diff == pytest.approx(-0.5 * hard.mean())
    # Paired, the gain is many standard errors; unpaired it would be about 2-3.
    assert abs(diff) > 6 * se
    same, se0 = metrics.paired_bootstrap(hard, hard, mean)
    assert same == 0.0 and se0 == 0.0
    # A statistic of the whole list, as the dev figures are (AUC, share under 3 px).
    auc = metrics.paired_bootstrap(better, hard, lambda e: metrics.pose_auc(e, [5])[0])
    assert auc[0] > 0 and 0 < auc[1] < auc[0]
    assert metrics.paired_bootstrap([1.0], [2.0], mean) == (-1.0, math.inf)
    with pytest.raises(ValueError, match="one shape"):
        metrics.paired_bootstrap([1.0, 2.0], [1.0], mean)
