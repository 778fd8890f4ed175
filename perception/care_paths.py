"""Paths for the care motions on a surface estimate: comb lanes, pat points, and the area the
strokes covered. Pure geometry on sampled surfaces (base frame, metres)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LanePath:
    """One comb lane: points on the surface in stroke order and their outward normals.

    Attributes:
        points_m: (K, 3) points, base frame, m.
        normals: (K, 3) unit outward normals.
        offset_m: the lane's offset across the lanes (from the region's middle), m.
    """

    points_m: np.ndarray
    normals: np.ndarray
    offset_m: float

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.points_m, axis=0), axis=1).sum())


def lane_paths(
    points_m: np.ndarray,
    normals: np.ndarray,
    direction: np.ndarray,
    spacing_m: float,
    step_m: float,
    band_m: float = 0.006,
    max_gap_m: float = 0.05,
    smooth_m: float = 0.04,
) -> list[LanePath]:
    """Lanes over a sampled surface region, running along `direction` (its horizontal part:
    front to back of a head), `spacing_m` apart across it, each a path of points `step_m`
    apart in order from the front over the top to the back.

    Each lane is the region's samples within `band_m` of a vertical plane along the direction,
    averaged per `step_m` of arc around the region's middle (in that plane), so the points lie
    slightly inside a convex surface: project them onto the surface before use. Gaps in the
    samples up to `max_gap_m` of arc are bridged (the samples of an estimate have holes); a
    lane with a wider gap is cut there, and its longest piece is kept. The averages are then
    smoothed over `smooth_m` of arc: where a plane grazes the side of a head, its band holds a
    patch of samples, not a curve, and the bins' averages jump up and down across it (a stroke
    would go up and down the side); smoothed, the lane runs along the patch's middle.

    Args:
        points_m, normals: (N, 3) samples of the region and their outward normals.
        direction: (3,) the way the strokes run (base frame); only its horizontal part counts.

    Returns:
        The lanes in order across the region, from one side to the other.
    """
    points = np.asarray(points_m, float).reshape(-1, 3)
    normals = np.asarray(normals, float).reshape(-1, 3)
    u = np.array([direction[0], direction[1], 0.0], float)
    if np.linalg.norm(u) < 1e-9:
        raise ValueError("the lane direction must have a horizontal part")
    u /= np.linalg.norm(u)
    v = np.array([-u[1], u[0], 0.0])
    if len(points) < 3:
        return []
    centre = points.mean(axis=0)
    along = (points - centre) @ u
    across = (points - centre) @ v
    height = points[:, 2] - points[:, 2].min()
    # Arc angle around the region's middle, in the lane's plane: 0 at the front (where the
    # lanes start, along -u), pi/2 over the top, past pi down the back.
    angle = np.arctan2(height, -along)
    angle = np.where(angle < -np.pi / 2, angle + 2 * np.pi, angle)
    radius = float(np.median(np.hypot(along, height))) or 1.0
    bin_rad = step_m / radius
    gap_bins = max(3, int(np.ceil(max_gap_m / step_m)))
    lanes: list[LanePath] = []
    lo, hi = across.min(), across.max()
    n_lanes = max(1, int(np.floor((hi - lo) / spacing_m)) + 1)
    first = 0.5 * (lo + hi) - 0.5 * (n_lanes - 1) * spacing_m
    for offset in first + spacing_m * np.arange(n_lanes):
        band = np.abs(across - offset) <= band_m
        if band.sum() < 2:
            continue
        bins = np.floor(angle[band] / bin_rad).astype(int)
        keys, inverse = np.unique(bins, return_inverse=True)
        inverse = inverse.ravel()
        count = np.bincount(inverse)
        mean = np.stack([np.bincount(inverse, points[band][:, k]) / count for k in range(3)], 1)
        normal = np.stack([np.bincount(inverse, normals[band][:, k]) for k in range(3)], 1)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        pieces = np.split(np.arange(len(keys)), np.flatnonzero(np.diff(keys) > gap_bins) + 1)
        longest = max(pieces, key=lambda piece: keys[piece[-1]] - keys[piece[0]])
        if len(longest) < 2:
            continue
        # Bins the samples left empty inside the piece are filled in between their
        # neighbours (the caller projects the lane onto the surface).
        known, every = keys[longest], np.arange(keys[longest[0]], keys[longest[-1]] + 1)
        filled = [
            np.column_stack([np.interp(every, known, values[longest][:, k]) for k in range(3)])
            for values in (mean, normal)
        ]
        filled[0] = _moving_average(filled[0], round(0.5 * smooth_m / step_m))
        filled[1] /= np.maximum(np.linalg.norm(filled[1], axis=1, keepdims=True), 1e-12)
        lanes.append(LanePath(filled[0], filled[1], float(offset)))
    return lanes


def _moving_average(values: np.ndarray, half_width: int) -> np.ndarray:
    """Each row the mean of the rows within `half_width` of it, the path extended past its
    ends by its point reflection through them (so the ends stay where they are)."""
    half_width = min(half_width, len(values) - 1)
    if half_width <= 0:
        return values
    before = 2 * values[0] - values[half_width:0:-1]
    after = 2 * values[-1] - values[-2 : -half_width - 2 : -1]
    padded = np.vstack([before, values, after])
    kernel = np.ones(2 * half_width + 1) / (2 * half_width + 1)
    return np.column_stack(
        [np.convolve(padded[:, k], kernel, mode="valid") for k in range(values.shape[1])]
    )


def smoothed_normals(points_m: np.ndarray, normals: np.ndarray, window_m: float) -> np.ndarray:
    """A path's normals averaged over `window_m` of arc around each point (renormalised), so
    that a tool following them turns smoothly over a bumpy estimate."""
    points = np.asarray(points_m, float).reshape(-1, 3)
    normals = np.asarray(normals, float).reshape(-1, 3)
    if len(points) < 2 or window_m <= 0:
        return normals.copy()
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    near = np.abs(arc[:, None] - arc[None]) <= 0.5 * window_m
    mean = near.astype(float) @ normals
    return mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)


def advancing(points_m: np.ndarray, normals: np.ndarray, min_step_m: float) -> np.ndarray:
    """Indices of a path's points that advance over the surface: each kept point is at least
    `min_step_m` from the last kept one across that one's normal, so no stretch of the path
    runs into or out of the surface (points of a steep side projected onto the estimate can
    stack along the normal, where a stroke would press in instead of moving on)."""
    points = np.asarray(points_m, float).reshape(-1, 3)
    normals = np.asarray(normals, float).reshape(-1, 3)
    kept = [0] if len(points) else []
    for i in range(1, len(points)):
        step = points[i] - points[kept[-1]]
        n = normals[kept[-1]]
        if np.linalg.norm(step - (step @ n) * n) >= min_step_m:
            kept.append(i)
    return np.array(kept, int)


def spread_points(points_m: np.ndarray, n: int, start_m: np.ndarray | None = None) -> np.ndarray:
    """Indices of `n` of the points spread over them by farthest-point sampling, the first
    nearest `start_m` (the first point when None)."""
    points = np.asarray(points_m, float).reshape(-1, 3)
    if len(points) == 0 or n <= 0:
        return np.zeros(0, int)
    first = 0 if start_m is None else int(np.argmin(np.linalg.norm(points - start_m, axis=1)))
    chosen = [first]
    distance = np.linalg.norm(points - points[first], axis=1)
    for _ in range(min(n, len(points)) - 1):
        nxt = int(np.argmax(distance))
        chosen.append(nxt)
        distance = np.minimum(distance, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(chosen)


def covered_fraction(
    surface_m: np.ndarray,
    paths_m: list[np.ndarray],
    radius_m: float,
    weights: np.ndarray | None = None,
) -> float:
    """Fraction of a sampled surface (weights: the samples' areas, equal when None) within
    `radius_m` of any point of the paths (each (K, 3), densely sampled)."""
    surface = np.asarray(surface_m, float).reshape(-1, 3)
    if len(surface) == 0:
        return 0.0
    weights = np.ones(len(surface)) if weights is None else np.asarray(weights, float)
    nonempty = [np.asarray(p, float).reshape(-1, 3) for p in paths_m if len(p)]
    if not nonempty:
        return 0.0
    from scipy.spatial import cKDTree  # here: the skills import this module, light commands too

    distance = cKDTree(np.vstack(nonempty)).query(surface)[0]
    return float(weights[distance <= radius_m].sum() / weights.sum())


def densified(path_m: np.ndarray, step_m: float) -> np.ndarray:
    """A polyline (K, 3) resampled so no two consecutive points are more than `step_m` apart."""
    path = np.asarray(path_m, float).reshape(-1, 3)
    if len(path) < 2:
        return path
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step_m)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.vstack(out)
