"""Robust similarity registration of a prior signed distance field to contact points.

We do not assume the person's pose is known (the paper did): the prior is placed by the
similarity x_base = s R x_prior + t that puts the contacts on its zero level set. Each start
runs Gauss-Newton on the SDF residuals (ICP on the distance field, point-to-plane in effect)
with Cauchy weights against outliers and a weak Gaussian prior on the offset from the nominal
pose; several rotated starts are tried and the lowest cost wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation

from perception.priors import ElbowArmPrior, PlacedPrior, SdfPrior, similarity_matrix


@dataclass(frozen=True)
class RegistrationConfig:
    """Settings of the registration.

    Attributes:
        residual_scale_m: Cauchy scale of the SDF residuals (contact noise plus shape mismatch).
        translation_sigma_m: prior spread of the translation about the nominal pose.
        rotation_sigma_rad: prior spread of the rotation about the nominal pose.
        log_scale_sigma: prior spread of log(scale) about 0.
        scale_bounds: allowed range of the scale.
        start_angles_rad: rotation offsets of the extra starts, each about +-x, +-y, +-z.
        iterations: Gauss-Newton iterations per start.
        max_points: contacts used (evenly thinned beyond this), for speed.
        elbow_sigma_rad: prior spread of an arm prior's elbow about its nominal flexion.
        elbow_grid_rad: spacing of the flexions tried before the fit is refined.
        outside_margin_m: how far outside the surface the outside points (empty presses'
            paths) must lie.
    """

    residual_scale_m: float = 0.003
    translation_sigma_m: float = 0.04
    rotation_sigma_rad: float = 0.35
    log_scale_sigma: float = 0.08
    scale_bounds: tuple[float, float] = (0.85, 1.15)
    start_angles_rad: tuple[float, ...] = (0.3,)
    iterations: int = 25
    max_points: int = 600
    elbow_sigma_rad: float = 0.5
    elbow_grid_rad: float = 0.05
    outside_margin_m: float = 0.005


@dataclass(frozen=True)
class RegistrationResult:
    """A registered placement.

    Attributes:
        T_base_prior: 4x4 similarity mapping prior points to base points.
        cost: robust cost at the optimum (dimensionless).
        rms_residual_m: RMS signed distance of the inlier contacts (|r| < 3 scales).
        inlier_fraction: share of contacts within 3 residual scales of the surface.
        covariance: (7, 7) of the placement (rotation vector, translation m, log scale), by
            the Laplace approximation (`pose_jacobian` maps it to a signed distance's).
    """

    T_base_prior: np.ndarray
    cost: float
    rms_residual_m: float
    inlier_fraction: float
    covariance: np.ndarray


def _thinned(points: np.ndarray, max_points: int) -> np.ndarray:
    """At most `max_points` of `points`, evenly spaced in their order."""
    if len(points) <= max_points:
        return points
    return points[np.linspace(0, len(points) - 1, max_points).astype(int)]


def _stacked(
    points: np.ndarray, outside_m: np.ndarray | None, max_points: int
) -> tuple[np.ndarray, int]:
    """Contacts (thinned), then outside points (thinned), and how many are contacts."""
    contacts = _thinned(points, max_points)
    if outside_m is None or not len(outside_m):
        return contacts, len(contacts)
    outside = _thinned(np.asarray(outside_m, dtype=np.float64).reshape(-1, 3), max_points)
    return np.concatenate([contacts, outside]), len(contacts)


def _cost_parts(
    prior: SdfPrior, points: np.ndarray, rotation: np.ndarray, t: np.ndarray, log_s: float
) -> tuple[np.ndarray, np.ndarray]:
    return PlacedPrior(prior, similarity_matrix(rotation, t, np.exp(log_s))).sdf_and_gradient(
        points
    )


def _pose_prior(
    rotation: np.ndarray,
    t: np.ndarray,
    log_s: float,
    nominal: np.ndarray,
    config: RegistrationConfig,
) -> np.ndarray:
    """Whitened offsets from the nominal pose (rotation vector, translation, log scale)."""
    nominal_scale = np.cbrt(np.linalg.det(nominal[:3, :3]))
    rot_offset = Rotation.from_matrix(rotation @ nominal[:3, :3].T / nominal_scale).as_rotvec()
    return np.concatenate(
        [
            rot_offset / config.rotation_sigma_rad,
            (t - nominal[:3, 3]) / config.translation_sigma_m,
            [(log_s - np.log(nominal_scale)) / config.log_scale_sigma],
        ]
    )


def _robust_cost(
    residual: np.ndarray, whitened_prior: np.ndarray, scale_m: float, n_contacts: int | None = None
) -> float:
    """Cauchy cost of the contacts' residuals, squared cost of the outside points' (an empty
    press is certain, not an outlier to discount) and the Gaussian prior."""
    n = len(residual) if n_contacts is None else n_contacts
    return float(
        np.sum(np.log1p((residual[:n] / scale_m) ** 2))
        + np.sum((residual[n:] / scale_m) ** 2)
        + 0.5 * whitened_prior @ whitened_prior
    )


def _hinged(raw: np.ndarray, n_contacts: int, margin_m: float) -> np.ndarray:
    """Residuals: the contacts' signed distances, then how far each outside point is inside
    the margin (0 where it is clear)."""
    residual = raw.copy()
    residual[n_contacts:] = np.minimum(raw[n_contacts:] - margin_m, 0.0)
    return residual


def pose_jacobian(
    points: np.ndarray,
    distance: np.ndarray,
    normal: np.ndarray,
    rotation: np.ndarray,
    t: np.ndarray,
    log_s: float,
) -> np.ndarray:
    """(N, 7) derivatives of a placed prior's signed distance at base points (`distance`,
    `normal` there) by the placement's rotation vector (applied on the left), translation
    and log scale."""
    lever = points - t
    # r = s d(y), y = R^T (x - t) / s, n = R grad d(y): dr/dt = -n; for R <- exp([w]) R,
    # dr/dw = n x (x - t); dr/d(log s) = r - s grad d . y.
    J = np.empty((len(points), 7))
    J[:, :3] = np.cross(normal, lever)
    J[:, 3:6] = -normal
    s = np.exp(log_s)
    x_prior = lever @ rotation / s
    J[:, 6] = distance - s * np.einsum("ij,ij->i", normal @ rotation, x_prior)
    return J


def _covariance(
    prior: SdfPrior,
    points: np.ndarray,
    rotation: np.ndarray,
    t: np.ndarray,
    log_s: float,
    config: RegistrationConfig,
    n_contacts: int,
) -> np.ndarray:
    """(7, 7) the placement's covariance by the Laplace approximation: the inverse of the
    robust cost's Gauss-Newton Hessian at the optimum (the contacts' Cauchy terms and the
    pose prior; the outside points only bound it, so they are left out). The contacts of one
    probe are not independent, so it is optimistic."""
    contacts = points[:n_contacts]
    raw, normal = _cost_parts(prior, contacts, rotation, t, log_s)
    J = pose_jacobian(contacts, raw, normal, rotation, t, log_s)
    c = config.residual_scale_m
    w = 1.0 / (1.0 + (raw / c) ** 2) / c**2
    sigmas = np.array(
        [config.rotation_sigma_rad] * 3
        + [config.translation_sigma_m] * 3
        + [config.log_scale_sigma]
    )
    H = 2.0 * (J * w[:, None]).T @ J + np.diag(1.0 / sigmas**2)
    return np.linalg.inv(H)


def _refine(
    prior: SdfPrior,
    points: np.ndarray,
    rotation: np.ndarray,
    t: np.ndarray,
    log_s: float,
    nominal: np.ndarray,
    config: RegistrationConfig,
    n_contacts: int | None = None,
    margin_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Iteratively reweighted Gauss-Newton from one start; returns rotation, t, log s, cost.

    `points` are the contacts, then (from `n_contacts` on) points known to lie at least
    `margin_m` outside the surface, which only count where they do not.
    """
    n_contacts = len(points) if n_contacts is None else n_contacts
    c = config.residual_scale_m
    sigmas = np.array(
        [config.rotation_sigma_rad] * 3
        + [config.translation_sigma_m] * 3
        + [config.log_scale_sigma]
    )
    lo, hi = np.log(config.scale_bounds[0]), np.log(config.scale_bounds[1])
    raw, normal = _cost_parts(prior, points, rotation, t, log_s)
    residual = _hinged(raw, n_contacts, margin_m)
    cost = _robust_cost(residual, _pose_prior(rotation, t, log_s, nominal, config), c, n_contacts)
    for _ in range(config.iterations):
        J = pose_jacobian(points, raw, normal, rotation, t, log_s)
        J[n_contacts:][residual[n_contacts:] == 0.0] = 0.0  # clear outside points
        w = 1.0 / (1.0 + (residual / c) ** 2) / c**2
        w[n_contacts:] = 1.0 / c**2
        whitened = _pose_prior(rotation, t, log_s, nominal, config)
        # Cauchy cost sum log(1 + (r/c)^2): gradient 2 J^T W r, Gauss-Newton Hessian 2 J^T W J.
        H = 2.0 * (J * w[:, None]).T @ J + np.diag(1.0 / sigmas**2)
        g = 2.0 * (J * w[:, None]).T @ residual + whitened / sigmas
        step = -np.linalg.solve(H, g)
        for _halving in range(4):
            new_rotation = Rotation.from_rotvec(step[:3]).as_matrix() @ rotation
            new_t = t + step[3:6]
            new_log_s = float(np.clip(log_s + step[6], lo, hi))
            new_raw, new_normal = _cost_parts(prior, points, new_rotation, new_t, new_log_s)
            new_residual = _hinged(new_raw, n_contacts, margin_m)
            new_cost = _robust_cost(
                new_residual,
                _pose_prior(new_rotation, new_t, new_log_s, nominal, config),
                c,
                n_contacts,
            )
            if new_cost <= cost:
                break
            step = step / 2
        if new_cost > cost:
            break
        converged = cost - new_cost < 1e-6 * max(cost, 1.0)
        rotation, t, log_s, cost = new_rotation, new_t, new_log_s, new_cost
        raw, residual, normal = new_raw, new_residual, new_normal
        if converged:
            break
    return rotation, t, log_s, cost


def register_prior(
    prior: SdfPrior,
    points_m: np.ndarray,
    T_base_prior_nominal: np.ndarray,
    config: RegistrationConfig = RegistrationConfig(),
    T_base_prior_start: np.ndarray | None = None,
    multi_start: bool = True,
    outside_m: np.ndarray | None = None,
) -> RegistrationResult:
    """Register a canonical prior to contact points near its nominal placement.

    Args:
        prior: the canonical field (e.g. `MeshPrior` of the fsaverage head).
        points_m: (N, 3) contact points in the base frame, N >= 3.
        T_base_prior_nominal: 4x4 rigid (or similarity) nominal placement; offsets of 30 mm and
            20 deg from the truth are within reach.
        config: settings.
        T_base_prior_start: where to start instead of the nominal (a previous result).
        multi_start: also try the rotated starts; False refines one start only (fast).
        outside_m: (M, 3) points known to lie at least `config.outside_margin_m` outside the
            surface (where presses touched nothing); they count only where they do not.
    """
    points = np.asarray(points_m, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise ValueError(f"registration needs (N, 3) points with N >= 3, got {points.shape}")
    nominal = np.asarray(T_base_prior_nominal, dtype=np.float64)
    points, n_contacts = _stacked(points, outside_m, config.max_points)
    start = PlacedPrior(prior, nominal if T_base_prior_start is None else T_base_prior_start)
    starts = [start.rotation]
    if multi_start:
        for angle in config.start_angles_rad:
            for axis in np.eye(3):
                for sign in (1.0, -1.0):
                    starts.append(
                        Rotation.from_rotvec(sign * angle * axis).as_matrix() @ start.rotation
                    )
    # Rotate each start about the contacts' centroid so that the start stays near them.
    centroid = points[:n_contacts].mean(axis=0)
    best = None
    for rotation in starts:
        t = centroid + rotation @ start.rotation.T @ (start.translation_m - centroid)
        result = _refine(
            prior, points, rotation, t, np.log(start.scale), nominal, config, n_contacts,
            config.outside_margin_m,
        )  # fmt: skip
        if best is None or result[3] < best[3]:
            best = result
    rotation, t, log_s, cost = best
    covariance = _covariance(prior, points, rotation, t, log_s, config, n_contacts)
    T = similarity_matrix(rotation, t, np.exp(log_s))
    residual = PlacedPrior(prior, T).sdf(np.asarray(points_m, dtype=np.float64))
    inlier = np.abs(residual) < 3 * config.residual_scale_m
    rms = float(np.sqrt(np.mean(residual[inlier] ** 2))) if inlier.any() else float("nan")
    return RegistrationResult(T, cost, rms, float(inlier.mean()), covariance)


def _elbow_grid(arm: ElbowArmPrior, spacing_rad: float) -> np.ndarray:
    """Flexions over the arm prior's bounds, at most `spacing_rad` apart, both ends included."""
    lo, hi = arm.elbow_bounds_rad
    return np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / spacing_rad)) + 1))


def _elbow_cost(
    arm: ElbowArmPrior,
    points_m: np.ndarray,
    T_base_prior: np.ndarray,
    nominal_elbow_rad: float,
    config: RegistrationConfig,
    outside_m: np.ndarray | None,
):
    """`cost(elbow_rad)`: the registration's Cauchy cost of the contacts' signed distances
    (and the outside points' hinge) on the arm prior placed at `T_base_prior` and bent to
    `elbow_rad`, plus the weak Gaussian prior about `nominal_elbow_rad`."""
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    points, n_contacts = _stacked(points, outside_m, config.max_points)
    placed = PlacedPrior(arm, T_base_prior)
    local = placed.to_prior(points)

    def cost(elbow_rad: float) -> float:
        raw = placed.scale * arm.with_elbow(elbow_rad).sdf(local)
        residual = _hinged(raw, n_contacts, config.outside_margin_m)
        offset = (elbow_rad - nominal_elbow_rad) / config.elbow_sigma_rad
        return _robust_cost(residual, np.array([offset]), config.residual_scale_m, n_contacts)

    return cost


def fit_elbow(
    arm: ElbowArmPrior,
    points_m: np.ndarray,
    T_base_prior: np.ndarray,
    nominal_elbow_rad: float,
    config: RegistrationConfig = RegistrationConfig(),
    outside_m: np.ndarray | None = None,
) -> float:
    """The elbow flexion (rad) that puts contacts on an arm prior placed at `T_base_prior`.

    Minimises the registration's Cauchy cost of the contacts' signed distances plus a weak
    Gaussian prior about `nominal_elbow_rad`: on a grid over the prior's bounds, then by
    bounded Brent's method around the best grid point. Contacts on the upper arm alone leave
    the flexion at the nominal.
    """
    cost = _elbow_cost(arm, points_m, T_base_prior, nominal_elbow_rad, config, outside_m)
    grid = _elbow_grid(arm, config.elbow_grid_rad)
    best = int(np.argmin([cost(a) for a in grid]))
    bracket = (grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)])
    refined = minimize_scalar(cost, bounds=bracket, method="bounded", options={"xatol": 1e-3})
    return float(refined.x) if refined.fun <= cost(grid[best]) else float(grid[best])


def elbow_std_rad(
    arm: ElbowArmPrior,
    points_m: np.ndarray,
    T_base_prior: np.ndarray,
    nominal_elbow_rad: float,
    config: RegistrationConfig = RegistrationConfig(),
    outside_m: np.ndarray | None = None,
    step_rad: float = 0.05,
) -> float:
    """The spread of the arm prior's flexion about `arm.elbow_rad` (rad), by the Laplace
    approximation: one over the square root of the cost's curvature there (the cost is a
    negative log-likelihood: Cauchy contacts, Gaussian prior). Contacts that do not see the
    forearm leave the prior's `elbow_sigma_rad`; the contacts of one probe are not
    independent, so it is optimistic once they do."""
    cost = _elbow_cost(arm, points_m, T_base_prior, nominal_elbow_rad, config, outside_m)
    lo, hi = arm.elbow_bounds_rad
    centre = float(np.clip(arm.elbow_rad, lo + step_rad, hi - step_rad))
    curvature = (cost(centre + step_rad) - 2 * cost(centre) + cost(centre - step_rad)) / step_rad**2
    floor = 1.0 / config.elbow_sigma_rad**2
    return float(1.0 / np.sqrt(max(curvature, floor)))


def register_arm(
    arm: ElbowArmPrior,
    points_m: np.ndarray,
    T_base_prior_nominal: np.ndarray,
    nominal_elbow_rad: float,
    config: RegistrationConfig = RegistrationConfig(),
    T_base_prior_start: np.ndarray | None = None,
    outside_m: np.ndarray | None = None,
) -> tuple[RegistrationResult, ElbowArmPrior]:
    """Register an arm prior and bend its elbow together: a similarity registration (one
    start, from `T_base_prior_start`) at every flexion of a grid over the prior's bounds, the
    lowest cost (with the weak prior about `nominal_elbow_rad`) wins, then its flexion is
    refined by `fit_elbow` and the placement once more. Bending and placing one after the
    other does not work: the placement tilts a wrongly bent forearm onto the contacts and
    then holds the elbow where it was."""
    best = None
    for elbow in _elbow_grid(arm, 2 * config.elbow_grid_rad):
        bent = arm.with_elbow(float(elbow))
        result = register_prior(
            bent, points_m, T_base_prior_nominal, config, T_base_prior_start, False, outside_m
        )
        total = result.cost + 0.5 * ((elbow - nominal_elbow_rad) / config.elbow_sigma_rad) ** 2
        if best is None or total < best[0]:
            best = (total, result, bent)
    _, result, bent = best
    elbow = fit_elbow(bent, points_m, result.T_base_prior, nominal_elbow_rad, config, outside_m)
    bent = arm.with_elbow(elbow)
    result = register_prior(
        bent, points_m, T_base_prior_nominal, config, result.T_base_prior, False, outside_m
    )
    return result, bent
