"""The MOE-Care perception service: markers → finger shape → contacts → hidden surface.

It composes the parts (keypoints and identities, smoothed-rotation ARAP, a contact estimator,
the GP surface service) behind perception.service.PerceptionService. Everything it needs from
the rest of the system comes in as arrays and callables: the finger template, the free shape
for a tendon state, the camera's pose on the MOE.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from perception import poses
from perception.arap import ArapShapeEstimator, deflection_m
from perception.keypoints import KeypointConfig, detect_markers, marker_regions
from perception.marker_tracking import MarkerTracker, TrackingConfig
from perception.service import ContactEstimate, FingerShape, Markers
from perception.surface_service import SurfaceService

ContactFn = Callable[[np.ndarray, np.ndarray], ContactEstimate]
"""`contact(fitted_vertices_moe_m, free_vertices_moe_m) -> ContactEstimate`."""


@dataclass(frozen=True)
class FingerTemplate:
    """The fingers' undeformed surface, as perception fits it.

    Attributes:
        rest_vertices_m: (V, 3) rest surface, MOE frame.
        faces: (F, 3) triangles (watertight per finger).
        marker_vertex_ids: (M,) vertex under each marker.
        anchor_vertex_ids: vertices clamped to the wrist (held at the free shape).
        T_moe_cam: the camera's pose in the MOE frame.
    """

    rest_vertices_m: np.ndarray
    faces: np.ndarray
    marker_vertex_ids: np.ndarray
    anchor_vertex_ids: np.ndarray
    T_moe_cam: np.ndarray


class MoeCarePipeline:
    """PerceptionService of MOE-Care (see the module docstring).

    Args:
        template: the finger template and camera mount.
        free_shape: `free_shape(tendon_displacement_m, gravity_moe_m_s2) -> (V, 3)`, the
            contact-free surface for a tendon state and gravity in the MOE frame.
        contact: the contact estimator.
        surface: the task's surface model.
        smoothness: ARAP rotation-smoothness weight.
    """

    def __init__(
        self,
        template: FingerTemplate,
        free_shape: Callable[[np.ndarray, np.ndarray], np.ndarray],
        contact: ContactFn,
        surface: SurfaceService,
        keypoints: KeypointConfig = KeypointConfig(),
        tracking: TrackingConfig = TrackingConfig(),
        smoothness: float = 0.01,
    ):
        self.template = template
        self.free_shape = free_shape
        self.contact = contact
        self.surface = surface
        self.keypoints = keypoints
        least = tracking.reacquire_gate_m + keypoints.marker_radius_m
        if 0 < keypoints.roi_margin_m < least:
            raise ValueError(
                f"keypoints.roi_margin_m ({keypoints.roi_margin_m} m) must be 0 (the whole frame) "
                f"or beyond the tracker's gate plus the marker radius ({least} m)"
            )
        self.T_cam_moe = poses.invert(template.T_moe_cam)
        self.arap = ArapShapeEstimator(
            template.rest_vertices_m,
            template.faces,
            template.marker_vertex_ids,
            anchor_vertex_ids=template.anchor_vertex_ids,
            smoothness=smoothness,
        )
        rest_markers = template.rest_vertices_m[template.marker_vertex_ids]
        self.tracker = MarkerTracker(poses.apply(self.T_cam_moe, rest_markers), tracking)
        self.last_fit: np.ndarray | None = None
        self.last_free: np.ndarray = template.rest_vertices_m
        self._zero: tuple[np.ndarray, np.ndarray | None] | None = None

    def find_markers(self, color: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> Markers:
        return self.identify(self.detect(color, depth_m, K))

    def detect(self, color: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
        """The frame's marker centres (N, 3), camera frame, unordered: within
        `KeypointConfig.roi_margin_m` of where the tracker will look for each marker (the whole
        frame when the margin is 0). A margin beyond the tracker's gates and the marker disc
        keeps every detection the tracker could accept, so identities are those of a
        whole-frame search."""
        margin = self.keypoints.roi_margin_m
        regions = None
        if margin > 0:
            expected = self.tracker.prediction(self._predicted_markers())
            regions = marker_regions(expected, K, depth_m.shape, margin)
        return detect_markers(color, depth_m, K, self.keypoints, regions)

    def identify(self, detections_cam_m: np.ndarray) -> Markers:
        """Marker identities for one frame's detections (camera frame)."""
        return self.tracker.update(detections_cam_m, self._predicted_markers())

    def _predicted_markers(self) -> np.ndarray | None:
        """The handle vertices of the last fit in the camera frame (None before a fit)."""
        if self.last_fit is None:
            return None
        return poses.apply(self.T_cam_moe, self.last_fit[self.template.marker_vertex_ids])

    def reset_tracking(
        self, tendon_displacement_m: np.ndarray, gravity_moe_m_s2: np.ndarray
    ) -> None:
        free = self.free_shape(np.asarray(tendon_displacement_m, float), gravity_moe_m_s2)
        self.tracker.reset(poses.apply(self.T_cam_moe, free[self.template.marker_vertex_ids]))
        self.arap.reset(free)
        self.last_fit, self.last_free = None, free

    def estimate_shape(
        self,
        markers_moe_m: np.ndarray,
        tendon_displacement_m: np.ndarray,
        gravity_moe_m_s2: np.ndarray,
    ) -> FingerShape:
        free = self.free_shape(np.asarray(tendon_displacement_m, float), gravity_moe_m_s2)
        fitted = self.arap.fit(markers_moe_m, rest_vertices_m=free)
        self.last_fit, self.last_free = fitted, free
        return FingerShape(fitted, self.template.faces, deflection_m(fitted, free))

    def estimate_contact(self, shape: FingerShape) -> ContactEstimate:
        """The contact estimator's answer for the fitted shape, its force less the estimator's
        own zero: what it gives for the free shape deflected by nothing (`force_zero`)."""
        estimate = self.contact(shape.vertices_moe_m, self.last_free)
        zero = self.force_zero(self.last_free)
        if estimate.force_moe_n is None or zero is None:
            return estimate
        return ContactEstimate(estimate.points_moe_m, estimate.force_moe_n - zero)

    def force_zero(self, free_vertices_moe_m: np.ndarray) -> np.ndarray | None:
        """The force the contact estimator gives for an undeflected free shape (MOE frame, N;
        None without a force estimate): tared from each estimate as the wrist sensor is tared
        out of contact. A learnt estimator need not give zero there (the shipped network
        gives about 0.2 N, as much as a gentle stroke's force); kept for the last free shape."""
        if self._zero is None or self._zero[0] is not free_vertices_moe_m:
            zero = self.contact(free_vertices_moe_m, free_vertices_moe_m).force_moe_n
            self._zero = (free_vertices_moe_m, None if zero is None else np.asarray(zero, float))
        return self._zero[1]

    def update_surface(self, points_base_m, approach_base):
        return self.surface.update_surface(points_base_m, approach_base)

    def add_contacts(self, points_base_m, approach_base):
        return self.surface.add_contacts(points_base_m, approach_base)

    def update_free_space(self, start_base_m, end_base_m):
        return self.surface.update_free_space(start_base_m, end_base_m)

    def surface_clearance(self, points_base_m, n_std=2.0):
        return self.surface.surface_clearance(points_base_m, n_std)

    def task_surface(self):
        return self.surface.task_surface()

    def project_to_surface(self, points_base_m):
        return self.surface.project_to_surface(points_base_m)

    def arm_axis(self):
        return self.surface.arm_axis()

    def select_probe(self, current_tcp_base_m, allowed, region=None):
        return self.surface.select_probe(current_tcp_base_m, allowed, region)

    def reconstruct(self):
        return self.surface.reconstruct()
