"""Next-probe choice: the unobserved side, travel cost, the caller's veto."""

import numpy as np
import pytest

from perception.priors import SpherePrior
from perception.probe_selection import ProbeSelectionConfig, choose, project_to_surface
from perception.surface_service import SurfaceService, SurfaceServiceConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _service(method="gp_prior", region=lambda p: np.ones(len(p), dtype=bool), strategy="variance"):
    config = SurfaceServiceConfig(
        method=method,
        candidate_spacing_m=0.01,
        register_from_probes=99,
        selection=ProbeSelectionConfig(strategy=strategy),
    )
    return SurfaceService(config, SpherePrior((0.0, 0.0, 0.0), 0.09), np.eye(4), region)


def _probe(service, direction, rng):
    d = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    patch = d + 0.15 * rng.uniform(-1, 1, size=(80, 3))
    patch = 0.09 * patch / np.linalg.norm(patch, axis=1, keepdims=True)
    return service.update_surface(patch, -d)


@pytest.mark.parametrize("method", ["gp_prior", "gp_sphere", "sphere"])
def test_picks_the_unobserved_side(method):
    rng = np.random.default_rng(0)
    service = _service(method)
    for d in (
        [1, 0, 0],
        [1, 0.5, 0.3],
        [1, -0.5, -0.3],
        [0.7, 0.7, 0],
        [0.7, -0.7, 0],
        [0.7, 0, 0.7],
        [0.7, 0, -0.7],
    ):
        _probe(service, d, rng)
    target = service.select_probe(np.array([0.3, 0.0, 0.0]), lambda p, n: True)
    assert target is not None
    assert target.point_base_m[0] < 0.0  # the far side, although the TCP is on the near side
    if method != "sphere":
        spread = service.posterior_variance(
            np.stack([target.point_base_m, [0.09, 0, 0]]), exact=True
        )
        assert spread[0] > 10 * spread[1]  # far less known than where it was probed
    assert np.linalg.norm(target.point_base_m) == pytest.approx(0.09, abs=0.004)
    assert np.dot(target.normal_base, target.point_base_m / 0.09) > 0.95


def test_variance_drops_where_probed_and_summary_reports_region_max():
    rng = np.random.default_rng(1)
    service = _service(region=lambda p: p[:, 0] > 0.05)
    first = _probe(service, [1, 0, 0], rng)
    second = _probe(service, [1, 0.3, 0.2], rng)
    assert second.n_points == 160
    assert second.max_variance <= first.max_variance
    assert service.posterior_variance(np.array([[0.09, 0.0, 0.0]]))[0] < 0.05 * second.max_variance


def test_allowed_veto_and_region_are_honoured():
    rng = np.random.default_rng(2)
    service = _service(region=lambda p: p[:, 2] > 0.0)
    _probe(service, [0, 0, 1], rng)
    target = service.select_probe(np.zeros(3), lambda p, n: p[1] > 0.02)
    assert target.point_base_m[2] > 0.0 and target.point_base_m[1] > 0.02
    assert service.select_probe(np.zeros(3), lambda p, n: False) is None


def test_travel_cost_breaks_ties_toward_the_tcp():
    points = np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.1, 0]])
    normals = points / 0.1
    variance = np.full(3, 1e-4)
    choice = choose(
        points, normals, variance, np.ones(3, bool), np.array([0, 0.3, 0]), lambda p, n: True
    )
    assert choice.index == 2
    choice = choose(
        points,
        normals,
        np.array([1e-4, 4e-4, 1e-4]),
        np.ones(3, bool),
        np.array([0, 0.3, 0]),
        lambda p, n: True,
        ProbeSelectionConfig(travel_weight=0.01),
    )
    assert choice.index == 1  # 10 mm more spread outweighs 0.14 m more travel at 0.01


def test_projection_lands_on_the_level_set():
    sphere = SpherePrior((0.0, 0.0, 0.0), 0.09)
    seeds = np.random.default_rng(3).normal(size=(100, 3)) * 0.05
    points, normals = project_to_surface(seeds, sphere.sdf_and_gradient, iterations=3)
    assert np.abs(sphere.sdf(points)).max() < 1e-9
    assert np.allclose(normals, points / 0.09)


def test_fixed_strategy_spreads_probes_over_the_region_and_skips_refused_ones():
    service = _service(region=lambda p: p[:, 2] > 0.0, strategy="fixed")
    tcp = np.zeros(3)
    plan = [service.select_probe(tcp, lambda p, n: True) for _ in range(6)]
    points = np.array([t.point_base_m for t in plan])
    assert np.all(points[:, 2] > 0.0)
    gaps = np.linalg.norm(points[:, None] - points[None], axis=2) + np.eye(6)
    assert gaps.min() > 0.06  # six probes on a 9 cm hemisphere, well apart
    # Contacts do not change a fixed plan; a refused point is skipped, and when every point
    # is refused, nothing is offered.
    service.update_surface(points[:1], np.array([0.0, 0.0, -1.0]))
    refused = service.select_probe(tcp, lambda p, n: p[2] > 0.2)
    assert refused is None
    assert service.select_probe(tcp, lambda p, n: True) is None  # the plan is spent


def test_before_any_contact_the_nearest_candidate_wins_and_empty_probes_are_ignored():
    service = _service()
    tcp = np.array([0.0, 0.0, 0.3])
    target = service.select_probe(tcp, lambda p, n: True)
    assert target.point_base_m[2] > 0.085  # the top of the sphere, under the TCP
    summary = service.update_surface(np.zeros((0, 3)), np.array([0.0, 0.0, -1.0]))
    assert summary.n_points == 0 and service.n_probes == 0
    assert summary.max_variance == pytest.approx(service.config.gp.signal_std_m**2)


def test_coarse_variance_twin_tracks_the_exact_variance():
    rng = np.random.default_rng(4)
    service = _service()
    for d in ([1, 0, 0], [0, 1, 0.2], [0, 0, 1], [-0.5, -0.5, 0.5]):
        _probe(service, d, rng)
    query = rng.normal(size=(400, 3))
    query = 0.09 * query / np.linalg.norm(query, axis=1, keepdims=True)
    coarse, exact = service.posterior_variance(query), service.posterior_variance(query, exact=True)
    prior_var = service.config.gp.signal_std_m**2
    assert np.all(coarse >= exact - 1e-12)  # fewer, noisier observations: never more certain
    assert np.abs(coarse - exact).max() < 0.1 * prior_var


def test_an_empty_press_moves_the_surface_and_the_next_probe_away():
    service = _service()
    rng = np.random.default_rng(1)
    _probe(service, [0.0, 0.0, 1.0], rng)  # the top is known
    top = np.array([0.0, 0.0, 0.3])
    first = service.select_probe(top, lambda p, n: True)
    side, normal = first.point_base_m, first.normal_base
    # The fingertips went from 3 cm outside the estimate there to 3 cm inside it: nothing.
    start, end = side + 0.03 * normal, side - 0.03 * normal
    before = service.posterior_sdf(np.array([side, end]))
    summary = service.update_free_space(start, end)
    after = service.posterior_sdf(np.array([side, end]))
    # The field rises where the fingers passed (the GP's signal scale bounds how far).
    assert abs(before[0]) < 1e-3 and after[0] > 0.004
    assert after[1] - before[1] > 0.02
    assert summary.n_points == len(service.contacts_base_m)  # no contacts were added
    chosen = service.select_probe(top, lambda p, n: True)
    assert np.linalg.norm(chosen.point_base_m - side) > 0.03  # it goes elsewhere now
    with pytest.raises(ValueError, match="finite"):
        service.update_free_space(np.full(3, np.nan), end)


@pytest.mark.parametrize("strategy", ["variance", "fixed"])
def test_no_candidate_facing_down_is_offered(strategy):
    service = _service(strategy=strategy)
    tcp = np.array([0.0, 0.0, 0.3])
    for _ in range(12):
        target = service.select_probe(tcp, lambda p, n: True)
        assert target.normal_base[2] >= service.config.selection.min_normal_z
        if strategy == "variance":
            service.update_free_space(target.point_base_m, target.point_base_m)


@pytest.mark.parametrize("method", ["gp_prior", "sphere"])
def test_surface_clearance_is_cautious_where_unprobed(method):
    rng = np.random.default_rng(3)
    service = _service(method)
    for d in ([1, 0, 0], [1, 0.3, 0.2], [1, -0.3, -0.2]):
        _probe(service, d, rng)
    probed, unprobed = np.array([0.12, 0.0, 0.0]), np.array([-0.12, 0.0, 0.0])
    mean = service.surface_clearance(np.stack([probed, unprobed]), n_std=0.0)
    np.testing.assert_allclose(mean, [0.03, 0.03], atol=0.004)  # 3 cm off the 9 cm sphere
    cautious = service.surface_clearance(np.stack([probed, unprobed]), n_std=2.0)
    assert mean[0] - cautious[0] < 0.01  # well known near the contacts
    assert mean[1] - cautious[1] > 2 * (mean[0] - cautious[0])  # less so on the far side
    if method != "sphere":
        std = np.sqrt(service.posterior_variance(unprobed[None]))[0]
        assert cautious[1] == pytest.approx(mean[1] - 2 * std)
