"""Distances exact only near the subject: most vertices' distances are bounded by their
group's centre, the decisions are those of the exact distances, and a solve with them gives
the fingers and forces of one with every distance exact."""

from __future__ import annotations

import numpy as np

from moecare_tasks.moe.distance_bounds import VertexGroups
from moecare_tasks.moe.moe_model import ContactSpec, MoeModel
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.sim import shapes
from moecare_tasks.sim.settings import SubjectConfig
from moecare_tasks.sim.subjects import build_subject
from tests.test_sim_camera import scalp_pose


def test_bounded_distances_decide_as_the_exact_ones():
    model = MoeModel(MoeParams())
    surface = model.solve(np.zeros(4)).surface_m
    subject = build_subject(SubjectConfig(hair_thickness_m=0.0))
    groups = VertexGroups(surface)
    assert len(groups.radii_m) < len(surface) / 4
    T_subject_moe = scalp_pose(subject)  # fingertips 1 mm above the scalp
    clear_m, bounded_any = 0.006, False
    for lift_m in (0.0, 0.002, 0.005, 0.01, 0.03, 0.08):
        T = T_subject_moe.copy()
        T[:3, 3] += lift_m * np.array([0.0, 0.0, 1.0])
        sdf = subject.sdf.moved(np.linalg.inv(T))
        assert sdf.exact_outside
        exact = sdf(surface)[0]
        bound = groups.distances(sdf, surface, clear_m)
        assert np.all(bound <= exact + 1e-9)
        near = exact <= clear_m
        assert np.array_equal(bound[near], exact[near])
        assert (bound.min() > clear_m) == (exact.min() > clear_m)
        if exact.min() <= clear_m:
            assert bound.min() == exact.min()
        bounded_any |= bool(np.any(bound != exact))
    assert bounded_any  # the bound spared some queries


def test_distances_without_an_exact_field_are_exact():
    field = shapes.Ellipsoid(radii_m=(0.1, 0.05, 0.03))
    assert not field.exact_outside and not shapes.Union([field, shapes.Sphere()]).exact_outside
    points = np.random.default_rng(0).uniform(-0.2, 0.2, (500, 3))
    groups = VertexGroups(points)
    assert np.array_equal(groups.distances(field, points, 0.005), field(points)[0])
    assert np.array_equal(VertexGroups.distances_of(field, points, 0.005), field(points)[0])


def test_a_press_with_far_distances_bounded_is_the_exact_press():
    """Pressing into the hair and sliding on: the fingers, forces and labels of a solve whose
    far distances are bounded are those of the exact solve, and its distances are exact
    near the subject and lower bounds of the exact ones elsewhere."""
    model = MoeModel(MoeParams())
    subject = build_subject(SubjectConfig())
    h = subject.layer_thickness_m
    T_subject_moe = scalp_pose(subject)
    T_subject_moe[:3, 3] -= [0.0, 0.0, 0.003]  # fingertips 3 mm into the hair
    slide = np.eye(4)
    slide[:3, 3] = [0.002, 0.0, 0.0]
    results = {}
    for exact_m in (np.inf, h + 0.01):
        warm, T_before, solved = None, None, []
        for T in (T_subject_moe, slide @ T_subject_moe, slide @ slide @ T_subject_moe):
            sdf = subject.sdf.moved(np.linalg.inv(T))
            contact = ContactSpec(
                sdf, layer_thickness_m=h, friction_coefficient=0.3, exact_distance_m=exact_m
            )
            motion = None if T_before is None else np.linalg.inv(T) @ T_before
            result = model.solve(np.zeros(4), contact, warm, object_motion=motion)
            warm, T_before = result.state, T
            solved.append((result, sdf))
        results[exact_m] = solved
    bounded_any = False
    for (exact, _), (bounded, sdf) in zip(results[np.inf], results[h + 0.01], strict=True):
        assert exact.converged and np.any(exact.contact_label)
        assert np.array_equal(bounded.surface_m, exact.surface_m)
        assert np.array_equal(bounded.contact_force_n, exact.contact_force_n)
        assert np.array_equal(bounded.contact_label, exact.contact_label)
        assert np.array_equal(exact.surface_distance_m, sdf(exact.surface_m)[0])
        near = exact.surface_distance_m <= h + 0.01
        assert np.array_equal(bounded.surface_distance_m[near], exact.surface_distance_m[near])
        assert np.all(bounded.surface_distance_m[~near] > h + 0.01)
        assert np.all(bounded.surface_distance_m <= exact.surface_distance_m)
        bounded_any |= bool(np.any(bounded.surface_distance_m != exact.surface_distance_m))
    assert bounded_any
