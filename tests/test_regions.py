"""Probing a region: named parts of the head and arm priors, spheres, and a tree that keeps
its probes on the forehead."""

from __future__ import annotations

import numpy as np
import pytest

from moecare_tasks import testing
from moecare_tasks.perception_setup import task_prior
from perception.priors import SpherePrior
from perception.regions import HEAD_REGIONS, SphereRegion, region_mask
from perception.surface_service import SurfaceService, SurfaceServiceConfig

moecare_session = testing.moecare_session


def test_head_regions_are_where_their_names_say_on_the_fsaverage_head():
    prior = task_prior("haircare")
    points = np.asarray(prior.vertices_m)
    lo, hi = prior.bounds_m()
    middle = 0.5 * (lo + hi)
    masks = {name: region_mask(name, points, prior) for name in HEAD_REGIONS}
    for name, mask in masks.items():
        assert mask.sum() >= 20, name
    assert points[masks["forehead"], 0].min() > middle[0]  # in front
    assert points[masks["crown"], 2].min() > points[:, 2].max() - 0.06  # on top
    assert points[masks["nape"], 0].max() < middle[0] and points[masks["nape"], 2].max() < middle[2]
    left = points[masks["temples"], 1] > middle[1]
    assert 0 < left.sum() < len(left)  # both sides
    assert not (masks["forehead"] & masks["nape"]).any()


def test_arm_regions_follow_the_arm_axis():
    prior = task_prior("dressing")
    shoulder, elbow, wrist = prior.axis_m
    on_axis = np.array([shoulder + 0.5 * (elbow - shoulder), elbow, elbow + 0.95 * (wrist - elbow)])
    surface = on_axis + np.array([0.0, 0.0, 0.04])
    expected = {"upper_arm": [1, 0, 0], "elbow": [0, 1, 0], "wrist": [0, 0, 1]}
    for name, mask in expected.items():
        assert region_mask(name, surface, prior).tolist() == [bool(m) for m in mask], name
    # The arm's span: not the prior's rounded ends past the shoulder and the wrist.
    ends = np.array([shoulder - 0.03 * (elbow - shoulder), wrist + 0.1 * (wrist - elbow)])
    span = region_mask("arm", np.concatenate([surface, ends]), prior)
    assert span.tolist() == [True, True, True, False, False]
    with pytest.raises(ValueError, match="no arm axis"):
        region_mask("forearm", surface, task_prior("haircare"))
    with pytest.raises(ValueError, match="unknown region 'chin'"):
        region_mask("chin", surface, prior)


def test_a_sphere_region_and_the_service_maps_base_points_into_the_subject_frame():
    T_base_subject = np.eye(4)
    T_base_subject[:3, 3] = [0.5, 0.0, 0.2]
    service = SurfaceService(
        SurfaceServiceConfig(candidate_spacing_m=0.02, register_from_probes=99),
        SpherePrior((0.0, 0.0, 0.0), 0.09),
        T_base_subject,
        lambda p: np.ones(len(p), dtype=bool),
    )
    points = np.array([[0.572, 0.0, 0.254], [0.5, 0.0, 0.29], [0.41, 0.0, 0.2]])
    assert service.region_mask(points, "forehead").tolist() == [True, False, False]
    assert service.region_mask(points, "crown").tolist() == [False, True, False]
    assert service.region_mask(points[0], "forehead").tolist() == [True]  # one point, as (3,)
    sphere = SphereRegion((-0.09, 0.0, 0.0), 0.02)
    assert service.region_mask(points, sphere).tolist() == [False, False, True]
    with pytest.raises(ValueError):
        SphereRegion((0.0, 0.0, 0.0), 0.0)


def test_the_forehead_tree_probes_only_the_forehead(moecare_session):
    session = moecare_session("forehead")
    assert session.run() == "success"
    probes = session.metrics["probes"]
    assert len(probes) == 3 and all(p["ok"] for p in probes)
    center = np.array([0.5, 0.0, 0.2])  # the mock rig's sphere (configs/mock.yaml)
    directions = np.array([p["target_m"] for p in probes]) - center
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    assert (directions[:, 0] >= 0.5).all() and (directions[:, 2] >= 0.25).all()


def test_a_region_with_no_candidate_fails_the_probe_with_its_name(moecare_session, tmp_path):
    tree = tmp_path / "nape.yaml"
    tree.write_text(
        "tree: nape\nroot:\n  skill: select_probe\n  with: {region: nape}\n", encoding="utf-8"
    )
    session = moecare_session(str(tree))
    assert session.run() == "failure"  # the mock candidates cover the upper half only
    assert "in region nape" in session.metrics["message"]


@pytest.mark.parametrize("strategy", ["variance", "fixed"])
def test_the_surface_service_selects_in_the_region_before_its_checks_budget(strategy):
    from perception.probe_selection import ProbeSelectionConfig

    config = SurfaceServiceConfig(
        candidate_spacing_m=0.02,
        register_from_probes=99,
        selection=ProbeSelectionConfig(strategy=strategy, max_allowed_checks=1),
    )
    service = SurfaceService(
        config, SpherePrior((0.0, 0.0, 0.0), 0.09), np.eye(4), lambda p: np.ones(len(p), bool)
    )
    target = service.select_probe(np.zeros(3), lambda p, n: True, "forehead")
    direction = target.point_base_m / np.linalg.norm(target.point_base_m)
    assert direction[0] >= 0.5 and direction[2] >= 0.25
    # what lies outside the region stays for later probes (the fixed plan keeps it)
    assert service.select_probe(np.zeros(3), lambda p, n: True) is not None
