"""Parametric mesh of one MOE finger: a coarse tetrahedral mesh for the mechanics and a finer
watertight triangle surface embedded in it barycentrically (rendering, labels, perception).

The finger occupies a rounded prism around the z axis: cross-section ``width_m`` across, from the
base plane z = 0 to the tip z = ``length_m``. Both meshes are images of one parametric map of the
box (u, v, w) in [-1, 1]^2 x [0, 1]: the cross-section blends from a square (roundness 0) to a disk
(roundness 1), and a rounded tip shrinks and domes the last ``width_m / 2`` of the length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class FingerMesh:
    """Meshes of one finger at rest, in the finger frame (m).

    Attributes:
        nodes_m: (N, 3) coarse node positions.
        tets: (E, 4) node ids of positively oriented tetrahedra.
        fixed_nodes: (N,) bool, nodes on the base plane (clamped to the wrist).
        surface_m: (V, 3) fine surface vertices.
        faces: (F, 3) outward-oriented triangles of the fine surface (watertight).
        surface_tet: (V,) coarse tetrahedron holding each fine vertex.
        surface_bary: (V, 4) barycentric weights of each fine vertex in that tetrahedron.
        vertex_area_m2: (V,) a third of the rest area of the triangles around each vertex.
        marker_vertex_ids: (n_markers,) fine vertices carrying the red markers (-y face).
    """

    nodes_m: np.ndarray
    tets: np.ndarray
    fixed_nodes: np.ndarray
    surface_m: np.ndarray
    faces: np.ndarray
    surface_tet: np.ndarray
    surface_bary: np.ndarray
    vertex_area_m2: np.ndarray
    marker_vertex_ids: np.ndarray


def finger_map(
    uvw: np.ndarray,
    width_m: float,
    length_m: float,
    roundness: float,
    rounded_tip: bool,
) -> np.ndarray:
    """Map parametric points (P, 3) in [-1, 1]^2 x [0, 1] to the finger body (P, 3), m."""
    u, v, w = uvw[:, 0], uvw[:, 1], uvw[:, 2]
    # Square-to-disk (elliptical grid) map, blended by roundness.
    du = u * np.sqrt(np.clip(1.0 - 0.5 * v**2, 0.0, None))
    dv = v * np.sqrt(np.clip(1.0 - 0.5 * u**2, 0.0, None))
    radius = 0.5 * width_m
    x = radius * ((1.0 - roundness) * u + roundness * du)
    y = radius * ((1.0 - roundness) * v + roundness * dv)
    z = w * length_m
    if rounded_tip:
        z_tip = length_m - radius
        t = np.clip((z - z_tip) / radius, 0.0, 1.0)
        rho2 = np.clip((x**2 + y**2) / radius**2, 0.0, 1.0)
        shrink = np.sqrt(1.0 - (0.8 * t) ** 2)
        x, y = x * shrink, y * shrink
        z = z - 0.3 * radius * t * rho2
    return np.stack([x, y, z], axis=1)


def _grid_tets(n_across: int, n_along: int) -> np.ndarray:
    """Split a structured hex grid into 5 tets per hex with alternating parity (conforming and
    mirror-symmetric when ``n_across`` is even). Node id = k*(n+1)^2 + j*(n+1) + i."""
    n1 = n_across + 1

    def nid(i, j, k):
        return k * n1 * n1 + j * n1 + i

    even = [
        ((0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)),
        ((1, 1, 0), (1, 0, 0), (0, 1, 0), (1, 1, 1)),
        ((1, 0, 1), (1, 0, 0), (1, 1, 1), (0, 0, 1)),
        ((0, 1, 1), (0, 1, 0), (0, 0, 1), (1, 1, 1)),
        ((1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)),
    ]
    odd = [tuple((1 - a, b, c) for a, b, c in tet) for tet in even]
    tets = []
    for k in range(n_along):
        for j in range(n_across):
            for i in range(n_across):
                pattern = even if (i + j + k) % 2 == 0 else odd
                for tet in pattern:
                    tets.append([nid(i + a, j + b, k + c) for a, b, c in tet])
    return np.asarray(tets, dtype=np.int64)


def _box_surface(n_across: int, n_along: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boundary grid of the parametric box: vertices (V, 3) in parametric coordinates,
    triangles (F, 3), and the parametric outward axis of each triangle (F, 3)."""
    n1 = n_across + 1
    ii, jj, kk = np.meshgrid(np.arange(n1), np.arange(n1), np.arange(n_along + 1), indexing="ij")
    on_boundary = (ii == 0) | (ii == n_across) | (jj == 0) | (jj == n_across)
    on_boundary |= (kk == 0) | (kk == n_along)
    index = -np.ones(ii.shape, dtype=np.int64)
    index[on_boundary] = np.arange(int(on_boundary.sum()))
    ijk = np.stack([ii[on_boundary], jj[on_boundary], kk[on_boundary]], axis=1)
    uvw = np.stack(
        [-1.0 + 2.0 * ijk[:, 0] / n_across, -1.0 + 2.0 * ijk[:, 1] / n_across, ijk[:, 2] / n_along],
        axis=1,
    )
    faces, axes = [], []
    sizes = (n_across, n_across, n_along)
    for axis in range(3):
        a1, a2 = [a for a in range(3) if a != axis]
        for side in (0, sizes[axis]):
            outward = np.zeros(3)
            outward[axis] = 1.0 if side else -1.0
            for p in range(sizes[a1]):
                for q in range(sizes[a2]):
                    corners = []
                    for dp, dq in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        c = [0, 0, 0]
                        c[axis], c[a1], c[a2] = side, p + dp, q + dq
                        corners.append(index[c[0], c[1], c[2]])
                    faces += [
                        [corners[0], corners[1], corners[2]],
                        [corners[0], corners[2], corners[3]],
                    ]
                    axes += [outward, outward]
    return uvw, np.asarray(faces, dtype=np.int64), np.asarray(axes)


def locate_points(
    nodes_m: np.ndarray, tets: np.ndarray, points_m: np.ndarray, candidates: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedron (P,) and barycentric weights (P, 4) of each point: the candidate (by centroid
    distance) whose smallest weight is largest, so points slightly outside are extrapolated."""
    centroids = nodes_m[tets].mean(axis=1)
    k = min(candidates, len(tets))
    _, cand = cKDTree(centroids).query(points_m, k=k)
    cand = cand.reshape(len(points_m), k)
    x0 = nodes_m[tets[cand, 0]]
    Dm = np.stack([nodes_m[tets[cand, c]] - x0 for c in (1, 2, 3)], axis=-1)
    b123 = np.linalg.solve(Dm, (points_m[:, None, :] - x0)[..., None])[..., 0]
    bary = np.concatenate([1.0 - b123.sum(axis=-1, keepdims=True), b123], axis=-1)
    best = np.argmax(bary.min(axis=-1), axis=1)
    rows = np.arange(len(points_m))
    return cand[rows, best], bary[rows, best]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of a triangle mesh."""
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for c in range(3):
        np.add.at(normals, faces[:, c], face_n)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)


def build_finger_mesh(
    width_m: float = 0.018,
    length_m: float = 0.080,
    roundness: float = 1.0,
    rounded_tip: bool = True,
    coarse_cells_across: int = 4,
    coarse_cells_along: int = 14,
    fine_cells_across: int = 6,
    fine_cells_along: int = 24,
    n_markers: int = 7,
    marker_span: tuple[float, float] = (0.15, 0.92),
) -> FingerMesh:
    """Build the coarse tetrahedral and fine surface meshes of one finger (finger frame, m).

    Cell counts across must be even (a vertex line on the centre of each face, mirror symmetry).
    Markers sit on the -y face centre line at fractions ``marker_span`` of the length.
    """
    if coarse_cells_across < 2 or coarse_cells_across % 2 or fine_cells_across % 2:
        raise ValueError(
            "cells across must be even and >= 2 (got coarse "
            f"{coarse_cells_across}, fine {fine_cells_across})"
        )
    if coarse_cells_along < 2 or fine_cells_along < 2 or n_markers < 1:
        raise ValueError("cells along must be >= 2 and n_markers >= 1")
    if not (width_m > 0 and length_m > width_m and 0.0 <= roundness <= 1.0):
        raise ValueError("need width_m > 0, length_m > width_m and roundness in [0, 1]")

    def fmap(uvw):
        return finger_map(uvw, width_m, length_m, roundness, rounded_tip)

    n1 = coarse_cells_across + 1
    ii, jj, kk = np.meshgrid(
        np.arange(n1), np.arange(n1), np.arange(coarse_cells_along + 1), indexing="ij"
    )
    # Node id k*(n+1)^2 + j*(n+1) + i: order the grid with k slowest, i fastest.
    ijk = np.stack(
        [
            ii.transpose(2, 1, 0).ravel(),
            jj.transpose(2, 1, 0).ravel(),
            kk.transpose(2, 1, 0).ravel(),
        ],
        axis=1,
    )
    uvw = np.stack(
        [
            -1.0 + 2.0 * ijk[:, 0] / coarse_cells_across,
            -1.0 + 2.0 * ijk[:, 1] / coarse_cells_across,
            ijk[:, 2] / coarse_cells_along,
        ],
        axis=1,
    )
    nodes = fmap(uvw)
    tets = _grid_tets(coarse_cells_across, coarse_cells_along)
    x0 = nodes[tets[:, 0]]
    det = np.linalg.det(np.stack([nodes[tets[:, c]] - x0 for c in (1, 2, 3)], axis=-1))
    flip = det < 0
    tets[flip, 1], tets[flip, 2] = tets[flip, 2].copy(), tets[flip, 1].copy()

    s_uvw, faces, axes = _box_surface(fine_cells_across, fine_cells_along)
    surface = fmap(s_uvw)
    tri = surface[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    # Parametric outward axes map to physical outward directions (x, y lateral, z along).
    backwards = np.einsum("ij,ij->i", normal, axes) < 0
    faces[backwards] = faces[backwards][:, ::-1]

    surface_tet, surface_bary = locate_points(nodes, tets, surface)
    tri = surface[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    vertex_area = np.zeros(len(surface))
    for c in range(3):
        np.add.at(vertex_area, faces[:, c], area / 3.0)

    on_line = np.flatnonzero((np.abs(s_uvw[:, 0]) < 1e-9) & (s_uvw[:, 1] < -1 + 1e-9))
    targets = np.linspace(marker_span[0], marker_span[1], n_markers) * length_m
    markers = on_line[np.argmin(np.abs(surface[on_line, 2][None, :] - targets[:, None]), axis=1)]
    if len(np.unique(markers)) != n_markers:
        raise ValueError(f"fine_cells_along={fine_cells_along} too coarse for {n_markers} markers")
    return FingerMesh(
        nodes_m=nodes,
        tets=tets,
        fixed_nodes=nodes[:, 2] < 1e-9 * length_m,
        surface_m=surface,
        faces=faces,
        surface_tet=surface_tet,
        surface_bary=surface_bary,
        vertex_area_m2=vertex_area,
        marker_vertex_ids=markers,
    )
