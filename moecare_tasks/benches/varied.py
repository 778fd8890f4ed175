"""A bench's MOE as simulated and as perceived: the varied MOE the simulator presses and
renders, and the template perception fits (nominal, or calibrated on the varied MOE's free
fingers through the wrist camera).

The calibration views are those `moecare calibrate template` takes on a rig (the free fingers
at each of its tendon postures under each of its wrist tilts), rendered with camera noise,
detected, identified against the nominal template's markers, with the skin's depth points
near the nominal template, and fitted by
`template_calibration.fit_template`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from moecare_tasks.moe.markers import MarkerPoints
from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.sim.camera import finger_mesh, render
from moecare_tasks.sim.settings import FACTORS, CameraConfig, VariationConfig
from moecare_tasks.sim.variation import Variation, draw_variation
from moecare_tasks.template_calibration import (
    POSTURES_M,
    TILTS_RAD,
    MarkerFrames,
    TemplateCalibration,
    TemplateView,
    calibrated_surface,
    fit_template,
    template_view,
    tilt_rotation,
)
from perception import poses
from perception.keypoints import KeypointConfig, detect_markers

GRAVITIES = tuple(
    tuple(tilt_rotation(rx, ry).T @ np.array([0.0, 0.0, 9.81])) for rx, ry in TILTS_RAD
)
"""Gravity in the MOE frame at each tilt of the calibration (hanging straight down at none)."""


@dataclass
class BenchMoe:
    """The truth side and the perception side of a bench's MOE.

    Attributes:
        truth: the finger model the simulator solves (varied).
        markers: where the markers sit on `truth`'s fingers.
        variation: the drawn variation (identity when off).
        camera: the camera model as rendered (colour, light, depth varied).
        T_moe_cam_true: where the camera really is on the MOE.
        template: the finger model perception fits.
        offsets_m: the template's marker offsets (a calibration's), None: on the vertices.
        T_moe_cam: where perception believes the camera is.
        calibration: the calibration used, None when uncalibrated.
    """

    truth: MoeModel
    markers: MarkerPoints
    variation: Variation
    camera: CameraConfig
    T_moe_cam_true: np.ndarray
    template: MoeModel
    offsets_m: np.ndarray | None
    T_moe_cam: np.ndarray
    calibration: TemplateCalibration | None = None

    def tendon_true(self, tendon_m: np.ndarray) -> np.ndarray:
        """The tendon state the fingers really have when the servos read `tendon_m`."""
        return np.asarray(tendon_m, float) + self.variation.tendon_zero_m

    def template_rest(self) -> np.ndarray:
        return self.template_surface(self.template.rest_surface_m)

    def template_surface(self, surface_m: np.ndarray) -> np.ndarray:
        """A template surface with the marker vertices on their calibrated markers."""
        if self.offsets_m is None:
            return surface_m
        frames = MarkerFrames(
            self.template.rest_surface_m,
            self.template.surface_faces,
            self.template.marker_vertex_ids,
        )
        return calibrated_surface(frames, surface_m, self.offsets_m)

    def template_free(self, tendon_m: np.ndarray, gravity_m_s2=None) -> np.ndarray:
        """The free shape perception takes for a servo reading (the calibration's tendon
        zeros added)."""
        zero = np.zeros(4) if self.calibration is None else self.calibration.tendon_zero_m
        u = np.asarray(tendon_m, float) + zero
        free = self.template.solve(u, gravity_m_s2=gravity_m_s2)
        return self.template_surface(free.surface_m)


def variation_plan(seed: int, factor: str | None) -> list[tuple[VariationConfig, bool]]:
    """A bench's (variation, calibrated) sets for a variation seed: all factors uncalibrated
    and calibrated, then each factor alone uncalibrated; with `factor`, that factor alone
    uncalibrated and calibrated."""
    if factor is not None:
        return [(VariationConfig(seed=seed, factor=factor), cal) for cal in (False, True)]
    plan = [(VariationConfig(seed=seed), cal) for cal in (False, True)]
    return plan + [(VariationConfig(seed=seed, factor=name), False) for name in FACTORS]


def bench_moe(
    params: MoeParams,
    camera: CameraConfig,
    variation: VariationConfig,
    calibrated: bool,
    seed: int = 0,
) -> BenchMoe:
    """The bench's MOE for nominal `params`: varied by `variation` (identity when its seed is
    None) and, when `calibrated`, perceived through a template calibrated on it."""
    n_markers = 2 * params.finger.n_markers
    drawn = draw_variation(variation, n_markers) or Variation()
    nominal = MoeModel(params)
    truth = MoeModel(drawn.moe_params(params)) if variation.enabled else nominal
    moe = BenchMoe(
        truth,
        drawn.marker_points(truth),
        drawn,
        drawn.camera(camera),
        drawn.T_moe_cam(camera),
        nominal,
        None,
        camera.T_moe_cam(),
    )
    if calibrated:
        calibration = _calibration(params, camera, variation, seed)
        moe.template = MoeModel(calibration.moe_params(params))
        moe.offsets_m = calibration.marker_offsets_m
        moe.T_moe_cam = calibration.T_moe_cam
        moe.calibration = calibration
    return moe


@functools.lru_cache(maxsize=4)
def _calibration(
    params: MoeParams, camera: CameraConfig, variation: VariationConfig, seed: int
) -> TemplateCalibration:
    """The template calibrated on the MOE varied by `variation` (kept for the bench's other
    rows on the same MOE)."""
    moe = bench_moe(params, camera, variation, calibrated=False)
    views = calibration_views(moe, np.random.default_rng([seed, 18]))
    return fit_template(views, params, camera.T_moe_cam())


def calibration_views(moe: BenchMoe, rng: np.random.Generator) -> list[TemplateView]:
    """The free varied fingers at each posture and gravity, through the camera: the markers
    detected and identified against the nominal template's, and the skin's depth points (see
    the module docstring)."""
    K = moe.camera.K()
    T_cam_moe_nominal = poses.invert(moe.T_moe_cam)

    def detect(frame: SimpleNamespace) -> np.ndarray:
        return detect_markers(frame.color, frame.depth_m, K, KeypointConfig())

    views = []
    for gravity in GRAVITIES:
        g = np.asarray(gravity)
        for posture in POSTURES_M:
            u = np.asarray(posture)
            surface = moe.truth.solve(moe.tendon_true(u), gravity_m_s2=g).surface_m
            mesh = finger_mesh(
                surface,
                moe.truth.surface_faces,
                moe.truth.rest_surface_m,
                moe.markers.at(moe.truth.rest_surface_m),
            )
            color, depth = render(moe.camera, moe.T_moe_cam_true, [mesh], rng)
            frame = SimpleNamespace(color=color, depth_m=depth, K=K)
            views.append(template_view(frame, detect, moe.template, T_cam_moe_nominal, u, g))
    return views


def goal_rows(rows: list[dict]) -> list[dict]:
    """The rows a bench's goals are judged on: on a varied MOE (any row with a variation
    seed), its calibrated rows with every factor together; else all of them."""
    if all(r.get("variation") is None for r in rows):
        return rows
    return [
        r
        for r in rows
        if r.get("variation") is not None and r.get("calibrated") and r.get("factor") is None
    ]


def varied_label(row: dict) -> str:
    """A row's variation as a table shows it: '—', or seed/factor ('all': every factor)."""
    if row.get("variation") is None:
        return "—"
    return f"{row['variation']}/{row.get('factor') or 'all'}"
