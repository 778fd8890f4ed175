"""What describes a subject: its pose, its shape settings and config (`SubjectConfig`), the
built subject (`Subject`: contact, appearance) and what only evaluation reads (`GroundTruth`,
with the true contacts and the fingers' true state per step). `sim.subjects` builds them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from moecare_tasks.sim import shapes
from moecare_tasks.sim.camera import HairStrands, SceneMesh
from perception import poses

if TYPE_CHECKING:
    pass


@dataclass(frozen=True)
class ContactRecord:
    """The true contact at one control step: contacting fine-surface vertices (base frame, m)
    and the true contact force on the tool (base frame, N), all of it (friction, the hair's
    tangles) and its normal part (friction and tangles left out; None where not known)."""

    stamp_s: float
    points_base_m: np.ndarray
    force_n: np.ndarray
    normal_force_n: np.ndarray | None = None


@dataclass(frozen=True)
class ToolTruth:
    """The fingers as simulated at the latest control step: both fingertips (base frame, m)
    and the true contact force on the tool (base frame, N; zero out of contact), all of it and
    its normal part (as in ContactRecord)."""

    stamp_s: float
    fingertips_base_m: np.ndarray
    force_n: np.ndarray
    normal_force_n: np.ndarray | None = None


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

    def record(
        self,
        stamp_s: float,
        points_base_m: np.ndarray,
        force_n: np.ndarray,
        normal_force_n: np.ndarray | None = None,
    ) -> None:
        """Append the true contact of one step (its force and the force's normal part)."""
        normal = None if normal_force_n is None else normal_force_n.copy()
        self.contacts.append(ContactRecord(stamp_s, points_base_m.copy(), force_n.copy(), normal))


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
