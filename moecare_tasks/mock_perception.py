"""A geometric stand-in for the perception service, for tests and mock-rig dry runs.

It sees no images: the finger shape is the free shape (no deflection, so presses end on
force), the contact is the fingertip, and the "surface model" is a least-squares sphere through
the contacts. Candidates lie on a sphere known in advance (the mock rig's subject); the
"variance" of a candidate grows with its distance from the nearest contact. For the dressing
tree it offers a straight stand-in arm through the sphere. Nothing here
pretends to be the MOE-Care pipeline; it exercises the trees end to end.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh

from perception.priors import SpherePrior
from perception.regions import ProbeRegion, region_mask
from perception.service import (
    ContactEstimate,
    FingerShape,
    Markers,
    ProbeTarget,
    Reconstruction,
    SurfaceSummary,
)


class MockPerception:
    """Perception stand-in around a known sphere.

    Args:
        center_m, radius_m: the sphere candidates are placed on (base frame), m.
        finger_length_m: MOE base to fingertip, m (the contact point in the MOE frame).
        n_markers: markers reported (all missing: no images are analysed).
        length_scale_m: distance at which a candidate's "variance" saturates, m.
        distance_std_m: the spread its surface clearance allows for, m.
    """

    def __init__(
        self,
        center_m,
        radius_m: float,
        finger_length_m: float,
        n_markers: int = 14,
        length_scale_m: float = 0.04,
        distance_std_m: float = 0.005,
    ):
        self.center = np.asarray(center_m, float)
        self.radius = radius_m
        self.finger_length_m = finger_length_m
        self.n_markers = n_markers
        self.length_scale_m = length_scale_m
        self.distance_std_m = distance_std_m
        self.points = np.zeros((0, 3))
        self.free_paths: list[tuple[np.ndarray, np.ndarray]] = []
        self.candidates = self._upper_hemisphere(200)
        self.n_surface = max(200, int(2 * np.pi * radius_m**2 / 0.005**2))

    def _upper_hemisphere(self, n: int) -> np.ndarray:
        """Unit directions spread over the upper hemisphere (Fibonacci lattice)."""
        i = np.arange(n) + 0.5
        z = 1.0 - i / n * 0.9
        phi = np.pi * (1 + 5**0.5) * i
        r = np.sqrt(1 - z**2)
        return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])

    def find_markers(self, color: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> Markers:
        return Markers(np.full((self.n_markers, 3), np.nan), np.zeros(self.n_markers, bool))

    def reset_tracking(
        self, tendon_displacement_m: np.ndarray, gravity_moe_m_s2: np.ndarray
    ) -> None:
        return None

    def estimate_shape(
        self,
        markers_moe_m: np.ndarray,
        tendon_displacement_m: np.ndarray,
        gravity_moe_m_s2: np.ndarray,
    ) -> FingerShape:
        tip = np.array([[0.0, 0.0, self.finger_length_m]])
        return FingerShape(tip, np.zeros((0, 3), int), 0.0)

    def estimate_contact(self, shape: FingerShape) -> ContactEstimate:
        return ContactEstimate(shape.vertices_moe_m.copy(), None)

    def _variance(self, directions: np.ndarray) -> np.ndarray:
        if len(self.points) == 0:
            return np.ones(len(directions))
        on_sphere = self.center + self.radius * directions
        gaps = np.linalg.norm(on_sphere[:, None] - self.points[None], axis=2).min(axis=1)
        return 1.0 - np.exp(-((gaps / self.length_scale_m) ** 2))

    def update_surface(
        self, points_base_m: np.ndarray, approach_base: np.ndarray
    ) -> SurfaceSummary:
        self.points = np.vstack([self.points, np.asarray(points_base_m).reshape(-1, 3)])
        return SurfaceSummary(len(self.points), float(self._variance(self.candidates).max()))

    def add_contacts(self, points_base_m: np.ndarray, approach_base: np.ndarray) -> SurfaceSummary:
        """As update_surface: the stand-in keeps every contact."""
        return self.update_surface(points_base_m, approach_base)

    def update_free_space(self, start_base_m: np.ndarray, end_base_m: np.ndarray) -> SurfaceSummary:
        """The stand-in keeps no free space: it records the path and reports its summary."""
        self.free_paths.append((np.asarray(start_base_m), np.asarray(end_base_m)))
        return SurfaceSummary(len(self.points), float(self._variance(self.candidates).max()))

    def region_mask(self, points_base_m: np.ndarray, region: ProbeRegion) -> np.ndarray:
        """Regions of the sphere as a head: subject frame at its centre, axes as the base's."""
        points = np.asarray(points_base_m, float).reshape(-1, 3) - self.center
        return region_mask(region, points, SpherePrior((0.0, 0.0, 0.0), self.radius))

    def surface_clearance(self, points_base_m: np.ndarray, n_std: float = 2.0) -> np.ndarray:
        """Distance to the known sphere less `n_std` times the fixed `distance_std_m`."""
        points = np.asarray(points_base_m, float).reshape(-1, 3)
        distance = np.linalg.norm(points - self.center, axis=1) - self.radius
        return distance - n_std * self.distance_std_m

    def task_surface(self) -> tuple[np.ndarray, np.ndarray]:
        """The candidates' hemisphere, densely sampled (about 5 mm apart on the mock head)."""
        directions = self._upper_hemisphere(self.n_surface)
        return self.center + self.radius * directions, directions

    def project_to_surface(self, points_base_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Radially onto the known sphere."""
        offset = np.asarray(points_base_m, float).reshape(-1, 3) - self.center
        normals = offset / np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-12)
        return self.center + self.radius * normals, normals

    def arm_axis(self) -> tuple[np.ndarray, np.ndarray]:
        """A stand-in arm for dry runs of the dressing tree: an axis through the sphere's
        centre along base y (wrist at +y, shoulder at -y), the sphere's radius throughout;
        the path planned on it runs over the sphere at the clearance."""
        axis = self.center + np.array([[0.0, 0.25, 0.0], [0.0, 0.0, 0.0], [0.0, -0.3, 0.0]])
        return axis, np.full(3, self.radius)

    def select_probe(
        self,
        current_tcp_base_m: np.ndarray,
        allowed: Callable[[np.ndarray, np.ndarray], bool],
        region: ProbeRegion | None = None,
    ) -> ProbeTarget | None:
        variance = self._variance(self.candidates)
        on_sphere = self.center + self.radius * self.candidates
        inside = (
            np.ones(len(on_sphere), bool) if region is None else self.region_mask(on_sphere, region)
        )
        for index in np.argsort(-variance, kind="stable"):
            direction = self.candidates[index]
            point = on_sphere[index]
            if inside[index] and allowed(point, direction):
                return ProbeTarget(point, direction.copy(), float(variance[index]))
        return None

    def reconstruct(self) -> Reconstruction:
        center, radius = self.center, self.radius
        if len(self.points) >= 4:
            A = np.column_stack([2 * self.points, np.ones(len(self.points))])
            b = (self.points**2).sum(axis=1)
            solution = np.linalg.lstsq(A, b, rcond=None)[0]
            center = solution[:3]
            radius = float(np.sqrt(max(solution[3] + center @ center, 1e-12)))
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=radius)
        sphere.apply_translation(center)
        return Reconstruction(
            sphere.vertices.copy(),
            sphere.faces.copy(),
            bool(sphere.is_watertight),
            {"radius_m": radius},
        )
