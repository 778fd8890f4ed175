"""Poses as 4x4 homogeneous arrays `T_a_b` (maps points from frame b to frame a): apply one to
points or vectors, invert one, compose several.

Pure numpy, so that every floor (perception, skills, the simulator, the application) uses the
same few lines.
"""

from __future__ import annotations

from functools import reduce

import numpy as np


def apply(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Points (N, 3) or one point (3,) in frame b, expressed in frame a."""
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def rotate(T_a_b: np.ndarray, vectors_b: np.ndarray) -> np.ndarray:
    """Free vectors (N, 3) or one vector (3,) in frame b (forces, directions), in frame a."""
    return vectors_b @ T_a_b[:3, :3].T


def invert(T_a_b: np.ndarray) -> np.ndarray:
    """T_b_a, the inverse pose (a general 4x4 inverse: exact for any homogeneous T)."""
    return np.linalg.inv(T_a_b)


def compose(*poses: np.ndarray) -> np.ndarray:
    """The product of poses, left to right: compose(T_a_b, T_b_c) is T_a_c."""
    if not poses:
        raise ValueError("compose needs at least one pose")
    return reduce(np.matmul, poses)
