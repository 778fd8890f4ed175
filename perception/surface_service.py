"""The surface half of the perception service: one task's hidden-surface model.

Three methods (Section III-D of the paper, the prior registered rather than assumed placed):
- 'sphere': the non-probabilistic baseline (fitted sphere deformed to the contacts);
- 'gp_sphere': GP implicit surface on the residual from the fitted sphere;
- 'gp_prior': GP implicit surface on the residual from a task prior (canonical head mesh,
  capsule arm) registered to the contacts by a robust similarity transform.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from perception.arm_probes import ARM_STATIONS, choose_station, station_point
from perception.gp_surface import GpConfig, GpImplicitSurface, merge_observations
from perception.priors import ElbowArmPrior, PlacedPrior, SdfPrior, SpherePrior, surface_samples
from perception.probe_selection import (
    ProbeSelectionConfig,
    choose,
    fixed_grid,
    project_to_surface,
)
from perception.reconstruction import ReconstructionConfig, mesh_from_sdf
from perception.regions import ProbeRegion, region_mask
from perception.registration import (
    RegistrationConfig,
    RegistrationResult,
    elbow_std_rad,
    pose_jacobian,
    register_arm,
    register_prior,
)
from perception.service import ProbeTarget, Reconstruction, SurfaceSummary
from perception.sphere_fit import SphereFitConfig, deformed_sphere_mesh, fit_sphere

Method = Literal["sphere", "gp_sphere", "gp_prior"]

SPHERE_MIN_CONTACTS = 4
"""The sphere methods refit their sphere once there are this many contacts (a sphere's four
unknowns); until then they keep the sphere around the task prior."""
Region = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class SurfaceServiceConfig:
    """Settings of one task's surface model (lengths in metres).

    Attributes:
        method: 'sphere', 'gp_sphere' or 'gp_prior' (see the module docstring).
        merge_voxel_m: one probe's contacts are averaged per voxel of this size (0: off).
        variance_voxel_m: posterior variance (probe scores, the stop test) comes from a twin GP
            whose contacts are merged per voxel of this size; far cheaper, and close while
            this is well below the length scale (0: the exact variance of the model).
        contact_offset_m: how far outside the hidden surface the contacts lie (the compressed
            hair or gown thickness, when known); contacts are moved this far along the approach.
        free_space_offsets_m: per probe, observations at the contacts' centroid moved these
            distances back along the approach, with signed distance equal to the offset
            (negative offsets lie inside); they keep the fit from flattening the field.
        free_space_noise_scale: noise multiplier of those observations.
        empty_press_margin_m: a press that touched nothing adds observations along the
            fingertips' path (every `empty_press_spacing_m`) saying the surface is at least
            this far beyond them (an approximation of "outside": the GP has no inequalities).
        empty_press_spacing_m: spacing of those observations, m.
        register_from_probes: the prior stays where it was placed until this many probes.
        multi_start_at_probes: probe counts at which registration tries all its starts;
            otherwise it refines from the last result (fast).
        fit_hyperparameters_at_probes: probe counts at which the GP hyperparameters are refitted
            by marginal likelihood (a full refactorisation); fixed otherwise.
        candidate_spacing_m: spacing of next-probe candidates on the surface estimate.
        max_candidates: at most this many candidates.
        surface_margin_m: the reconstruction box extends this far beyond the prior's bounds.
        gp, registration, reconstruction, selection, sphere: the parts' settings.
    """

    method: Method = "gp_prior"
    merge_voxel_m: float = 0.004
    variance_voxel_m: float = 0.01
    contact_offset_m: float = 0.0
    free_space_offsets_m: tuple[float, ...] = (0.02, 0.01, -0.01, -0.02)
    free_space_noise_scale: float = 3.0
    empty_press_margin_m: float = 0.005
    empty_press_spacing_m: float = 0.01
    register_from_probes: int = 3
    multi_start_at_probes: tuple[int, ...] = (3, 6, 12)
    fit_hyperparameters_at_probes: tuple[int, ...] = (5, 12, 24)
    candidate_spacing_m: float = 0.006
    max_candidates: int = 2000
    surface_margin_m: float = 0.03
    gp: GpConfig = field(default_factory=GpConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    reconstruction: ReconstructionConfig = field(default_factory=ReconstructionConfig)
    selection: ProbeSelectionConfig = field(default_factory=ProbeSelectionConfig)
    sphere: SphereFitConfig = field(default_factory=SphereFitConfig)


class SurfaceService:
    """Holds the surface model of one task; provides the surface part of PerceptionService.

    Args:
        config: settings; `config.method` picks the method.
        prior: the canonical task prior (`MeshPrior` of the head, `CapsulePrior` of the arm).
            The sphere methods use it only for the first sphere, before contacts exist.
        T_base_prior: 4x4 nominal placement of the prior in the base frame (the subject's
            expected pose); the true pose may differ by several cm and tens of degrees.
        region: `region(points_base_m) -> (N,) bool`, the task region (e.g. the scalp above
            the ears); probes are chosen and the stop variance is measured inside it.
    """

    def __init__(
        self,
        config: SurfaceServiceConfig,
        prior: SdfPrior,
        T_base_prior: np.ndarray,
        region: Region,
    ) -> None:
        if config.method not in ("sphere", "gp_sphere", "gp_prior"):
            raise ValueError(
                f"method must be 'sphere', 'gp_sphere' or 'gp_prior', got {config.method!r}"
            )
        self.config = config
        self.region = region
        self._canonical = prior
        self._nominal = np.asarray(T_base_prior, dtype=np.float64)
        self._placed = PlacedPrior(prior, self._nominal)
        self._seed_points = self._surface_seeds(prior, self._placed.scale)
        self._nominal_elbow_rad = getattr(prior, "elbow_rad", 0.0)
        self.elbow_std_rad = config.registration.elbow_sigma_rad
        """An arm prior's flexion spread as registered (rad; the Laplace approximation)."""
        start_centre, start_radius = fit_sphere(self._placed_seeds())
        self._sphere = SpherePrior(tuple(start_centre), start_radius)
        self._gp = GpImplicitSurface(config.gp)
        self._variance_gp = GpImplicitSurface(config.gp) if config.variance_voxel_m > 0 else None
        self._contacts = np.zeros((0, 3))
        self._outside = np.zeros((0, 3))
        self._n_probes = 0
        self._sphere_mesh: tuple[np.ndarray, np.ndarray] | None = None
        self._candidates: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._fixed_plan: list[tuple[np.ndarray, np.ndarray]] | None = None
        self._stations_used = 0
        self.last_registration: RegistrationResult | None = None
        self.timings_ms: dict[str, float] = {}
        """The last update's phases: prior (registration / sphere fit), model (the incremental
        GP update), hyperparameters (the occasional refit) and candidates (the region's
        variance for the summary), in ms."""

    def _surface_seeds(self, prior: SdfPrior, scale: float) -> np.ndarray:
        """Candidate seeds on the canonical prior, `candidate_spacing_m` apart once placed."""
        cfg = self.config
        seeds, _ = surface_samples(prior, cfg.candidate_spacing_m / scale, cfg.max_candidates, 0)
        return seeds

    # ----- the field -------------------------------------------------------------------
    def _placed_seeds(self) -> np.ndarray:
        return (
            self._placed.scale * self._seed_points @ self._placed.rotation.T
            + self._placed.translation_m
        )

    def _prior(self) -> SdfPrior:
        return self._placed if self.config.method == "gp_prior" else self._sphere

    @property
    def canonical_prior(self) -> SdfPrior:
        """The task prior in its own frame, as registered (an arm's elbow bent to the contacts)."""
        return self._canonical

    def region_mask(self, points_base_m: np.ndarray, region: ProbeRegion) -> np.ndarray:
        """(N,) bool: the points in `region` of the prior as registered (perception.regions)."""
        points = np.asarray(points_base_m, dtype=np.float64).reshape(-1, 3)
        return region_mask(region, self._placed.to_prior(points), self._canonical)

    def arm_axis(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The arm prior as registered: its axis (wrist, elbow, shoulder) (3, 3) and radii
        (3,) in the base frame, m; None when the task prior is not an arm."""
        if not isinstance(self._canonical, ElbowArmPrior):
            return None
        placed = self._placed
        axis = placed.scale * self._canonical.axis_m @ placed.rotation.T + placed.translation_m
        return axis[::-1].copy(), placed.scale * self._canonical.radii_m[::-1].copy()

    @property
    def T_base_prior(self) -> np.ndarray:
        """The current (registered) placement of the task prior."""
        return self._placed.T_base_prior

    @property
    def n_probes(self) -> int:
        """Probes with contact conditioned on so far."""
        return self._n_probes

    @property
    def contacts_base_m(self) -> np.ndarray:
        """(N, 3) all contact points conditioned on (moved by `contact_offset_m`)."""
        return self._contacts.copy()

    def posterior_sdf(self, points_m: np.ndarray) -> np.ndarray:
        """Posterior mean signed distance (m) at (N, 3) base points (GP methods)."""
        self._require_gp()
        return self._prior().sdf(points_m) + self._gp.predict(points_m, with_variance=False)[0]

    def posterior_sdf_and_gradient(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean signed distance (N,) and its gradient (N, 3) at base points."""
        self._require_gp()
        distance, gradient = self._prior().sdf_and_gradient(points_m)
        mean, mean_gradient = self._gp.mean_and_gradient(points_m)
        return distance + mean, gradient + mean_gradient

    def posterior_variance(self, points_m: np.ndarray, exact: bool = False) -> np.ndarray:
        """Posterior variance (m^2) of the signed distance at (N, 3) base points (GP methods).

        From the coarse twin unless `exact` or `variance_voxel_m` is 0.
        """
        self._require_gp()
        model = self._gp if exact or self._variance_gp is None else self._variance_gp
        return model.predict(points_m)[1]

    def surface_clearance(self, points_base_m: np.ndarray, n_std: float = 2.0) -> np.ndarray:
        """(N,) signed distance (m) to the surface estimate less `n_std` standard deviations.

        The GP methods use their posterior, its variance raised where the GP has seen nothing
        by the registered prior's own (`_prior_variance`); the sphere method, which has none,
        its sphere and as the spread the distance from the point's projection on it to the
        nearest contact (1 m before any contact).
        """
        points = np.asarray(points_base_m, dtype=np.float64).reshape(-1, 3)
        if self.config.method != "sphere":
            mean = self.posterior_sdf(points)
            variance = np.maximum(self.posterior_variance(points), 0.0)
            variance = variance + self._prior_variance(points, variance)
            return mean - n_std * np.sqrt(variance)
        centre, radius = np.asarray(self._sphere.center_m), self._sphere.radius_m
        offset = points - centre
        distance = np.linalg.norm(offset, axis=1)
        spread = np.ones(len(points))
        if len(self._contacts):
            on_sphere = centre + radius * offset / np.maximum(distance, 1e-12)[:, None]
            spread = cKDTree(self._contacts).query(on_sphere)[0]
        return distance - radius - n_std * spread

    def task_surface(self) -> tuple[np.ndarray, np.ndarray]:
        """Points on the current estimate inside the task region, `candidate_spacing_m` apart
        (the probe candidates), and their outward normals, base frame."""
        points, normals, _, in_region = self._candidate_set()
        return points[in_region].copy(), normals[in_region].copy()

    def project_to_surface(self, points_base_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Base points moved onto the current estimate (Newton steps on the posterior mean;
        radially onto the sphere of the 'sphere' method) and the outward normals there."""
        points = np.asarray(points_base_m, dtype=np.float64).reshape(-1, 3)
        if self.config.method == "sphere":
            centre, radius = np.asarray(self._sphere.center_m), self._sphere.radius_m
            offset = points - centre
            normals = offset / np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-12)
            return centre + radius * normals, normals
        return project_to_surface(
            points, self.posterior_sdf_and_gradient, self.config.selection.newton_iterations
        )

    def _require_gp(self) -> None:
        if self.config.method == "sphere":
            raise ValueError("the 'sphere' method has no posterior field; use a 'gp_*' method")

    # ----- updates ---------------------------------------------------------------------
    def update_surface(
        self, points_base_m: np.ndarray, approach_base: np.ndarray
    ) -> SurfaceSummary:
        """Condition the model on one probe's contact points.

        Args:
            points_base_m: (N, 3) contact points in the base frame (N may be 0: no contact).
            approach_base: (3,) direction the fingers moved in, into the surface.
        """
        points = np.asarray(points_base_m, dtype=np.float64).reshape(-1, 3)
        approach = np.asarray(approach_base, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(points)) or np.linalg.norm(approach) < 1e-9:
            raise ValueError("contact points must be finite and the approach a nonzero 3-vector")
        approach = approach / np.linalg.norm(approach)
        points = points + self.config.contact_offset_m * approach
        if len(points) == 0:
            return SurfaceSummary(len(self._contacts), self._max_variance())
        self._n_probes += 1
        self._contacts = np.concatenate([self._contacts, points])
        cfg = self.config
        t0 = time.perf_counter()
        prior_changed = self._update_prior()
        t1 = time.perf_counter()
        if cfg.method == "sphere":
            fitted = None
            if len(self._contacts) < SPHERE_MIN_CONTACTS:
                fitted = (np.asarray(self._sphere.center_m), self._sphere.radius_m)
            self._sphere_mesh = deformed_sphere_mesh(self._contacts, cfg.sphere, fitted)[:2]
        else:
            if prior_changed and self._gp.n_points:
                self._gp.set_prior_values(self._prior().sdf(self._gp.points_m))
            self._condition(points, approach)
        t2 = time.perf_counter()
        if cfg.method != "sphere" and self._n_probes in cfg.fit_hyperparameters_at_probes:
            fitted = self._gp.fit_hyperparameters(seed=self._n_probes)
            if self._variance_gp is not None:
                self._variance_gp.length_scale_m = fitted["length_scale_m"]
                self._variance_gp.signal_std_m = fitted["signal_std_m"]
                self._variance_gp.noise_std_m = fitted["noise_std_m"]
                self._variance_gp.refit()
        t3 = time.perf_counter()
        self._candidates = None
        summary = SurfaceSummary(len(self._contacts), self._max_variance())
        self.timings_ms = {
            "prior_ms": 1e3 * (t1 - t0),
            "model_ms": 1e3 * (t2 - t1),
            "hyperparameters_ms": 1e3 * (t3 - t2),
            "candidates_ms": 1e3 * (time.perf_counter() - t3),
        }
        return summary

    def add_contacts(self, points_base_m: np.ndarray, approach_base: np.ndarray) -> SurfaceSummary:
        """Condition the model on contacts found along a care motion's path (many, close
        together): the GP (or the sphere's mesh) takes them like a probe's, but the prior is
        not registered again and no hyperparameters are refitted, and they count as no probe.

        Args:
            points_base_m: (N, 3) contact points in the base frame.
            approach_base: (3,) direction the fingers pressed in, into the surface.
        """
        points = np.asarray(points_base_m, dtype=np.float64).reshape(-1, 3)
        approach = np.asarray(approach_base, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(points)) or np.linalg.norm(approach) < 1e-9:
            raise ValueError("contact points must be finite and the approach a nonzero 3-vector")
        approach = approach / np.linalg.norm(approach)
        points = points + self.config.contact_offset_m * approach
        if len(points):
            self._contacts = np.concatenate([self._contacts, points])
            if self.config.method == "sphere":
                self._sphere_mesh = deformed_sphere_mesh(self._contacts, self.config.sphere)[:2]
            else:
                self._condition(points, approach)
            self._candidates = None
        return SurfaceSummary(len(self._contacts), self._max_variance())

    def update_free_space(self, start_base_m: np.ndarray, end_base_m: np.ndarray) -> SurfaceSummary:
        """Condition the model on a press that went from `start_base_m` to `end_base_m` (the
        fingertips, base frame) without touching: observations along the path say the surface
        is `empty_press_margin_m` beyond them (noise as the free-space points), and the task
        prior is registered again, kept that far off the path. The sphere method keeps no
        field and ignores it."""
        start = np.asarray(start_base_m, dtype=np.float64).reshape(3)
        end = np.asarray(end_base_m, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(start)) and np.all(np.isfinite(end))):
            raise ValueError("the free path's ends must be finite 3-vectors")
        cfg = self.config
        if cfg.method != "sphere":
            n = max(2, int(np.ceil(np.linalg.norm(end - start) / cfg.empty_press_spacing_m)) + 1)
            points = start + np.linspace(0.0, 1.0, n)[:, None] * (end - start)
            self._outside = np.concatenate([self._outside, points])
            moved = cfg.method == "gp_prior" and self._update_prior(multi_start=False)
            if moved and self._gp.n_points:
                self._gp.set_prior_values(self._prior().sdf(self._gp.points_m))
            values = np.full(n, cfg.empty_press_margin_m)
            scale = np.full(n, cfg.free_space_noise_scale)
            self._gp.add(points, values, self._prior().sdf(points), scale)
            if self._variance_gp is not None:
                zeros = np.zeros(n)
                self._variance_gp.add(points, zeros, zeros, scale)
            self._candidates = None
        return SurfaceSummary(len(self._contacts), self._max_variance())

    def _condition(self, points: np.ndarray, approach: np.ndarray) -> None:
        """Add one probe's merged contacts and its free-space points to the GP (and its twin)."""
        cfg = self.config
        offsets = np.asarray(cfg.free_space_offsets_m, dtype=np.float64)
        free = points.mean(axis=0) - offsets[:, None] * approach
        free_scale = np.full(len(offsets), cfg.free_space_noise_scale)
        obs, values, scale = merge_observations(points, np.zeros(len(points)), cfg.merge_voxel_m)
        obs = np.concatenate([obs, free])
        values = np.concatenate([values, offsets])
        self._gp.add(obs, values, self._prior().sdf(obs), np.concatenate([scale, free_scale]))
        if self._variance_gp is not None:
            # The variance does not depend on the targets: zeros stand in for them.
            coarse, _, coarse_scale = merge_observations(
                points, np.zeros(len(points)), cfg.variance_voxel_m
            )
            coarse = np.concatenate([coarse, free])
            zeros = np.zeros(len(coarse))
            self._variance_gp.add(coarse, zeros, zeros, np.concatenate([coarse_scale, free_scale]))

    def _update_prior(self, multi_start: bool = True) -> bool:
        """Re-register the task prior (to the contacts, kept off the empty presses' paths) or
        refit the sphere; True if the prior moved. `multi_start` False: one start only."""
        cfg = self.config
        if self._n_probes < cfg.register_from_probes:
            return False
        if cfg.method == "gp_prior":
            result = register_prior(
                self._canonical,
                self._contacts,
                self._nominal,
                cfg.registration,
                T_base_prior_start=self._placed.T_base_prior,
                multi_start=multi_start and self._n_probes in cfg.multi_start_at_probes,
                outside_m=self._outside,
            )
            if isinstance(self._canonical, ElbowArmPrior):
                before = self._canonical.elbow_rad
                result, self._canonical = register_arm(
                    self._canonical,
                    self._contacts,
                    self._nominal,
                    self._nominal_elbow_rad,
                    cfg.registration,
                    result.T_base_prior,
                    self._outside,
                )
                if self._canonical.elbow_rad != before:  # the candidates' seeds move with it
                    self._seed_points = self._surface_seeds(self._canonical, self._placed.scale)
                self.elbow_std_rad = elbow_std_rad(
                    self._canonical,
                    self._contacts,
                    result.T_base_prior,
                    self._nominal_elbow_rad,
                    cfg.registration,
                    self._outside,
                )
            self.last_registration = result
            self._placed = PlacedPrior(self._canonical, result.T_base_prior)
        elif len(self._contacts) >= SPHERE_MIN_CONTACTS:
            centre, radius = fit_sphere(self._contacts)
            self._sphere = SpherePrior(tuple(centre), radius)
        else:  # one contact a probe (the network's least) gives too few points for a sphere
            return False
        return True

    # ----- probe selection -------------------------------------------------------------
    def _candidate_set(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Candidates (points, normals, variance, in-region mask) on the current estimate."""
        if self._candidates is not None:
            return self._candidates
        if self.config.method == "sphere":
            c, r = np.asarray(self._sphere.center_m), self._sphere.radius_m
            seeds = self._placed_seeds()
            normals = (seeds - c) / np.linalg.norm(seeds - c, axis=1, keepdims=True)
            points = c + r * normals
            if len(self._contacts):
                # No posterior here: the distance to the nearest contact stands in for the spread.
                variance = cKDTree(self._contacts).query(points)[0] ** 2
            else:
                variance = np.ones(len(points))
        else:
            seeds = self._placed_seeds()
            seeds = seeds[np.asarray(self.region(seeds), dtype=bool)]
            points, normals = project_to_surface(
                seeds, self.posterior_sdf_and_gradient, self.config.selection.newton_iterations
            )
            variance = self.posterior_variance(points)
            variance = variance + self._prior_variance(points, variance)
        in_region = np.asarray(self.region(points), dtype=bool)
        self._candidates = (points, normals, variance, in_region)
        return self._candidates

    def _prior_variance(self, points: np.ndarray, gp_variance: np.ndarray) -> np.ndarray:
        """(N,) the variance the registered prior's own uncertainty adds to the signed
        distance at base points, m^2, where the GP has seen nothing (its variance at the
        prior's, falling to 0 where it has): its placement's (the registration's Laplace
        covariance) and, for an arm, its flexion's ((d sdf / d elbow * elbow_std)^2). The GP's
        variance is the same everywhere it has no data, so without this the probes would
        creep along the arm from where they start instead of going where the registered arm
        is least certain (the hand's end of the forearm), and the sleeve's path would come as
        close to the arm there as where it was touched. 0 before the prior is registered
        (a probe sent where the nominal bend puts the forearm often touches nothing)."""
        result = self.last_registration
        if self.config.method != "gp_prior" or result is None:
            return np.zeros(len(points))
        placed = self._placed
        distance, normal = placed.sdf_and_gradient(points)
        J = pose_jacobian(
            points, distance, normal, placed.rotation, placed.translation_m, np.log(placed.scale)
        )
        variance = np.einsum("ij,jk,ik->i", J, result.covariance, J)
        arm = self._canonical
        if isinstance(arm, ElbowArmPrior):
            step = 0.05 if arm.elbow_rad + 0.05 <= arm.elbow_bounds_rad[1] else -0.05
            bent = PlacedPrior(arm.with_elbow(arm.elbow_rad + step), placed.T_base_prior)
            variance += ((bent.sdf(points) - distance) / step * self.elbow_std_rad) ** 2
        unseen = np.clip(gp_variance / max(self._gp.signal_std_m**2, 1e-12), 0.0, 1.0)
        return variance * unseen

    def _max_variance(self) -> float:
        _, _, variance, in_region = self._candidate_set()
        return float(variance[in_region].max()) if in_region.any() else 0.0

    def select_probe(
        self,
        current_tcp_base_m: np.ndarray,
        allowed: Callable[[np.ndarray, np.ndarray], bool],
        region: ProbeRegion | None = None,
    ) -> ProbeTarget | None:
        """The next point to probe inside the task region (and `region`, when given), or None
        if no candidate is allowed."""
        if self.config.selection.strategy == "fixed":
            return self._next_fixed_probe(allowed, region)
        points, normals, variance, in_region = self._candidate_set()
        if region is not None:  # before the checks' budget, which the best candidates fill
            in_region = in_region & self.region_mask(points, region)
        if self.config.selection.strategy == "arm_axis":
            index = self._next_station(points, normals, in_region, allowed)
            if index is not None:
                return ProbeTarget(points[index].copy(), normals[index].copy(), 0.0)
        picked = choose(
            points, normals, variance, in_region, current_tcp_base_m, allowed, self.config.selection
        )
        if picked is None:
            return None
        return ProbeTarget(points[picked.index].copy(), normals[picked.index].copy(), picked.score)

    def _next_station(
        self,
        points: np.ndarray,
        normals: np.ndarray,
        in_region: np.ndarray,
        allowed: Callable[[np.ndarray, np.ndarray], bool],
    ) -> int | None:
        """The 'arm_axis' strategy: the candidate at the next arm station (on the axis as
        registered now) that `allowed` takes, stations with none skipped for good; None once
        every station is used."""
        arm = self.arm_axis()
        if arm is None:
            raise ValueError("the 'arm_axis' probe strategy needs an arm prior (task dressing)")
        while self._stations_used < len(ARM_STATIONS):
            segment, fraction = ARM_STATIONS[self._stations_used]
            self._stations_used += 1
            ridge = station_point(*arm, segment, fraction)
            index = choose_station(
                points, normals, in_region, ridge, allowed, self.config.selection.min_normal_z
            )
            if index is not None:
                return index
        return None

    def _next_fixed_probe(
        self,
        allowed: Callable[[np.ndarray, np.ndarray], bool],
        region: ProbeRegion | None = None,
    ) -> ProbeTarget | None:
        """The fixed-grid baseline: the next point of a plan over the region on the placed
        prior, made at the first call (before any contact, so on the nominal placement) in
        farthest-point order; points that `allowed` refuses are skipped for good, points
        outside `region` are kept for later calls."""
        if self._fixed_plan is None:
            seeds = self._placed_seeds()
            normals = self._placed.gradient(seeds)
            keep = np.asarray(self.region(seeds), dtype=bool)
            keep &= normals[:, 2] >= self.config.selection.min_normal_z
            seeds, normals = seeds[keep], normals[keep]
            order = fixed_grid(seeds, len(seeds)) if len(seeds) else np.zeros(0, int)
            self._fixed_plan = [(seeds[i], normals[i]) for i in order]
        elsewhere: list[tuple[np.ndarray, np.ndarray]] = []
        target = None
        while self._fixed_plan:
            point, normal = self._fixed_plan.pop(0)
            if region is not None and not self.region_mask(point, region)[0]:
                elsewhere.append((point, normal))
            elif allowed(point, normal):
                target = ProbeTarget(point.copy(), normal.copy(), 0.0)
                break
        self._fixed_plan = elsewhere + self._fixed_plan
        return target

    # ----- reconstruction --------------------------------------------------------------
    def _reconstruction_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the surface can be: the prior's bounds, within the task prior's (as placed)
        and the contacts' together, plus `surface_margin_m` (a sphere fitted to an arm's
        contacts is nearly flat: its own bounds run to metres)."""
        lower, upper = self._prior().bounds_m()
        task_lower, task_upper = self._placed.bounds_m()
        if len(self._contacts):
            task_lower = np.minimum(task_lower, self._contacts.min(axis=0))
            task_upper = np.maximum(task_upper, self._contacts.max(axis=0))
        margin = self.config.surface_margin_m
        return np.maximum(lower, task_lower) - margin, np.minimum(upper, task_upper) + margin

    def reconstruct(self) -> Reconstruction:
        """The watertight surface from everything conditioned on so far."""
        cfg = self.config
        if cfg.method == "sphere":
            if self._sphere_mesh is None:
                raise ValueError("no contacts yet: the 'sphere' method has nothing to reconstruct")
            vertices, faces = self._sphere_mesh
            watertight = bool(trimesh.Trimesh(vertices, faces, process=False).is_watertight)
            return Reconstruction(
                vertices.copy(),
                faces.copy(),
                watertight,
                {"n_contacts": float(len(self._contacts))},
            )
        lower, upper = self._reconstruction_box()
        t0 = time.perf_counter()
        mesh = mesh_from_sdf(self.posterior_sdf, lower, upper, cfg.reconstruction)
        metrics = {
            "n_contacts": float(len(self._contacts)),
            "n_observations": float(self._gp.n_points),
            "evaluated_fraction": mesh.evaluated_fraction,
            "n_components": float(mesh.n_components),
            "poisson": float(mesh.method == "poisson"),
            "length_scale_m": self._gp.length_scale_m,
            "signal_std_m": self._gp.signal_std_m,
            "noise_std_m": self._gp.noise_std_m,
            "reconstruction_s": time.perf_counter() - t0,
        }
        if cfg.method == "gp_prior":
            metrics["prior_scale"] = self._placed.scale
            if isinstance(self._canonical, ElbowArmPrior):
                metrics["prior_elbow_rad"] = self._canonical.elbow_rad
            if self.last_registration is not None:
                metrics["registration_rms_mm"] = 1e3 * self.last_registration.rms_residual_m
        return Reconstruction(mesh.vertices_m, mesh.faces, mesh.watertight, metrics)
