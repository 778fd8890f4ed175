"""Build the MOE-Care perception service from the config: the finger template and free
shapes from the finger model, the camera mount, the task prior and region."""

from __future__ import annotations

import dataclasses
from functools import lru_cache

import numpy as np

from moecare_tasks.canonical_head import canonical_head_subject_frame, head_hair_weight
from moecare_tasks.config import AppConfig
from moecare_tasks.contact_offset_file import load_contact_offset, resolve
from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.template_calibration import (
    MarkerFrames,
    TemplateCalibration,
    calibrated_surface,
    load_template_calibration,
)
from perception import poses, task_priors
from perception.contact_model import ContactEstimator
from perception.pipeline import FingerTemplate, MoeCarePipeline
from perception.priors import SdfPrior
from perception.surface_service import SurfaceService, SurfaceServiceConfig
from perception.tip_contact import TipContactEstimator

BASE_ANCHOR_M = 1e-6
"""Template vertices at or below this height (MOE z) are clamped to the wrist, m."""


class FreeShapes:
    """Contact-free finger surfaces per tendon state and gravity (MOE frame), from the finger
    model; cached on a grid of `resolution_m` of tendon and `gravity_step_m_s2` of gravity
    (0.2 m/s^2 is about 1.2 degrees of wrist tilt). With a template calibration's
    `marker_offsets_m`, each marker vertex sits on its calibrated marker; with its
    `tendon_zero_m`, the tendons are the servos' reading plus it."""

    def __init__(
        self,
        model: MoeModel,
        resolution_m: float = 1e-5,
        gravity_step_m_s2: float = 0.2,
        marker_offsets_m: np.ndarray | None = None,
        tendon_zero_m: np.ndarray | None = None,
    ):
        self.model = model
        self.tendon_zero_m = np.zeros(4) if tendon_zero_m is None else np.asarray(tendon_zero_m)
        self.resolution_m = resolution_m
        self.gravity_step = gravity_step_m_s2
        self.marker_offsets_m = marker_offsets_m
        self._frames = _marker_frames(model) if marker_offsets_m is not None else None
        self._solve = lru_cache(maxsize=256)(self._free)

    def _free(self, tendon_key: tuple[int, ...], gravity_key: tuple[int, ...]) -> np.ndarray:
        displacement = np.asarray(tendon_key, float) * self.resolution_m + self.tendon_zero_m
        gravity = np.asarray(gravity_key, float) * self.gravity_step
        surface = self.model.solve(displacement, gravity_m_s2=gravity).surface_m
        if self._frames is None:
            return surface
        return calibrated_surface(self._frames, surface, self.marker_offsets_m)

    def __call__(
        self, tendon_displacement_m: np.ndarray, gravity_moe_m_s2: np.ndarray
    ) -> np.ndarray:
        tendon = np.round(np.asarray(tendon_displacement_m) / self.resolution_m)
        gravity = np.round(np.asarray(gravity_moe_m_s2) / self.gravity_step)
        return self._solve(tuple(int(v) for v in tendon), tuple(int(v) for v in gravity))


class TaskRegion:
    """The task region, following the prior as it is registered to the contacts.

    haircare: the scalp where hair grows (above the ears and the nape); dressing: the arm
    from the shoulder to the wrist, not the arm prior's rounded ends (perception.regions).
    """

    def __init__(self, task: str):
        self.task = task
        self.service: SurfaceService | None = None

    def __call__(self, points_base_m: np.ndarray) -> np.ndarray:
        points = np.asarray(points_base_m, float).reshape(-1, 3)
        if self.task == "dressing":
            return self.service.region_mask(points, "arm")
        local = poses.apply(poses.invert(self.service.T_base_prior), points)
        return head_hair_weight(local) > 0.5


def task_prior(task: str) -> SdfPrior:
    """The canonical prior of a task in the subject frame: the fsaverage head, or a nominal
    adult arm (perception.task_priors)."""
    head = canonical_head_subject_frame() if task == "haircare" else None
    return task_priors.task_prior(task, head)


def camera_on_moe(config: AppConfig) -> np.ndarray:
    """T_moe_cam: the wrist camera's pose in the MOE frame for the configured rig."""
    if config.rig.backend == "real":
        T_tcp_cam = config.rig.real.camera.T_tcp_cam()
        return np.linalg.inv(config.rig.mount.T_tcp_moe) @ T_tcp_cam
    return config.sim.camera.T_moe_cam()


def surface_settings(config: AppConfig) -> SurfaceServiceConfig:
    """The surface model's settings, with the contact offset of the calibration file
    `perception.contact_offset` names, if any (InputError when it does not fit the config)."""
    settings = config.perception.surface
    if config.perception.contact_offset is None:
        return settings
    offset = load_contact_offset(config.perception.contact_offset, config)
    return dataclasses.replace(settings, contact_offset_m=offset)


def make_surface_service(
    config: AppConfig, surface: SurfaceServiceConfig | None = None
) -> SurfaceService:
    """The task's surface model: its prior placed at the subject's nominal pose, its region
    following the registered prior; `surface` replaces the configured settings (default:
    `surface_settings`)."""
    task = config.perception.task
    region = TaskRegion(task)
    service = SurfaceService(
        surface or surface_settings(config),
        task_prior(task),
        config.subject.pose.matrix(),
        region,
    )
    region.service = service
    return service


def _marker_frames(model: MoeModel) -> MarkerFrames:
    return MarkerFrames(model.rest_surface_m, model.surface_faces, model.marker_vertex_ids)


def finger_template(
    model: MoeModel, T_moe_cam: np.ndarray, marker_offsets_m: np.ndarray | None = None
) -> FingerTemplate:
    """What ARAP fits: the finger model's rest surface, its markers (each marker vertex moved
    onto its calibrated marker where `marker_offsets_m` is given), the vertices held at the
    base, and the camera on the MOE frame."""
    rest = model.rest_surface_m
    if marker_offsets_m is not None:
        rest = calibrated_surface(_marker_frames(model), rest, marker_offsets_m)
    return FingerTemplate(
        rest_vertices_m=rest,
        faces=model.surface_faces,
        marker_vertex_ids=model.marker_vertex_ids,
        anchor_vertex_ids=np.flatnonzero(rest[:, 2] <= BASE_ANCHOR_M),
        T_moe_cam=T_moe_cam,
    )


def template_model(
    config: AppConfig,
) -> tuple[MoeModel, np.ndarray, TemplateCalibration | None]:
    """The finger model perception fits, the camera's pose on the MOE and the calibration:
    the nominal template (calibration None), or the calibration `perception.template` names
    (InputError when it is missing, malformed or made for another template)."""
    nominal = config.moe
    if config.perception.template is None:
        return MoeModel(nominal), camera_on_moe(config), None
    calibration = load_template_calibration(resolve(config.perception.template), nominal)
    model = MoeModel(calibration.moe_params(nominal))
    return model, calibration.T_moe_cam, calibration


def make_moecare_perception(config: AppConfig) -> MoeCarePipeline:
    """The perception pipeline for the configured task and rig."""
    settings = config.perception
    model, T_moe_cam, calibration = template_model(config)
    offsets = None if calibration is None else calibration.marker_offsets_m
    zero = None if calibration is None else calibration.tendon_zero_m
    template = finger_template(model, T_moe_cam, offsets)
    surface = make_surface_service(config)
    if settings.contact == "dgcnn":
        contact = ContactEstimator(settings.contact_model).estimate_contact
    else:
        contact = TipContactEstimator(model.finger_of_vertex)
    return MoeCarePipeline(
        template,
        FreeShapes(model, marker_offsets_m=offsets, tendon_zero_m=zero),
        contact,
        surface,
        settings.keypoints,
        settings.tracking,
        settings.smoothness,
    )
