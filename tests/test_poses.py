"""The pose helpers (perception.poses): apply, rotate, invert, compose."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception import poses


def random_pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
    T[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return T


def test_apply_maps_points_as_the_homogeneous_product():
    rng = np.random.default_rng(0)
    T, points = random_pose(rng), rng.normal(size=(5, 3))
    homogeneous = np.c_[points, np.ones(5)] @ T.T
    np.testing.assert_allclose(poses.apply(T, points), homogeneous[:, :3], atol=1e-12)
    np.testing.assert_allclose(poses.apply(T, points[0]), homogeneous[0, :3], atol=1e-12)
    np.testing.assert_allclose(poses.rotate(T, points), points @ T[:3, :3].T, atol=0)


def test_invert_and_compose_round_trip():
    rng = np.random.default_rng(1)
    T_a_b, T_b_c = random_pose(rng), random_pose(rng)
    points_c = rng.normal(size=(4, 3))
    T_a_c = poses.compose(T_a_b, T_b_c)
    np.testing.assert_allclose(
        poses.apply(T_a_c, points_c), poses.apply(T_a_b, poses.apply(T_b_c, points_c)), atol=1e-12
    )
    np.testing.assert_allclose(poses.compose(T_a_c, poses.invert(T_a_c)), np.eye(4), atol=1e-12)
    assert np.array_equal(poses.compose(T_a_b), T_a_b)
    with pytest.raises(ValueError, match="at least one pose"):
        poses.compose()
