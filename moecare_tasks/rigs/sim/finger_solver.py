"""The simulated rig's fingers solved against the subject at each control step: the free
shape reused while nothing is near, warm starts predicted from the last two steps in contact,
friction anchors moved with the subject, and a failed step solved again in smaller steps."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from moecare_tasks.moe.distance_bounds import VertexGroups
from moecare_tasks.moe.moe_model import ContactSpec, MoeModel, SolveResult
from perception import poses

GRAVITY_BASE_M_S2 = np.array([0.0, 0.0, -9.81])
FREE_CLEARANCE_M = 0.003
"""The free finger shape is reused while every vertex is this far outside the subject's layer."""
EXACT_BEYOND_LAYER_M = 0.01
"""The fingers' distances to the subject are exact up to this far outside its layer, lower
bounds beyond (`ContactSpec.exact_distance_m`): the rig's uses of them (contact labels, the
free shape's clearance, the hair's catch, the sleeve's clearance while it is pulled) look
nearer, m."""
GRAVITY_STEP_M_S2 = 0.2
"""Gravity in the MOE frame is rounded to this step per axis before the fingers are solved, so
the free shape is solved again only when the wrist has turned by about a degree, not at every
step of a turn (gravity sags the free fingers by tenths of a millimetre: the rounding, at most
1% of it per axis, moves them by microns), m/s^2."""
CONTINUATION_STEPS = (2, 4, 8)
"""A solve that fails to converge is tried again in this many pose steps from the last
converged pose, in turn (each from the furthest pose the one before reached)."""


class FingerSolver:
    """Both fingers' equilibrium at each control step, against the subject when it is within
    reach (the state between steps is this object's: warm start, free shape, anchors).

    Args:
        model: the simulated MOE (as varied from its template).
        subject: the built subject (`sim.subjects.build_subject`).
        friction_coefficient: Coulomb friction between the fingers and the subject.
        tendon_zero_m: the servos' zero offset from the model's tendon zero (4,), m.
        contact_margin_m: no contact solve while the subject is this much farther than the
            fingers can reach, m.
        predict: start a contact step that follows another from the last two steps' shapes
            (`MoeModel.solve`'s warm_before); else from the last step's.

    Attributes:
        last_solve: convergence figures of the latest solve (iterations, residual_n,
            converged, max_penetration_m, in_contact_range).
        cpu_time_s: CPU time of a process of its own, s (none here: its time is the
            caller's).
    """

    cpu_time_s = 0.0

    @property
    def helper_cpu_s(self) -> float:
        """CPU time of the model's press executor (another process) as of its last answer,
        s; 0 without one."""
        executor = self._model.press_executor
        return 0.0 if executor is None else executor.cpu_time_s

    def __init__(
        self,
        model: MoeModel,
        subject,
        friction_coefficient: float,
        tendon_zero_m: np.ndarray,
        contact_margin_m: float,
        predict: bool = True,
    ) -> None:
        self._model, self._subject = model, subject
        self._predict = predict
        self._friction = friction_coefficient
        self._tendon_zero_m = np.asarray(tendon_zero_m, dtype=float)
        self._margin_m = contact_margin_m
        self._exact_m = subject.layer_thickness_m + EXACT_BEYOND_LAYER_M
        self._clear_m = subject.layer_thickness_m + FREE_CLEARANCE_M
        self._reach_m = float(np.linalg.norm(model.rest_surface_m, axis=1).max())
        self._subject_centre, self._subject_radius = _bounding_sphere(subject)
        self._warm = None
        self._warm_T_base_moe: np.ndarray | None = None
        self._warm_before = None  # the converged contact state one solve before `_warm`
        self._free_result: tuple[tuple, SolveResult, VertexGroups] | None = None
        self._asked: tuple[np.ndarray, np.ndarray] | None = None
        self.last_solve: dict[str, float | bool] = {}

    def start(self, T_base_moe: np.ndarray, tendon_m: np.ndarray) -> None:
        """Ask for the fingers at MOE pose `T_base_moe` (base frame) and servo tendon
        displacements `tendon_m` (4,), m; `result()` gives them (here, solved then)."""
        self._asked = (np.array(T_base_moe, dtype=float), np.array(tendon_m, dtype=float))

    def result(self) -> SolveResult:
        """The fingers last asked for by `start()`."""
        if self._asked is None:
            raise RuntimeError("result() without start()")
        (T_base_moe, tendon_m), self._asked = self._asked, None
        return self.solve(T_base_moe, tendon_m)

    def close(self) -> None:
        """Nothing to release here (a `SolverProcess` ends its process)."""

    def solve(self, T_base_moe: np.ndarray, tendon_m: np.ndarray) -> SolveResult:
        """The fingers at MOE pose `T_base_moe` and servo tendon displacements `tendon_m`."""
        T_moe_base = poses.invert(T_base_moe)
        gravity_moe = T_moe_base[:3, :3] @ GRAVITY_BASE_M_S2
        gravity_moe = GRAVITY_STEP_M_S2 * np.round(gravity_moe / GRAVITY_STEP_M_S2)
        centre_moe = T_moe_base[:3, :3] @ self._subject_centre + T_moe_base[:3, 3]
        contact = None
        if np.linalg.norm(centre_moe) < self._subject_radius + self._reach_m + self._margin_m:
            contact = self._contact_at(T_base_moe)
        key = (tuple(tendon_m), tuple(gravity_moe))
        reuse = self._free_result if self._free_result and self._free_result[0] == key else None
        if reuse is not None:  # the free shape for these tendons: reuse it while untouched
            free, groups = reuse[1], reuse[2]
            distance = None
            if contact is not None:
                distance = groups.distances(contact.sdf, free.surface_m, self._exact_m)
            if distance is None or distance.min() > self._clear_m:
                # The next contact starts from the free shape, not from the last press's.
                # Its distances are exact where a vertex may be near (`VertexGroups`).
                self._warm, self._warm_T_base_moe, self._warm_before = free.state, None, None
                return (
                    free
                    if distance is None
                    else dataclasses.replace(free, surface_distance_m=distance)
                )
        result = self._model.solve(
            tendon_m + self._tendon_zero_m,
            contact=contact,
            warm=self._warm,
            gravity_m_s2=gravity_moe,
            object_motion=_subject_motion(self._warm_T_base_moe, T_base_moe),
            warm_before=self._warm_before if contact is not None and self._predict else None,
        )
        if not result.converged and contact is not None and self._warm_T_base_moe is not None:
            result = self._solve_by_continuation(T_base_moe, tendon_m, gravity_moe) or result
        untouched = contact is None or (result.surface_distance_m.min() > self._clear_m)
        if untouched:
            self._free_result = (key, result, VertexGroups(result.surface_m))
        if result.converged:
            # Two steps in contact in a row predict the next one's start (`MoeModel.solve`).
            in_contact = result.state.contact_points_m is not None
            steady = in_contact and self._warm_T_base_moe is not None
            steady = steady and self._warm.contact_points_m is not None
            self._warm_before = self._warm if steady else None
            self._warm, self._warm_T_base_moe = result.state, T_base_moe.copy()
        else:
            self._warm_before = None
        self.last_solve = {
            "converged": result.converged,
            "iterations": result.iterations,
            "residual_n": result.residual_n,
            "max_penetration_m": result.max_penetration_m,
            "in_contact_range": contact is not None,
        }
        return result

    def _contact_at(self, T_base_moe: np.ndarray) -> ContactSpec:
        """The subject (its field and compliant layer) as the fingers see it from this pose."""
        subject = self._subject
        sdf = subject.sdf.moved(poses.compose(poses.invert(T_base_moe), subject.T_base_subject))
        return ContactSpec(
            sdf,
            layer_thickness_m=subject.layer_thickness_m,
            friction_coefficient=self._friction,
            exact_distance_m=self._exact_m,
        )

    def _solve_by_continuation(
        self, T_base_moe: np.ndarray, tendon_m: np.ndarray, gravity_moe: np.ndarray
    ) -> SolveResult | None:
        """Solve again in smaller pose steps from the last converged pose (a step that is too
        large for Newton's method from the last shape, e.g. a finger caught on an edge);
        None if that fails too. Without it the unconverged shape's penalty forces (tens of
        newtons in the arm bench) reached the sensors. Each finer attempt goes on from the
        furthest pose a coarser one reached, and a failed continuation leaves that pose and
        its shape as the next solve's start (a converged shape on the way, nearer than the
        last step's), so a stuck finger does not solve the same steps again at every step."""
        start = self._warm_T_base_moe
        rotations = Slerp([0.0, 1.0], Rotation.from_matrix([start[:3, :3], T_base_moe[:3, :3]]))
        warm, T_warm, reached = self._warm, start, 0.0
        for n_steps in CONTINUATION_STEPS:
            for fraction in np.arange(1, n_steps + 1) / n_steps:
                if fraction <= reached + 1e-12:
                    continue
                T = np.eye(4)
                T[:3, :3] = rotations([fraction]).as_matrix()[0]
                T[:3, 3] = start[:3, 3] + fraction * (T_base_moe[:3, 3] - start[:3, 3])
                result = self._model.solve(
                    tendon_m + self._tendon_zero_m,
                    contact=self._contact_at(T),
                    warm=warm,
                    gravity_m_s2=gravity_moe,
                    object_motion=_subject_motion(T_warm, T),
                )
                if not result.converged:
                    break
                warm, T_warm, reached = result.state, T, fraction
            if reached >= 1.0:
                return result
        self._warm, self._warm_T_base_moe, self._warm_before = warm, T_warm.copy(), None
        return None


def _subject_motion(T_from: np.ndarray | None, T_to: np.ndarray) -> np.ndarray | None:
    """The subject's motion in the MOE frame when the MOE moves from pose T_from to T_to
    (base frame): the friction anchors of a solve at T_from, seen from T_to."""
    return None if T_from is None else poses.compose(poses.invert(T_to), T_from)


def _bounding_sphere(subject) -> tuple[np.ndarray, float]:
    """Centre (base frame) and radius (m) of a sphere around the subject's bald surface."""
    v = subject.ground_truth.surface.vertices
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    radius = float(np.linalg.norm(v - centre, axis=1).max()) + subject.layer_thickness_m
    T = subject.T_base_subject
    return T[:3, :3] @ centre + T[:3, 3], radius
