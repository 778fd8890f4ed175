"""Markers as points on the finger surface (a triangle and barycentric weights each), so that
they follow the surface as it deforms: the template's markers sit on vertices, a real MOE's
(or a varied simulated one's) wherever a hand put them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.open3d_pool import o3d


@dataclass(frozen=True)
class MarkerPoints:
    """Marker centres as points on the finger surface: a triangle and barycentric weights
    each, so they follow the surface as it deforms.

    Attributes:
        faces: (M, 3) vertex ids of each marker's triangle.
        weights: (M, 3) barycentric weights.
    """

    faces: np.ndarray
    weights: np.ndarray

    def at(self, surface_m: np.ndarray) -> np.ndarray:
        """(M, 3) marker centres on a surface of the model's vertices (any frame)."""
        return np.einsum("mk,mkd->md", self.weights, np.asarray(surface_m)[self.faces])

    @classmethod
    def nearest(
        cls, surface_m: np.ndarray, faces: np.ndarray, points_m: np.ndarray
    ) -> MarkerPoints:
        """The surface points nearest `points_m` (M, 3) on the mesh (`surface_m`, `faces`)."""
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(surface_m, np.float32)),
            o3d.core.Tensor(np.asarray(faces, np.uint32)),
        )
        hit = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points_m, np.float32)))
        tri = np.asarray(faces)[hit["primitive_ids"].numpy().astype(np.int64)]
        uv = hit["primitive_uvs"].numpy().astype(np.float64)
        weights = np.column_stack([1.0 - uv.sum(axis=1), uv[:, 0], uv[:, 1]])
        return cls(tri, weights)

    @classmethod
    def on_vertices(cls, vertex_ids: np.ndarray) -> MarkerPoints:
        ids = np.asarray(vertex_ids, dtype=np.int64)
        return cls(np.repeat(ids[:, None], 3, axis=1), np.tile([1.0, 0.0, 0.0], (len(ids), 1)))
