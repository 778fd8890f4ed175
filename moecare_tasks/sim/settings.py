"""The simulator's settings: plain data types that a config declares (the wrist camera, the
wrist sensor, the gown sleeve, the MOE's variation and the subject), kept apart from the
simulator's code so that loading a config imports none of it."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

Factor = Literal[
    "size", "stiffness", "markers", "tendon_zero", "mount", "hue", "brightness", "depth"
]

FACTORS = ("size", "stiffness", "markers", "tendon_zero", "mount", "hue", "brightness", "depth")
"""The variation factors, in the order of their random streams."""


@dataclass(frozen=True)
class VariationConfig:
    """How the simulated MOE differs from its template (`sim.variation` in the config).

    Attributes:
        seed: the variation's seed; None (the default): no variation, the MOE is the template.
        factor: vary only this factor (see FACTORS); None: all of them.
        length_frac, width_frac: finger length and width, +- this fraction.
        youngs_modulus_frac: the silicone's Young's modulus, +- this fraction.
        marker_m: each marker's centre along and across the finger face from the template's
            marker vertex, +- m per direction (then on the surface).
        tendon_zero_m: each servo's zero, +- m of tendon displacement.
        mount_m, mount_rad: the camera-to-MOE mount, +- m and +- rad per axis.
        hue_deg: the markers' hue, +- deg.
        brightness_frac: the light on the scene, +- this fraction.
        depth_noise_gain: the depth noise (stereo, growing with depth squared) is multiplied by
            a gain in [1, this].
        depth_holes_per_m2: a depth pixel at depth z reads 0 with probability k z^2, k drawn in
            [0, this], 1/m^2 (5 gives up to 5 % at 10 cm).
    """

    seed: int | None = None
    factor: Factor | None = None
    length_frac: float = 0.03
    width_frac: float = 0.03
    youngs_modulus_frac: float = 0.30
    marker_m: float = 0.0007
    tendon_zero_m: float = 0.0005
    mount_m: float = 0.001
    mount_rad: float = float(np.deg2rad(0.5))
    hue_deg: float = 8.0
    brightness_frac: float = 0.30
    depth_noise_gain: float = 2.0
    depth_holes_per_m2: float = 5.0

    def __post_init__(self) -> None:
        fracs = (self.length_frac, self.width_frac, self.youngs_modulus_frac, self.brightness_frac)
        if min(fracs) < 0 or max(fracs) >= 1:
            raise ValueError("length/width/youngs_modulus/brightness fractions must be in [0, 1)")
        lengths = (self.marker_m, self.tendon_zero_m, self.mount_m, self.mount_rad, self.hue_deg)
        if min(lengths) < 0 or self.depth_holes_per_m2 < 0:
            raise ValueError("variation magnitudes must be >= 0")
        if self.depth_noise_gain < 1:
            raise ValueError("depth_noise_gain must be >= 1")

    @property
    def enabled(self) -> bool:
        return self.seed is not None


@dataclass(frozen=True)
class CameraConfig:
    """Wrist camera model (D405 defaults at 848x480).

    Attributes:
        width_px, height_px: image size, px. Changing them alone does not rescale the
            intrinsics: set fx/fy/cx/cy for the new size too (or use `resized()`). A frame costs
            about 0.3 s of CPU at 848x480 and a quarter of that at 424x240.
        fx_px, fy_px, cx_px, cy_px: pinhole intrinsics, px.
        min_range_m, max_range_m: depth outside this range reads 0, m (D405 min ~7 cm).
        baseline_m: stereo baseline, m (D405: 18 mm).
        subpixel_rms_px: disparity noise, px RMS (gives the depth noise with z^2).
        color_noise_std: colour noise, 8-bit levels (standard deviation).
        position_moe_m: optical centre in the MOE frame, m (default: behind the finger base
            plane and beside the fingers on the marker side, so every marker is >= 7 cm away).
        look_at_moe_m: point on the optical axis in the MOE frame, m (mid-finger).
        marker_radius_m: radius of the red marker discs, m.
        ambient: ambient share of the shading, 0..1 (rest is a light at the camera).
        fps: frame rate; frames are stamped at multiples of 1/fps, Hz.
        marker_rgb: the markers' colour, RGB in [0, 1].
        light_gain: the light's strength (1: nominal); scales the shaded colour.
        depth_holes_per_m2: a depth pixel at depth z reads 0 with probability min(1, this z^2)
            (0: no holes beyond the range limits), 1/m^2.
        sharp_margin_m: the simulated rig's frames are exact (the whole scene's render)
            wherever a point within this distance of a marker can appear: where perception
            looks for the markers (`KeypointConfig.roi_margin_m` around where it expects them,
            which lie within millimetres of them while it tracks them), m.
        coarse_step_px: elsewhere the static scene (subject, table, strands the fingers do not
            move) is cast on every n-th pixel of every n-th row, each cast filling its n x n
            block; noise stays per pixel (1: every pixel, the whole image exact).
    """

    width_px: int = 848
    height_px: int = 480
    fx_px: float = 430.0
    fy_px: float = 430.0
    cx_px: float = 424.0
    cy_px: float = 240.0
    min_range_m: float = 0.07
    max_range_m: float = 0.5
    baseline_m: float = 0.018
    subpixel_rms_px: float = 0.08
    color_noise_std: float = 2.0
    position_moe_m: tuple[float, float, float] = (0.0, -0.065, -0.045)
    look_at_moe_m: tuple[float, float, float] = (0.0, 0.0, 0.055)
    marker_radius_m: float = 0.0025
    ambient: float = 0.35
    fps: float = 30.0
    marker_rgb: tuple[float, float, float] = (0.85, 0.08, 0.06)
    light_gain: float = 1.0
    depth_holes_per_m2: float = 0.0
    sharp_margin_m: float = 0.016
    coarse_step_px: int = 4

    def __post_init__(self) -> None:
        if self.coarse_step_px < 1 or self.sharp_margin_m < 0:
            raise ValueError(
                f"camera coarse_step_px must be >= 1 (got {self.coarse_step_px}) and "
                f"sharp_margin_m >= 0 (got {self.sharp_margin_m})"
            )

    def K(self) -> np.ndarray:
        """3x3 pinhole intrinsics, px."""
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    def resized(self, width_px: int, height_px: int) -> CameraConfig:
        """The same camera at another resolution (intrinsics scaled with it)."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        return replace(
            self,
            width_px=width_px,
            height_px=height_px,
            fx_px=self.fx_px * sx,
            fy_px=self.fy_px * sy,
            cx_px=(self.cx_px + 0.5) * sx - 0.5,
            cy_px=(self.cy_px + 0.5) * sy - 0.5,
        )

    def T_moe_cam(self) -> np.ndarray:
        """Camera pose in the MOE frame: z towards `look_at_moe_m`, x along the MOE's +x."""
        eye = np.asarray(self.position_moe_m, float)
        z = np.asarray(self.look_at_moe_m, float) - eye
        z /= np.linalg.norm(z)
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        if np.linalg.norm(x) < 1e-6:
            raise ValueError("camera look-at direction must not be parallel to the MOE x axis")
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
        return T


@dataclass(frozen=True)
class WristSensorConfig:
    """Wrist F/T sensor error model.

    Attributes:
        preset: 'ur_builtin' (UR e-series built-in sensor: published precision about 3.5 N,
            accuracy about 4 N), 'addon' (an add-on 6-axis sensor resolving about 0.1 N), or
            'custom' (use the fields below as given). A preset overrides the fields below.
        force_noise_std_n: white force noise per axis, N (standard deviation).
        torque_noise_std_nm: white torque noise per axis, N m.
        force_bias_std_n: per-axis standard deviation of the bias drawn at start-up, N.
        torque_bias_std_nm: same for torque, N m.
        force_drift_n_per_sqrt_s: random-walk drift of force per axis, N / sqrt(s).
        torque_drift_nm_per_sqrt_s: random-walk drift of torque per axis, N m / sqrt(s).
        force_resolution_n: quantisation step of force readings, N (0 = none).
        torque_resolution_nm: quantisation step of torque readings, N m (0 = none).
    """

    preset: Literal["ur_builtin", "addon", "custom"] = "addon"
    force_noise_std_n: float = 0.03
    torque_noise_std_nm: float = 0.002
    force_bias_std_n: float = 1.0
    torque_bias_std_nm: float = 0.05
    force_drift_n_per_sqrt_s: float = 0.005
    torque_drift_nm_per_sqrt_s: float = 0.0003
    force_resolution_n: float = 0.1
    torque_resolution_nm: float = 0.005

    def resolved(self) -> WristSensorConfig:
        """This config with the preset's figures filled in."""
        if self.preset == "custom":
            return self
        figures = _PRESETS[self.preset]
        return WristSensorConfig(preset="custom", **figures)


_PRESETS: dict[str, dict[str, float]] = {
    # UR e-series built-in F/T sensor: precision ~3.5 N (taken as ~3 sigma of the noise),
    # accuracy ~4 N (bias of that order, plus slow drift).
    "ur_builtin": {
        "force_noise_std_n": 1.2,
        "torque_noise_std_nm": 0.04,
        "force_bias_std_n": 4.0,
        "torque_bias_std_nm": 0.3,
        "force_drift_n_per_sqrt_s": 0.1,
        "torque_drift_nm_per_sqrt_s": 0.005,
        "force_resolution_n": 0.1,
        "torque_resolution_nm": 0.01,
    },
    # An add-on wrist sensor (ATI/Robotiq class): ~0.1 N resolution, small drift.
    "addon": {
        "force_noise_std_n": 0.03,
        "torque_noise_std_nm": 0.002,
        "force_bias_std_n": 1.0,
        "torque_bias_std_nm": 0.05,
        "force_drift_n_per_sqrt_s": 0.005,
        "torque_drift_nm_per_sqrt_s": 0.0003,
        "force_resolution_n": 0.1,
        "torque_resolution_nm": 0.005,
    },
}


@dataclass(frozen=True)
class SleeveConfig:
    """The gown sleeve's opening on an arm subject (see the module docstring).

    Attributes:
        enabled: a sleeve is handed to the fingers on arm subjects (kind 'arm', or a mesh
            worn under a gown).
        rest_circumference_m: length of the unstretched opening, m.
        stiffness_n: tension per unit strain, N.
        max_strain: stretch beyond which the opening cannot pass and catches.
        edge_clearance_m: the held edge closer than this to the arm's outer surface catches, m.
        snag_stiffness_n_per_m: pull on a caught opening per metre pulled past the catch, N/m.
        friction_coefficient: Coulomb friction of the fabric sliding on the arm.
        release_m: a caught opening is freed once the held edge is this far back, m.
        grasp_displacement_m: the edge is held while each finger's x-pair is bent at least
            this far towards the other finger, m.
        n_rays: rays that sample the arm's cross-section.
        weight_n: weight of the garment hanging from the held edge (on the wrist sensor while
            it is held), N.
        hold_force_n: the opening's pull on the edge above which it slips out of the fingers
            (until they open again), N.
        handed_over: False: no sleeve is put between the fingers (they close on nothing).
        entry_tolerance_m: the hand enters the opening hanging from the held edge when its
            centre is at most this far to the side of the held point, m.
    """

    enabled: bool = True
    rest_circumference_m: float = 0.34
    stiffness_n: float = 6.0
    max_strain: float = 0.35
    edge_clearance_m: float = 0.004
    snag_stiffness_n_per_m: float = 300.0
    friction_coefficient: float = 0.3
    release_m: float = 0.01
    grasp_displacement_m: float = 0.0007
    n_rays: int = 24
    weight_n: float = 0.5
    hold_force_n: float = 4.0
    handed_over: bool = True
    entry_tolerance_m: float = 0.04

    def __post_init__(self) -> None:
        positive = (
            "rest_circumference_m",
            "stiffness_n",
            "max_strain",
            "snag_stiffness_n_per_m",
            "hold_force_n",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"sleeve.{name} must be > 0, got {getattr(self, name)}")
        nonnegative = (
            "edge_clearance_m",
            "friction_coefficient",
            "release_m",
            "weight_n",
            "entry_tolerance_m",
        )
        if any(getattr(self, name) < 0 for name in nonnegative):
            raise ValueError(
                "sleeve.edge_clearance_m, friction_coefficient, release_m and weight_n must be >= 0"
            )
        if self.n_rays < 8:
            raise ValueError(f"sleeve.n_rays must be >= 8, got {self.n_rays}")


SKIN_RGB = (0.86, 0.66, 0.54)


@dataclass(frozen=True)
class SubjectPose:
    """The subject frame in the robot base frame: position (m) and roll-pitch-yaw (rad,
    extrinsic x-y-z). The default puts the head centre 0.5 m in front of the base (+x), 0.165 m
    above the base plane (the table) so the neck rests on it, face turned away from the robot
    (+x), the scalp reachable from above."""

    position_m: tuple[float, float, float] = (0.5, 0.0, 0.165)
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform."""
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", self.rpy_rad).as_matrix()
        T[:3, 3] = self.position_m
        return T


@dataclass(frozen=True)
class HeadShapeConfig:
    """Random adult heads: the fsaverage scalp scaled, bumped and posed, seeded.

    Attributes:
        randomize: False gives the canonical head at the configured pose.
        scale_range: per-axis scale factors drawn in this range (covers adult head breadth
            ~14-17 cm and length ~18-22 cm against fsaverage's 16.9 x 22.1 cm).
        n_bumps: number of smooth Gaussian bumps along the surface normal.
        bump_amplitude_m: largest bump height (either sign), m.
        bump_width_m: range of the bumps' standard deviation, m.
        pose_jitter_rad: largest extra roll, pitch, yaw of the head, rad.
        pose_jitter_m: largest extra offset of the head per axis, m.
    """

    randomize: bool = True
    scale_range: tuple[float, float] = (0.88, 1.05)
    n_bumps: int = 6
    bump_amplitude_m: float = 0.004
    bump_width_m: tuple[float, float] = (0.03, 0.05)
    pose_jitter_rad: tuple[float, float, float] = (0.08, 0.08, 0.15)
    pose_jitter_m: float = 0.01


@dataclass(frozen=True)
class ArmShapeConfig:
    """Random adult arms, seeded; every field is a (low, high) range to draw from.

    Attributes:
        upper_length_m: shoulder to elbow, m.
        shoulder_radius_m, elbow_radius_m: upper-arm radius at the shoulder and elbow, m.
        forearm_length_m: elbow to wrist, m.
        wrist_radius_m: forearm radius at the wrist, m.
        elbow_flexion_rad: elbow angle (0 = straight arm), rad.
    """

    upper_length_m: tuple[float, float] = (0.28, 0.34)
    shoulder_radius_m: tuple[float, float] = (0.045, 0.058)
    elbow_radius_m: tuple[float, float] = (0.034, 0.042)
    forearm_length_m: tuple[float, float] = (0.23, 0.28)
    wrist_radius_m: tuple[float, float] = (0.024, 0.030)
    elbow_flexion_rad: tuple[float, float] = (0.0, 1.0)


@dataclass(frozen=True)
class HairTangleConfig:
    """Tangles in the hair that catch a finger combing through it (`sim/hair_strands.py`),
    seeded per head by the subject's seed.

    Attributes:
        n_tangles: tangles on the hair region (0: none).
        nape_decay_m: denser towards the nape: a tangle's chance falls e-fold per this much
            height above the region's lowest point (the nape hairline), m.
        radius_m: a fingertip within this of a tangle's centre, along the scalp, catches it, m.
        height_frac: range of a tangle's top above the bald scalp, as fractions of the hair
            thickness; a fingertip deeper than that in the hair catches it, lifted above it
            slips free.
        stiffness_n_per_m: range of the pull per metre a caught fingertip is dragged, N/m.
        strength_n: range of the pull at which a tangle gives way (combed out for good), N.
    """

    n_tangles: int = 0
    nape_decay_m: float = 0.04
    radius_m: float = 0.006
    height_frac: tuple[float, float] = (0.4, 0.8)
    stiffness_n_per_m: tuple[float, float] = (40.0, 120.0)
    strength_n: tuple[float, float] = (0.3, 1.5)

    def __post_init__(self) -> None:
        if self.n_tangles < 0:
            raise ValueError(f"subject.tangles.n_tangles must be >= 0, got {self.n_tangles}")
        if not (self.nape_decay_m > 0 and self.radius_m > 0):
            raise ValueError("subject.tangles.nape_decay_m and radius_m must be > 0")
        ranges = {
            "height_frac": (self.height_frac, 0.0, 1.0),
            "stiffness_n_per_m": (self.stiffness_n_per_m, 0.0, np.inf),
            "strength_n": (self.strength_n, 0.0, np.inf),
        }
        for name, ((low, high), least, most) in ranges.items():
            if not least < low <= high <= most:
                raise ValueError(
                    f"subject.tangles.{name} must be a range (low, high) with "
                    f"{least} < low <= high <= {most}, got {(low, high)}"
                )


@dataclass(frozen=True)
class SubjectConfig:
    """The subject in front of the robot.

    Attributes:
        kind: 'head' (a random adult head, fsaverage-based), 'arm' (an arm under a gown) or
            'mesh' (the closed mesh file `mesh`, in metres).
        cover: what covers the subject: 'hair', 'gown' or 'none'; '' takes the kind's
            default (hair for heads and meshes, gown for arms). A mesh under a gown is an
            arm in the arm frame (elbow at the origin, shoulder along -x, forearm in the x-y
            plane); a mesh under hair is a head in the head frame (x to the nose, y to the
            left ear, z up).
        seed: draws the head or arm shape, the hair strands and the gown folds.
        mesh: path of a closed PLY/OBJ/STL mesh in metres (kind 'mesh').
        pose: the subject frame in the robot base frame (see SubjectPose for the default).
        hair_thickness_m: hair layer the fingers compress (a wig's hair net ~5 mm; 0 = bald,
            no strands). Applies to heads and meshes (where the canonical head grows hair:
            `subjects.mesh_hair_weight`).
        n_hair_strands: loose strands arching over the hair that hide markers from the camera.
        hair_strand_radius_m: strand (clump) radius, m.
        hair_strand_length_m: range of strand lengths root to end, m.
        hair_strand_height_m: range of how far strands arch above the hair surface, m.
        hair_tip_strands: most strands caught around each finger while it is in the hair.
        hair_tip_height_m: how far above the fingertip those strands reach, m.
        friction_coefficient: Coulomb friction of the fingers on the subject's outer surface
            (hair, skin or gown; 0: frictionless). Lagged: it acts from the second control
            step of a contact on (see moe_model.ContactSpec).
        tangles: tangles in the hair that catch a combing finger (none by default).
        hair_rgb: hair colour, RGB in [0, 1].
        skin_rgb: skin colour, RGB in [0, 1].
        gown_thickness_m: compressed fabric layer the fingers press through, m.
        gown_gap_m: mean looseness of the gown over the skin, m.
        gown_fold_amplitude_m: amplitude of the gown's folds, m.
        gown_sleeve_end_m: the gown stops this far short of the wrist along the forearm;
            negative: it runs on this far past the wrist, drooping over the hand, m.
        gown_rgb: gown colour, RGB in [0, 1].
        head: random head shape ranges.
        arm: random arm shape ranges.
    """

    kind: Literal["head", "arm", "mesh"] = "head"
    cover: Literal["", "hair", "gown", "none"] = ""
    seed: int = 0
    mesh: str = ""
    pose: SubjectPose = field(default_factory=SubjectPose)
    hair_thickness_m: float = 0.005
    n_hair_strands: int = 300
    hair_strand_radius_m: float = 0.0004
    hair_strand_length_m: tuple[float, float] = (0.03, 0.08)
    hair_strand_height_m: tuple[float, float] = (0.003, 0.025)
    hair_tip_strands: int = 3
    hair_tip_height_m: float = 0.02
    friction_coefficient: float = 0.0
    tangles: HairTangleConfig = field(default_factory=HairTangleConfig)
    hair_rgb: tuple[float, float, float] = (0.22, 0.14, 0.09)
    skin_rgb: tuple[float, float, float] = SKIN_RGB
    gown_thickness_m: float = 0.0015
    gown_gap_m: float = 0.02
    gown_fold_amplitude_m: float = 0.01
    gown_sleeve_end_m: float = -0.08
    gown_rgb: tuple[float, float, float] = (0.55, 0.70, 0.82)
    head: HeadShapeConfig = field(default_factory=HeadShapeConfig)
    arm: ArmShapeConfig = field(default_factory=ArmShapeConfig)

    def __post_init__(self) -> None:
        if self.hair_thickness_m < 0 or self.gown_thickness_m < 0 or self.gown_gap_m < 0:
            raise ValueError("hair_thickness_m, gown_thickness_m and gown_gap_m must be >= 0")
        if self.n_hair_strands < 0:
            raise ValueError("n_hair_strands must be >= 0")
        if self.mesh and self.kind != "mesh":
            raise ValueError(
                f"mesh is set ({self.mesh}) but kind is '{self.kind}', which never reads it: "
                "set subject.kind=mesh to use the file, or drop subject.mesh"
            )
        cover = self.resolved_cover
        if (self.kind == "head" and cover == "gown") or (self.kind == "arm" and cover == "hair"):
            raise ValueError(
                f"subject.cover '{cover}' does not fit kind '{self.kind}': valid covers are "
                "hair or none for a head, gown or none for an arm, any for a mesh"
            )

    @property
    def resolved_cover(self) -> str:
        """The cover in effect: `cover`, or the kind's default (gown for arms, else hair)."""
        if self.cover:
            return self.cover
        return "gown" if self.kind == "arm" else "hair"
