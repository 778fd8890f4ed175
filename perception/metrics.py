"""Chamfer distances between point sets and meshes, optionally restricted to a region.

A shape is either an (N, 3) point array or a (vertices, faces) mesh tuple. Distances from a
mesh are measured from area-uniform samples of its surface; distances to a mesh are exact
point-to-triangle distances (open3d), to a point set nearest-neighbour distances (k-d tree).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from perception.open3d_pool import o3d

Shape = np.ndarray | tuple[np.ndarray, np.ndarray]
Region = Callable[[np.ndarray], np.ndarray]


def sample_mesh(vertices_m: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniform by area on a triangle mesh."""
    tri = np.asarray(vertices_m, dtype=np.float64)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def _points_of(shape: Shape, n_samples: int, seed: int) -> np.ndarray:
    if isinstance(shape, tuple):
        return sample_mesh(shape[0], shape[1], n_samples, seed)
    points = np.asarray(shape, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(
            f"a shape is an (N, 3) array or a (vertices, faces) tuple, got {points.shape}"
        )
    return points


def distances_to(points_m: np.ndarray, target: Shape) -> np.ndarray:
    """(N,) unsigned distance in m from points to a point set or to a mesh surface."""
    if isinstance(target, tuple):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(target[0], dtype=np.float32)),
            o3d.core.Tensor(np.asarray(target[1], dtype=np.uint32)),
        )
        query = o3d.core.Tensor(points_m.astype(np.float32))
        return scene.compute_distance(query).numpy().astype(np.float64)
    return cKDTree(np.asarray(target, dtype=np.float64)).query(points_m)[0]


def unidirectional_chamfer_mm(
    source: Shape,
    target: Shape,
    region: Region | None = None,
    n_samples: int = 20000,
    seed: int = 0,
) -> tuple[float, float]:
    """Mean and max distance (mm) from the source (within the region) to the target."""
    points = _points_of(source, n_samples, seed)
    if region is not None:
        points = points[np.asarray(region(points), dtype=bool)]
    if len(points) == 0:
        raise ValueError("no source points inside the region: nothing to measure")
    d = distances_to(points, target)
    return 1e3 * float(d.mean()), 1e3 * float(d.max())


def chamfer_mm(
    estimate: Shape,
    truth: Shape,
    region: Region | None = None,
    n_samples: int = 20000,
    seed: int = 0,
) -> dict[str, float]:
    """Chamfer distance both ways between an estimate and the truth, in mm.

    Returns:
        `to_truth_mean_mm`/`to_truth_max_mm` (estimate → truth), `from_truth_mean_mm`/
        `from_truth_max_mm` (truth → estimate), and `mean_mm` (mean of the two means) and
        `max_mm` (larger of the two maxima).
    """
    fwd = unidirectional_chamfer_mm(estimate, truth, region, n_samples, seed)
    bwd = unidirectional_chamfer_mm(truth, estimate, region, n_samples, seed + 1)
    return {
        "to_truth_mean_mm": fwd[0],
        "to_truth_max_mm": fwd[1],
        "from_truth_mean_mm": bwd[0],
        "from_truth_max_mm": bwd[1],
        "mean_mm": 0.5 * (fwd[0] + bwd[0]),
        "max_mm": max(fwd[1], bwd[1]),
    }


def mask_scores(predicted: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Precision, recall and IoU of a boolean prediction against boolean truth (pooled)."""
    predicted, truth = np.asarray(predicted, bool), np.asarray(truth, bool)
    tp = float(np.sum(predicted & truth))
    fp, fn = float(np.sum(predicted & ~truth)), float(np.sum(~predicted & truth))
    return {
        "precision": tp / max(tp + fp, 1.0),
        "recall": tp / max(tp + fn, 1.0),
        "iou": tp / max(tp + fp + fn, 1.0),
    }
