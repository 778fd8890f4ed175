"""What describes a subject: its pose, its shape settings and config (`SubjectConfig`), the
built subject (`Subject`: contact, appearance) and what only evaluation reads (`GroundTruth`,
with the true contacts and the fingers' true state per step). `sim.subjects` builds them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from moecare_tasks.sim import shapes
from moecare_tasks.sim.camera import HairStrands, SceneMesh
from perception import poses

if TYPE_CHECKING:
    pass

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
            no strands). Applies to heads and meshes (upward-facing part).
        n_hair_strands: loose strands arching over the hair that hide markers from the camera.
        hair_strand_radius_m: strand (clump) radius, m.
        hair_strand_length_m: range of strand lengths root to end, m.
        hair_strand_height_m: range of how far strands arch above the hair surface, m.
        hair_tip_strands: most strands caught around each finger while it is in the hair.
        hair_tip_height_m: how far above the fingertip those strands reach, m.
        friction_coefficient: Coulomb friction of the fingers on the subject's outer surface
            (hair, skin or gown; 0: frictionless). Lagged: it acts from the second control
            step of a contact on (see moe_model.ContactSpec).
        hair_rgb: hair colour, RGB in [0, 1].
        skin_rgb: skin colour, RGB in [0, 1].
        gown_thickness_m: compressed fabric layer the fingers press through, m.
        gown_gap_m: mean looseness of the gown over the skin, m.
        gown_fold_amplitude_m: amplitude of the gown's folds, m.
        gown_sleeve_end_m: the sleeve stops this far from the wrist along the forearm, m.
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
    hair_rgb: tuple[float, float, float] = (0.22, 0.14, 0.09)
    skin_rgb: tuple[float, float, float] = SKIN_RGB
    gown_thickness_m: float = 0.0015
    gown_gap_m: float = 0.008
    gown_fold_amplitude_m: float = 0.005
    gown_sleeve_end_m: float = 0.10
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


@dataclass(frozen=True)
class ContactRecord:
    """The true contact at one control step: contacting fine-surface vertices (base frame, m)
    and the true contact force on the tool (base frame, N)."""

    stamp_s: float
    points_base_m: np.ndarray
    force_n: np.ndarray


@dataclass(frozen=True)
class ToolTruth:
    """The fingers as simulated at the latest control step: both fingertips (base frame, m)
    and the true contact force on the tool (base frame, N; zero out of contact)."""

    stamp_s: float
    fingertips_base_m: np.ndarray
    force_n: np.ndarray


class GroundTruth:
    """What only evaluation may read: the bald surface, the task region and the true contacts.

    Attributes:
        kind: subject kind.
        T_base_subject: subject pose in the base frame.
        surface: bald surface in the subject frame (closed trimesh, m).
        region_mask: (V,) bool, vertices of `surface` in the task region (scalp, covered arm).
        params: the drawn shape parameters (scales, radii, angles), for reports.
        contacts: true contacts, one record per control step in contact.
        tool: the fingers at the latest control step (None before the first).
    """

    def __init__(
        self,
        kind: str,
        T_base_subject: np.ndarray,
        surface: trimesh.Trimesh,
        region_mask: np.ndarray,
        params: dict[str, float | list[float]],
    ):
        self.kind = kind
        self.T_base_subject = T_base_subject
        self.surface = surface
        self.region_mask = region_mask
        self.params = params
        self.contacts: list[ContactRecord] = []
        self.tool: ToolTruth | None = None

    def surface_base(self) -> trimesh.Trimesh:
        """The bald surface in the base frame."""
        return self.surface.copy().apply_transform(self.T_base_subject)

    def region_points_base_m(self) -> np.ndarray:
        """Task-region vertices in the base frame, (K, 3) m."""
        v = self.surface.vertices[self.region_mask]
        return poses.apply(self.T_base_subject, v)

    def record(self, stamp_s: float, points_base_m: np.ndarray, force_n: np.ndarray) -> None:
        """Append the true contact of one step."""
        self.contacts.append(ContactRecord(stamp_s, points_base_m.copy(), force_n.copy()))


@dataclass(frozen=True)
class Subject:
    """A built subject.

    Attributes:
        sdf: signed distance in the subject frame, `sdf(points (N, 3)) -> (d (N,), n (N, 3))`,
            negative inside; the bald surface (skin), not the hair or gown.
        layer_thickness_m: compliant layer over the surface (hair or compressed gown), m.
        visuals: coloured meshes for the camera, in the subject frame.
        strands: loose hair strands for the camera (subject frame), or None.
        T_base_subject: subject pose in the base frame.
        ground_truth: the bald surface and task region (for evaluation only).
        axis_m: an arm's axis (K, 3) in the subject frame, its distal end first (the wrist
            of the parametric arm), for the sleeve; None for heads.
    """

    sdf: shapes.MeshSdf | shapes.Union
    layer_thickness_m: float
    visuals: list[SceneMesh]
    T_base_subject: np.ndarray
    ground_truth: GroundTruth
    strands: HairStrands | None = None
    axis_m: np.ndarray | None = None


# ---------------------------------------------------------------------------------------------
# The canonical head
