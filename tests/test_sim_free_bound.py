"""The rig's check that the free finger shape is still clear of the subject bounds most
vertices' distances by their group's centre and gives the decisions the exact distances give."""

from __future__ import annotations

import numpy as np

from moecare_tasks.moe.moe_model import MoeModel, MoeParams
from moecare_tasks.rigs.sim.finger_solver import FREE_CELL_M, _VertexGroups
from moecare_tasks.sim import shapes
from moecare_tasks.sim.settings import SubjectConfig
from moecare_tasks.sim.subjects import build_subject
from tests.test_sim_camera import scalp_pose


def test_bounded_distances_decide_as_the_exact_ones():
    model = MoeModel(MoeParams())
    surface = model.solve(np.zeros(4)).surface_m
    subject = build_subject(SubjectConfig(hair_thickness_m=0.0))
    groups = _VertexGroups(surface, FREE_CELL_M)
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
    groups = _VertexGroups(points, FREE_CELL_M)
    assert np.array_equal(groups.distances(field, points, 0.005), field(points)[0])
