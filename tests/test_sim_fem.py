"""The MOE finger mechanics: mesh, FEM terms, equilibrium, bending, contact, shapes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from scipy.spatial import cKDTree

from moecare_tasks.moe import fem
from moecare_tasks.moe.contact_terms import (
    LaggedFriction,
    SdfContact,
    SurfaceContact,
    onset_penalty,
    point_weights,
)
from moecare_tasks.moe.fem import Cable, NeoHookean, embedding_matrix, lame_parameters
from moecare_tasks.moe.finger_mesh import build_finger_mesh
from moecare_tasks.moe.moe_model import ContactSpec, MoeModel, servo_ticks_to_displacement
from moecare_tasks.moe.newton import NewtonParams, solve_equilibrium
from moecare_tasks.moe.params import FingerParams, MoeParams
from moecare_tasks.sim import shapes

SMALL = FingerParams(
    coarse_cells_across=2, coarse_cells_along=6, fine_cells_across=4, fine_cells_along=12
)


@pytest.fixture(scope="module")
def model() -> MoeModel:
    return MoeModel(MoeParams(finger=SMALL))


def _tip(model: MoeModel, result, finger: int) -> np.ndarray:
    ids = np.flatnonzero(model.finger_of_vertex == finger)
    top = ids[np.argmax(model.rest_surface_m[ids, 2])]
    return result.surface_m[top]


def _sphere_against_finger0_side(depth_m: float, radius_m: float = 0.02) -> shapes.Sphere:
    """A sphere touching finger 0's -x side at 60 mm height, pushed in by depth_m."""
    half_width = SMALL.width_m / 2
    pose = np.eye(4)
    pose[:3, 3] = (-0.015 - half_width - radius_m + depth_m, 0.0, 0.06)
    return shapes.Sphere(pose=pose, radius_m=radius_m)


def test_default_mesh_is_watertight_with_enough_vertices_and_markers_on_minus_y():
    mesh = build_finger_mesh()
    surface = trimesh.Trimesh(mesh.surface_m, mesh.faces, process=False)
    assert surface.is_watertight and surface.is_winding_consistent
    assert surface.volume > 0  # outward faces
    assert len(mesh.surface_m) >= 500
    assert len(mesh.marker_vertex_ids) == 7
    markers = mesh.surface_m[mesh.marker_vertex_ids]
    assert np.all(markers[:, 1] < -0.008) and np.all(np.abs(markers[:, 0]) < 1e-9)
    assert np.all(np.diff(markers[:, 2]) > 0)
    # Every fine vertex is reproduced by its barycentric embedding at rest.
    embedded = np.einsum("vk,vki->vi", mesh.surface_bary, mesh.nodes_m[mesh.tets[mesh.surface_tet]])
    np.testing.assert_allclose(embedded, mesh.surface_m, atol=1e-12)


def test_model_layout_two_fingers(model: MoeModel):
    v = model.rest_surface_m
    assert len(v) == 2 * model.vertices_per_finger
    assert np.all(v[model.finger_of_vertex == 0, 0] < 0) and np.all(
        v[model.finger_of_vertex == 1, 0] > 0
    )
    assert model.surface_faces.max() == len(v) - 1
    assert len(model.marker_vertex_ids) == 14
    assert servo_ticks_to_displacement(4096, SMALL) == pytest.approx(
        2 * np.pi * SMALL.spool_radius_m
    )


def _fd_gradient(term, x, idx, h=1e-8):
    out = []
    for k in idx:
        d = np.zeros(x.size)
        d[k] = h
        d = d.reshape(x.shape)
        out.append((term.energy(x + d) - term.energy(x - d)) / (2 * h))
    return np.asarray(out)


def test_energy_gradients_and_hessian_match_finite_differences(model: MoeModel):
    finger = model.fingers[0]
    rng = np.random.default_rng(0)
    x = finger.rest + rng.normal(scale=3e-4, size=finger.rest.shape)
    idx = rng.choice(x.size, 10, replace=False)
    cable = finger.cables[0].with_free_length(finger.rest_cable_length[0] - 0.002)
    contact = SdfContact(
        finger.surface_embed,
        finger.area,
        _sphere_against_finger0_side(0.002),
        1e9,
        0.002,
        2e6,
        2e-4,
    )
    for term in (finger.elastic, cable, contact):
        _, g, H = term.energy_grad_hess(x, False)
        np.testing.assert_allclose(g.ravel()[idx], _fd_gradient(term, x, idx), rtol=1e-4, atol=1e-9)
    # The exact elastic and cable Hessians are the derivatives of their gradients.
    for term in (finger.elastic, cable):
        H = term.energy_grad_hess(x, False)[2].tocsc()  # any scipy sparse format
        for k in [*idx[:4], 3 * cable.nodes[len(cable.nodes) // 2] + 2]:
            d = np.zeros(x.size)
            d[k] = 1e-8
            gp = term.energy_grad_hess(x + d.reshape(x.shape), False)[1].ravel()
            gm = term.energy_grad_hess(x - d.reshape(x.shape), False)[1].ravel()
            np.testing.assert_allclose(H[:, [k]].toarray().ravel(), (gp - gm) / 2e-8, atol=1e-3)
    # The projected Hessian is positive semi-definite.
    _, _, Hp = finger.elastic.energy_grad_hess(x, True)
    assert np.linalg.eigvalsh(Hp.toarray()).min() > -1e-8


def test_onset_penalty_is_c2():
    s = np.array([-1e-4, 0.0, 1e-4, 2e-4 - 1e-12, 2e-4 + 1e-12, 5e-4])
    e, de, dde = onset_penalty(s, 1e9, 2e-4)
    assert e[0] == de[0] == dde[0] == 0
    assert de[3] == pytest.approx(de[4], rel=1e-6) and dde[3] == pytest.approx(dde[4], rel=1e-6)
    assert np.all(np.diff(e) >= 0)


class _Kinked:
    """k/2 |x - c|^2 + w |x_0| on one node (metres): a kink at x_0 = 0, where the smooth
    part's pull falls short of the kink's by w - k c (N): the residual that remains there."""

    def __init__(self, k_n_m: float, c_m: float, w_n: float):
        self.k, self.c, self.w = k_n_m, c_m, w_n

    def energy(self, x: np.ndarray) -> float:
        return 0.5 * self.k * float(np.sum((x - self.c) ** 2)) + self.w * abs(float(x[0, 0]))

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        g = self.k * (x - self.c)
        g[0, 0] += self.w * np.sign(x[0, 0])
        H = sp.identity(x.size, format="coo") * self.k if hessian else None
        return self.energy(x), g, H


def test_a_solve_stalled_at_a_kink_is_converged_only_within_the_stall_tolerance():
    """Newton's line search cuts its steps ever shorter at a kink: the solve counts as
    converged once it has stalled there with the imbalance below stall_tolerance_n (5e-4 N
    left here), and fails where that is as tight as the tolerance (the dataset's setting)."""
    kinked, x0, free = _Kinked(100.0, 1e-3, 0.1 + 5e-4), np.full((1, 3), 5e-4), np.array([True])
    tight = solve_equilibrium(x0, [kinked], free, NewtonParams(stall_tolerance_n=1e-4))
    assert not tight.converged
    trace: list = []
    loose = solve_equilibrium(x0, [kinked], free, NewtonParams(stall_tolerance_n=1e-3), trace=trace)
    assert loose.converged and 5e-4 <= loose.residual_n < 1e-3
    assert loose.iterations < tight.iterations and abs(loose.x[0, 0]) < 1e-6
    assert min(alpha for _, alpha, _ in trace) > NewtonParams().stall_step_fraction


def test_rest_state_is_an_equilibrium_below_tolerance(model: MoeModel):
    result = model.solve(np.zeros(4))
    assert result.converged
    assert result.residual_n < model.params.newton.tolerance_n
    assert result.max_penetration_m == 0 and not result.contact_label.any()
    np.testing.assert_allclose(result.net_force_n, 0.0)


def test_bending_is_monotonic_in_pull_and_mirror_symmetric(model: MoeModel):
    pulls = [0.0005, 0.0015, 0.003]
    tips_x = []
    for pull in pulls:
        plus = model.solve(np.array([pull, 0.0, 0.0, 0.0]))
        minus = model.solve(np.array([-pull, 0.0, 0.0, 0.0]))
        assert plus.converged and minus.converged
        assert plus.residual_n < model.params.newton.tolerance_n
        tip_p, tip_m = _tip(model, plus, 0), _tip(model, minus, 0)
        centre = -model.params.finger_spacing_m / 2
        # Mirror image about the finger's centre plane x = centre.
        assert tip_p[0] - centre == pytest.approx(-(tip_m[0] - centre), abs=1e-6)
        assert tip_p[1:] == pytest.approx(tip_m[1:], abs=1e-6)
        tips_x.append(tip_p[0] - centre)
        # The pulled tendon is taut, its antagonist slack.
        assert plus.tendon_tension_n[0] > 0 and plus.tendon_tension_n[1] == 0
    assert np.all(np.diff(tips_x) > 0) and tips_x[0] > 0
    # The y pair bends towards +y; the other finger does not move.
    bent_y = model.solve(np.array([0.0, 0.002, 0.0, 0.0]))
    rest = model.solve(np.zeros(4))
    assert _tip(model, bent_y, 0)[1] > 0.002
    np.testing.assert_allclose(_tip(model, bent_y, 1), _tip(model, rest, 1), atol=1e-9)


def test_press_penetration_labels_and_no_inversion(model: MoeModel):
    contact = ContactSpec(_sphere_against_finger0_side(0.004))
    result = model.solve(np.array([0.001, 0.0, 0.0, 0.0]), contact)
    assert result.converged and result.residual_n < model.params.newton.stall_tolerance_n
    assert result.max_penetration_m < 0.0005
    assert result.min_det_f > 0
    d = result.surface_distance_m
    np.testing.assert_array_equal(result.contact_label, d <= model.params.label_tolerance_m)
    assert result.contact_label.sum() >= 1
    assert not result.contact_label[model.finger_of_vertex == 1].any()
    # Forces act only where the penalty is active, and push the finger away (+x).
    loaded = np.linalg.norm(result.contact_force_n, axis=1) > 0
    assert np.all(d[loaded] < model.params.contact_onset_m)
    assert result.net_force_n[0] > 0
    np.testing.assert_allclose(result.net_force_n, result.contact_force_n.sum(axis=0))
    # The sphere's own signed distance agrees with the reported one.
    d_check, _ = contact.sdf(result.surface_m)
    np.testing.assert_allclose(d_check[model.finger_of_vertex == 0], d[model.finger_of_vertex == 0])


def test_wrench_grows_with_press_depth(model: MoeModel):
    forces, warm = [], None
    for depth in (0.001, 0.002, 0.003, 0.004):
        result = model.solve(np.zeros(4), ContactSpec(_sphere_against_finger0_side(depth)), warm)
        assert result.converged
        forces.append(np.linalg.norm(result.net_force_n))
        warm = result.state
    assert np.all(np.diff(forces) > 0)


def test_compliant_layer_touches_earlier_and_pushes_softer(model: MoeModel):
    sphere = _sphere_against_finger0_side(0.001)
    bare = model.solve(np.zeros(4), ContactSpec(sphere))
    haired = model.solve(np.zeros(4), ContactSpec(sphere, layer_thickness_m=0.003))
    assert haired.converged
    assert np.linalg.norm(haired.net_force_n) > np.linalg.norm(bare.net_force_n)
    away = model.solve(np.zeros(4), ContactSpec(_sphere_against_finger0_side(-0.002)))
    layered_away = model.solve(
        np.zeros(4), ContactSpec(_sphere_against_finger0_side(-0.002), layer_thickness_m=0.003)
    )
    assert not away.contact_label.any() and layered_away.contact_label.any()
    assert np.linalg.norm(layered_away.net_force_n) < np.linalg.norm(bare.net_force_n)


def test_solves_are_reproducible_and_warm_starts_agree(model: MoeModel):
    contact = ContactSpec(_sphere_against_finger0_side(0.003))
    u = np.array([0.001, -0.0005, 0.0, 0.0])
    a = MoeModel(MoeParams(finger=SMALL)).solve(u, contact)
    b = MoeModel(MoeParams(finger=SMALL)).solve(u, contact)
    np.testing.assert_array_equal(a.surface_m, b.surface_m)
    near = model.solve(u, ContactSpec(_sphere_against_finger0_side(0.0025)))
    warm = model.solve(u, contact, warm=near.state)
    np.testing.assert_allclose(warm.surface_m, a.surface_m, atol=2e-6)


def test_a_stale_warm_start_from_another_press_gives_the_cold_answer(model: MoeModel):
    """A warm start from a press on the other side (finger 0 bent 12 mm towards +x) must not
    leave the finger straddling a thin plate that the free finger just touches on +x."""
    u = np.zeros(4)
    other = model.solve(u, ContactSpec(_sphere_against_finger0_side(0.010)))
    ids = np.flatnonzero(model.finger_of_vertex == 0)
    pose = np.eye(4)
    pose[:3, 3] = (model.solve(u).surface_m[ids, 0].max() + 0.0025, 0.0, 0.06)
    contact = ContactSpec(shapes.Box(pose=pose, half_extents_m=(0.003, 0.03, 0.03)))
    cold = model.solve(u, contact)
    warm = model.solve(u, contact, warm=other.state)
    assert warm.max_penetration_m < 1e-4
    np.testing.assert_allclose(warm.net_force_n, cold.net_force_n, atol=0.02)


def test_bad_tendon_input_is_refused(model: MoeModel):
    with pytest.raises(ValueError, match="4 finite values"):
        model.solve(np.zeros(3))


SHAPES = [
    shapes.Sphere(radius_m=0.03),
    shapes.Ellipsoid(radii_m=(0.04, 0.03, 0.02)),
    shapes.Capsule(radius_m=0.02, half_length_m=0.03),
    shapes.TaperedCapsule(radius_0_m=0.03, radius_1_m=0.015, length_m=0.06),
    shapes.Box(half_extents_m=(0.03, 0.02, 0.01)),
    shapes.Plane(),
]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: type(s).__name__)
def test_sdf_normals_are_unit_gradients_and_poses_apply(shape):
    rng = np.random.default_rng(1)
    pose = np.eye(4)
    q = rng.normal(size=4)
    pose[:3, :3] = trimesh.transformations.quaternion_matrix(q / np.linalg.norm(q))[:3, :3]
    pose[:3, 3] = (0.01, -0.02, 0.03)
    placed = shape.moved(pose)
    points = pose[:3, 3] + rng.normal(scale=0.04, size=(500, 3))
    d, n = placed(points)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    h = 1e-7
    grad = np.stack(
        [(placed(points + h * e)[0] - placed(points - h * e)[0]) / (2 * h) for e in np.eye(3)], 1
    )
    smooth = np.linalg.norm(grad, axis=1) > 0.5
    cos = np.einsum("ij,ij->i", grad[smooth], n[smooth]) / np.linalg.norm(grad[smooth], axis=1)
    assert np.median(cos) > 0.999
    # Same distances as the unmoved shape at the points mapped back.
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    np.testing.assert_allclose(shape(local)[0], d, atol=1e-12)


def test_mesh_sdf_matches_sphere_and_union_takes_nearest():
    ico = trimesh.creation.icosphere(subdivisions=4, radius=0.03)
    mesh_sdf = shapes.MeshSdf(ico.vertices, ico.faces)
    points = np.random.default_rng(2).normal(scale=0.04, size=(300, 3))
    d_mesh, n_mesh = mesh_sdf(points)
    d_ref, n_ref = shapes.Sphere(radius_m=0.03)(points)
    np.testing.assert_allclose(d_mesh, d_ref, atol=2e-4)
    assert np.median(np.einsum("ij,ij->i", n_mesh, n_ref)) > 0.99
    both = shapes.Union(
        [shapes.Sphere(radius_m=0.01), shapes.Box(half_extents_m=(0.05, 0.05, 0.001))]
    )
    d, _ = both(np.array([[0.0, 0.0, 0.005], [0.04, 0.0, 0.005]]))
    np.testing.assert_allclose(d, [-0.005, 0.004], atol=1e-12)


def test_fem_building_blocks_validate_input():
    with pytest.raises(ValueError):
        lame_parameters(85e3, 0.5)
    rest = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    with pytest.raises(ValueError, match="inverted"):
        NeoHookean(rest, np.array([[0, 2, 1, 3]]), 1.0, 1.0)
    tets = np.array([[0, 1, 2, 3]])
    E = embedding_matrix(np.array([0]), np.array([[0.25] * 4]), tets, 4)
    np.testing.assert_allclose(E @ rest.ravel(), rest.mean(axis=0))
    cable = Cable(np.array([0, 0]), np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]]), tets, 10.0, 0.5)
    assert cable.tension_n(rest) == pytest.approx(5.0)


def test_cofactors_and_determinants_are_numpys():
    rng = np.random.default_rng(3)
    F = np.eye(3) + 0.4 * rng.standard_normal((200, 3, 3))  # some of them inverted
    cofactor = fem._cofactor(F)
    det = np.linalg.det(F)
    np.testing.assert_allclose(
        cofactor, det[:, None, None] * np.linalg.inv(F).transpose(0, 2, 1), atol=1e-12
    )
    np.testing.assert_allclose(fem._det(F), det, atol=1e-12)
    assert np.array_equal(fem._det(F, cofactor), fem._det(F))  # the same sums either way
    assert np.any(det < 0)


def test_finger_to_finger_contact_gradient_is_exact_internal_and_its_hessian_psd(model: MoeModel):
    f0, f1 = model.fingers
    zero = sp.csr_matrix(f0.surface_embed.shape)
    embeds = (
        sp.hstack([f0.surface_embed, zero], format="csr"),
        sp.hstack([zero, f1.surface_embed], format="csr"),
    )
    term = SurfaceContact(embeds, model.mesh.vertex_area_m2, model.mesh.faces, 1e9, 2e-4)
    # Finger 1 moved across to 0.1 mm from finger 0's inner face, inside the penalty's onset.
    gap = model.params.finger_spacing_m - SMALL.width_m
    rng = np.random.default_rng(3)
    x = np.concatenate([f0.rest, f1.rest - [gap - 1e-4, 0.0, 0.0]])
    x += rng.normal(scale=2e-5, size=x.shape)
    energy, g, H = term.energy_grad_hess(x)
    assert energy > 0 and 0 < term.gap_m(x) < 2e-4
    moving = np.flatnonzero(np.abs(g.ravel()) > 1e-3 * np.abs(g).max())
    idx = rng.choice(moving, 12, replace=False)
    np.testing.assert_allclose(g.ravel()[idx], _fd_gradient(term, x, idx), rtol=1e-3, atol=1e-9)
    # Equal and opposite: the fingers' contact adds no net force at the wrist.
    np.testing.assert_allclose(g.sum(axis=0), 0.0, atol=1e-9 * np.abs(g).max())
    assert np.linalg.eigvalsh(H.toarray()).min() > -1e-6 * abs(H).max()


def _x_shift(model: MoeModel, result, finger: int) -> float:
    ids = model.finger_of_vertex == finger
    return float(np.max(np.abs(result.surface_m[ids, 0] - model.rest_surface_m[ids, 0])))


def test_fingers_bent_into_each_other_meet_mirror_symmetric_without_overlap(model: MoeModel):
    nv = model.vertices_per_finger
    result = model.solve(np.array([0.003, 0.0, -0.003, 0.0]))
    assert result.converged and -5e-5 < result.finger_gap_m < model.params.contact_onset_m
    # Alone, each finger's tip would bend about 3 mm past the midline, into the other.
    assert np.max(result.surface_m[:nv, 0]) < 0.0
    flip = np.array([-1.0, 1.0, 1.0])
    partner = cKDTree(model.rest_surface_m[nv:] * flip).query(model.rest_surface_m[:nv])[1]
    mirrored = result.surface_m[nv:][partner] * flip
    np.testing.assert_allclose(result.surface_m[:nv], mirrored, atol=1e-6)
    np.testing.assert_allclose(result.net_force_n, 0.0)
    # Pulled harder, the rounded tips slide past each other (frictionless): still no overlap.
    harder = model.solve(np.array([0.005, 0.0, -0.005, 0.0]))
    assert harder.converged and harder.finger_gap_m > -5e-5


def test_one_finger_bent_against_the_other_pushes_it_aside(model: MoeModel):
    straight = model.solve(np.zeros(4))
    pushed = model.solve(np.array([0.006, 0.0, 0.0, 0.0]))
    assert pushed.converged and pushed.finger_gap_m > -5e-5
    assert _x_shift(model, straight, 1) < 1e-4
    assert _x_shift(model, pushed, 1) > 0.0005


def test_an_object_pressing_one_finger_into_the_other_bends_both(model: MoeModel):
    warm, result = None, None
    for depth in (0.004, 0.008, 0.012, 0.014):
        spec = ContactSpec(_sphere_against_finger0_side(depth))
        result = model.solve(np.zeros(4), spec, warm=warm)
        warm = result.state
    assert result.converged and result.finger_gap_m > -5e-5
    assert result.max_penetration_m < 5e-4
    assert _x_shift(model, result, 1) > 0.002


def test_friction_gradient_and_hessian_are_exact_and_the_hessian_psd(model: MoeModel):
    finger = model.fingers[0]
    rng = np.random.default_rng(4)
    x = finger.rest + rng.normal(scale=3e-5, size=finger.rest.shape)
    points = finger.surface(finger.rest)
    normal = rng.normal(size=points.shape)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    # Some points within the slip distance of their anchors (sticking), some beyond (sliding).
    anchors = points + rng.normal(scale=1e-4, size=points.shape)
    force = np.where(rng.uniform(size=len(points)) < 0.5, 0.0, rng.uniform(0.01, 0.1, len(points)))
    term = LaggedFriction(finger.surface_embed, anchors, normal, force, 0.6, 1e-4)
    _, g, H = term.energy_grad_hess(x)
    H = H.tocsr()
    idx = rng.choice(np.flatnonzero(np.abs(g.ravel()) > 1e-6), 10, replace=False)
    np.testing.assert_allclose(g.ravel()[idx], _fd_gradient(term, x, idx), rtol=1e-4, atol=1e-9)
    for k in idx[:4]:
        d = np.zeros(x.size)
        d[k] = 1e-9
        gp = term.energy_grad_hess(x + d.reshape(x.shape))[1].ravel()
        gm = term.energy_grad_hess(x - d.reshape(x.shape))[1].ravel()
        np.testing.assert_allclose(H[:, [k]].toarray().ravel(), (gp - gm) / 2e-9, atol=1e-2)
    assert np.linalg.eigvalsh(H.toarray()).min() > -1e-8
    # Coulomb's bound: no point's friction exceeds mu times its normal force.
    bound = 0.6 * force[term.point_ids]
    assert np.all(np.linalg.norm(term.point_forces(x), axis=1) <= bound * (1 + 1e-9))


def _slab_against_finger0_side(depth_m: float) -> shapes.Box:
    """A slab on finger 0's -x side from 15 to 35 mm height, 100 mm wide along y, pushed in by
    depth_m: sliding it along y leaves its field unchanged, only friction sees the motion."""
    pose = np.eye(4)
    pose[:3, 3] = (-0.015 - SMALL.width_m / 2 - 0.01 + depth_m, 0.0, 0.025)
    return shapes.Box(pose=pose, half_extents_m=(0.01, 0.05, 0.01))


@pytest.mark.parametrize("mu", [0.0, 0.5])
def test_friction_sticks_then_slides_at_mu_times_the_normal_force(model: MoeModel, mu: float):
    spec = ContactSpec(_slab_against_finger0_side(0.001), friction_coefficient=mu)
    first = model.solve(np.zeros(4), spec)  # the first touch has no anchors yet
    assert first.net_force_n[0] > 0.1 and first.net_force_n[1] == pytest.approx(0.0, abs=1e-9)
    y0 = first.surface_m[first.contact_label, 1].mean()
    warm, drag, bound, shift = first.state, [], [], []
    for step_m in [2e-5] + [2e-4] * 12:  # the slab slides along +y
        motion = np.eye(4)
        motion[1, 3] = step_m
        result = model.solve(np.zeros(4), spec, warm=warm, object_motion=motion)
        assert result.converged and result.max_penetration_m < 5e-4
        drag.append(result.net_force_n[1])
        bound.append(mu * np.linalg.norm(warm.normal_force_n, axis=1).sum())
        shift.append(result.surface_m[result.contact_label, 1].mean() - y0)
        warm = result.state
    if mu == 0:
        np.testing.assert_allclose(drag, 0.0, atol=1e-9)
        np.testing.assert_allclose(shift, 0.0, atol=1e-9)
        return
    # Sticking: the contact moves with the slab, well below the Coulomb bound.
    assert shift[0] == pytest.approx(2e-5, rel=0.2) and drag[0] < 0.5 * bound[0]
    # Then sliding, dragged at the bound; the contact lags behind the slab.
    assert drag[-1] == pytest.approx(bound[-1], rel=0.02) and shift[-1] < 0.5 * 0.00242
    assert np.all(np.diff(drag) > -1e-4) and np.all(np.asarray(drag) <= np.asarray(bound) * 1.001)


def _press_in_steps(model: MoeModel, predict: bool) -> tuple[list, int]:
    """Finger 0 pressed by the sphere (friction 0.3) 0.2 mm deeper at each step, each solve
    warm-started from the last (and predicted from the last two, with `predict`); the results
    and the Newton iterations in all."""
    warm = before = None
    results, iterations = [], 0
    motion = np.eye(4)
    motion[0, 3] = 2e-4  # the sphere's motion between steps
    for k in range(10):
        spec = ContactSpec(_sphere_against_finger0_side(5e-4 + 2e-4 * k), friction_coefficient=0.3)
        moved = None if warm is None else motion
        result = model.solve(np.zeros(4), spec, warm=warm, object_motion=moved, warm_before=before)
        assert result.converged
        results.append(result)
        iterations += result.iterations
        before, warm = (warm if predict else None), result.state
    return results, iterations


def test_a_predicted_warm_start_finds_the_same_equilibria_in_fewer_iterations(model: MoeModel):
    predicted, fewer = _press_in_steps(model, predict=True)
    last, more = _press_in_steps(model, predict=False)
    assert fewer < 0.7 * more
    for a, b in zip(predicted, last, strict=True):
        np.testing.assert_allclose(a.surface_m, b.surface_m, atol=5e-6)
        np.testing.assert_allclose(a.net_force_n, b.net_force_n, atol=1e-3)


def test_a_prediction_that_would_invert_the_finger_starts_from_the_warm_state(model: MoeModel):
    spec = ContactSpec(_sphere_against_finger0_side(0.002))
    warm = model.solve(np.zeros(4), spec).state
    # A change that takes the finger through its centre: moved on by it, it is inverted.
    wild = tuple(3 * n - 2 * n.mean(axis=0) for n in warm.nodes_m)
    plain = model.solve(np.zeros(4), spec, warm=warm)
    guarded = model.solve(np.zeros(4), spec, warm=warm, warm_before=replace(warm, nodes_m=wild))
    np.testing.assert_array_equal(guarded.surface_m, plain.surface_m)
    assert guarded.iterations == plain.iterations


def test_a_contact_term_started_from_known_distances_gives_the_same_answers_cheaper(
    model: MoeModel,
):
    """Seeded with the free surface's distances, a contact term's first evaluation near it
    asks the object only where its penalty can act, with the same energy, gradient and
    Hessian as a term that asks everywhere."""
    finger = model.fingers[0]
    sphere = _sphere_against_finger0_side(0.002)
    asked = []

    def counted(points):
        asked.append(len(points))
        return sphere(points)

    free = finger.surface(finger.rest)
    seeded = SdfContact(
        finger.surface_embed, finger.area, counted, 1e9, 0.0, 0.0, 2e-4,
        reference=(free, sphere(free)[0]),
    )  # fmt: skip
    plain = SdfContact(finger.surface_embed, finger.area, sphere, 1e9, 0.0, 0.0, 2e-4)
    x = finger.rest + np.array([0.0005, 0.0, 0.0])  # 0.5 mm from the rest, still pressed
    e1, g1, H1 = seeded.energy_grad_hess(x, False)
    e2, g2, H2 = plain.energy_grad_hess(x, False)
    assert e1 > 0 and e1 == e2 and np.array_equal(g1, g2)
    np.testing.assert_array_equal(H1.toarray(), H2.toarray())
    assert 0 < asked[0] < 0.5 * len(free)


def test_contact_terms_read_each_points_nodes_and_weights_off_the_embed():
    mesh = build_finger_mesh()
    embed = embedding_matrix(mesh.surface_tet, mesh.surface_bary, mesh.tets, len(mesh.nodes_m))
    nodes, weights = point_weights(embed)
    order = np.argsort(mesh.tets[mesh.surface_tet], axis=1)  # CSR keeps each row's nodes sorted
    np.testing.assert_array_equal(nodes, np.take_along_axis(mesh.tets[mesh.surface_tet], order, 1))
    np.testing.assert_array_equal(weights, np.take_along_axis(mesh.surface_bary, order, 1))
    W = sp.csr_matrix(([0.5, 0.2, 0.3, 1.0], ([0, 0, 0, 1], [0, 1, 2, 1])), shape=(2, 3))
    nodes, weights = point_weights(sp.kron(W, sp.identity(3), format="csr"))
    np.testing.assert_array_equal(nodes, [[0, 1, 2], [1, 0, 0]])  # the second point padded
    np.testing.assert_array_equal(weights, [[0.5, 0.2, 0.3], [1.0, 0.0, 0.0]])
    skewed = embed.tolil()
    skewed[1, 1] = 0.5  # the point's y moves unlike its x
    with pytest.raises(ValueError, match="kron"):
        point_weights(skewed.tocsr())
