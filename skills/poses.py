"""Pose arithmetic the motion skills share (4x4 homogeneous transforms, metres)."""

from __future__ import annotations

import numpy as np

from perception import poses


def approach_pose(
    point_m: np.ndarray,
    normal: np.ndarray,
    standoff_m: float,
    T_tcp_moe: np.ndarray,
    finger_length_m: float,
    reference_x: np.ndarray | None = None,
) -> np.ndarray:
    """The TCP pose that puts the fingertips `standoff_m` above `point_m` along `normal`,
    with the fingers (MOE +z) pointing along -normal.

    Args:
        reference_x: a direction the MOE x axis should follow (projected onto the plane
            normal to the approach); base x (or y when nearly parallel) by default.
    """
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    z = -n
    ref = np.array([1.0, 0.0, 0.0]) if reference_x is None else np.asarray(reference_x, float)
    if abs(ref @ z) > 0.95:
        ref = np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T_base_moe = np.eye(4)
    T_base_moe[:3, :3] = np.column_stack([x, y, z])
    tip = np.asarray(point_m, float) + standoff_m * n
    T_base_moe[:3, 3] = tip - finger_length_m * z
    return poses.compose(T_base_moe, poses.invert(T_tcp_moe))


def translated_along_tool_z(T_base_tcp: np.ndarray, distance_m: float) -> np.ndarray:
    """`T_base_tcp` moved by `distance_m` along its own z axis (positive: towards the tips)."""
    T = T_base_tcp.copy()
    T[:3, 3] += distance_m * T[:3, 2]
    return T


def finger_axis_points(
    T_base_tcp: np.ndarray, T_tcp_moe: np.ndarray, finger_length_m: float, n: int = 5
) -> np.ndarray:
    """(n, 3) points on the MOE axis from its base to the fingertips, base frame, m."""
    along = np.linspace(0.0, finger_length_m, n)
    local = np.column_stack([np.zeros((n, 2)), along, np.ones(n)])
    return (local @ (T_base_tcp @ T_tcp_moe).T)[:, :3]


def interpolated_poses(
    T_start: np.ndarray, T_goal: np.ndarray, fractions: np.ndarray
) -> np.ndarray:
    """(K, 4, 4) poses on the straight line from `T_start` to `T_goal` (rotation by slerp)."""
    from scipy.spatial.transform import Rotation, Slerp  # scipy loads slowly: only here

    fractions = np.asarray(fractions, float)
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix([T_start[:3, :3], T_goal[:3, :3]]))
    poses = np.tile(np.eye(4), (len(fractions), 1, 1))
    poses[:, :3, :3] = slerp(fractions).as_matrix()
    poses[:, :3, 3] = T_start[:3, 3] + fractions[:, None] * (T_goal[:3, 3] - T_start[:3, 3])
    return poses


def poses_along(T_start: np.ndarray, T_goal: np.ndarray, spacing_m: float) -> np.ndarray:
    """(K, 4, 4) poses on the straight line from `T_start` to `T_goal`, both ends included,
    at most `spacing_m` apart (K >= 2)."""
    n = max(2, int(np.ceil(position_error_m(T_start, T_goal) / spacing_m)) + 1)
    return interpolated_poses(T_start, T_goal, np.linspace(0.0, 1.0, n))


def position_error_m(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Distance between the origins of two poses, m."""
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))


GRAVITY_BASE_M_S2 = np.array([0.0, 0.0, -9.81])
"""Gravity in the robot base frame (z up), m/s^2."""


def gravity_in(T_base_frame: np.ndarray) -> np.ndarray:
    """Gravity expressed in a frame whose pose in the base frame is `T_base_frame`, m/s^2."""
    return T_base_frame[:3, :3].T @ GRAVITY_BASE_M_S2


def transit_pose(T_goal: np.ndarray, height_m: float) -> np.ndarray:
    """`T_goal` raised to `height_m` (orientation kept), or itself if it is that high."""
    above = T_goal.copy()
    above[2, 3] = max(height_m, T_goal[2, 3])
    return above
