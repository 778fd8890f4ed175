"""The press-and-perceive loop the benches share: pose MOE, find first touch, solve the
fingers, render them through the wrist camera, detect and track the red markers.

The shape, contact and pipeline benches press different objects (a plate, a subject's surface)
and score different stages, but they see a press the same way; this module is that part.
Poses are 4x4 homogeneous transforms; lengths are in metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from moecare_tasks.moe.moe_model import ContactSpec, MoeModel, SolveResult
from moecare_tasks.sim.camera import SceneMesh, finger_mesh, render
from moecare_tasks.sim.settings import CameraConfig
from moecare_tasks.sim.subject_types import Subject
from perception import poses
from perception.keypoints import KeypointConfig, detect_markers
from perception.marker_tracking import MarkerTracker, TrackingConfig


def press_pose(z_base: np.ndarray, spin_rad: float, origin_base_m: np.ndarray) -> np.ndarray:
    """T_base_moe with the MOE z axis along `z_base`, turned by `spin_rad` about it."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(z_base[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z_base)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z_base, x), z_base])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(spin_rad * z_base).as_matrix() @ R
    T[:3, 3] = origin_base_m
    return T


def moved_along(T0: np.ndarray, direction: np.ndarray, travel_m: float) -> np.ndarray:
    """T0 translated by `travel_m` along the unit `direction` (base frame)."""
    T = T0.copy()
    T[:3, 3] += travel_m * direction
    return T


def clearance(subject: Subject, T_base_moe: np.ndarray, surface_moe_m: np.ndarray) -> float:
    """Smallest distance of the finger surface outside the subject's layer, m."""
    T_subject_moe = poses.compose(poses.invert(subject.T_base_subject), T_base_moe)
    points = poses.apply(T_subject_moe, surface_moe_m)
    return float(np.min(subject.sdf(points)[0])) - subject.layer_thickness_m


def first_touch(
    subject: Subject, T0: np.ndarray, direction: np.ndarray, free_m: np.ndarray
) -> float:
    """Travel (m) along `direction` from T0 at which the free fingers first touch the layer,
    by bisection on the subject's SDF."""

    def at(s: float) -> np.ndarray:
        return moved_along(T0, direction, s)

    lo, hi = 0.0, 0.01
    while clearance(subject, at(lo), free_m) <= 0.0:
        lo -= 0.01
    while clearance(subject, at(hi), free_m) > 0.0:
        lo, hi = hi, hi + 0.01
        if hi > 0.3:
            raise RuntimeError("the fingers never reach the subject on this approach")
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if clearance(subject, at(mid), free_m) > 0.0 else (lo, mid)
    return lo


def solve_against(
    model: MoeModel,
    tendon_m: np.ndarray,
    subject: Subject,
    T_base_moe: np.ndarray,
    warm=None,
) -> SolveResult:
    """The fingers at tendon state `tendon_m` pressed against `subject` with MOE at
    `T_base_moe` (warm-started from `warm`, a previous solution's state)."""
    T_moe_subject = poses.compose(poses.invert(T_base_moe), subject.T_base_subject)
    spec = ContactSpec(subject.sdf.moved(T_moe_subject), subject.layer_thickness_m)
    return model.solve(tendon_m, spec, warm=warm)


def fingers_mesh(
    model: MoeModel, surface_m: np.ndarray, marker_rest_m: np.ndarray | None = None
) -> SceneMesh:
    """The fingers at `surface_m` (MOE frame) as the camera sees them, markers painted on
    around `marker_rest_m` (rest shape; default: the model's marker vertices)."""
    rest = model.rest_surface_m
    markers = rest[model.marker_vertex_ids] if marker_rest_m is None else marker_rest_m
    return finger_mesh(surface_m, model.surface_faces, rest, markers)


@dataclass
class SeenMarkers:
    """What the wrist camera's chain made of one frame.

    Attributes:
        positions_moe_m: (M, 3) tracked marker positions, MOE frame, m (stale where hidden).
        visible: (M,) bool, the markers seen in this frame.
        keypoint_seconds: CPU time of detection and tracking, s.
    """

    positions_moe_m: np.ndarray
    visible: np.ndarray
    keypoint_seconds: float


class MarkerCamera:
    """The wrist camera over one press: renders each frame, detects the red markers and
    tracks their identities from the free shape's markers. Perception takes the camera to be
    at `T_moe_cam` (default: the camera model's pose); it renders from `T_moe_cam_true`
    (default: the same), where a varied MOE's camera really is."""

    def __init__(
        self,
        camera: CameraConfig,
        free_markers_moe_m: np.ndarray,
        T_moe_cam: np.ndarray | None = None,
        T_moe_cam_true: np.ndarray | None = None,
    ) -> None:
        self.camera = camera
        self.T_moe_cam = camera.T_moe_cam() if T_moe_cam is None else T_moe_cam
        self.T_moe_cam_true = self.T_moe_cam if T_moe_cam_true is None else T_moe_cam_true
        T_cam_moe = poses.invert(self.T_moe_cam)
        self.K = camera.K()
        self.tracker = MarkerTracker(poses.apply(T_cam_moe, free_markers_moe_m), TrackingConfig())

    def see(
        self,
        meshes: list[SceneMesh],
        rng: np.random.Generator,
        T_base_moe: np.ndarray | None = None,
    ) -> SeenMarkers:
        """Render `meshes` (base frame; MOE frame when `T_base_moe` is None) with camera noise
        from `rng`, detect and track the markers."""
        T_true = self.T_moe_cam_true
        T_world_cam = T_true if T_base_moe is None else T_base_moe @ T_true
        color, depth_m = render(self.camera, T_world_cam, meshes, rng)
        start = time.process_time()
        markers = self.tracker.update(detect_markers(color, depth_m, self.K, KeypointConfig()))
        seconds = time.process_time() - start
        return SeenMarkers(
            poses.apply(self.T_moe_cam, markers.positions_cam_m), markers.visible, seconds
        )
