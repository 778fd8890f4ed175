"""Choosing the next probe: candidates on the surface estimate, scored by uncertainty and travel.

Candidates are seed points (the placed prior's surface samples) moved onto the current
posterior zero level set by Newton steps; each is scored by its posterior standard deviation
less a travel cost, and the best one that the caller's `allowed(point, normal)` accepts wins.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

FieldWithGradient = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
Allowed = Callable[[np.ndarray, np.ndarray], bool]


@dataclass(frozen=True)
class ProbeSelectionConfig:
    """Settings of the next-probe choice.

    Attributes:
        strategy: 'variance' (active: the most uncertain candidate, less travel), 'fixed'
            (the baseline: a fixed grid planned on the nominal placement before any contact,
            visited in farthest-point order so that every prefix is spread evenly) or
            'arm_axis' (an arm prior only: the ridge at stations along the axis as registered,
            perception.arm_probes; then 'variance' once they are used up).
        min_normal_z: candidates whose outward normal's upward (base z) component is below
            this are not offered: the probe skill comes down to them from above, which past
            the underside of a subject (an arm's, a chin's) runs the fingers into it.
        travel_weight: score lost per metre between the TCP and the candidate, in metres of
            posterior standard deviation per metre (dimensionless).
        newton_iterations: projection steps onto the zero level set.
        max_allowed_checks: `allowed` is asked about at most this many candidates, best first.
    """

    strategy: Literal["variance", "fixed", "arm_axis"] = "variance"
    min_normal_z: float = -0.2
    travel_weight: float = 0.01
    newton_iterations: int = 1
    max_allowed_checks: int = 200


@dataclass(frozen=True)
class Choice:
    """The chosen candidate: index into the candidate arrays and its score (m)."""

    index: int
    score: float


def project_to_surface(
    points_m: np.ndarray, sdf_and_gradient: FieldWithGradient, iterations: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Newton steps x <- x - f(x) g / |g|^2 onto the zero level set of a field.

    Returns:
        (N, 3) projected points and (N, 3) unit outward normals there.
    """
    points = np.array(points_m, dtype=np.float64, copy=True)
    for _ in range(iterations):
        f, g = sdf_and_gradient(points)
        points -= (f / np.maximum((g * g).sum(1), 1e-6))[:, None] * g
    g = sdf_and_gradient(points)[1]
    return points, g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


def scores(
    variance_m2: np.ndarray,
    points_m: np.ndarray,
    current_tcp_base_m: np.ndarray,
    travel_weight: float,
) -> np.ndarray:
    """Posterior standard deviation less travel_weight times the distance from the TCP (m)."""
    travel = np.linalg.norm(points_m - np.asarray(current_tcp_base_m, dtype=np.float64), axis=1)
    return np.sqrt(np.maximum(variance_m2, 0.0)) - travel_weight * travel


def choose(
    points_m: np.ndarray,
    normals: np.ndarray,
    variance_m2: np.ndarray,
    in_region: np.ndarray,
    current_tcp_base_m: np.ndarray,
    allowed: Allowed,
    config: ProbeSelectionConfig = ProbeSelectionConfig(),
) -> Choice | None:
    """The best-scoring candidate inside the region, not facing down past `min_normal_z`, that
    `allowed` accepts, or None.

    Args:
        points_m, normals: (N, 3) candidates on the surface estimate and their outward normals.
        variance_m2: (N,) posterior variance of the signed distance there.
        in_region: (N,) bool, candidates inside the task region.
        current_tcp_base_m: (3,) TCP position for the travel cost.
        allowed: `allowed(point, normal) -> bool`, reachability and permission of the approach.
        config: settings.
    """
    in_region = np.asarray(in_region, dtype=bool)
    if in_region.shape != (len(points_m),):
        raise ValueError("in_region must be one bool per candidate")
    score = scores(variance_m2, points_m, current_tcp_base_m, config.travel_weight)
    order = np.flatnonzero(in_region & (np.asarray(normals)[:, 2] >= config.min_normal_z))
    order = order[np.argsort(-score[order], kind="stable")]
    for i in order[: config.max_allowed_checks]:
        if allowed(points_m[i], normals[i]):
            return Choice(int(i), float(score[i]))
    return None


def fixed_grid(points_m: np.ndarray, n_probes: int) -> np.ndarray:
    """Indices of `n_probes` evenly spread points (farthest-point order), the fixed-grid baseline.

    Starts from the highest point (largest last coordinate), so the plan is deterministic for
    a given candidate set.
    """
    points = np.asarray(points_m, dtype=np.float64)
    if n_probes < 1 or len(points) == 0:
        raise ValueError(f"need n_probes >= 1 and candidates, got {n_probes} and {len(points)}")
    chosen = [int(np.argmax(points[:, -1]))]
    distance = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(min(n_probes, len(points)) - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.array(chosen)
