"""A watertight mesh from a signed distance field: narrow-band grid, marching cubes, Poisson.

The field is evaluated on a coarse grid first; only coarse cells that the zero level set can
cross (a corner closer than the cell diagonal, or a sign change) are evaluated at full
resolution. Marching cubes (scikit-image) extracts the level set; Poisson surface
reconstruction (open3d) of its oriented points gives the final mesh, as in the paper.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.ndimage import map_coordinates
from skimage.measure import marching_cubes

from perception.open3d_pool import o3d


@dataclass(frozen=True)
class ReconstructionConfig:
    """Settings of the mesh extraction.

    Attributes:
        resolution_m: fine grid spacing.
        coarse_factor: coarse grid spacing in fine cells.
        band_factor: coarse cells whose nearest corner is within band_factor half-diagonals of
            the surface are refined (> 1 allows fields that are not exact distances).
        margin_m: padding of the box around the surface's expected bounds.
        poisson: run Poisson reconstruction on the marching-cubes points; False returns the
            marching-cubes mesh.
        poisson_scale: open3d Poisson `scale` (box enlargement).
        poisson_threads: threads for Poisson: on one, the same points give the same mesh from
            call to call (on more, open3d's Poisson sums in another order each time), a
            little slower than on two.
        max_nodes: most fine-grid nodes a box may have (the grid is held in memory).
    """

    resolution_m: float = 0.003
    coarse_factor: int = 4
    band_factor: float = 1.5
    margin_m: float = 0.015
    poisson: bool = True
    poisson_scale: float = 1.1
    poisson_threads: int = 1
    max_nodes: int = 50_000_000


@dataclass(frozen=True)
class MeshResult:
    """An extracted mesh.

    Attributes:
        vertices_m: (V, 3) vertices.
        faces: (F, 3) triangles, outward winding.
        watertight: closed, manifold and consistently wound (trimesh's test).
        evaluated_fraction: share of fine grid nodes where the field was evaluated.
        n_components: connected components before keeping the largest.
        method: 'poisson', or 'marching_cubes' where Poisson gave no closed mesh (or was off).
    """

    vertices_m: np.ndarray
    faces: np.ndarray
    watertight: bool
    evaluated_fraction: float
    n_components: int
    method: str


def narrow_band_grid(
    sdf: Callable[[np.ndarray], np.ndarray],
    lower_m: np.ndarray,
    upper_m: np.ndarray,
    config: ReconstructionConfig = ReconstructionConfig(),
) -> tuple[np.ndarray, np.ndarray, float]:
    """The field on a fine grid, evaluated exactly only near its zero level set.

    Returns:
        values (nx, ny, nz) in m, grid origin (3,) in m, fraction of nodes evaluated.
    """
    h, c = config.resolution_m, config.coarse_factor
    if not h > 0 or c < 1:
        raise ValueError("resolution_m must be > 0 and coarse_factor >= 1")
    origin = np.asarray(lower_m, dtype=np.float64) - config.margin_m
    extent = np.asarray(upper_m, dtype=np.float64) + config.margin_m - origin
    if np.any(extent <= 0):
        raise ValueError("upper bound must be above the lower bound on every axis")
    n_coarse = np.ceil(extent / (c * h)).astype(int)  # coarse cells per axis
    n_nodes = int(np.prod(n_coarse * c + 1))
    if n_nodes > config.max_nodes:
        raise ValueError(
            f"the reconstruction box {np.round(extent, 3).tolist()} m at {h * 1e3:g} mm needs "
            f"{n_nodes:,} grid nodes, more than max_nodes {config.max_nodes:,}: bound the box "
            "or coarsen resolution_m"
        )
    coarse_axes = [origin[i] + c * h * np.arange(n_coarse[i] + 1) for i in range(3)]
    coarse_nodes = np.stack(np.meshgrid(*coarse_axes, indexing="ij"), -1).reshape(-1, 3)
    coarse = sdf(coarse_nodes).reshape(*(n_coarse + 1))

    corners = np.stack(
        [
            coarse[i : i + n_coarse[0], j : j + n_coarse[1], k : k + n_coarse[2]]
            for i in (0, 1)
            for j in (0, 1)
            for k in (0, 1)
        ]
    )
    band = config.band_factor * 0.5 * c * h * math.sqrt(3.0)  # half diagonal: nearest corner
    near = (np.abs(corners).min(0) <= band) | ((corners.min(0) < 0) & (corners.max(0) > 0))

    shape = n_coarse * c + 1
    fine_index = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"))
    values = map_coordinates(coarse, fine_index.reshape(3, -1) / c, order=1).reshape(*shape)

    mask = np.zeros(shape, dtype=bool)
    for ci, cj, ck in np.argwhere(near):
        mask[ci * c : ci * c + c + 1, cj * c : cj * c + c + 1, ck * c : ck * c + c + 1] = True
    idx = np.argwhere(mask)
    if len(idx):
        values[mask] = sdf(origin + h * idx)
    return values, origin, float(mask.mean())


def _largest_component(mesh: o3d.geometry.TriangleMesh) -> tuple[o3d.geometry.TriangleMesh, int]:
    clusters, sizes, _ = mesh.cluster_connected_triangles()
    clusters, sizes = np.asarray(clusters), np.asarray(sizes)
    if len(sizes) > 1:
        mesh.remove_triangles_by_mask(clusters != int(np.argmax(sizes)))
        mesh.remove_unreferenced_vertices()
    return mesh, len(sizes)


def poisson_mesh(
    points_m: np.ndarray, normals: np.ndarray, depth: int, config: ReconstructionConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Poisson surface (open3d) of oriented points: vertices (V, 3) and faces (F, 3); the
    same for the same points where `config.poisson_threads` is 1."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        cloud, depth=depth, scale=config.poisson_scale, n_threads=config.poisson_threads
    )
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def mesh_from_sdf(
    sdf: Callable[[np.ndarray], np.ndarray],
    lower_m: np.ndarray,
    upper_m: np.ndarray,
    config: ReconstructionConfig = ReconstructionConfig(),
) -> MeshResult:
    """Narrow-band grid → marching cubes → Poisson → the largest component, closed.

    Args:
        sdf: signed distance (negative inside) at (N, 3) points, in m.
        lower_m, upper_m: (3,) box corners that contain the surface.
        config: settings.
    """
    values, origin, fraction = narrow_band_grid(sdf, lower_m, upper_m, config)
    if not (values.min() < 0 < values.max()):
        raise ValueError("the field has no zero crossing inside the box: no surface to extract")
    h = config.resolution_m
    verts, faces, normals, _ = marching_cubes(values, level=0.0, spacing=(h, h, h))
    verts = verts + origin
    mesh, n_components = _closed_mesh(verts, faces)
    method = "marching_cubes"
    if config.poisson:
        # scikit-image's normals point down the field's gradient; ours point outward (up it).
        extent = float(np.max(verts.max(0) - verts.min(0))) * config.poisson_scale
        depth = max(5, math.ceil(math.log2(extent / h)))
        poisson = _closed_mesh(*poisson_mesh(verts, -normals, depth, config))
        # Poisson can leave a non-manifold seam; then the closed marching-cubes mesh is kept.
        if poisson[0].is_watertight or not mesh.is_watertight:
            open_surface = not mesh.is_watertight
            (mesh, n_components), method = poisson, "poisson"
            if open_surface:  # the surface leaves the box: Poisson's closure beyond it is made up
                mesh = _cropped(mesh, origin, origin + h * (np.array(values.shape) - 1))
    return MeshResult(
        np.asarray(mesh.vertices),
        np.asarray(mesh.faces),
        bool(mesh.is_watertight),
        fraction,
        n_components,
        method,
    )


def _cropped(mesh: trimesh.Trimesh, lower_m: np.ndarray, upper_m: np.ndarray) -> trimesh.Trimesh:
    """The faces of `mesh` whose vertices all lie in the box."""
    inside = np.all((mesh.vertices >= lower_m) & (mesh.vertices <= upper_m), axis=1)
    keep = inside[mesh.faces].all(axis=1)
    if keep.all() or not keep.any():
        return mesh
    return mesh.submesh([np.flatnonzero(keep)], append=True)


def _closed_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[trimesh.Trimesh, int]:
    """The largest component as a trimesh, wound outward when closed; also the component count."""
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces)
    )
    mesh, n_components = _largest_component(mesh)
    out = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=True)
    if out.is_watertight and out.volume < 0:
        out.invert()
    return out, n_components
