"""Signed distances of a shape's vertices that are exact only where they are small: the
vertices are grouped in cubic cells, and a group whose centre is far enough off the field
keeps a lower bound instead of its vertices' queries."""

from __future__ import annotations

import numpy as np

CELL_M = 0.01
"""Cell size of the vertex groups, m."""


class VertexGroups:
    """The vertices of a shape grouped in cubic cells, each group's centre and radius, for
    bounding their distances to a field from the distances of the centres alone.

    Args:
        points_m: (N, 3) vertices, m.
        cell_m: cell size, m.
    """

    def __init__(self, points_m: np.ndarray, cell_m: float = CELL_M) -> None:
        cells = np.floor(points_m / cell_m).astype(np.int64)
        cells -= cells.min(axis=0)
        size = cells.max(axis=0) + 1
        # One key per cell, in the order of its (x, y, z) index: a 1-D unique is much faster.
        key = (cells[:, 0] * size[1] + cells[:, 1]) * size[2] + cells[:, 2]
        _, self.group = np.unique(key, return_inverse=True)
        count = np.bincount(self.group)
        self.centres_m = np.stack(
            [np.bincount(self.group, points_m[:, k]) / count for k in range(3)], axis=1
        )
        spread = np.linalg.norm(points_m - self.centres_m[self.group], axis=1)
        self.radii_m = np.zeros(len(count))
        np.maximum.at(self.radii_m, self.group, spread)

    @classmethod
    def distances_of(cls, sdf, points_m: np.ndarray, exact_within_m: float) -> np.ndarray:
        """`distances` of vertices grouped for this one query (none grouped where every
        distance is to be exact)."""
        if not _bounds_apply(sdf, exact_within_m):
            return sdf(points_m)[0]
        return cls(points_m).distances(sdf, points_m, exact_within_m)

    def distances(self, sdf, points_m: np.ndarray, exact_within_m: float) -> np.ndarray:
        """Signed distances of `points_m` (these vertices) to `sdf` where one may be within
        `exact_within_m`; elsewhere a lower bound above it (its centre's distance less its
        radius: a distance exact outside the surface changes no faster than the point). So
        the minimum and whether it exceeds any level up to `exact_within_m` are those of the
        distances themselves. Exact everywhere for a field not known to be exact or an
        infinite `exact_within_m`."""
        if not _bounds_apply(sdf, exact_within_m):
            return sdf(points_m)[0]
        bound = (sdf(self.centres_m)[0] - self.radii_m)[self.group]
        near = bound <= exact_within_m
        if near.any():
            bound[near] = sdf(points_m[near])[0]
        return bound


def _bounds_apply(sdf, exact_within_m: float) -> bool:
    """Whether far distances may be bounded: a field exact outside its surface, and a finite
    distance up to which they must be exact."""
    return bool(getattr(sdf, "exact_outside", False)) and bool(np.isfinite(exact_within_m))
