"""Signed distance fields of rigid objects, each placed by a 4x4 pose.

Every shape is a callable ``sdf(points_m (N, 3)) -> (distance_m (N,), normal (N, 3))`` in the
frame its pose maps into: distance is negative inside, normal is the unit gradient of the distance
(outward on the surface). ``pose`` is ``T_frame_shape``: it maps points from the shape's own frame
(centred on the shape, axes as documented per shape) to the frame the caller works in.
"""

from __future__ import annotations

import itertools
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import ClassVar

import numpy as np

_EPS = 1e-12


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), _EPS)


def _check_pose(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise ValueError("pose must be a 4x4 rigid transform (orthonormal rotation block)")
    return T


@dataclass(frozen=True)
class Shape:
    """Base of the analytic shapes: applies the pose around ``_local``.

    ``exact_outside``: the distance is the true distance to the surface wherever it is
    positive, so it changes by at most |p - q| from q to p there (callers may bound it).
    """

    exact_outside: ClassVar[bool] = False
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        object.__setattr__(self, "pose", _check_pose(self.pose))

    def __call__(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R, t = self.pose[:3, :3], self.pose[:3, 3]
        local = (np.asarray(points_m, dtype=float) - t) @ R
        d, n = self._local(local)
        return d, n @ R.T

    def moved(self, T_new_frame: np.ndarray) -> Shape:
        """The same shape with pose ``T_new_frame @ pose`` (re-expressed in a new frame)."""
        return replace(self, pose=_check_pose(T_new_frame) @ self.pose)

    def _local(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


@dataclass(frozen=True)
class Sphere(Shape):
    """Sphere of ``radius_m`` centred on the shape origin (exact)."""

    exact_outside: ClassVar[bool] = True

    radius_m: float = 0.05

    def _local(self, p):
        r = np.linalg.norm(p, axis=1)
        return r - self.radius_m, _unit(p)


@dataclass(frozen=True)
class Ellipsoid(Shape):
    """Axis-aligned ellipsoid with semi-axes ``radii_m`` (x, y, z). Approximate distance
    d = k0 (k0 - 1) / k1 with k0 = |p / r|, k1 = |p / r^2|: exact on the surface and for a
    sphere, within a few percent of the true distance near the surface for moderate aspect
    ratios; the normal is the direction of the gradient of this d (so contact forces stay
    consistent with the energy), which is the exact surface normal on the surface."""

    radii_m: tuple[float, float, float] = (0.05, 0.04, 0.03)

    def _local(self, p):
        r = np.asarray(self.radii_m)
        q1, q2 = p / r**2, p / r**4
        k0 = np.maximum(np.linalg.norm(p / r, axis=1), _EPS)
        k1 = np.maximum(np.linalg.norm(q1, axis=1), _EPS)
        d = k0 * (k0 - 1.0) / k1
        grad = ((2 * k0 - 1) / k0)[:, None] * q1 / k1[:, None]
        grad -= (k0 * (k0 - 1.0) / k1**3)[:, None] * q2
        centre = np.linalg.norm(p, axis=1) < _EPS
        d[centre] = -r.min()
        grad[centre] = (0.0, 0.0, 1.0)
        return d, _unit(grad)


@dataclass(frozen=True)
class Capsule(Shape):
    """Capsule: segment from z = -half_length_m to +half_length_m with radius_m (exact)."""

    exact_outside: ClassVar[bool] = True

    radius_m: float = 0.02
    half_length_m: float = 0.05

    def _local(self, p):
        c = p.copy()
        c[:, :2] = 0.0
        c[:, 2] = np.clip(p[:, 2], -self.half_length_m, self.half_length_m)
        v = p - c
        return np.linalg.norm(v, axis=1) - self.radius_m, _unit(v)


@dataclass(frozen=True)
class TaperedCapsule(Shape):
    """Round cone: spheres of radius_0_m at z = 0 and radius_1_m at z = length_m joined by their
    common tangent cone (exact outside and on the surface; inside near the ends it is the
    distance to the nearer of the sphere or the cone side)."""

    exact_outside: ClassVar[bool] = True

    radius_0_m: float = 0.05
    radius_1_m: float = 0.035
    length_m: float = 0.28

    def __post_init__(self) -> None:
        super().__post_init__()
        if not abs(self.radius_0_m - self.radius_1_m) < self.length_m:
            raise ValueError("TaperedCapsule needs |radius_0_m - radius_1_m| < length_m")

    def _local(self, p):
        rho = np.linalg.norm(p[:, :2], axis=1)
        z = p[:, 2]
        sin_b = (self.radius_0_m - self.radius_1_m) / self.length_m
        cos_b = np.sqrt(1.0 - sin_b**2)
        # In the (rho, z) half plane: side normal n = (cos_b, sin_b), tangent t = (-sin_b, cos_b).
        s = -(rho - self.radius_0_m * cos_b) * sin_b + (z - self.radius_0_m * sin_b) * cos_b
        side_len = self.length_m * cos_b
        d0 = np.hypot(rho, z) - self.radius_0_m
        d1 = np.hypot(rho, z - self.length_m) - self.radius_1_m
        dside = rho * cos_b + z * sin_b - self.radius_0_m
        d = np.where(s < 0, d0, np.where(s > side_len, d1, dside))
        n_rho = np.where(s < 0, rho, np.where(s > side_len, rho, cos_b))
        n_z = np.where(s < 0, z, np.where(s > side_len, z - self.length_m, sin_b))
        n2 = _unit(np.stack([n_rho, n_z], axis=1))
        radial = p[:, :2] / np.maximum(rho, _EPS)[:, None]
        radial[rho < _EPS] = (1.0, 0.0)
        return d, np.column_stack([n2[:, :1] * radial, n2[:, 1]])


@dataclass(frozen=True)
class Box(Shape):
    """Box with half extents ``half_extents_m`` (x, y, z) centred on the origin (exact)."""

    exact_outside: ClassVar[bool] = True

    half_extents_m: tuple[float, float, float] = (0.03, 0.02, 0.01)

    def _local(self, p):
        q = np.abs(p) - np.asarray(self.half_extents_m)
        outside = np.maximum(q, 0.0)
        out_len = np.linalg.norm(outside, axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        d = out_len + inside
        sign = np.where(p >= 0, 1.0, -1.0)
        n_out = sign * outside / np.maximum(out_len, _EPS)[:, None]
        n_in = np.zeros_like(p)
        axis = np.argmax(q, axis=1)
        n_in[np.arange(len(p)), axis] = sign[np.arange(len(p)), axis]
        return d, np.where((out_len > 0)[:, None], n_out, n_in)


@dataclass(frozen=True)
class Plane(Shape):
    """Half space z <= 0 of the shape frame (the plane z = 0, normal +z)."""

    exact_outside: ClassVar[bool] = True

    def _local(self, p):
        n = np.zeros_like(p)
        n[:, 2] = 1.0
        return p[:, 2].copy(), n


FEATURE_TOLERANCE = 1e-5
"""A closest point whose barycentric weight for a corner is below this lies on the edge
opposite that corner (two such weights: on the vertex), for MeshSdf's sign."""


@lru_cache(maxsize=8)
def _edges(faces_bytes: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Of triangles (F, 3) given as int64 bytes: the edge opposite each corner (3F,), as an
    index into the unique edges, and each unique edge's number of faces. Cached: the
    dataset's random heads share one topology."""
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(-1, 3)
    # Edge opposite corner i joins corners i+1 and i+2; its faces are found by sorted ends.
    ends = np.stack([faces[:, [(i + 1) % 3, (i + 2) % 3]] for i in range(3)], axis=1)
    key = np.sort(ends, axis=2).reshape(-1, 2)
    _, edge, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    edge = edge.ravel()
    for shared in (edge, count):
        shared.setflags(write=False)
    return edge, count


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit outward normals (F, 3) of counter-clockwise triangles."""
    corners = vertices[faces]
    return _unit(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))


def _pseudonormals(
    vertices: np.ndarray, faces: np.ndarray, face_n: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Angle-weighted vertex pseudonormals (V, 3) and each face's edge pseudonormals (F, 3, 3):
    the sum of the two adjacent face normals across the edge opposite each corner (a boundary
    edge has its face's own). Not unit: only their direction is used. ``face_n``: the faces'
    unit normals where the caller has them (`_face_normals`)."""
    corners = vertices[faces]
    face_n = _face_normals(vertices, faces) if face_n is None else face_n
    vertex_n = np.zeros_like(vertices)
    for i in range(3):
        a = _unit(corners[:, (i + 1) % 3] - corners[:, i])
        b = _unit(corners[:, (i + 2) % 3] - corners[:, i])
        angle = np.arccos(np.clip(np.einsum("fk,fk->f", a, b), -1.0, 1.0))
        np.add.at(vertex_n, faces[:, i], angle[:, None] * face_n)
    edge, count = _edges(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    owner = np.repeat(np.arange(len(faces)), 3)
    summed = np.zeros((len(count), 3))
    np.add.at(summed, edge, face_n[owner])
    edge_n = np.where((count[edge] == 2)[:, None], summed[edge], face_n[owner])
    return vertex_n, edge_n.reshape(len(faces), 3, 3)


class MeshSdf:
    """Closed triangle mesh (metres) through open3d's RaycastingScene: distance to the closest
    point, signed by the angle-weighted pseudonormal of the feature (face, edge or vertex) it
    lies on (Baerentzen and Aanaes 2005: exact on a closed, consistently oriented mesh);
    normal from the closest point (the face normal on the surface itself). open3d finds the
    closest feature in float32; the offset to it is computed again in float64, so distances
    change smoothly with the points instead of in float32's steps (which the finger solver's
    line search would see as noise in the contact energy).

    Args:
        vertices_m: (V, 3) vertices in the mesh's own frame.
        faces: (F, 3) triangles, counter-clockwise seen from outside; the mesh must be
            watertight for the sign to be right.
        pose: T_frame_mesh.
        nthreads: open3d threads per query (1 avoids TBB overhead on small machines).

    Pickled, it is its pose and a key to the mesh, which only a process that holds the mesh
    can unpickle: this one, or one forked from it after the mesh was built (the simulated
    rig's solver processes); the mesh and its ray-casting scene do not travel.
    """

    exact_outside = True

    def __init__(
        self,
        vertices_m: np.ndarray,
        faces: np.ndarray,
        pose: np.ndarray | None = None,
        nthreads: int = 1,
    ):
        from perception.open3d_pool import o3d

        self.vertices_m = np.asarray(vertices_m, dtype=float)
        self.faces = np.asarray(faces, dtype=np.int64)
        if self.vertices_m.ndim != 2 or self.vertices_m.shape[1] != 3 or self.faces.shape[1] != 3:
            raise ValueError("MeshSdf needs vertices (V, 3) and faces (F, 3)")
        self.pose = _check_pose(np.eye(4) if pose is None else pose)
        self.nthreads = nthreads
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(self.vertices_m.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(self.faces.astype(np.int32))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(mesh)
        self._o3d = o3d
        self._face_n = _face_normals(self.vertices_m, self.faces)
        self._vertex_n, self._edge_n = _pseudonormals(self.vertices_m, self.faces, self._face_n)
        self._held = _HeldMesh(next(_MESH_KEYS), dict(self.__dict__))
        _HELD_MESHES[self._held.key] = self._held

    def __getstate__(self) -> dict:
        return {"key": self._held.key, "pose": self.pose, "nthreads": self.nthreads}

    def __setstate__(self, state: dict) -> None:
        held = _HELD_MESHES.get(state["key"])
        if held is None:
            raise RuntimeError(
                "this MeshSdf's mesh is not held by this process: a MeshSdf unpickles only "
                "where it was built or in a process forked after that"
            )
        self.__dict__.update(held.fields)
        self.pose, self.nthreads, self._held = state["pose"], state["nthreads"], held

    def moved(self, T_new_frame: np.ndarray) -> MeshSdf:
        """The same mesh with pose ``T_new_frame @ pose`` (shares the raycasting scene)."""
        other = object.__new__(MeshSdf)
        other.__dict__.update(self.__dict__)
        other.pose = _check_pose(T_new_frame) @ self.pose
        return other

    def inside_by_rays(self, points_m: np.ndarray) -> np.ndarray:
        """Whether each point (N, 3) is inside by a majority of 3 rays' parity (open3d's
        occupancy): the reference for the pseudonormal sign."""
        q = self._o3d.core.Tensor(self._in_mesh_frame(points_m).astype(np.float32))
        return self._scene.compute_occupancy(q, nthreads=self.nthreads, nsamples=3).numpy() > 0.5

    def _in_mesh_frame(self, points_m: np.ndarray) -> np.ndarray:
        """The points (N, 3) in the mesh's own frame (float64; the raycasting scene takes
        float32)."""
        R, t = self.pose[:3, :3], self.pose[:3, 3]
        return (np.asarray(points_m, dtype=float) - t) @ R

    def __call__(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        local = self._in_mesh_frame(points_m)
        closest = self._scene.compute_closest_points(
            self._o3d.core.Tensor(local.astype(np.float32)), nthreads=self.nthreads
        )
        face = closest["primitive_ids"].numpy().astype(np.int64)
        uv = closest["primitive_uvs"].numpy().astype(float)
        weights = np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv])
        on_corner = weights < FEATURE_TOLERANCE
        n_small = on_corner.sum(axis=1)
        face_n = self._face_n[face]
        pseudo = face_n.copy()
        corners = self.faces[face]
        # The offset from the closest point on the face's plane, edge or vertex (float64).
        offset = np.einsum("nk,nk->n", local - self.vertices_m[corners[:, 0]], face_n)
        offset = offset[:, None] * face_n
        edge = np.flatnonzero(n_small == 1)
        if len(edge):
            opposite = np.argmax(on_corner[edge], axis=1)
            pseudo[edge] = self._edge_n[face[edge], opposite]
            start = self.vertices_m[corners[edge, (opposite + 1) % 3]]
            along = self.vertices_m[corners[edge, (opposite + 2) % 3]] - start
            w = local[edge] - start
            share = np.einsum("nk,nk->n", w, along) / np.einsum("nk,nk->n", along, along)
            offset[edge] = w - np.clip(share, 0.0, 1.0)[:, None] * along
        vertex = np.flatnonzero(n_small >= 2)
        if len(vertex):
            ids = corners[vertex, np.argmax(weights[vertex], axis=1)]
            pseudo[vertex] = self._vertex_n[ids]
            offset[vertex] = local[vertex] - self.vertices_m[ids]
        inside = np.einsum("nk,nk->n", offset, pseudo) < 0
        d = np.linalg.norm(offset, axis=1) * np.where(inside, -1.0, 1.0)
        v = offset * np.sign(d)[:, None]
        vn = np.linalg.norm(v, axis=1)
        n = np.where((vn > 1e-7)[:, None], v / np.maximum(vn, _EPS)[:, None], face_n)
        return d, _unit(n) @ self.pose[:3, :3].T


class _HeldMesh:
    """A MeshSdf's mesh fields under its key, alive while a MeshSdf of that mesh is."""

    def __init__(self, key: int, fields: dict) -> None:
        self.key, self.fields = key, fields


_MESH_KEYS = itertools.count()
_HELD_MESHES: weakref.WeakValueDictionary[int, _HeldMesh] = weakref.WeakValueDictionary()


@dataclass(frozen=True)
class Union:
    """Union of several SDFs (minimum distance, normal of the nearest member)."""

    members: Sequence

    @property
    def exact_outside(self) -> bool:
        return all(getattr(m, "exact_outside", False) for m in self.members)

    def __call__(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        results = [m(points_m) for m in self.members]
        d = np.stack([r[0] for r in results])
        best = np.argmin(d, axis=0)
        cols = np.arange(d.shape[1])
        n = np.stack([r[1] for r in results])[best, cols]
        return d[best, cols], n

    def moved(self, T_new_frame: np.ndarray) -> Union:
        return Union([m.moved(T_new_frame) for m in self.members])
