"""Prior signed distance fields: sphere, canonical mesh, generalised cylinder (an arm).

Convention everywhere: signed distance in metres, negative inside, positive outside; gradients are
unit outward normals. A prior lives in its own canonical frame; `PlacedPrior` puts it in the base
frame with a similarity transform (rotation, translation, uniform scale).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from skimage.measure import marching_cubes

from perception.open3d_pool import o3d


class SdfPrior(Protocol):
    """A signed distance field with outward normals and a bounding box (all in metres)."""

    def sdf(self, points_m: np.ndarray) -> np.ndarray:
        """(N,) signed distance at (N, 3) points."""
        ...

    def gradient(self, points_m: np.ndarray) -> np.ndarray:
        """(N, 3) unit outward direction of increasing distance at (N, 3) points."""
        ...

    def sdf_and_gradient(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both of the above in one pass."""
        ...

    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) corners of a box that contains the zero level set."""
        ...


def _as_points(points_m: np.ndarray) -> np.ndarray:
    points = np.asarray(points_m, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array, got shape {points.shape}")
    return points


def _unit(vectors: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(vectors, axis=1, keepdims=True)
    safe = norms[:, 0] > 1e-12
    out = np.array(fallback, dtype=np.float64, copy=True)
    out[safe] = vectors[safe] / norms[safe]
    return out


@dataclass(frozen=True)
class SpherePrior:
    """A sphere: sdf = |x - c| - r (the paper's r - |x - c| with our outside-positive sign)."""

    center_m: tuple[float, float, float]
    radius_m: float

    def __post_init__(self) -> None:
        if not self.radius_m > 0:
            raise ValueError(f"sphere radius must be > 0 m, got {self.radius_m}")

    def sdf(self, points_m: np.ndarray) -> np.ndarray:
        return (
            np.linalg.norm(_as_points(points_m) - np.asarray(self.center_m), axis=1) - self.radius_m
        )

    def gradient(self, points_m: np.ndarray) -> np.ndarray:
        d = _as_points(points_m) - np.asarray(self.center_m)
        fallback = np.tile([0.0, 0.0, 1.0], (len(d), 1))
        return _unit(d, fallback)

    def sdf_and_gradient(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.sdf(points_m), self.gradient(points_m)

    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.asarray(self.center_m, dtype=np.float64)
        return c - self.radius_m, c + self.radius_m


class MeshPrior:
    """The signed distance of a closed triangle mesh (e.g. the canonical fsaverage scalp).

    Args:
        vertices_m: (V, 3) vertex positions in the prior's canonical frame.
        faces: (F, 3) triangle indices; the mesh must be closed for the sign to be right.
    """

    def __init__(self, vertices_m: np.ndarray, faces: np.ndarray) -> None:
        vertices = _as_points(vertices_m)
        faces = np.asarray(faces)
        if (
            faces.ndim != 2
            or faces.shape[1] != 3
            or faces.min() < 0
            or faces.max() >= len(vertices)
        ):
            raise ValueError("faces must be an (F, 3) array of indices into the vertices")
        self.vertices_m = vertices
        self.faces = faces.astype(np.int64)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
        )

    def sdf(self, points_m: np.ndarray) -> np.ndarray:
        query = o3d.core.Tensor(_as_points(points_m).astype(np.float32))
        return self._scene.compute_signed_distance(query).numpy().astype(np.float64)

    def gradient(self, points_m: np.ndarray) -> np.ndarray:
        return self.sdf_and_gradient(points_m)[1]

    def sdf_and_gradient(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = _as_points(points_m)
        query = o3d.core.Tensor(points.astype(np.float32))
        closest = self._scene.compute_closest_points(query)
        face_normals = closest["primitive_normals"].numpy().astype(np.float64)
        distance = self._scene.compute_signed_distance(query).numpy().astype(np.float64)
        sign = np.where(distance < 0, -1.0, 1.0)
        away = (points - closest["points"].numpy()) * sign[:, None]
        # Near the surface the offset is noise: use the face normal there.
        near = np.linalg.norm(away, axis=1) < 1e-5
        away[near] = face_normals[near]
        return distance, _unit(away, face_normals)

    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices_m.min(axis=0), self.vertices_m.max(axis=0)


class CapsulePrior:
    """A generalised cylinder: a polyline axis with a radius per axis point (an arm).

    The distance to each segment is |x - axis(t)| - r(t) with r linear along the segment; the
    field is the minimum over segments (exact for equal radii, close for gentle tapers).

    Args:
        axis_m: (K, 3) axis points, K >= 2 (e.g. wrist, elbow, shoulder).
        radii_m: (K,) radius at each axis point, > 0.
    """

    def __init__(self, axis_m: np.ndarray, radii_m: np.ndarray) -> None:
        axis = _as_points(axis_m)
        radii = np.asarray(radii_m, dtype=np.float64)
        if len(axis) < 2 or radii.shape != (len(axis),) or np.any(radii <= 0):
            raise ValueError("a capsule needs K >= 2 axis points and K radii > 0 m")
        if np.any(np.linalg.norm(np.diff(axis, axis=0), axis=1) < 1e-9):
            raise ValueError("capsule axis points must be distinct")
        self.axis_m = axis
        self.radii_m = radii

    def _segments(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.axis_m[:-1], self.axis_m[1:]
        ab = b - a
        rel = points[:, None, :] - a[None]
        t = np.clip(np.einsum("nkj,kj->nk", rel, ab) / np.einsum("kj,kj->k", ab, ab), 0.0, 1.0)
        offset = rel - t[..., None] * ab[None]
        radius = self.radii_m[:-1] + t * (self.radii_m[1:] - self.radii_m[:-1])
        dist = np.linalg.norm(offset, axis=2) - radius
        best = np.argmin(dist, axis=1)
        rows = np.arange(len(points))
        return dist[rows, best], offset[rows, best]

    def sdf(self, points_m: np.ndarray) -> np.ndarray:
        return self._segments(_as_points(points_m))[0]

    def gradient(self, points_m: np.ndarray) -> np.ndarray:
        return self.sdf_and_gradient(points_m)[1]

    def sdf_and_gradient(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        distance, offset = self._segments(_as_points(points_m))
        return distance, _unit(offset, np.tile([1.0, 0.0, 0.0], (len(offset), 1)))

    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.radii_m.max()
        return self.axis_m.min(axis=0) - r, self.axis_m.max(axis=0) + r


class ElbowArmPrior(CapsulePrior):
    """An arm as two tapered capsules that meet at an elbow: the upper arm along -x from the
    elbow at the origin, the forearm at `elbow_rad` from +x towards +y (0 = straight).

    Args:
        upper_length_m, forearm_length_m: shoulder to elbow and elbow to wrist, m.
        radii_m: (shoulder, elbow, wrist) radii, m.
        elbow_rad: elbow flexion, rad.
        elbow_bounds_rad: the flexions a registration may choose from, rad.
    """

    def __init__(
        self,
        upper_length_m: float,
        forearm_length_m: float,
        radii_m: tuple[float, float, float],
        elbow_rad: float,
        elbow_bounds_rad: tuple[float, float] = (0.0, 2.0),
    ) -> None:
        lo, hi = elbow_bounds_rad
        if not lo <= elbow_rad <= hi:
            raise ValueError(
                f"elbow_rad {elbow_rad} is outside elbow_bounds_rad {elbow_bounds_rad}"
            )
        self.upper_length_m, self.forearm_length_m = upper_length_m, forearm_length_m
        self.elbow_rad, self.elbow_bounds_rad = float(elbow_rad), (float(lo), float(hi))
        wrist = forearm_length_m * np.array([np.cos(elbow_rad), np.sin(elbow_rad), 0.0])
        axis = np.array([[-upper_length_m, 0.0, 0.0], [0.0, 0.0, 0.0], wrist])
        super().__init__(axis, np.asarray(radii_m, dtype=np.float64))

    def with_elbow(self, elbow_rad: float) -> ElbowArmPrior:
        """The same arm bent to `elbow_rad`, rad."""
        return ElbowArmPrior(
            self.upper_length_m,
            self.forearm_length_m,
            tuple(self.radii_m),
            elbow_rad,
            self.elbow_bounds_rad,
        )


def similarity_matrix(rotation: np.ndarray, translation_m: np.ndarray, scale: float) -> np.ndarray:
    """4x4 matrix mapping canonical points x to scale * R x + t."""
    T = np.eye(4)
    T[:3, :3] = scale * np.asarray(rotation, dtype=np.float64)
    T[:3, 3] = translation_m
    return T


class PlacedPrior:
    """A canonical prior placed in the base frame by x_base = s R x_prior + t.

    The placed field is s * sdf_prior(x_prior), still a signed distance in metres.

    Args:
        prior: the canonical field.
        T_base_prior: 4x4 similarity (rotation times a positive uniform scale, plus translation).
    """

    def __init__(self, prior: SdfPrior, T_base_prior: np.ndarray) -> None:
        T = np.asarray(T_base_prior, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_base_prior must be 4x4, got {T.shape}")
        scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
        if not scale > 0:
            raise ValueError("T_base_prior must have a positive scale (no reflection)")
        rotation = T[:3, :3] / scale
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6):
            raise ValueError("T_base_prior must be a rotation times a uniform scale")
        self.prior = prior
        self.T_base_prior = T
        self.rotation = rotation
        self.translation_m = T[:3, 3].copy()
        self.scale = scale

    def to_prior(self, points_m: np.ndarray) -> np.ndarray:
        """Base-frame points mapped into the prior's canonical frame."""
        return (_as_points(points_m) - self.translation_m) @ self.rotation / self.scale

    def sdf(self, points_m: np.ndarray) -> np.ndarray:
        return self.scale * self.prior.sdf(self.to_prior(points_m))

    def gradient(self, points_m: np.ndarray) -> np.ndarray:
        return self.prior.gradient(self.to_prior(points_m)) @ self.rotation.T

    def sdf_and_gradient(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        distance, gradient = self.prior.sdf_and_gradient(self.to_prior(points_m))
        return self.scale * distance, gradient @ self.rotation.T

    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.prior.bounds_m()
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        placed = self.scale * corners @ self.rotation.T + self.translation_m
        return placed.min(axis=0), placed.max(axis=0)


def surface_samples(
    prior: SdfPrior, spacing_m: float, max_points: int | None = None, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Points on a prior's zero level set and their outward normals, about `spacing_m` apart.

    Marching cubes of the field on a grid of that spacing, so it works for any prior.

    Returns:
        (N, 3) points and (N, 3) unit normals, randomly thinned to `max_points` if given.
    """
    if not spacing_m > 0:
        raise ValueError(f"spacing must be > 0 m, got {spacing_m}")
    lo, hi = prior.bounds_m()
    lo = lo - 2 * spacing_m
    hi = hi + 2 * spacing_m
    axes = [np.arange(lo[i], hi[i] + spacing_m, spacing_m) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    values = prior.sdf(grid).reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    verts, _, _, _ = marching_cubes(values, level=0.0, spacing=(spacing_m,) * 3)
    points = verts + lo
    distance, gradient = prior.sdf_and_gradient(points)
    points = points - distance[:, None] * gradient  # onto the level set
    if max_points is not None and len(points) > max_points:
        keep = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
        points = points[np.sort(keep)]
    return points, prior.gradient(points)
