"""A simulated MOE that differs from its template, as a moulded one does: seeded, off by default.

Perception fits the nominal template (the finger model's rest shape, its marker vertices, the
camera where the drawing puts it); a varied simulator builds, renders and drives a MOE whose
fingers, markers, tendon zero, camera mount, marker colour, light and depth sensor each differ
from it by a random amount within the configured magnitude. Each factor has its own random
stream (the seed and the factor's index), so a factor drawn alone (`factor`) takes the value it
takes among all of them. The two fingers share one size and stiffness draw: the finger model
builds both from one mesh.

Every draw is uniform within +-magnitude, per axis where a quantity has axes.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from moecare_tasks.moe.markers import MarkerPoints
from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.sim.settings import FACTORS, CameraConfig, VariationConfig


@dataclass(frozen=True)
class Variation:
    """One drawn variation (identity values where a factor is not drawn).

    Attributes:
        length_scale, width_scale, youngs_scale: the fingers' size and stiffness over the
            template's.
        marker_offsets_m: (M, 2) each marker's offset across (MOE x) and along (MOE z) the
            finger face, m; None: on the template's marker vertices.
        tendon_zero_m: (4,) what the tendons really are when the servos read zero, m.
        mount_translation_m, mount_rotvec_rad: (3,) the camera's true pose on the MOE is the
            template's composed with this motion (in the camera frame).
        hue_deg: marker hue shift, deg; brightness: light gain; depth_noise_gain: depth noise
            gain; depth_holes_per_m2: depth holes, see VariationConfig.
    """

    length_scale: float = 1.0
    width_scale: float = 1.0
    youngs_scale: float = 1.0
    marker_offsets_m: np.ndarray | None = None
    tendon_zero_m: np.ndarray = field(default_factory=lambda: np.zeros(4))
    mount_translation_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mount_rotvec_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hue_deg: float = 0.0
    brightness: float = 1.0
    depth_noise_gain: float = 1.0
    depth_holes_per_m2: float = 0.0

    def moe_params(self, params: MoeParams) -> MoeParams:
        """The fingers as moulded: lengths (and the tendon anchors) and widths (and the tendon
        channels) scaled, the silicone's modulus scaled."""
        f = params.finger
        finger = replace(
            f,
            length_m=f.length_m * self.length_scale,
            tendon_anchor_m=f.tendon_anchor_m * self.length_scale,
            width_m=f.width_m * self.width_scale,
            tendon_offset_m=f.tendon_offset_m * self.width_scale,
            youngs_modulus_pa=f.youngs_modulus_pa * self.youngs_scale,
        )
        return replace(params, finger=finger)

    def mount(self) -> np.ndarray:
        """4x4 motion of the camera from its template pose (camera frame)."""
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(self.mount_rotvec_rad).as_matrix()
        T[:3, 3] = self.mount_translation_m
        return T

    def T_moe_cam(self, camera: CameraConfig) -> np.ndarray:
        """The camera's true pose on the MOE."""
        return camera.T_moe_cam() @ self.mount()

    def camera(self, camera: CameraConfig) -> CameraConfig:
        """The camera model with the markers' colour, the light and the depth sensor varied."""
        h, light, s = colorsys.rgb_to_hls(*camera.marker_rgb)
        rgb = colorsys.hls_to_rgb((h + self.hue_deg / 360.0) % 1.0, light, s)
        return replace(
            camera,
            marker_rgb=tuple(float(c) for c in rgb),
            light_gain=camera.light_gain * self.brightness,
            subpixel_rms_px=camera.subpixel_rms_px * self.depth_noise_gain,
            depth_holes_per_m2=camera.depth_holes_per_m2 + self.depth_holes_per_m2,
        )

    def marker_points(self, model: MoeModel) -> MarkerPoints:
        """The markers where they sit on `model`'s fingers (rest shape): the marker vertices
        moved by the offsets across and along the face, then onto the surface."""
        ids = model.marker_vertex_ids
        if self.marker_offsets_m is None:
            return MarkerPoints.on_vertices(ids)
        rest = model.rest_surface_m
        moved = rest[ids].copy()
        moved[:, 0] += self.marker_offsets_m[:, 0]
        moved[:, 2] += self.marker_offsets_m[:, 1]
        return MarkerPoints.nearest(rest, model.surface_faces, moved)


def draw_variation(config: VariationConfig, n_markers: int) -> Variation | None:
    """The variation of `config` for a MOE with `n_markers` markers in all; None when off."""
    if config.seed is None:
        return None
    if config.factor is not None and config.factor not in FACTORS:
        raise ValueError(f"unknown variation factor {config.factor!r}; valid: {', '.join(FACTORS)}")
    drawn: dict = {}
    for index, name in enumerate(FACTORS):
        if config.factor is not None and name != config.factor:
            continue
        rng = np.random.default_rng([config.seed, index])

        def pm(scale: float, size=None, rng=rng):
            return rng.uniform(-scale, scale, size)

        if name == "size":
            drawn["length_scale"] = 1.0 + pm(config.length_frac)
            drawn["width_scale"] = 1.0 + pm(config.width_frac)
        elif name == "stiffness":
            drawn["youngs_scale"] = 1.0 + pm(config.youngs_modulus_frac)
        elif name == "markers":
            drawn["marker_offsets_m"] = pm(config.marker_m, (n_markers, 2))
        elif name == "tendon_zero":
            drawn["tendon_zero_m"] = pm(config.tendon_zero_m, 4)
        elif name == "mount":
            drawn["mount_translation_m"] = pm(config.mount_m, 3)
            drawn["mount_rotvec_rad"] = pm(config.mount_rad, 3)
        elif name == "hue":
            drawn["hue_deg"] = pm(config.hue_deg)
        elif name == "brightness":
            drawn["brightness"] = 1.0 + pm(config.brightness_frac)
        else:
            drawn["depth_noise_gain"] = rng.uniform(1.0, config.depth_noise_gain)
            drawn["depth_holes_per_m2"] = rng.uniform(0.0, config.depth_holes_per_m2)
    return Variation(**{k: float(v) if np.ndim(v) == 0 else v for k, v in drawn.items()})
