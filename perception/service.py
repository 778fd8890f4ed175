"""The perception service interface that the perception skills call, and its result types.

All arrays are float64 numpy in SI units. Frames are named as in the rest of the project:
`cam` (wrist camera), `moe` (the end-effector's base, fingers along +z), `base` (robot base).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from perception.regions import ProbeRegion


@dataclass(frozen=True)
class Markers:
    """Identified marker centres in the camera frame.

    Attributes:
        positions_cam_m: (M, 3) positions, NaN rows for markers not seen this frame.
        visible: (M,) bool, False for missing (occluded) markers; never guessed.
    """

    positions_cam_m: np.ndarray
    visible: np.ndarray


@dataclass(frozen=True)
class FingerShape:
    """The fitted surface of both fingers in the MOE frame.

    Attributes:
        vertices_moe_m: (V, 3) fitted vertex positions.
        faces: (F, 3) triangle indices (the template's; watertight).
        deflection_m: largest vertex displacement from the free (contact-free) shape for the
            same tendon state; the press skill's contact-onset signal.
    """

    vertices_moe_m: np.ndarray
    faces: np.ndarray
    deflection_m: float


PRESS_APPROACH_MOE = (0.0, 0.0, 1.0)
"""The direction the fingers move toward the subject in a probe's press, MOE frame: along the
fingers (+z)."""


@dataclass(frozen=True)
class ContactEstimate:
    """Where and how hard the fingers touch, in the MOE frame.

    Attributes:
        points_moe_m: (N, 3) contact points (N may be 0).
        force_moe_n: (3,) estimated net contact force on the fingers, or None when the service
            does not estimate force.
    """

    points_moe_m: np.ndarray
    force_moe_n: np.ndarray | None = None


@dataclass(frozen=True)
class ProbeTarget:
    """A point to probe on the current surface estimate, in the base frame.

    Attributes:
        point_base_m: (3,) target on the surface.
        normal_base: (3,) unit outward normal; the press approaches along its negative.
        score: the selection score (posterior variance or information gain, less travel cost).
        reference_x: a direction the MOE x axis (the line through both fingers) should follow
            at the stand-off (projected across the approach); None: the probe skill's default.
    """

    point_base_m: np.ndarray
    normal_base: np.ndarray
    score: float
    reference_x: np.ndarray | None = None


@dataclass(frozen=True)
class SurfaceSummary:
    """The surface model's state after an update.

    Attributes:
        n_points: contact points conditioned on so far.
        max_variance: largest posterior variance over the task region (signed distance, m^2).
    """

    n_points: int
    max_variance: float


@dataclass(frozen=True)
class Reconstruction:
    """The reconstructed hidden surface, in the base frame.

    Attributes:
        vertices_base_m: (V, 3) mesh vertices.
        faces: (F, 3) triangles.
        watertight: whether the mesh is closed and manifold.
        metrics: figures the service computed about the reconstruction (names carry units).
    """

    vertices_base_m: np.ndarray
    faces: np.ndarray
    watertight: bool
    metrics: dict[str, float] = field(default_factory=dict)


class PerceptionService(Protocol):
    """What the perception skills call; implemented by the real pipeline and by test mocks."""

    def find_markers(self, color: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> Markers:
        """Find and identify the finger markers in one RGB-D frame."""
        ...

    def reset_tracking(
        self, tendon_displacement_m: np.ndarray, gravity_moe_m_s2: np.ndarray
    ) -> None:
        """The fingers are free (out of contact): restart marker identities and the shape fit
        from the free shape for this tendon state and gravity (MOE frame, m/s^2)."""
        ...

    def estimate_shape(
        self,
        markers_moe_m: np.ndarray,
        tendon_displacement_m: np.ndarray,
        gravity_moe_m_s2: np.ndarray,
    ) -> FingerShape:
        """Fit both fingers' surfaces to the markers (MOE frame, NaN rows missing); the free
        shape they deflect from depends on the tendons and on gravity in the MOE frame."""
        ...

    def estimate_contact(self, shape: FingerShape) -> ContactEstimate:
        """Infer contact points (and force, where supported) from a fitted shape."""
        ...

    def update_surface(
        self, points_base_m: np.ndarray, approach_base: np.ndarray
    ) -> SurfaceSummary:
        """Condition the surface model on one probe's contact points (base frame)."""
        ...

    def add_contacts(self, points_base_m: np.ndarray, approach_base: np.ndarray) -> SurfaceSummary:
        """Condition the surface model on contacts along a care motion's path (base frame),
        without re-registering the prior or refitting the model: cheap, for many updates."""
        ...

    def update_free_space(self, start_base_m: np.ndarray, end_base_m: np.ndarray) -> SurfaceSummary:
        """Condition the surface model on a press whose fingertips went from `start_base_m` to
        `end_base_m` (base frame, m) without touching anything."""
        ...

    def surface_clearance(self, points_base_m: np.ndarray, n_std: float = 2.0) -> np.ndarray:
        """(N,) cautious distance (m) from base points to the hidden surface: the estimate's
        signed distance less `n_std` standard deviations of it; below 0, a point may be in
        or on the subject."""
        ...

    def task_surface(self) -> tuple[np.ndarray, np.ndarray]:
        """Points (K, 3) on the current surface estimate inside the task region, spread
        evenly (a few mm apart), and their unit outward normals (K, 3), base frame."""
        ...

    def project_to_surface(self, points_base_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Base points (N, 3) moved onto the current surface estimate, and the unit outward
        normals there (N, 3)."""
        ...

    def arm_axis(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The arm as the task prior is registered now: axis points (wrist, elbow, shoulder)
        (3, 3) and radii (3,), base frame, m; None when the task is not on an arm."""
        ...

    def select_probe(
        self,
        current_tcp_base_m: np.ndarray,
        allowed: Callable[[np.ndarray, np.ndarray], bool],
        region: ProbeRegion | None = None,
    ) -> ProbeTarget | None:
        """The next point to probe inside the task region, or None if no candidate is left.

        Args:
            current_tcp_base_m: (3,) where the TCP is now, for the travel cost.
            allowed: `allowed(point_base_m, normal_base)` says whether the arm can reach and
                may take the stand-off pose for that candidate.
            region: only candidates in this part of the subject as currently registered (a
                name of perception.regions, or a sphere in the subject frame); None: all.
        """
        ...

    def reconstruct(self) -> Reconstruction:
        """Reconstruct the surface from everything conditioned on so far."""
        ...
